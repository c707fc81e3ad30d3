"""The lab's two computers in one test (issue 15): two network namespaces joined by a veth pair, the shipped
deployment installed by `orbitemu deploy install` into a temporary prefix, every process started with exactly
its installed systemd unit's command line (ExecStart, Environment, WorkingDirectory read from the unit file),
mutual TLS between all processes and Zenoh access control in every one.

- the simulator host runs the ODS, the recorder and the dashboard; the control host both controllers and both
  sim sensors, installed one of the two ways `deploy install --machine control` ships (the test's parameter):
  `one-process`: `--one-process`, the four nodes in one `orbitemu host` process (`orbitemu-control-host.service`,
  identity `control-host`): what fits a 2-core machine (the CI machine, and a lab with one small control PC);
  `per-node`: `orbitemu-control.target`'s four units, a process (and identity) each: what a lab with a real control
  computer runs, opt-in on top (ORBITEMU_TWO_HOST_PER_NODE=1) because it overloads 2 cores (PER_NODE_REASON);
  an observer on the control host (identity `observer`, subscribe-only) sees that side live;
- intruders, before the run: no certificate → no connection; a valid certificate of a non-operator identity
  (the sensor ft_1's, from the lab's cert dir) → cannot start the scenario, change gains, release an e-stop, or
  publish a satellite state or target that a robot follows (the joints do not move); each refusal is a log line:
  the intruder's own for each unanswered query, Zenoh's access-control trace in the process that receives its
  sat-state and e-stop puts and robot_1's gains query (the control host, or controller robot_1 per node);
- that process is restarted (without the trace): it comes back holding and its robots settle;
- the operator's queries of the nodes across the machines are answered: robot_1's approach status, and a scenario
  load into every node of both computers (check, then load);
- the collision scenario runs; mid-run the link is cut for 1 s: both controllers hold within 0.5 s, the ODS
  pauses, nothing crashes; after the link returns the run stays paused until the operator resumes;
- the recording on the simulator host holds every key of both hosts, shows the gap and loses nothing else,
  and its tracking and restitution agree with `orbitemu simulate` of the same scenario.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest

from services.deploy import certs
from services.deploy.install import MACHINES, machine_spec
from services.ods.node import PACKET_WAIT_S
from services.recorder.metrics import compute_metrics
from services.sim import Simulation
from tests.support import ROOT, wait_until
from tests.twohost.lab import K, Lab, Observed, joints, recorded
from tests.twohost.netns import TwoHosts, namespaces_unavailable

#: Opt-in: root (namespaces), ~4 minutes, and a machine whose two cores are not busy with other work.
OPT_IN = os.environ.get("ORBITEMU_TWO_HOST") == "1"
REASON = namespaces_unavailable() if OPT_IN else (
    "the two-host test is opt-in: ORBITEMU_TWO_HOST=1 (root; needs a machine not saturated by other work)")
pytestmark = [pytest.mark.live, pytest.mark.skipif(bool(REASON), reason=REASON or "-")]
#: The per-node control computer on top: seven 500 Hz service processes and an observer overload 2 cores. Measured on
#: a 2-core machine: all at normal scheduling, max lateness 0.25-1.8 s per process, 25 000-77 000 deadline misses
#: each, and the ODS rightly paused ("contact packets late for sat2 (waited 1.5 s)") at scenario time 0.13 s; with
#: the ODS and the recorder at their FIFO priorities (REALTIME) the run completes (restitution 0.188 vs 0.190, no
#: sample lost, tracking 2.9 mm RMS), 24x slower than the wall clock, but the four control processes stall for up
#: to 0.86-0.91 s (max lateness 0.29-0.64 s, 79 000-93 000 misses each): the cut is not the only gap.
PER_NODE = os.environ.get("ORBITEMU_TWO_HOST_PER_NODE") == "1"
PER_NODE_REASON = ("the per-node control computer (four 500 Hz processes) overloads a 2-core machine beside the "
                   "simulator's: its processes stall up to 0.9 s (max lateness 0.3-0.6 s, 80 000-93 000 deadline "
                   "misses each), as long as the 1 s link cut the recording must show as its only gap; opt-in on a "
                   "machine with more cores: ORBITEMU_TWO_HOST_PER_NODE=1")

SERVICES = ["ods/ods", "recorder/recorder", "dashboard/dashboard", "controller/robot_1", "controller/robot_2",
            "ftsensor/ft_1", "ftsensor/ft_2"]
#: what the observer on the control host watches (all it needs; everything would load a busy machine)
OBSERVED = ("emu/robot/*/state", "emu/sat/sat1/state", "emu/ft/ft_2/raw", "emu/sat/sat1/wrench")
#: numba's compiled kernels kept between runs of this test (the install compiles them into its prefix)
KEPT_NUMBA = ROOT / ".pytest_cache" / "two_host_numba"
CUT_AT_S = 4.5  # scenario time of the link cut: after the impact (≈ 2.5 s), satellites separating
RUN_TO_S = 8.0


def _position_at(states: list[tuple[int, msgspec.Struct]], t_scn: float) -> np.ndarray:
    """Position at scenario time t_scn, linear between the bracketing states."""
    ts = np.array([m.scenario_time_s for _, m in states])  # type: ignore[attr-defined]
    order = np.argsort(ts, kind="stable")
    ps = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in states])  # type: ignore[attr-defined]
    return np.array([np.interp(t_scn, ts[order], ps[order, i]) for i in range(3)])


ROBOTS = ("robot_1", "robot_2")
#: Units started with their own scheduling (`chrt`, as systemd would); the others with normal scheduling. On 2 cores:
#: the recorder (SCHED_FIFO 10 in its unit, ~30 % of a core) at normal scheduling starved for over a second while
#: the control host used a core, Zenoh dropped its messages (DROP congestion control: a slow subscriber never blocks
#: a loop) and the recording lost 1.37 s of every control-host key that the observer had seen; the ODS (FIFO 49,
#: ~40 %) at normal scheduling stalled 0.3-0.5 s and a starved Zenoh tx thread dropped one of its states to the
#: recorder (the observer had it). The control host at its FIFO 50 (105-140 % of a core on this machine) starved the
#: test's observer (1.5 robot states per second instead of 100): it keeps normal scheduling here; a dedicated
#: control computer gives it its priority.
REALTIME = {"orbitemu-recorder.service", "orbitemu-ods.service"}
#: Progress bound of a running scenario: fail when its scenario time stands still this long [s, wall clock]. The
#: contact is in lockstep between the two hosts (the ODS waits for every interval's packet from the control host,
#: docs/ftsensor.md), so on a 2-core machine scenario time runs 7-15x slower than the wall clock (measured: 4.5 s of
#: scenario time in 28-32 s with the ODS at its FIFO priority, 4.15 s in 63 s without): progress, not a fixed time,
#: is what the waits below bound.
STALL_S = 10.0


def wait_scenario(lab: Lab, obs: Observed, t_s: float, limit_s: float = 300.0) -> None:
    """Until the ODS's scenario time reaches `t_s` while running; fails at once on a pause (with the ODS's
    reason), when scenario time stands still for STALL_S, or after `limit_s`."""
    start = time.monotonic()
    last = [-1.0, start]

    def reached() -> bool:
        s = obs.last(K.sat_state("sat1"))
        if s is None:
            return False
        if s["run"] == "paused":
            why = [ln for ln in lab.log("orbitemu-ods.service").splitlines() if "scenario paused" in ln]
            raise AssertionError(f"the ODS paused at scenario time {s['st']} s: {why[-1:]}")
        now = time.monotonic()
        if s["st"] > last[0] or s["run"] != "running":  # `resuming`: the robots re-converge (bounded by the ODS)
            last[:] = [float(s["st"]), now]
        elif now - last[1] > STALL_S:
            raise AssertionError(f"scenario time stood still at {s['st']} s for {STALL_S} s ({s['run']})")
        return s["run"] == "running" and s["st"] >= t_s

    wait_until(reached, limit_s, f"scenario time {t_s} s")
#: the stolen certificate: a valid lab certificate of a non-operator identity (the lab's cert dir holds every
#: identity, `deploy certs`); its grants (puts of ft_1's raw and sat1's wrench only) allow none of the intrusions
STOLEN = "ftsensor-ft_1"


@pytest.mark.timeout(900)  # ≈ 4 min on a quiet machine; the install and starts take minutes on a saturated one
@pytest.mark.parametrize("control", [
    "one-process",
    pytest.param("per-node", marks=pytest.mark.skipif(not PER_NODE, reason=PER_NODE_REASON)),
])
def test_two_hosts_mutual_tls_access_control_link_cut(tmp_path: Path, control: str) -> None:
    """See the module docstring; the phases are marked below. `control`: how the control computer is installed."""
    one_process = control == "one-process"
    specs = {machine: machine_spec(machine, one_process and machine == "control") for machine in MACHINES}
    hosts = TwoHosts()
    lab: Lab | None = None
    try:
        # ---- certificates and the install command, as a lab does it -------------------------------------
        cdir = tmp_path / "certs"
        idents = certs.lab_identities(["robot_1", "robot_2"], ["ft_1", "ft_2"], hosts.sim_addr, hosts.ctl_addr)
        certs.make_lab_certs(cdir, [*idents, certs.Identity("observer", (hosts.ctl_addr,))])
        prefix = tmp_path / "root"
        numba_cache = prefix / "var/cache/orbitemu/numba"
        if KEPT_NUMBA.exists():  # a previous run's compiled kernels: the install's warm-up then only checks them
            shutil.copytree(KEPT_NUMBA, numba_cache, dirs_exist_ok=True)
        for i, machine in enumerate(MACHINES):
            res = subprocess.run([sys.executable, "-m", "services.cli", "deploy", "install", "--machine", machine,
                                "--prefix", str(prefix), "--certs", str(cdir), "--simulator-address", hosts.sim_addr,
                                "--control-address", hosts.ctl_addr, "--python", sys.executable,
                                *(["--one-process"] if specs[machine] is not MACHINES[machine] else []),
                                *(["--no-warm"] if i else [])],  # one prefix, one numba cache: warmed once
                               capture_output=True, text=True, cwd=str(ROOT), timeout=600)
            assert res.returncode == 0, res.stdout + res.stderr
        shutil.copytree(numba_cache, KEPT_NUMBA, dirs_exist_ok=True)
        logs = tmp_path / "logs"
        logs.mkdir()
        lab = Lab(hosts, prefix, logs)
        # the intruders' target logs each refusal (Zenoh's trace, a forensic switch far too verbose for a run):
        # from the start until its restart after the intruders. The process that receives their sat-state and
        # e-stop puts and answers robot_1's gains: controller robot_1's (per node) or the control host's.
        traced = specs["control"].instances[0] if one_process else "orbitemu-controller@robot_1.service"
        for machine, m in specs.items():
            for inst in m.instances:
                lab.start_unit(machine, inst, trace=inst == traced, realtime=inst in REALTIME)
        etc = prefix / "etc/orbitemu"
        lab.spawn("observer", hosts.run_in(hosts.ctl, [
            sys.executable, "-m", "tests.twohost.observer",
            "--zenoh-config", str(etc / "zenoh/control-pc.json5"),
            "--tls-certificate", str(cdir / "observer.crt"), "--tls-key", str(cdir / "observer.key"),
            "--listen", f"tls/{hosts.ctl_addr}:0", "--out", str(logs / "observed.jsonl"),
            "--downsample-hz", "100", *(f"--key={k}" for k in OBSERVED)]),
            env={**os.environ, "PYTHONPATH": str(ROOT)})
        obs = Observed(logs / "observed.jsonl")
        lab.wait_alive(obs, SERVICES)
        for n in lab.procs:
            if n != "observer":
                assert "mtls=True" in lab.log(n) and "access_control=True" in lab.log(n), (n, lab.log(n)[-1500:])

        # ---- intruders (scenario loaded, robots holding the initial pose) --------------------------------
        def settled(robot: str) -> bool:
            """Still, and not e-stopped (tracking the loaded scenario's pose, or holding on a late state: on a
            saturated machine a 0.1 s-stale satellite state happens; a fresh injected one would move it)."""
            st = obs.last(K.robot_state(robot))
            q = joints(obs, robot, time.time_ns() - 300_000_000)
            return bool(st and st["hold"] != "estop" and len(q) > 10 and np.ptp(q, axis=0).max() < 1e-6)

        wait_until(lambda: all(settled(r) for r in ROBOTS), 60, "both robots settled")
        t_intr = time.time_ns()
        q0 = {r: joints(obs, r, t_intr - 200_000_000)[-1] for r in ROBOTS}
        rc, out_nocert = lab.run("control", [sys.executable, "-m", "tests.twohost.intruder", "nocert", "--address",
                                             hosts.sim_addr, "--port", "7447", "--ca", str(cdir / "ca.crt")])
        assert rc == 0 and out_nocert.count("REFUSED") == 2 and "CONNECTED" not in out_nocert, out_nocert
        # every process of both hosts but the observer is the intruder's peer (it waits to see them all)
        peers = sum(len(m.instances) for m in specs.values())
        stolen = ["--zenoh-config", str(etc / "zenoh/control-pc.json5"), "--tls-certificate",
                  str(cdir / f"{STOLEN}.crt"), "--tls-key", str(cdir / f"{STOLEN}.key"),
                  "--listen", f"tls/{hosts.ctl_addr}:0", "--peers", str(peers)]
        rc, out_act = lab.run("control", [sys.executable, "-m", "tests.twohost.intruder", "act", *stolen,
                                          "sat-state", "target", "gains", "start"], timeout_s=60)
        assert rc == 0, out_act
        assert "put emu/sat/sat1/state x50 sent (subscribers matching: True)" in out_act, out_act
        assert out_act.count("REFUSED (no reply") == 3 and "ANSWERED" not in out_act, out_act
        ods_log = lab.log("orbitemu-ods.service")
        assert "peer sent no certificates" in ods_log and "InvalidContentType" in ods_log
        refused = f"CertCommonName({STOLEN})+Transport(Tls)"
        time.sleep(0.3)  # three times the controllers' 0.1 s staleness bound past the last injected state
        for r in ROBOTS:
            q = joints(obs, r, t_intr)
            assert len(q) > 100 and np.abs(q - q0[r]).max() < 1e-6, (r, np.abs(q - q0[r]).max())
        sat = obs.last(K.sat_state("sat1"))
        assert sat is not None and sat["run"] == "loaded", sat
        # an operator's e-stop is not released by the intruder
        wait_until(lambda: lab.ctl("estop", "--reason", "two-host test")[0] == 0 and time.sleep(1.0) is None and all(
            (s := obs.last(K.robot_state(r))) and s["hold"] == "estop" for r in ROBOTS), 60,
            "both robots holding on the operator's e-stop")
        t_rel = time.time_ns()
        rc, out_rel = lab.run("control", [sys.executable, "-m", "tests.twohost.intruder", "act", *stolen,
                                          "estop-release"], timeout_s=60)
        assert rc == 0 and "put emu/estop x10 sent (subscribers matching: True)" in out_rel, out_rel
        time.sleep(0.3)
        for r in ROBOTS:
            recs = obs.of(K.robot_state(r), t_rel)
            assert recs and all(x["hold"] == "estop" for x in recs), r
        # the release is a latched put: repeated until both robots saw it (a put can precede a peer's
        # subscription declaration reaching the sender on a busy machine)
        wait_until(lambda: lab.ctl("release")[0] == 0 and time.sleep(1.0) is None and all(
            (s := obs.last(K.robot_state(r))) and s["hold"] != "estop" for r in ROBOTS), 60, "the operator's release")
        # each refusal is a log line of the receiving service
        c1_log = lab.log(traced)
        for what in ("Put (ingress) on emu/sat/sat1/state", "Put (ingress) on emu/estop",
                     "Query (ingress) on emu/robot/robot_1/gains"):
            assert any(refused in ln and f"is unauthorized to {what}" in ln for ln in c1_log.splitlines()), what
        lab.restart("control", traced)  # without the trace; a restarted controller comes up holding
        lab.wait_alive(obs, SERVICES)
        wait_until(lambda: all(settled(r) for r in ROBOTS), 60, "both robots settled after the restart")
        # the operator's own queries across the machines, under the access control (they were refused): a real
        # arm's approach (its status here) and a scenario load into every node of both computers
        assert '"ok": true' in lab.ctl_ok("approach", "robot_1", "--status")
        loaded = lab.ctl_ok("load", "collision")
        assert all(f"  {s}: collision@" in loaded for s in SERVICES if not s.startswith(("recorder", "dashboard"))), \
            loaded
        wait_until(lambda: all(settled(r) for r in ROBOTS), 60, "both robots settled after the load")

        # ---- the collision scenario, with the link cut mid-run -------------------------------------------
        lab.ctl_ok("start")
        t_start = time.time_ns()

        wait_scenario(lab, obs, CUT_AT_S)
        t_down = time.time_ns()
        hosts.link(False)
        time.sleep(1.0)  # the cut itself: 1 s, as the issue specifies
        hosts.link(True)
        t_up = time.time_ns()
        assert not lab.crashed(), lab.crashed()
        sims = {K.alive("ods", "ods"), K.alive("recorder", "recorder"), K.alive("dashboard", "dashboard")}
        wait_until(lambda: sims <= obs.poll().alive and obs.of(K.sat_state("sat1"), t_up), 30,
                   "the simulator host back")
        t_back = time.time_ns()
        # the ODS paused (when: from the recording on its own host, below; the observer sees nothing of the cut)
        wait_until(lambda: any(x["run"] == "paused" for x in obs.of(K.sat_state("sat1"), t_down)), 10,
                   "the ODS paused after the cut")
        first_paused = next(x for x in obs.of(K.sat_state("sat1"), t_down) if x["run"] == "paused")
        # and stays paused with the link back: 200 states (≥ 2 s at the observer's 100 Hz) after the return
        wait_until(lambda: len(obs.of(K.sat_state("sat1"), t_back)) > 200, 30, "states after the return")
        after = [x for x in obs.of(K.sat_state("sat1"), t_down) if x["ts"] >= first_paused["ts"]]
        assert all(x["run"] == "paused" for x in after), {x["run"] for x in after}
        t_resume = time.time_ns()
        lab.ctl_ok("resume")
        wait_until(lambda: any(x["run"] != "paused" for x in obs.of(K.sat_state("sat1"), t_resume)), 30,
                   "the resume seen on the control host")
        wait_scenario(lab, obs, RUN_TO_S)
        t_end = time.time_ns()
        assert not lab.crashed(), lab.crashed()
        # controllers hold within 0.5 s of the cut (their own stamps, on the control host)
        held_after = {}
        for r in ROBOTS:
            held = [x for x in obs.of(K.robot_state(r), t_down) if x["mode"] == "holding"]
            assert held, r
            held_after[r] = (held[0]["ts"] - t_down) / 1e9
            assert held[0]["ts"] - t_down <= 0.5e9, (r, held_after[r])
        codes = lab.stop_all()
        assert all(c == 0 for c in codes.values()), (codes, {n: lab.log(n)[-800:] for n, c in codes.items() if c})
    finally:
        if lab is not None:
            lab.stop_all()
        hosts.close()

    # ---- the recording on the simulator host; tracking and restitution as `orbitemu simulate` ----------------
    runs = list((prefix / "var/lib/orbitemu/runs").glob("run-*.mcap"))
    assert len(runs) == 1, runs
    ph = {"start": t_start, "down": t_down, "up": t_up, "back": t_back, "resume": t_resume, "end": t_end}
    (logs / "phases.json").write_text(json.dumps(ph))
    # the control host's loops' own worst lateness (their `stopped` log lines): how long they stalled themselves
    stall_s = max(float(m) for n in specs["control"].instances
                  for m in re.findall(r"msg=stopped .*max_lateness_ms=([0-9.]+)", lab.log(n))) / 1e3
    numbers = {"hold_after_cut_s": held_after,
               "control_loop_max_lateness_s": stall_s,
               **check_recording(runs[0], obs, ph, stall_s), **compare_with_simulate(runs[0])}
    (logs / "numbers.json").write_text(json.dumps(numbers, indent=1))
    print(f"two-host [{control}]:", json.dumps(numbers))


def check_recording(run: Path, obs: Observed, ph: dict[str, int], loop_stall_s: float) -> dict[str, object]:
    """The recording holds every key of both hosts, shows the cut as the one gap of the control host's streams
    (others no longer than its loops' own stalls, `loop_stall_s`), loses nothing the observer saw outside it, and
    the ODS paused at the cut until the operator's resume."""
    malformed: list[tuple[str, int]] = []
    msgs = recorded(run, malformed)
    # a sample that arrived corrupted is kept by the recorder as evidence (and counted, "rejected input"): seen
    # once, one robot state received at the link's loss (Zenoh's transport at the cut); never outside the cut
    assert all(ph["down"] <= t <= ph["back"] + 2e9 for _, t in malformed), (malformed, ph)
    keys = {k for k, _, _ in msgs}
    both_hosts = {K.sat_state("sat1"), K.sat_state("sat2"), K.status("ods", "ods"), K.status("recorder", "recorder"),
                  K.status("dashboard", "dashboard"), K.estop}
    for r, s, f in (("robot_1", "sat1", "ft_1"), ("robot_2", "sat2", "ft_2")):
        both_hosts |= {K.robot_state(r), K.robot_target(r), K.ft_raw(f), K.sat_wrench(s),
                       K.status("controller", r), K.status("ftsensor", f)}
    assert both_hosts <= keys, sorted(both_hosts - keys)
    assert set(obs.by_key) <= keys, sorted(set(obs.by_key) - keys)
    # the intruder's messages never reached the recording
    assert not [m for k, m, _ in msgs if k == K.robot_target("robot_1") and m.frame_id == "intruder"]  # type: ignore[attr-defined]
    # the ODS paused at the cut and stayed paused until the operator's resume
    sat1 = [(t, m) for k, m, t in msgs if k == K.sat_state("sat1")]
    paused = [(t, m) for t, m in sat1 if ph["down"] <= t < ph["resume"] and m.run_state == "paused"]  # type: ignore[attr-defined]
    assert paused, "the ODS never paused"
    first_pause = paused[0][0]
    assert all(m.run_state == "paused" for t, m in sat1 if first_pause <= t < ph["resume"]), "resumed on its own"  # type: ignore[attr-defined]
    # when: at the lease's expiry (1 s, "lost ...") or when the contact packets it waits for are PACKET_WAIT_S
    # late, counted from the last packet that reached it — which can be up to 0.6 s after the cut began (measured:
    # samples queued in the loaded control host's Zenoh and TCP buffers); its own stamp, on the simulator host
    pause_s = (paused[0][1].timestamp.to_ns() - ph["down"]) / 1e9  # type: ignore[attr-defined]
    assert 0 < pause_s <= PACKET_WAIT_S + 0.6 + 0.5, pause_s
    out: dict[str, object] = {"malformed_at_cut": len(malformed), "pause_after_cut_s": round(pause_s, 3)}
    # the control host's streams: one gap around the cut, nothing lost outside it
    for key in (K.robot_state("robot_1"), K.ft_raw("ft_2"), K.sat_wrench("sat1")):
        rows = sorted((m.timestamp.to_ns(), t) for k, m, t in msgs  # type: ignore[attr-defined]
                      if k == key and ph["start"] <= m.timestamp.to_ns() <= ph["end"])  # type: ignore[attr-defined]
        stamps = np.array([st for st, _ in rows])
        recv = np.sort(np.array([t for _, t in rows]))
        # the recording shows the cut: nothing of this key received while the link was down (the recorder's
        # receive times); the gap ends when the link is back and the data flows again (a new session, or the old
        # TCP connection delivering what it held): measured 0.97-1.25 s
        rgaps = np.diff(recv)
        r_at = (recv[1:] >= ph["down"]) & (recv[:-1] <= ph["back"]) & (rgaps > 0.05e9)
        assert r_at.any(), (key, "no gap in the receive times at the cut")
        i = int(np.argmax(np.where(r_at, rgaps, -1)))
        r0, r1 = int(recv[i]), int(recv[i + 1])
        assert r1 - r0 >= 0.5e9 and r0 >= ph["down"] - 0.1e9 and r1 <= ph["back"] + 0.5e9, (
            key, (r1 - r0) / 1e9, (r0 - ph["down"]) / 1e9, (r1 - ph["back"]) / 1e9)
        # by the senders' stamps, what was sent during the cut is either lost or delivered late. It is lost when
        # Zenoh's transport closed at its lease (1 s, as long as the cut) and the sessions were re-established. It
        # is delivered late when the TCP connection outlived the cut: what the sender's queues held arrived after
        # the link's return, and the rest was dropped (DROP streams). Measured: a stamp gap of 0.81-1.25 s, and
        # once none (32 robot states stamped inside the cut, all received after it)
        gaps = np.diff(stamps)
        at_cut = (stamps[1:] >= ph["down"]) & (stamps[:-1] <= ph["back"]) & (gaps > 0.05e9)
        if at_cut.any():
            i = int(np.argmax(np.where(at_cut, gaps, -1)))
            g0, g1 = int(stamps[i]), int(stamps[i + 1])
        else:
            g0 = g1 = ph["down"]
        late = [st for st, t in rows if ph["down"] <= st <= ph["back"] and t >= ph["back"]]
        out[f"delivered_late[{key}]"] = len(late)
        # the cut is the only gap: any other is a stall of the publishing loop itself, no longer than its own worst
        # lateness and the late ticks before it (measured in one process on 2 cores: 0.06-0.22 s next gap for
        # 0.06-0.21 s of lateness, no sample of it seen by the observer either; per node the stalls outgrow the
        # reported lateness, PER_NODE); 0.37 s, with samples the observer had, only while the recorder starved and
        # lost them (see REALTIME) — the loss check below catches that whatever the gap
        other = gaps[~at_cut]
        next_gap = float(other.max()) if other.size else 0.0
        assert next_gap < max(0.1, loop_stall_s + 0.1) * 1e9, (key, np.sort(other)[-3:] / 1e9, loop_stall_s)
        # nothing lost: every sample the observer saw is recorded, but those of the cut (the link down, then the
        # sessions re-established: sent while no link carried them)
        seen = {x["ts"] for x in obs.of(key)}
        lost = {t for t in seen if ph["start"] <= t <= ph["end"] - 1e9 and not ph["down"] <= t <= ph["back"]
                and not g0 < t < g1} - set(stamps.tolist())
        assert not lost, (key, len(lost), sorted(lost)[:5])
        out[f"gap_s[{key}]"] = round((r1 - r0) / 1e9, 3)
        out[f"stamp_gap_s[{key}]"] = round((g1 - g0) / 1e9, 3)
        out[f"next_gap_s[{key}]"] = round(next_gap / 1e9, 3)
    # the simulator host's own stream: nothing lost that the observer saw (outside the cut), and recorded through
    # the cut with no gap beyond the ODS loop's own stalls, which the observer sees too (0.3-0.5 s measured on
    # 2 cores: the ODS at normal scheduling; not the link)
    st = np.array(sorted(m.timestamp.to_ns() for _, m in sat1))  # type: ignore[attr-defined]
    seen_sat = sorted(x["ts"] for x in obs.of(K.sat_state("sat1")))
    lost = {t for t in seen_sat if ph["start"] <= t <= ph["end"] - 1e9 and not ph["down"] <= t <= ph["back"]}
    lost -= set(st.tolist())
    assert not lost, ("sat1 state", len(lost), sorted(lost)[:5])
    before = np.array([t for t in seen_sat if ph["start"] <= t <= ph["down"]])
    stall = float(np.diff(before).max()) if len(before) > 1 else 0.0
    cut = st[(st >= ph["down"] - 0.5e9) & (st <= ph["back"])]
    assert len(cut) > 10 and np.diff(cut).max() <= max(0.1e9, stall + 0.05e9), (np.diff(cut).max() / 1e9, stall / 1e9)
    out["sim_host_gap_at_cut_s"] = round(float(np.diff(cut).max()) / 1e9, 3)
    out["ods_stall_seen_s"] = round(stall / 1e9, 3)
    return out


def compare_with_simulate(run: Path) -> dict[str, object]:
    """Restitution, tracking and the satellites' positions of the live run against `orbitemu simulate`."""
    msgs = recorded(run, [])
    sim = Simulation.of("collision", keep_messages=True)
    sim.run(RUN_TO_S)
    sim.close()
    live_m, sim_m = compute_metrics(msgs), compute_metrics(sim.messages)
    assert live_m.collisions and sim_m.collisions
    e_live, e_sim = live_m.collisions[0].restitution, sim_m.collisions[0].restitution
    out: dict[str, object] = {"restitution_live": e_live, "restitution_simulate": e_sim}
    # ±0.05 of e: the restitution tolerance of the live collision test (contact timing of separate processes)
    assert e_live is not None and e_sim is not None and abs(e_live - e_sim) <= 0.05, (e_live, e_sim)
    for s in ("sat1", "sat2"):
        lt, st_ = live_m.tracking[s], sim_m.tracking[s]
        out[f"tracking_mm[{s}]"] = {"max": round(lt.position_tracking_m.max * 1e3, 3),
                                    "rms": round(lt.position_tracking_m.rms * 1e3, 3),
                                    "simulate_rms": round(st_.position_tracking_m.rms * 1e3, 3)}
        # the live maximum of test_live_up (10 mm while tracking); the RMS within 2 mm of simulate's (the live
        # tolerance) plus the lead of the controllers' extrapolation: they extrapolate a target by its age with the
        # satellite's velocity, as if scenario time ran with the wall clock, while in lockstep over two hosts on
        # 2 cores it runs 7-15x slower (STALL_S): 0.04 m/s x 0.05 s (the p95 age measured) = 2 mm more. Measured:
        # 2.0-2.7 mm RMS, 3.7-7.4 mm max live; 0.24 mm RMS, 1.6 mm max in simulate.
        assert lt.position_tracking_m.max <= 0.010, (s, lt)
        assert lt.position_tracking_m.rms <= st_.position_tracking_m.rms + 0.002 + 0.002, (s, lt, st_)
        live_states = [(t, m) for k, m, t in msgs if k == K.sat_state(s) and m.run_state == "running"]  # type: ignore[attr-defined]
        sim_states = [(t, m) for k, m, t in sim.messages if k == K.sat_state(s) and m.run_state == "running"]  # type: ignore[attr-defined]
        for t_scn, tol in ((1.5, 1e-6), (RUN_TO_S - 0.5, 0.002 * 5 + 0.005)):
            p_live = _position_at(live_states, t_scn)
            p_sim = _position_at(sim_states, t_scn)
            out[f"position_diff_m[{s}@{t_scn}]"] = float(np.linalg.norm(p_live - p_sim))
            assert np.linalg.norm(p_live - p_sim) <= tol, (s, t_scn, p_live, p_sim)
    return out
