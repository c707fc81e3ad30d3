"""`orbitemu simulate`: both paper scenarios end to end in one process on a simulated clock (issue 2).

Truths: impulse / mass (free floating), the closed-form CW state-transition matrix (floating on between pushes),
Newton's third law and the scenario's coefficient of restitution (collision), the ODS pose at the same instant
(tracking), and determinism (same inputs and seed → the same messages).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import msgspec
import numpy as np
import pytest

from services.core.cw import cw_stm
from services.core.orbit import mean_motion
from services.interfaces import codec
from services.interfaces.messages import ContactWrench, RobotState, SatelliteState
from services.interfaces.scenario import load_scenario
from services.recorder.metrics import compute_metrics
from services.sim import Simulation, main


def run(name: str, duration_s: float, seed: int = 0) -> Simulation:
    load_scenario(name)
    sim = Simulation.of(name, seed=seed, keep_messages=True)
    sim.run(duration_s)
    sim.close()
    return sim


def series(sim: Simulation, key: str) -> list[tuple[int, msgspec.Struct]]:
    return [(t, m) for k, m, t in sim.messages if k == key]


@pytest.fixture(scope="module")
def collision() -> Simulation:
    return run("collision", 7.0)


@pytest.fixture(scope="module")
def free_floating() -> Simulation:
    return run("free_floating", 12.0)


def state_at(states: list[tuple[int, SatelliteState]], t_scn: float) -> SatelliteState:
    """The first running state at or after scenario time t_scn."""
    for _, m in states:
        if m.run_state == "running" and m.scenario_time_s >= t_scn - 1e-12:
            return m
    raise AssertionError(f"no state at t={t_scn}")


def xv(m: SatelliteState) -> np.ndarray:
    p, v = m.pose.position, m.twist.linear
    return np.array([p.x, p.y, p.z, v.x, v.y, v.z])


def test_free_floating_push_changes_velocity_by_impulse_over_mass(free_floating: Simulation) -> None:
    """Δv across each scripted push = ∫F dt / m within 2 % (the push travels sensor → processing → ODS)."""
    sc = load_scenario("free_floating")
    sat = sc.satellite[0]
    states = series(free_floating, "emu/sat/sat1/state")
    for push in sat.push:
        before = state_at(states, push.t_s - 0.05)
        after = state_at(states, push.t_s + push.duration_s + 0.05)
        dv = xv(after)[3:] - xv(before)[3:]
        expected = np.asarray(push.force_n) * push.duration_s / sat.mass_kg
        assert np.linalg.norm(dv - expected) <= 0.02 * np.linalg.norm(expected), (push, dv, expected)


def test_free_floating_floats_on_under_cw_between_pushes(free_floating: Simulation) -> None:
    """Between pushes (no contact) the satellite follows the closed-form CW solution from its own state."""
    sc = load_scenario("free_floating")
    omega = mean_motion(sc.orbit.altitude_m)
    states = series(free_floating, "emu/sat/sat1/state")
    a = state_at(states, 5.5)
    b = state_at(states, 7.9)
    predicted = cw_stm(omega, b.scenario_time_s - a.scenario_time_s) @ xv(a)
    assert np.allclose(predicted[:3], xv(b)[:3], atol=1e-9), predicted[:3] - xv(b)[:3]


def test_free_floating_robot_tracks_the_satellite(free_floating: Simulation) -> None:
    """Isochronous error (robot TCP in R vs the ODS pose at the same instant): ≤ 10 mm always, ≤ 2 mm RMS."""
    m = compute_metrics(free_floating.messages)
    t = m.tracking["sat1"]
    assert t.position_m.n > 1000
    assert t.position_m.max <= 0.010, t.position_m
    assert t.position_m.rms <= 0.002, t.position_m


def test_collision_wrenches_are_equal_and_opposite(collision: Simulation) -> None:
    """Newton's third law through two independent simulated sensors: per contact interval, and in total."""
    from tests.run.test_live_up import assert_equal_and_opposite

    assert_equal_and_opposite(collision.messages)
    w1 = [m for _, m in series(collision, "emu/sat/sat1/wrench") if not m.faulty]
    w2 = [m for _, m in series(collision, "emu/sat/sat2/wrench") if not m.faulty]
    assert isinstance(w1[0], ContactWrench)
    f1 = np.array([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z] for m in w1])
    f2 = np.array([[m.wrench.force.x, m.wrench.force.y, m.wrench.force.z] for m in w2])
    dt = 1.0 / load_scenario("collision").sensor[0].rate_hz
    j1, j2 = f1.sum(0) * dt, f2.sum(0) * dt
    peak = max(np.abs(f1).max(), np.abs(f2).max())
    assert peak > 1.0  # there was a collision, mostly along R x
    assert abs(j1[0]) > 10 * max(abs(j1[1]), abs(j1[2]))
    assert np.linalg.norm(j1 + j2) <= 0.03 * np.linalg.norm(j1), (j1, j2)


def test_collision_velocities_reverse_as_the_restitution_implies(collision: Simulation) -> None:
    """Relative velocity along the normal after / before = −e (scenario e = 0.2) within 0.05; momentum kept."""
    sc = load_scenario("collision")
    s1 = series(collision, "emu/sat/sat1/state")
    s2 = series(collision, "emu/sat/sat2/state")
    before = xv(state_at(s1, 1.0))[3:] - xv(state_at(s2, 1.0))[3:]
    after = xv(state_at(s1, 6.0))[3:] - xv(state_at(s2, 6.0))[3:]
    e = -after[0] / before[0]
    assert abs(e - sc.contact.restitution) <= 0.05, e
    p_before = xv(state_at(s1, 1.0))[3:] + xv(state_at(s2, 1.0))[3:]
    p_after = xv(state_at(s1, 6.0))[3:] + xv(state_at(s2, 6.0))[3:]
    assert np.linalg.norm(p_after - p_before) <= 0.03 * abs(before[0]), (p_before, p_after)


def test_collision_robots_track_their_satellites(collision: Simulation) -> None:
    """Isochronous error ≤ 10 mm at every instant and ≤ 2 mm RMS for both robots (paper: < 10 mm)."""
    m = compute_metrics(collision.messages)
    for sat in ("sat1", "sat2"):
        t = m.tracking[sat]
        assert t.position_m.max <= 0.010, (sat, t.position_m)
        assert t.position_m.rms <= 0.002, (sat, t.position_m)
    robot_states = [m for k, m, _ in collision.messages if k.startswith("emu/robot/") and k.endswith("/state")]
    assert robot_states and all(isinstance(r, RobotState) and r.mode == "tracking" for r in robot_states[-100:])


def test_simulate_is_deterministic() -> None:
    """Two runs with the same scenario and seed give the same message stream, byte for byte; another seed not."""
    a, b, c = run("collision", 3.0, seed=7), run("collision", 3.0, seed=7), run("collision", 3.0, seed=8)

    def stream(sim: Simulation) -> list[tuple[str, int, bytes]]:
        return [(k, t, codec.encode(m)) for k, m, t in sim.messages]

    sa, sb, sc = stream(a), stream(b), stream(c)
    assert len(sa) > 5000
    assert sa == sb
    assert sa != sc


def test_simulate_cli_writes_a_recording(tmp_path: Path) -> None:
    """The CLI records every published key as a channel with a JSON schema; it refuses to overwrite."""
    from mcap.reader import make_reader

    out = tmp_path / "run.mcap"
    assert main(["collision", "--duration", "1.0", "--out", str(out), "--no-progress"]) == 0
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {ch.topic for ch in summary.channels.values()}
        counts: dict[str, int] = defaultdict(int)
        for _schema, channel, _message in reader.iter_messages():
            counts[channel.topic] += 1
    for key in ("emu/sat/sat1/state", "emu/sat/sat2/state", "emu/sat/sat1/wrench", "emu/robot/robot_1/state",
                "emu/robot/robot_2/target", "emu/ft/ft_2/raw"):
        assert key in topics and counts[key] > 0
    for ch in summary.channels.values():
        assert summary.schemas[ch.schema_id].encoding == "jsonschema"
    assert main(["collision", "--duration", "0.2", "--out", str(out), "--no-progress"]) == 2


def test_bad_duration_is_rejected() -> None:
    """A clear error, not a traceback."""
    assert main(["collision", "--duration", "-1", "--no-progress"]) == 2
    assert main(["no_such_scenario", "--duration", "1", "--no-progress"]) == 2


def test_ctrl_c_leaves_a_complete_recording(tmp_path: Path) -> None:
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) during `orbitemu simulate --out`: exit 130 with
    a message, no traceback; the recording is a finished mcap (summary, statistics) with what was simulated, and
    the writer process is gone. Synchronised on the file growing, every wait bounded."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from mcap.reader import make_reader

    out = tmp_path / "run.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "simulate", "collision", "--duration", "600", "--out", str(out),
         "--no-progress"], cwd=Path(__file__).resolve().parents[2], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 60.0
        while not (out.exists() and out.stat().st_size > 1_000_000):  # chunks of simulated messages on disk
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the recording did not grow"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err.decode()
    assert "interrupted" in err.decode() and "Traceback" not in err.decode()
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None and summary.statistics.message_count > 1000
    with pytest.raises(ProcessLookupError):  # the whole group, the writer process included, has ended
        os.killpg(proc.pid, 0)


def _stalled_collision(stall_s: float, after_contact_s: float = 0.008) -> Simulation:
    """The collision with both sensors silent (no reading, no contact packet) for `stall_s` of clock time,
    starting `after_contact_s` into the contact: a sensor process stalled live."""
    load_scenario("collision")
    sim = Simulation.of("collision", keep_messages=True)
    t_contact = 2.502  # first contact force, seconds after the start (deterministic: the unstalled run's)
    lo, hi = t_contact + after_contact_s, t_contact + after_contact_s + stall_s
    for node in sim.sensors.values():
        def tick(now_ns: int, orig=node.tick) -> None:  # type: ignore[no-untyped-def]
            started = sim.started_at_ns
            if started is not None and lo <= (now_ns - started) * 1e-9 < hi:
                return
            orig(now_ns)
        node.tick = tick  # type: ignore[method-assign]
    sim.run(7.0)
    sim.close()
    return sim


def _vx(sim: Simulation, sat: str, t_scn: float) -> float:
    return next(m.twist.linear.x for k, m, _ in sim.messages if k == f"emu/sat/{sat}/state"
                and m.run_state == "running" and m.scenario_time_s >= t_scn)


def test_a_sensor_stall_in_contact_stops_the_scenario_clock_not_the_physics() -> None:
    """Truth: the restitution of the unstalled run (0.19, the scenario's e = 0.2 at this resolution). A 0.3 s stall
    of both sensors in the middle of the contact: the ODS waits with its scenario clock standing still (it lags
    the clock by the stall, no steps slipped, no catch-up), then the contact goes on from the same state, so the
    restitution is the unstalled one to 1e-6. (Integrating on without the packets let the mockups interpenetrate:
    e = 286.)"""
    ref = run("collision", 7.0)
    e_ref = -(_vx(ref, "sat1", 6.0) - _vx(ref, "sat2", 6.0)) / (_vx(ref, "sat1", 1.0) - _vx(ref, "sat2", 1.0))
    sim = _stalled_collision(0.3)
    e = -(_vx(sim, "sat1", 6.0) - _vx(sim, "sat2", 6.0)) / (_vx(sim, "sat1", 1.0) - _vx(sim, "sat2", 1.0))
    assert abs(e_ref - 0.2) < 0.02 and abs(e - e_ref) < 1e-6, (e, e_ref)
    assert sim.ods.packet_timeouts == 0 and sim.ods.slipped_steps == 0 and sim.ods.run_state == "running"
    assert sim.ods.contact_wait_s == pytest.approx(0.3, abs=0.004)
    lag = (sim.clock.now_ns() - sim.started_at_ns) * 1e-9 - sim.ods.engine.time_s  # type: ignore[operator]
    assert lag == pytest.approx(0.3, abs=0.004)


def test_a_lasting_sensor_fault_in_contact_pauses_naming_the_fault() -> None:
    """robot_2's controller silent from 8 ms into the contact on: its sensor has no robot state to compensate
    gravity with and sends faulty readings (no contact packets). The ODS waits for sat2's packets, then pauses, and
    the reason names what the sensor reported, not only that packets were late."""
    from services.ods.node import PACKET_WAIT_S

    sim = Simulation.of("collision", keep_messages=True)
    node = sim.controllers["robot_2"]
    lo = 2.502 + 0.008  # seconds after the start: 8 ms into the contact (the unstalled run's first force at 2.502)

    def tick(now_ns: int, orig=node.tick) -> None:  # type: ignore[no-untyped-def]
        started = sim.started_at_ns
        if started is not None and (now_ns - started) * 1e-9 >= lo:
            return
        orig(now_ns)
    node.tick = tick  # type: ignore[method-assign]
    sim.run(lo + PACKET_WAIT_S + 0.6)
    sim.close()
    assert sim.ods.run_state == "paused", sim.ods.run_state
    assert "contact packets late for sat2" in sim.ods.pause_reason, sim.ods.pause_reason
    assert "sensor ft_2 of sat2 reports 'no robot state'" in sim.ods.pause_reason, sim.ods.pause_reason


def test_a_long_sensor_stall_in_contact_pauses_the_scenario() -> None:
    """Silent sensors for longer than the ODS waits (PACKET_WAIT_S): the scenario pauses with the reason; the
    satellites never move faster than they approached (nothing thrown apart)."""
    from services.ods.node import PACKET_WAIT_S

    sim = _stalled_collision(PACKET_WAIT_S + 0.5)
    assert sim.ods.run_state == "paused" and "contact packets late" in sim.ods.pause_reason
    assert sim.ods.packet_timeouts == 1
    speeds = [abs(m.twist.linear.x) for k, m, _ in sim.messages if k.endswith("/state") and k.startswith("emu/sat/")]
    assert max(speeds) <= 0.0401, max(speeds)  # the approach speed is 0.04 m/s each
