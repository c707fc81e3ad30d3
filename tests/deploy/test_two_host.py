"""The lab's two computers in one test (issue 15): two network namespaces joined by a veth pair, the shipped
deployment installed by `orbitemu deploy install` into a temporary prefix, every process started with exactly
its installed systemd unit's command line (ExecStart, Environment, WorkingDirectory read from the unit file),
mutual TLS between all processes and Zenoh access control in every one.

- the simulator host runs the ODS, the recorder and the dashboard; the control host both controllers and both
  sim sensors; an observer on the control host (identity `observer`, subscribe-only) sees that side live;
- intruders, before the run: no certificate → no connection; a valid certificate of a non-operator identity
  (the sensor ft_1's) → cannot start the scenario, change gains, release an e-stop, or publish a satellite
  state or target that a robot follows (the joints do not move); each refusal is a log line;
- the collision scenario runs; mid-run the link is cut for 1 s: both controllers hold within 0.5 s, the ODS
  pauses, nothing crashes; after the link returns the run stays paused until the operator resumes;
- the recording on the simulator host holds every key of both hosts, shows the gap and loses nothing else,
  and its tracking and restitution agree with `orbitemu simulate` of the same scenario.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest

from services.deploy import certs
from services.deploy.install import MACHINES
from services.interfaces.lab import load_lab
from services.interfaces.scenario import load_scenario
from services.recorder.metrics import compute_metrics
from services.sim import Simulation
from tests.support import ROOT, wait_until
from tests.twohost.lab import K, Lab, Observed, joints, recorded
from tests.twohost.netns import TwoHosts, namespaces_unavailable

#: Opt-in: seven services and an observer at 500 Hz over TLS need most of two cores. On the shared machine this was
#: written on (load average 30-45 on 2 cores from parallel work) every phase up to the scenario start passed, but
#: 1.3 s scheduling stalls then expired the 1 s leases (the ODS rightly paused: "lost controller/robot_2, ...").
OPT_IN = os.environ.get("ORBITEMU_TWO_HOST") == "1"
REASON = namespaces_unavailable() if OPT_IN else (
    "the two-host test is opt-in: ORBITEMU_TWO_HOST=1 (root; needs a machine not saturated by other work)")
pytestmark = [pytest.mark.live, pytest.mark.skipif(bool(REASON), reason=REASON or "-")]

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


@pytest.mark.timeout(900)  # ≈ 3 min on a quiet machine; the install and starts take minutes on a saturated one
def test_two_hosts_mutual_tls_access_control_link_cut(tmp_path: Path) -> None:
    """See the module docstring; the phases are marked below."""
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
            r = subprocess.run([sys.executable, "-m", "services.cli", "deploy", "install", "--machine", machine,
                                "--prefix", str(prefix), "--certs", str(cdir), "--simulator-address", hosts.sim_addr,
                                "--control-address", hosts.ctl_addr, "--python", sys.executable,
                                *(["--no-warm"] if i else [])],  # one prefix, one numba cache: warmed once
                               capture_output=True, text=True, cwd=str(ROOT), timeout=600)
            assert r.returncode == 0, r.stdout + r.stderr
        shutil.copytree(numba_cache, KEPT_NUMBA, dirs_exist_ok=True)
        logs = tmp_path / "logs"
        logs.mkdir()
        lab = Lab(hosts, prefix, logs)
        # the intruders' target logs each refusal (Zenoh's trace, a forensic switch far too verbose for a run):
        # from the start until its restart after the intruders
        traced = "orbitemu-controller@robot_1.service"
        for machine, m in MACHINES.items():
            for inst in m.instances:
                lab.start_unit(machine, inst, trace=inst == traced)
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
        stolen = ["--zenoh-config", str(etc / "zenoh/control-pc.json5"), "--tls-certificate",
                  str(etc / "tls/ftsensor-ft_1.crt"), "--tls-key", str(etc / "tls/ftsensor-ft_1.key"),
                  "--listen", f"tls/{hosts.ctl_addr}:0"]
        rc, out_act = lab.run("control", [sys.executable, "-m", "tests.twohost.intruder", "act", *stolen,
                                          "sat-state", "target", "gains", "start"], timeout_s=60)
        assert rc == 0, out_act
        assert "put emu/sat/sat1/state x50 sent (subscribers matching: True)" in out_act, out_act
        assert out_act.count("REFUSED (no reply") == 3 and "ANSWERED" not in out_act, out_act
        ods_log = lab.log("orbitemu-ods.service")
        assert "peer sent no certificates" in ods_log and "InvalidContentType" in ods_log
        refused = "CertCommonName(ftsensor-ft_1)+Transport(Tls)"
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
        c1_log = lab.log("orbitemu-controller@robot_1.service")
        for what in ("Put (ingress) on emu/sat/sat1/state", "Put (ingress) on emu/estop",
                     "Query (ingress) on emu/robot/robot_1/gains"):
            assert any(refused in ln and f"is unauthorized to {what}" in ln for ln in c1_log.splitlines()), what
        lab.restart("control", "orbitemu-controller@robot_1.service")
        lab.wait_alive(obs, SERVICES)
        wait_until(lambda: all(settled(r) for r in ROBOTS), 60, "both robots settled after the restart")

        # ---- the collision scenario, with the link cut mid-run -------------------------------------------
        lab.ctl_ok("start")
        t_start = time.time_ns()

        def scenario_time() -> float:
            s = obs.last(K.sat_state("sat1"))
            return float(s["st"]) if s is not None and s["run"] == "running" else -1.0

        wait_until(lambda: scenario_time() >= CUT_AT_S, 60, f"scenario time {CUT_AT_S} s")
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
        wait_until(lambda: len(obs.of(K.sat_state("sat1"), t_back)) > 200, 10, "states after the return")
        after = obs.of(K.sat_state("sat1"), t_up)
        assert after and all(x["run"] == "paused" for x in after), {x["run"] for x in after}
        t_resume = time.time_ns()
        lab.ctl_ok("resume")
        wait_until(lambda: scenario_time() >= RUN_TO_S, 60, f"scenario time {RUN_TO_S} s")
        t_end = time.time_ns()
        assert not lab.crashed(), lab.crashed()
        # controllers hold within 0.5 s of the cut (their own stamps, on the control host)
        for r in ROBOTS:
            held = [x for x in obs.of(K.robot_state(r), t_down) if x["mode"] == "holding"]
            assert held, r
            assert held[0]["ts"] - t_down <= 0.5e9, (r, (held[0]["ts"] - t_down) / 1e9)
        codes = lab.stop_all()
        assert all(c == 0 for c in codes.values()), (codes, {n: lab.log(n)[-800:] for n, c in codes.items() if c})
    finally:
        if lab is not None:
            lab.stop_all()
        hosts.close()

    # ---- the recording on the simulator host ---------------------------------------------------------------
    runs = list((prefix / "var/lib/orbitemu/runs").glob("run-*.mcap"))
    assert len(runs) == 1, runs
    msgs = recorded(runs[0])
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
    paused = [(t, m) for t, m in sat1 if t_down <= t < t_resume and m.run_state == "paused"]  # type: ignore[attr-defined]
    assert paused, "the ODS never paused"
    first_pause = paused[0][0]
    assert all(m.run_state == "paused" for t, m in sat1 if first_pause <= t < t_resume), "resumed on its own"  # type: ignore[attr-defined]
    # the control host's streams: one gap around the cut, nothing lost outside it
    for key in (K.robot_state("robot_1"), K.ft_raw("ft_2"), K.sat_wrench("sat1")):
        stamps = np.array(sorted(m.timestamp.to_ns() for k, m, _ in msgs  # type: ignore[attr-defined]
                                 if k == key and t_start <= m.timestamp.to_ns() <= t_end))  # type: ignore[attr-defined]
        gaps = np.diff(stamps)
        i = int(np.argmax(gaps))
        g0, g1 = int(stamps[i]), int(stamps[i + 1])
        assert g1 - g0 >= 0.9e9 and g0 >= t_down - 0.1e9 and g1 <= t_back + 0.5e9, (
            key, (g0 - t_down) / 1e9, (g1 - t_up) / 1e9)
        assert np.sort(gaps)[-2] < 0.1e9, (key, np.sort(gaps)[-3:] / 1e9)  # the cut is the only gap
        seen = {x["ts"] for x in obs.of(key)}
        lost = {t for t in seen if t_start <= t <= t_end - 1e9 and not g0 < t < g1} - set(stamps.tolist())
        assert not lost, (key, len(lost), sorted(lost)[:5])
    # the simulator host's own streams have no gap at all
    st = np.array(sorted(m.timestamp.to_ns() for t, m in sat1 if t_start <= t <= t_end))  # type: ignore[attr-defined]
    assert np.diff(st).max() < 0.1e9, np.diff(st).max() / 1e9

    # ---- tracking and restitution as `orbitemu simulate` ----------------------------------------------------
    sc = load_scenario("collision")
    sim = Simulation(sc, load_lab(sc.lab), keep_messages=True, scenario_name="collision")
    sim.run(RUN_TO_S)
    sim.close()
    live_m, sim_m = compute_metrics(msgs), compute_metrics(sim.messages)
    assert live_m.collisions and sim_m.collisions
    e_live, e_sim = live_m.collisions[0].restitution, sim_m.collisions[0].restitution
    # ±0.05 of e: the restitution tolerance of the live collision test (contact timing of separate processes)
    assert e_live is not None and e_sim is not None and abs(e_live - e_sim) <= 0.05, (e_live, e_sim)
    for s in ("sat1", "sat2"):
        lt, st_ = live_m.tracking[s], sim_m.tracking[s]
        # the live bounds of test_live_up (10 mm max, 2 mm RMS while tracking), and within 2 mm RMS of simulate's
        assert lt.position_tracking_m.max <= 0.010 and lt.position_tracking_m.rms <= 0.002, (s, lt)
        assert abs(lt.position_tracking_m.rms - st_.position_tracking_m.rms) <= 0.002, (s, lt, st_)
        live_states = [(t, m) for k, m, t in msgs if k == K.sat_state(s) and m.run_state == "running"]  # type: ignore[attr-defined]
        sim_states = [(t, m) for k, m, t in sim.messages if k == K.sat_state(s) and m.run_state == "running"]  # type: ignore[attr-defined]
        for t_scn, tol in ((1.5, 1e-6), (RUN_TO_S - 0.5, 0.002 * 5 + 0.005)):
            p_live = _position_at(live_states, t_scn)
            p_sim = _position_at(sim_states, t_scn)
            assert np.linalg.norm(p_live - p_sim) <= tol, (s, t_scn, p_live, p_sim)
