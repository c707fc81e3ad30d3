"""Run metrics (services.recorder.metrics) against synthetic data whose answers are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.recorder import metrics as mt


def _robot(t: np.ndarray, pos: np.ndarray, vel: np.ndarray, mode: list[str] | None = None,
           reason: list[str] | None = None, sat_id: str = "sat1") -> mt.RobotSeries:
    n = t.size
    return mt.RobotSeries(sat_id=sat_id, t_s=t, position_m=pos, velocity_mps=vel,
                          mode=np.array(mode or ["tracking"] * n, dtype=object),
                          hold_reason=np.array(reason or [""] * n, dtype=object),
                          latency_s=np.full(n, 0.004), overruns=np.arange(n) // 100, cycle=np.arange(n))


def test_isochronous_error_known_sine_and_shuffled_order() -> None:
    """Truth: desired x = 0.1 t (100 Hz), actual = desired + 3 mm·sin(2πt) on y at 500 Hz, offset grid, samples
    shuffled: RMS = 3 mm/√2, max = 3 mm, p95 = 3 mm·sin(0.95π/2); velocity offset 0.01 m/s → RMS = max = 0.01
    (linear interpolation is exact for a linear trajectory, so message order and grid offsets must not matter)."""
    ts = np.arange(0, 10.0001, 0.01)
    sat = mt.SatSeries(ts, np.column_stack([0.1 * ts, 0 * ts, 0 * ts]), np.tile([0.1, 0.0, 0.0], (ts.size, 1)))
    tr = np.arange(0.0013, 10.0, 0.002)
    err = 0.003 * np.sin(2 * np.pi * tr)
    pos = np.column_stack([0.1 * tr, err, 0 * tr])
    vel = np.tile([0.1, 0.01, 0.0], (tr.size, 1))
    perm = np.random.default_rng(0).permutation(tr.size)
    r = _robot(tr[perm], pos[perm], vel[perm])
    tm = mt.tracking_metrics("sat1", "robot_1", sat, r)
    assert tm.position_m.rms == pytest.approx(0.003 / math.sqrt(2), rel=1e-3)
    assert tm.position_m.max == pytest.approx(0.003, rel=1e-4)
    # |sin| of a uniform phase: P(|sin| <= x) = (2/π) arcsin x, so p95 = sin(0.95·π/2)
    assert tm.position_m.p95 == pytest.approx(0.003 * math.sin(0.95 * math.pi / 2), rel=1e-3)
    assert tm.velocity_mps.rms == pytest.approx(0.01, rel=1e-9)
    assert tm.velocity_mps.max == pytest.approx(0.01, rel=1e-9)
    assert tm.position_m.n == tr.size


def test_robot_samples_outside_the_satellite_span_are_dropped() -> None:
    """Truth: only robot stamps within [first, last] satellite stamp are compared (no extrapolation)."""
    ts = np.linspace(1.0, 2.0, 11)
    sat = mt.SatSeries(ts, np.zeros((11, 3)), np.zeros((11, 3)))
    tr = np.linspace(0.0, 3.0, 31)
    r = _robot(tr, np.ones((31, 3)), np.zeros((31, 3)))
    err = mt.isochronous_error(sat, r)
    assert err.t_s.min() >= 1.0 and err.t_s.max() <= 2.0
    assert err.t_s.size == 11


def _collision(e: float, J: float, T: float = 0.1, t_c: float = 2.0, noise: float = 0.0):
    """Two 1 kg satellites at ±0.04 m/s, equal and opposite half-sine contact forces of impulse J over T."""
    t = np.arange(0.0, 4.0, 0.002)
    F0 = J * math.pi / (2 * T)
    inside = (t >= t_c) & (t <= t_c + T)
    f = np.where(inside, F0 * np.sin(np.pi * (t - t_c) / T), 0.0)
    # cumulative impulse of the half sine, closed form
    Jt = np.where(t < t_c, 0.0, np.where(t > t_c + T, J, J / 2 * (1 - np.cos(np.pi * (t - t_c) / T))))
    va = -0.04 + Jt  # impulse on a along +x (a sits at +x, moving -x)
    vb = 0.04 - Jt
    rng = np.random.default_rng(1)
    fa = np.column_stack([f, 0 * t, 0 * t]) + noise * rng.standard_normal((t.size, 3))
    fb = np.column_stack([-f, 0 * t, 0 * t]) + noise * rng.standard_normal((t.size, 3))
    z = np.zeros_like(t)
    sat_a = mt.SatSeries(t, np.column_stack([0.2 - 0.04 * t, z, z]), np.column_stack([va, z, z]))
    sat_b = mt.SatSeries(t, np.column_stack([-0.2 + 0.04 * t, z, z]), np.column_stack([vb, z, z]))
    wa = mt.WrenchSeries(t, fa, np.zeros(t.size, dtype=bool))
    wb = mt.WrenchSeries(t, fb, np.zeros(t.size, dtype=bool))
    return sat_a, sat_b, wa, wb, F0


@pytest.mark.parametrize("e", [0.2, 0.5, 0.9])
def test_restitution_of_a_known_collision(e: float) -> None:
    """Truth: momentum exchange with reduced mass μ = 0.5 kg, approach 0.08 m/s: J = μ(1+e)·0.08 gives back e;
    half-sine peak F0 = Jπ/(2T), impulse J."""
    J = 0.5 * (1 + e) * 0.08
    sat_a, sat_b, wa, wb, F0 = _collision(e, J, noise=0.01)
    inputs = mt.MetricsInputs(satellites={"sat1": sat_a, "sat2": sat_b}, wrenches={"sat1": wa, "sat2": wb},
                              expected_restitution=e)
    res = mt.compute_metrics(inputs)
    assert len(res.collisions) == 1
    c = res.collisions[0]
    assert {c.sat_a, c.sat_b} == {"sat1", "sat2"}
    assert c.restitution == pytest.approx(e, abs=0.01)
    assert c.approach_speed_mps == pytest.approx(0.08, abs=1e-3)
    assert c.peak_force_n == pytest.approx(F0, abs=0.05)
    assert c.t_start_s == pytest.approx(2.0, abs=0.02)
    imp = [i for i in res.impacts if i.sat_id == "sat1"]
    assert len(imp) == 1 and imp[0].impulse_norm_ns == pytest.approx(J, rel=0.03)
    assert abs(c.normal[0]) == pytest.approx(1.0, abs=1e-3)
    flat = res.flat()
    assert flat["collision0.restitution"] == pytest.approx(e, abs=0.01)


def test_no_impact_below_threshold() -> None:
    """Truth: pure sensor noise (σ = 0.01 N) never crosses the 0.2 N threshold."""
    t = np.arange(0, 5, 0.002)
    w = mt.WrenchSeries(t, 0.01 * np.random.default_rng(2).standard_normal((t.size, 3)), np.zeros(t.size, bool))
    assert mt.detect_impacts("sat1", w) == []


def test_faulty_samples_are_ignored() -> None:
    """Truth: a spike flagged faulty is not an impact."""
    t = np.arange(0, 1, 0.002)
    f = np.zeros((t.size, 3))
    f[100:110, 0] = 50.0
    faulty = np.zeros(t.size, bool)
    faulty[100:110] = True
    assert mt.detect_impacts("sat1", mt.WrenchSeries(t, f, faulty)) == []


def test_hold_spans_and_reasons() -> None:
    """Truth: a hand-written mode sequence: holds 1.0–2.0 s (stale_target), 2.0–2.5 s (workspace), 3.0 s–end."""
    t = np.round(np.arange(0, 4.0, 0.5), 6)  # 0, .5, ..., 3.5
    mode = ["tracking", "tracking", "holding", "holding", "holding", "tracking", "holding", "holding"]
    reason = ["", "", "stale_target", "stale_target", "workspace", "", "estop", "estop"]
    r = _robot(t, np.zeros((8, 3)), np.zeros((8, 3)), mode, reason)
    spans = mt.hold_spans("robot_1", r)
    assert [(s.t_start_s, s.t_end_s, s.reason) for s in spans] == [
        (1.0, 2.0, "stale_target"), (2.0, 2.5, "workspace"), (3.0, 3.5, "estop")]


def test_loop_overruns_and_latency() -> None:
    """Truth: the last counters of the status series; latency stats of a constant 4 ms."""
    s = mt.StatusSeries(np.array([0.0, 0.5, 1.0]), np.array([250, 500, 750]), np.array([0, 2, 3]),
                        np.array([0.001, 0.004, 0.002]), np.array([0, 1, 1]))
    lm = mt.loop_metrics("ods/ods", s)
    assert (lm.cycles, lm.overruns, lm.max_lateness_s, lm.deadline_misses) == (750, 3, 0.004, 1)
    assert lm.overrun_fraction == pytest.approx(3 / 750)
    assert lm.deadline_miss_fraction == pytest.approx(1 / 750)
    old = mt.StatusSeries(s.t_s, s.cycles, s.overruns, s.max_lateness_s)  # a recording without the counter
    assert mt.loop_metrics("ods/ods", old).deadline_misses == 0
    ts = np.linspace(0, 1, 11)
    sat = mt.SatSeries(ts, np.zeros((11, 3)), np.zeros((11, 3)))
    r = _robot(ts, np.zeros((11, 3)), np.zeros((11, 3)))
    res = mt.compute_metrics(mt.MetricsInputs(satellites={"sat1": sat}, robots={"robot_1": r},
                                              statuses={"ods/ods": s}))
    assert res.robot_latency["robot_1"].mean_s == pytest.approx(0.004)
    d = res.to_dict()
    assert d["tracking"]["sat1"]["position_m"]["rms"] == 0.0
    assert "sat1.pos_rms_m" in res.flat()


def test_samples_while_not_running_are_not_tracking_error() -> None:
    """Truth: the satellite is 'loaded' until t = 1 s (its state is not a trajectory yet): a 5 mm robot offset
    before then does not count; afterwards the error is exactly 1 mm."""
    ts = np.round(np.arange(0, 2.0001, 0.01), 6)
    sat = mt.SatSeries(ts, np.zeros((ts.size, 3)), np.zeros((ts.size, 3)), running=ts >= 1.0)
    tr = np.arange(0.001, 2.0, 0.002)
    pos = np.zeros((tr.size, 3))
    pos[:, 0] = np.where(tr < 1.0, 0.005, 0.001)
    err = mt.isochronous_error(sat, _robot(tr, pos, np.zeros((tr.size, 3))))
    assert err.t_s.min() >= 1.0
    assert np.allclose(np.linalg.norm(err.position_error_m, axis=1), 0.001)


def test_restitution_undefined_when_the_scenario_paused_mid_contact() -> None:
    """Truth: velocities frozen by a pause are not a collision outcome: e is None, the impact is still reported."""
    sat_a, sat_b, wa, wb, _ = _collision(0.2, 0.5 * 1.2 * 0.08)
    paused = np.asarray(sat_a.t_s) < 2.05
    a = mt.SatSeries(sat_a.t_s, sat_a.position_m, sat_a.velocity_mps, running=paused)
    b = mt.SatSeries(sat_b.t_s, sat_b.position_m, sat_b.velocity_mps, running=paused)
    res = mt.compute_metrics(mt.MetricsInputs(satellites={"sat1": a, "sat2": b}, wrenches={"sat1": wa, "sat2": wb}))
    assert len(res.collisions) == 1 and res.collisions[0].restitution is None
    assert math.isnan(res.flat()["collision0.restitution"])


def test_collector_keeps_the_fields_of_the_messages() -> None:
    """`MetricsCollector` (what `orbitemu simulate` keeps instead of the messages) against the messages of a short
    simulated collision, field by field: stamps on the first satellite stamp, positions, velocities, forces,
    flags, modes, counters, per-channel delays; message types the metrics do not use are counted, not kept."""
    from services.interfaces import messages as m
    from services.interfaces.scenario import load_scenario
    from services.sim import Simulation

    load_scenario("collision")
    sim = Simulation.of("collision", keep_messages=True)
    c = mt.MetricsCollector()
    sim.bus.taps.append(c.add)
    sim.run(0.2, warmup_s=0.1)
    sim.close()
    msgs = sim.messages
    assert c.count == len(msgs)
    got = c.inputs()
    sats = [x for _, x, _ in msgs if isinstance(x, m.SatelliteState)]
    t0 = min(x.timestamp.to_ns() for x in sats)
    for sid, s in got.satellites.items():
        xs = [x for x in sats if x.sat_id == sid]
        np.testing.assert_array_equal(s.t_s, [(x.timestamp.to_ns() - t0) * 1e-9 for x in xs])
        np.testing.assert_array_equal(s.position_m, [[x.pose.position.x, x.pose.position.y, x.pose.position.z]
                                                     for x in xs])
        np.testing.assert_array_equal(s.velocity_mps[:, 1], [x.twist.linear.y for x in xs])
        np.testing.assert_array_equal(s.applied_force_n[:, 0], [x.applied_wrench.force.x for x in xs])
        np.testing.assert_array_equal(s.running, [x.run_state == "running" for x in xs])
    robots = [x for _, x, _ in msgs if isinstance(x, m.RobotState)]
    assert set(got.robots) == {x.robot_id for x in robots} == {"robot_1", "robot_2"}
    for rid, r in got.robots.items():
        xs = [x for x in robots if x.robot_id == rid]
        assert r.sat_id == xs[-1].sat_id
        np.testing.assert_array_equal(r.position_m[:, 2], [x.tcp_R.position.z for x in xs])
        np.testing.assert_array_equal(r.velocity_mps[:, 0], [x.tcp_twist_R.linear.x for x in xs])
        assert list(r.mode) == [x.mode for x in xs] and list(r.hold_reason) == [x.hold_reason for x in xs]
        np.testing.assert_array_equal(r.latency_s, [x.latency_s for x in xs])
        np.testing.assert_array_equal(r.cycle, [x.cycle for x in xs])
        np.testing.assert_array_equal(r.overruns, [x.overruns for x in xs])
    wrenches = [x for _, x, _ in msgs if isinstance(x, m.ContactWrench)]
    for sid, w in got.wrenches.items():
        xs = [x for x in wrenches if x.sat_id == sid]
        np.testing.assert_array_equal(w.force_n[:, 2], [x.wrench.force.z for x in xs])
        np.testing.assert_array_equal(w.faulty, [x.faulty for x in xs])
    statuses = [x for _, x, _ in msgs if isinstance(x, m.ServiceStatus)]
    assert set(got.statuses) == {f"{x.service}/{x.id}" for x in statuses}
    for key, st in got.statuses.items():
        xs = [x for x in statuses if f"{x.service}/{x.id}" == key]
        np.testing.assert_array_equal(st.cycles, [x.cycles for x in xs])
        np.testing.assert_array_equal(st.deadline_misses, [x.deadline_misses for x in xs])
    for key, d in got.stamp_delays_s.items():
        xs = [(t - x.timestamp.to_ns()) * 1e-9 for k, x, t in msgs if k == key]
        np.testing.assert_array_equal(d, xs)
    assert not any("/raw" in k or "/target" in k or "/status/" in k for k in got.stamp_delays_s)
