"""Simulated UR10e servo tests.

Independent truths: the closed-form ramp-following lag of a first-order filter (τ) in series with a proportional
loop (1/gain), i.e. τ + 1/gain; the UR10e speed limits; bit-for-bit determinism of two identical runs.
"""
from __future__ import annotations

import numpy as np
import pytest

from services.controller.backends.sim import SimRobot, SimRobotParams
from services.controller.ur10e import build_ur10e

Q0 = np.array([0.3, -1.2, 1.5, -1.8, -1.5, 0.2])


@pytest.fixture(scope="module")
def robot():
    return build_ur10e()


def _ramp(sim: SimRobot, speed: float, seconds: float, joint: int = 0, accel: float = 4.0) -> np.ndarray:
    """Set-point ramp to ``speed`` [rad/s] at ``accel`` [rad/s²]; returns the last set-point."""
    q_set, v = Q0.copy(), 0.0
    for _ in range(round(seconds / 0.002)):
        v = min(speed, v + accel * 0.002)
        q_set = q_set.copy()
        q_set[joint] += v * 0.002
        sim.send(q_set, np.zeros(6), 0.002)
    return q_set


def test_rests_at_q0(robot) -> None:
    """Commanding q0 keeps the arm exactly at q0 with zero velocity."""
    sim = SimRobot(robot, Q0)
    for _ in range(100):
        sim.send(Q0, np.zeros(6), 0.002)
    m = sim.read()
    np.testing.assert_array_equal(m.q, Q0)
    assert not m.protective_stop and m.tcp_force is None


def test_ramp_lag_matches_tau_plus_inverse_gain(robot) -> None:
    """Ramp at 0.2 rad/s: steady lag = speed·(τ + 1/gain) (first order + P loop) within one 2 ms period."""
    sim = SimRobot(robot, Q0)
    q_set = _ramp(sim, 0.2, 2.0)
    m = sim.read()
    lag = q_set[0] - m.q[0]
    assert abs(lag / 0.2 - SimRobotParams().lag_s) < 0.002
    assert m.dq[0] == pytest.approx(0.2, rel=1e-2)


def test_configurable_lag(robot) -> None:
    """smoothing_time_s overrides the lookahead-derived τ; lag follows τ + 1/gain."""
    params = SimRobotParams(smoothing_time_s=0.03, gain=1000.0)
    sim = SimRobot(robot, Q0, params)
    q_set = _ramp(sim, 0.2, 1.0)
    lag = q_set[0] - sim.read().q[0]
    assert abs(lag / 0.2 - (0.03 + 0.001)) < 0.002


def test_over_speed_protective_stop_latched(robot) -> None:
    """A set-point ramp at 1.5× the base speed limit stops the arm; latched until released."""
    sim = SimRobot(robot, Q0)
    _ramp(sim, 1.5 * robot.dq_max_rad_s[0], 2.0)
    m = sim.read()
    assert m.protective_stop and "speed" in m.message
    q_stop = m.q.copy()
    sim.send(Q0, np.zeros(6), 0.002)
    np.testing.assert_array_equal(sim.read().q, q_stop)
    sim.release_protective_stop()
    assert not sim.read().protective_stop


def test_set_point_jump_protective_stop(robot) -> None:
    """A 0.5 rad set-point jump is an over-speed stop; a sudden 0.2 rad/s set-point speed an over-acceleration."""
    sim = SimRobot(robot, Q0)
    sim.send(Q0 + np.array([0.5, 0, 0, 0, 0, 0]), np.zeros(6), 0.002)
    assert sim.read().protective_stop and "speed" in sim.read().message
    sim2 = SimRobot(robot, Q0)  # 0.2 rad/s set-point speed appearing within one period: 100 rad/s² > 25
    sim2.send(Q0 + np.array([0.0004, 0, 0, 0, 0, 0]), np.zeros(6), 0.002)
    assert sim2.read().protective_stop and "acceleration" in sim2.read().message


def test_deterministic(robot) -> None:
    """Two identical runs give identical states (no clock, no randomness)."""
    a, b = SimRobot(robot, Q0), SimRobot(robot, Q0)
    _ramp(a, 0.3, 0.5, joint=2)
    _ramp(b, 0.3, 0.5, joint=2)
    np.testing.assert_array_equal(a.read().q, b.read().q)


def test_hold_settles_without_jump(robot) -> None:
    """hold() during a ramp: the arm settles on its smoothed set-point, speeds decay, no protective stop."""
    sim = SimRobot(robot, Q0)
    _ramp(sim, 0.2, 1.0)
    sim.hold()
    for _ in range(200):
        sim.advance(0.002)
    m = sim.read()
    assert not m.protective_stop and np.max(np.abs(m.dq)) < 1e-3


def test_rejects_bad_q0(robot) -> None:
    """q0 must be 6 finite angles."""
    with pytest.raises(ValueError, match="q0"):
        SimRobot(robot, np.array([0.0, np.nan, 0, 0, 0, 0]))


def test_compiled_servo_is_its_python_source_bit_for_bit() -> None:
    """The numba kernels give the numbers of their own source run by the interpreter (IEEE operations in the
    same order, no contraction into FMAs): random states, with the speed and acceleration clips active."""
    from services.controller.backends.sim import _check_setpoints, _servo_steps

    rng = np.random.default_rng(7)
    v_max = np.array([2.0, 2.0, 3.1, 3.1, 3.1, 3.1])
    hit_clip = 0
    for trial in range(300):
        q, dq, qf = rng.normal(size=6), rng.normal(size=6) * 0.5, rng.normal(size=6)
        q_set = q + rng.normal(size=6) * (0.5 if trial % 2 else 1e-3)
        args = (q_set, v_max, int(rng.integers(1, 9)), 0.0005, float(rng.uniform(0.001, 0.5)), 300.0, 0.0125,
                bool(trial % 3), bool(trial % 5))
        a = [x.copy() for x in (q, dq, qf)]
        b = [x.copy() for x in (q, dq, qf)]
        _servo_steps(*a, *args)
        _servo_steps.py_func(*b, *args)
        for x, y in zip(a, b, strict=True):
            assert x.tobytes() == y.tobytes()
        if args[-2]:  # clipping on: count the trials in which it changed the result
            c = [x.copy() for x in (q, dq, qf)]
            _servo_steps(*c, *args[:-2], False, args[-1])
            hit_clip += int(c[1].tobytes() != a[1].tobytes())
        prev, v_prev = q + rng.normal(size=6) * 0.01, rng.normal(size=6)
        outs = [np.empty(6) for _ in range(4)]
        j1 = _check_setpoints(q, prev, v_prev, 0.002, v_max, 1.05, 25.0, outs[0], outs[1])
        j2 = _check_setpoints.py_func(q, prev, v_prev, 0.002, v_max, 1.05, 25.0, outs[2], outs[3])
        assert j1 == j2 and outs[0].tobytes() == outs[2].tobytes() and outs[1].tobytes() == outs[3].tobytes()
    assert hit_clip > 20  # the clipping branches were exercised
