"""Both paper scenarios live: `orbitemu up --headless`, real processes, real Zenoh sessions over loopback (issue 2).

Truths as in test_simulate (impulse / mass, Newton's third law, the scenario's restitution, the ODS pose at the
same instant), plus agreement with `orbitemu simulate` of the same scenario, and safe behaviour when any one
child process is killed.
"""

from __future__ import annotations

import math
import os
import signal
import time

import numpy as np
import pytest

from services.interfaces.messages import RobotState, SatelliteState
from services.interfaces.scenario import load_scenario
from services.recorder.metrics import compute_metrics
from services.sim import Simulation
from services.up import RT_AUTO_PRIORITY, rt_permitted
from tests.support import child_pids, running_up, wait_until

pytestmark = pytest.mark.live

COLLISION_SERVICES = ["ods/ods", "controller/robot_1", "controller/robot_2", "ftsensor/ft_1", "ftsensor/ft_2"]


def assert_equal_and_opposite(msgs: list[tuple[str, object, int]]) -> None:
    """The contact wrench of every contact interval (tag) is equal and opposite on the two satellites within
    sensor noise and the deadband; at least 90 % of the intervals reached both sides (a dropped message loses one).

    Bound: both sides feel ±F, read F + n₁ and −F + n₂ (independent noise, 0.01 N per axis). Where neither is
    zeroed, |sum| = |n₁ + n₂|; at the first and last touch one side can fall under the 0.05 N deadband and read 0
    while the other reads just above it, and then |sum| < 0.05 + |n₂ − n₁|. |n₂ − n₁| is a 3-D Gaussian of
    √2 · 0.01 N per axis (less after the filter); 6 of those (P(χ₃ > 6) ≈ 1e-7 per interval) + 0.05 = 0.135 N.
    Measured: the worst interval is always a deadband one, 0.054–0.069 N over six simulation seeds, 0.081 N once
    live (the old 0.08 bound left out the noise on the deadband side)."""
    tags: dict[str, dict[float, np.ndarray]] = {"sat1": {}, "sat2": {}}
    for k, m, _ in msgs:
        for sat in tags:
            if k == f"emu/sat/{sat}/wrench" and m.apply_from_s is not None and not m.faulty:  # type: ignore
                f = m.wrench.force  # type: ignore[attr-defined]
                tags[sat][round(m.apply_from_s, 9)] = np.array([f.x, f.y, f.z])  # type: ignore[attr-defined]
    common = sorted(set(tags["sat1"]) & set(tags["sat2"]))
    assert len(common) >= 10, (len(tags["sat1"]), len(tags["sat2"]))
    assert len(common) >= 0.9 * max(len(tags["sat1"]), len(tags["sat2"])), (len(common), len(tags["sat1"]))
    peak = max(float(np.linalg.norm(tags["sat1"][t])) for t in common)
    assert peak > 1.0, peak
    worst = max(float(np.linalg.norm(tags["sat1"][t] + tags["sat2"][t])) for t in common)
    assert worst <= 0.05 + 6 * math.sqrt(2) * 0.01, worst


def scenario_time(tap: object, sat: str) -> float:
    m = tap.last(f"emu/sat/{sat}/state")  # type: ignore[attr-defined]
    return m.scenario_time_s if m is not None else -1.0


def velocity_at(states: list[tuple[int, SatelliteState]], t_scn: float) -> np.ndarray:
    for _, m in states:
        if m.run_state == "running" and m.scenario_time_s >= t_scn:
            v = m.twist.linear
            return np.array([v.x, v.y, v.z])
    raise AssertionError(f"no running state at t={t_scn}")


def position_at(states: list[tuple[int, SatelliteState]], t_scn: float) -> tuple[float, np.ndarray]:
    for _, m in states:
        if m.run_state == "running" and m.scenario_time_s >= t_scn:
            p = m.pose.position
            return m.scenario_time_s, np.array([p.x, p.y, p.z])
    raise AssertionError(f"no running state at t={t_scn}")


def interpolated(states: list[tuple[int, SatelliteState]], t_scn: float) -> np.ndarray:
    """Position at scenario time t_scn, linear between the bracketing states (10 ms apart: at constant velocity
    exact, otherwise off by ≤ a·dt²/8 ≈ 1e-7 m during contact)."""
    ts = np.array([m.scenario_time_s for _, m in states if m.run_state == "running"])
    ps = np.array([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for _, m in states
                   if m.run_state == "running"])
    return np.array([np.interp(t_scn, ts, ps[:, i]) for i in range(3)])


@pytest.mark.parametrize("mode", [
    # one process per node, as the lab's computers run them: on a 2-core machine these five 500 Hz processes
    # overload it by themselves (held out below)
    pytest.param("per-node", marks=pytest.mark.unverified(reason=(
    "with every contact interval in lockstep the physics checks pass; under normal scheduling on a 2-core machine"
    " the five per-node processes overload it (controllers 3.6 ms mean tick for a 2 ms period) and the tracking"
    " maximum was 12.5 mm against the 10 mm bound (RMS 1.6 mm within its 2 mm)"))),
    # the demo's configuration: every node in one `orbitemu host` process (a period's sensor → ODS → controller
    # chain runs back to back on one thread, so a starved machine slows the loop but cannot reorder a period)
    "one-process",
])
def test_collision_live_matches_physics_and_simulation(mode: str) -> None:
    """Live collision: equal and opposite wrenches, velocities reverse as e implies, robots track within
    10 mm / 2 mm RMS; and the live trajectories agree with `simulate`:

    before the impact there is no force, so both follow the same CW solution (agreement to 1e-6 m, limited only
    by the live clock's scenario-time stamps); after it, the live restitution may differ from the simulated one
    by the restitution tolerance (±0.05 of e at 0.08 m/s closing speed ⇒ ≤ 0.004 m/s relative velocity, 0.002
    per satellite), so positions 5 s after the impact agree within 0.002 m/s · 5 s + 5 mm contact-timing slack.
    """
    run_s = 8.0
    with running_up("collision", *(["--one-process"] if mode == "one-process" else [])) as (up, tap, _ep):
        tap.wait_alive(COLLISION_SERVICES)
        assert_scheduling(up, fifo=False)  # up's default: normal scheduling
        reply = tap.start()
        assert reply.ok and reply.state == "running", reply
        wait_until(lambda: scenario_time(tap, "sat1") >= run_s, 60, f"scenario time {run_s} s")
        msgs = tap.snapshot()
    states = {s: [(t, m) for k, m, t in msgs if k == f"emu/sat/{s}/state"] for s in ("sat1", "sat2")}
    # Newton's third law across two sensor processes: the wrench of each contact interval, sat1 vs sat2
    assert_equal_and_opposite(msgs)
    # and in the ODS: the momentum of the pair is conserved through the impact
    p_before = velocity_at(states["sat1"], 1.0) + velocity_at(states["sat2"], 1.0)
    p_after = velocity_at(states["sat1"], 7.0) + velocity_at(states["sat2"], 7.0)
    dp1 = velocity_at(states["sat1"], 7.0) - velocity_at(states["sat1"], 1.0)
    assert np.linalg.norm(dp1) > 0.04, dp1  # m(1+e)v_rel/2 = 0.048 N·s on 1 kg
    assert np.linalg.norm(p_after - p_before) <= 0.03 * np.linalg.norm(dp1), (p_before, p_after)
    # restitution from the ODS states
    v_rel_before = velocity_at(states["sat1"], 1.0) - velocity_at(states["sat2"], 1.0)
    v_rel_after = velocity_at(states["sat1"], 7.0) - velocity_at(states["sat2"], 7.0)
    e = -v_rel_after[0] / v_rel_before[0]
    assert abs(e - 0.2) <= 0.05, e
    # tracking
    metrics = compute_metrics(msgs)
    for sat in ("sat1", "sat2"):
        t = metrics.tracking[sat]
        assert t.position_m.max <= 0.010, (sat, t.position_m)
        assert t.position_m.rms <= 0.002, (sat, t.position_m)
    # agreement with the deterministic simulation
    load_scenario("collision")
    sim = Simulation.of("collision", keep_messages=True)
    sim.run(run_s)
    sim.close()
    for sat in ("sat1", "sat2"):
        sim_states = [(t, m) for k, m, t in sim.messages if k == f"emu/sat/{sat}/state"]
        t_live, p_live = position_at(states[sat], 1.5)
        p_sim = interpolated(sim_states, t_live)
        assert np.allclose(p_live, p_sim, atol=1e-6), (sat, p_live, p_sim)
        t_live, p_live = position_at(states[sat], 7.5)
        p_sim = interpolated(sim_states, t_live)
        assert np.linalg.norm(p_live - p_sim) <= 0.002 * 5.0 + 0.005, (sat, p_live, p_sim)


def test_free_floating_live_push_gives_impulse_over_mass() -> None:
    """Live free floating: every scripted push, felt by the sim sensor process and processed into R, changes the
    ODS velocity by impulse / mass within 2 %; the robot tracks within 10 mm / 2 mm RMS."""
    sc = load_scenario("free_floating")
    with running_up("free_floating", "--rt-priority", "auto") as (up, tap, _ep):
        tap.wait_alive(["ods/ods", "controller/robot_1", "ftsensor/ft_1"])
        assert_scheduling(up, fifo=rt_permitted(RT_AUTO_PRIORITY))  # --rt-priority auto (CI runs as root)
        assert tap.start().ok
        wait_until(lambda: scenario_time(tap, "sat1") >= 8.4, 60, "the third push")
        msgs = tap.snapshot()
    states = [(t, m) for k, m, t in msgs if k == "emu/sat/sat1/state"]
    sat = sc.satellite[0]
    for push in sat.push:
        dv = velocity_at(states, push.t_s + push.duration_s + 0.05) - velocity_at(states, push.t_s - 0.05)
        expected = np.asarray(push.force_n) * push.duration_s / sat.mass_kg
        assert np.linalg.norm(dv - expected) <= 0.02 * np.linalg.norm(expected), (push, dv, expected)
    t = compute_metrics(msgs).tracking["sat1"]
    assert t.position_m.max <= 0.010 and t.position_m.rms <= 0.002, t.position_m


def assert_scheduling(up: object, fifo: bool) -> None:
    """With `fifo`, controllers at 50, ODS 49, sensors 48 under SCHED_FIFO (every thread; the main one checked);
    without, normal scheduling; the supervisor itself normal either way."""
    expected = {"controller": RT_AUTO_PRIORITY, "ods": RT_AUTO_PRIORITY - 1, "ftsensor": RT_AUTO_PRIORITY - 2}
    pids = child_pids(up)  # type: ignore[arg-type]
    assert pids
    for name, pid in pids.items():
        prio = expected.get(name.split("/")[0])
        if prio is None:
            continue
        policy = os.sched_getscheduler(pid)
        if fifo:
            assert (policy, os.sched_getparam(pid).sched_priority) == (os.SCHED_FIFO, prio), name
        else:
            assert policy == os.SCHED_OTHER, name
    assert os.sched_getscheduler(up.proc.pid) == os.SCHED_OTHER  # type: ignore[attr-defined]


def _robots_holding(tap: object, since_ns: int, reason: str | None, robots: list[str]) -> bool:
    for r in robots:
        s = [m for _, m in tap.of(f"emu/robot/{r}/state", since_ns)]  # type: ignore[attr-defined]
        if not s or not isinstance(s[-1], RobotState) or s[-1].mode != "holding":
            return False
        if reason is not None and s[-1].hold_reason != reason:
            return False
    return True


def test_killing_any_child_pauses_and_holds() -> None:
    """Kill a sensor, then a controller, then the ODS (SIGKILL): each time the scenario is paused (or, without
    the ODS, the target goes stale) and every remaining robot holds within 0.5 s; the others keep running and
    the supervisor reports each exit."""
    with running_up("collision") as (up, tap, _ep):
        tap.wait_alive(COLLISION_SERVICES)
        assert tap.start().ok
        wait_until(lambda: scenario_time(tap, "sat1") >= 0.5, 30, "the scenario running")
        pids = child_pids(up)

        # 1. a sensor dies: the ODS loses its token and pauses; both controllers hold ("paused")
        t_kill = time.time_ns()
        os.kill(pids["ftsensor/ft_2"], signal.SIGKILL)
        wait_until(lambda: _robots_holding(tap, t_kill, "paused", ["robot_1", "robot_2"]), 0.5 + 0.5,
                   "both robots holding after the sensor died")
        first_hold = min(t for r in ("robot_1", "robot_2") for t, m in tap.of(f"emu/robot/{r}/state", t_kill)
                         if m.mode == "holding")
        assert first_hold - t_kill <= 0.5e9, (first_hold - t_kill) / 1e9
        reply = tap.ods("status")
        assert reply.state == "paused" and "ftsensor/ft_2" in reply.pause_reason, reply
        refused = tap.ods("resume")
        assert not refused.ok and "ftsensor/ft_2" in refused.message, refused
        up.wait_line(r"service exited.*child=ftsensor/ft_2", 5)

        # 2. a controller dies: the other robot keeps holding, the ODS stays paused
        t_kill = time.time_ns()
        os.kill(pids["controller/robot_1"], signal.SIGKILL)
        up.wait_line(r"service exited.*child=controller/robot_1", 5)
        wait_until(lambda: _robots_holding(tap, t_kill, None, ["robot_2"]), 0.5, "robot_2 holding")
        assert tap.ods("status").state == "paused"

        # 3. the ODS dies: no more targets, the remaining controller holds on the stale target within 0.5 s
        t_kill = time.time_ns()
        os.kill(pids["ods"], signal.SIGKILL)
        wait_until(lambda: _robots_holding(tap, t_kill, "stale_target", ["robot_2"]), 0.5 + 0.3,
                   "robot_2 holding on a stale target")
        first = min(t for t, m in tap.of("emu/robot/robot_2/state", t_kill) if m.hold_reason == "stale_target")
        assert first - t_kill <= 0.5e9, (first - t_kill) / 1e9
        up.wait_line(r"service exited.*child=ods", 5)
        # nothing else crashed
        assert tap.keys.alive("controller", "robot_2") in tap.alive
        assert tap.keys.alive("ftsensor", "ft_1") in tap.alive
