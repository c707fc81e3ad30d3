"""TLS must not cost the loop (issue 15): F/T sample → joint set-point latency and controller deadline misses
over two hosts, with mutual TLS + access control against plain TCP, side by side in one run.

The two hosts are two network namespaces joined by a veth pair (tests/twohost/netns.py; root needed). The
shipped deployment is installed twice by `orbitemu deploy install`: as shipped (tls/ endpoints, mutual TLS,
access control) and a plain copy (tcp/ endpoints, TLS and access control off). Each round runs the collision
scenario for `--seconds` of scenario time on each variant in turn (order alternating per round), every process
started from its installed unit, and reads the recording:

- latency = `RobotState.latency_s` (sample stamp → the controller cycle whose set-point first uses it), each
  new value once, while tracking — as bench/e2e_latency.py;
- deadline misses = the controllers' own counters (ServiceStatus.deadline_misses / cycles) over the run.

`--one-process` installs the control computer's four nodes as one `orbitemu host` process
(`orbitemu-control-host.service`, `deploy install --one-process`); `--realtime` applies every unit's SCHED_FIFO
priority, `--realtime-simulator` only the ODS's and the recorder's (as the two-host test runs them: on a shared
2-core machine a control host at FIFO starves everything else, at normal scheduling the recorder starves).

Usage: sudo .venv/bin/python bench/two_host_tls.py [--seconds 8] [--rounds 2] [--one-process]
       [--realtime | --realtime-simulator]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.deploy import certs  # noqa: E402
from services.deploy.install import MACHINES, Machine, machine_spec  # noqa: E402
from services.interfaces.messages import RobotState, ServiceStatus  # noqa: E402
from tests.support import wait_until  # noqa: E402
from tests.twohost.lab import K, Lab, Observed, recorded  # noqa: E402
from tests.twohost.netns import TwoHosts, namespaces_unavailable  # noqa: E402

SERVICES = ["ods/ods", "recorder/recorder", "dashboard/dashboard", "controller/robot_1", "controller/robot_2",
            "ftsensor/ft_1", "ftsensor/ft_2"]


def plain_copy(tls_prefix: Path, plain: Path) -> None:
    """The installed deployment with tcp/ endpoints and TLS and access control switched off."""
    shutil.copytree(tls_prefix, plain, symlinks=True)
    for f in plain.rglob("*"):
        if f.is_file() and f.suffix in (".toml", ".json5", ".service", ".target", "") and f.stat().st_size < 1e6:
            try:
                s = f.read_text()
            except UnicodeDecodeError:
                continue
            s = s.replace(str(tls_prefix), str(plain))
            if f.suffix in (".toml", ".json5"):
                s = s.replace("tls/", "tcp/").replace("enable_mtls: true", "enable_mtls: false")
                s = re.sub(r'access_control: \{\n(\s*)"enabled": true', r'access_control: {\n\1"enabled": false', s)
            f.write_text(s)


SIMULATOR_RT = {"orbitemu-recorder.service", "orbitemu-ods.service"}


def run_variant(hosts: TwoHosts, prefix: Path, cdir: Path, seconds: float, realtime: str, tls: bool,
                logs: Path, specs: dict[str, Machine]) -> dict[str, dict[str, float]]:
    """One scenario run on one installed variant: per robot latency percentiles [ms] and deadline misses [%]."""
    logs.mkdir(parents=True)
    lab = Lab(hosts, prefix, logs, realtime=realtime == "all")
    etc = prefix / "etc/orbitemu"
    proto = "tls" if tls else "tcp"
    try:
        for machine, m in specs.items():
            for inst in m.instances:
                lab.start_unit(machine, inst, realtime=realtime == "all" or (
                    realtime == "simulator" and inst in SIMULATOR_RT))
        lab.spawn("observer", hosts.run_in(hosts.ctl, [
            sys.executable, "-m", "tests.twohost.observer", "--zenoh-config", str(etc / "zenoh/control-pc.json5"),
            "--tls-certificate", str(cdir / "observer.crt"), "--tls-key", str(cdir / "observer.key"),
            "--listen", f"{proto}/{hosts.ctl_addr}:0", "--out", str(logs / "observed.jsonl"),
            "--downsample-hz", "50", "--key=emu/sat/sat1/state"]), env={**os.environ, "PYTHONPATH": str(ROOT)})
        obs = Observed(logs / "observed.jsonl")
        lab.wait_alive(obs, SERVICES, timeout_s=180)
        time.sleep(2.0)  # the robots settle on the initial pose
        # operator start (ctl uses the variant's files: tcp/ listen for the plain one)
        if tls:
            lab.ctl_ok("start")
        else:
            _plain_start(lab, hosts)
        t0 = time.time_ns()

        def scenario_time() -> float:
            s = obs.last(K.sat_state("sat1"))
            return float(s["st"]) if s is not None and s["run"] == "running" else -1.0

        resumes = [0.0]

        def progressed() -> bool:
            # a run paused by a lost peer (a lease expired on a saturated machine) is resumed by this operator:
            # the latency is measured while running, the pauses are counted and reported
            s = obs.last(K.sat_state("sat1"))
            if s is not None and s["run"] == "paused" and time.monotonic() - resumes[-1] > 3.0:
                resumes.append(time.monotonic())
                if tls:
                    lab.ctl("resume")
                else:
                    _plain_ctl(lab, hosts, "resume")
            return scenario_time() >= seconds

        wait_until(progressed, 300 + seconds * 5, f"scenario time {seconds} s")
        t1 = time.time_ns()
        crashed = lab.crashed()
        codes = lab.stop_all()
        if crashed or any(c != 0 for c in codes.values()):
            raise RuntimeError(f"a process failed: {crashed or codes}")
    finally:
        lab.stop_all()
    runs = list((prefix / "var/lib/orbitemu/runs").glob("run-*.mcap"))
    msgs = recorded(max(runs, key=lambda p: p.stat().st_mtime))
    for r in runs:
        r.unlink()
    out: dict[str, dict[str, float]] = {}
    for robot in ("robot_1", "robot_2"):
        lat, last = [], None
        for k, m, _ in msgs:
            if k == K.robot_state(robot) and isinstance(m, RobotState) and t0 <= m.timestamp.to_ns() <= t1:
                if m.latency_s and m.latency_s != last and m.mode == "tracking":
                    lat.append(m.latency_s)
                    last = m.latency_s
        st = [m for k, m, _ in msgs if k == K.status("controller", robot) and isinstance(m, ServiceStatus)
              and t0 <= m.timestamp.to_ns() <= t1]
        cycles = st[-1].cycles - st[0].cycles if len(st) > 1 else 0
        misses = st[-1].deadline_misses - st[0].deadline_misses if len(st) > 1 else 0
        a = np.array(lat) * 1e3
        out[robot] = {"resumes": float(len(resumes) - 1),
                      "n": float(a.size), "median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),
                      "p99_ms": float(np.percentile(a, 99)), "misses_pct": 100.0 * misses / max(cycles, 1),
                      "cycles": float(cycles)}
    return out


def _plain_ctl(lab: Lab, hosts: TwoHosts, cmd: str) -> bool:
    etc = lab.prefix / "etc/orbitemu"
    launcher = str(lab.prefix / "opt/orbitemu/bin/orbitemu")
    rc, _ = lab.run("simulator", [launcher, "ctl", "--zenoh-config", str(etc / "zenoh/simulator-pc.json5"),
                                  "--listen", f"tcp/{hosts.sim_addr}:0", "--timeout", "3", cmd])
    return rc == 0


def _plain_start(lab: Lab, hosts: TwoHosts) -> None:
    wait_until(lambda: _plain_ctl(lab, hosts, "start"), 60, "ctl start (plain)", poll_s=0.3)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=8.0, help="scenario seconds per run (default 8)")
    p.add_argument("--rounds", type=int, default=2, help="runs of each variant, interleaved (default 2)")
    rt = p.add_mutually_exclusive_group()
    rt.add_argument("--realtime", action="store_true", help="apply every unit's SCHED_FIFO priority (chrt)")
    rt.add_argument("--realtime-simulator", action="store_true",
                    help="apply only the ODS's and the recorder's SCHED_FIFO priorities")
    p.add_argument("--one-process", action="store_true",
                   help="the control computer's four nodes in one process (orbitemu-control-host.service)")
    args = p.parse_args()
    realtime = "all" if args.realtime else "simulator" if args.realtime_simulator else "none"
    specs = {m: machine_spec(m, args.one_process and m == "control") for m in MACHINES}
    why = namespaces_unavailable()
    if why:
        print(f"two_host_tls: {why}", file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="two_host_tls-"))
    hosts = TwoHosts()
    results: list[tuple[str, int, dict[str, dict[str, float]]]] = []
    try:
        cdir = tmp / "certs"
        idents = certs.lab_identities(["robot_1", "robot_2"], ["ft_1", "ft_2"], hosts.sim_addr, hosts.ctl_addr)
        certs.make_lab_certs(cdir, [*idents, certs.Identity("observer", (hosts.ctl_addr,))])
        tls_prefix = tmp / "tls"
        for machine in MACHINES:
            subprocess.run([sys.executable, "-m", "services.cli", "deploy", "install", "--machine", machine,
                            "--prefix", str(tls_prefix), "--certs", str(cdir), "--simulator-address", hosts.sim_addr,
                            "--control-address", hosts.ctl_addr,
                            *(["--one-process"] if specs[machine] is not MACHINES[machine] else [])],
                           check=True, cwd=str(ROOT), capture_output=True)
        plain_copy(tls_prefix, tmp / "plain")
        for rnd in range(args.rounds):
            order = [("tls", tls_prefix), ("plain", tmp / "plain")]
            for name, prefix in order if rnd % 2 == 0 else order[::-1]:
                print(f"round {rnd + 1}: {name} ...", flush=True)
                res = run_variant(hosts, prefix, cdir, args.seconds, realtime, name == "tls",
                                  tmp / f"logs-{name}-{rnd}", specs)
                results.append((name, rnd + 1, res))
    finally:
        hosts.close()
    print(f"\nF/T sample -> set-point latency and controller deadline misses, two hosts (veth), "
          f"{args.seconds:g} s of collision per run, control computer "
          f"{'in one process' if args.one_process else 'one process per node'}, SCHED_FIFO: {realtime}:")
    print("| variant | round | robot | samples | median | p90 | p99 | deadline misses | lost-peer pauses |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, rnd, res in results:
        for robot, r in res.items():
            print(f"| {name} | {rnd} | {robot} | {int(r['n'])} | {r['median_ms']:.2f} ms | {r['p90_ms']:.2f} ms | "
                  f"{r['p99_ms']:.2f} ms | {r['misses_pct']:.2f} % of {int(r['cycles'])} | {int(r['resumes'])} |")
    for metric in ("p99_ms", "misses_pct"):
        for name in ("tls", "plain"):
            vals = [r[metric] for n, _, res in results if n == name for r in res.values()]
            print(f"{name:>5} {metric}: mean {np.mean(vals):.3f}, worst {np.max(vals):.3f}")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
