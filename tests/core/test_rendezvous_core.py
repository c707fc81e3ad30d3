"""Rendezvous guidance core: the pure laws (services.core.rendezvous) and the thruster model
(services.core.thrusters). The guidance flown in the ODS and the scenario: tests/ods/test_rendezvous.py.

Truths: an independent numerical integration of eqs. (1)–(3) (scipy solve_ivp at rtol 1e-12) for the two-impulse
transfer, the ODS engine itself for an ideal (one-step) thruster, and the thruster limits by construction.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from services.core.orbit import mean_motion
from services.core.rendezvous import braking_speed, cw_acceleration, two_impulse_transfer
from services.core.thrusters import ThrusterModel
from services.ods.engine import OdsEngine, SatelliteSpec

OMEGA = mean_motion(800e3)


def cw_rhs(_t: float, s: np.ndarray) -> np.ndarray:
    return np.r_[s[3:], cw_acceleration(OMEGA, s[:3], s[3:])]


def test_two_impulse_transfer_reaches_the_hold_point_by_independent_integration() -> None:
    r0, v0 = np.array([0.3, -0.5, 0.05]), np.array([0.0, 0.001, 0.0])
    hold = np.array([0.0, -0.25, 0.0])
    tr = two_impulse_transfer(OMEGA, r0, v0, hold, 60.0)
    sol = solve_ivp(cw_rhs, (0.0, 60.0), np.r_[r0, v0 + tr.dv_depart], rtol=1e-12, atol=1e-15)
    end = sol.y[:, -1]
    assert np.linalg.norm(end[:3] - hold) < 1e-9
    assert np.linalg.norm(end[3:] + tr.dv_arrive) < 1e-9  # the second burn stops it there


def test_ideal_thruster_in_the_ods_engine_reaches_the_hold_point_within_1_mm() -> None:
    """An ideal thruster delivers each Δv in one 1 ms engine step (force m·Δv/step): the engine's chaser arrives
    within 1 mm of the closed-form hold point (measured 4.5e-6 m: the burn is spread over its 1 ms step, an offset
    of about |Δv|·dt/2)."""
    m, dt, T = 2.0, 0.001, 40.0
    r0, v0 = np.array([0.2, -0.6, 0.0]), np.zeros(3)
    hold = np.array([0.0, -0.3, 0.0])
    tr = two_impulse_transfer(OMEGA, r0, v0, hold, T)
    eng = OdsEngine([SatelliteSpec("chaser", m, np.array([0.01, 0.01, 0.01]), r0, v0, np.array([0, 0, 0, 1.0]),
                                   np.zeros(3))], OMEGA, dt)
    z = np.zeros((1, 3))
    eng.step((m * tr.dv_depart / dt)[None, :], z)
    for _ in range(round(T / dt) - 1):
        eng.step(z, z)
    p = eng.rows()[0][0]
    assert np.linalg.norm(np.asarray(p) - hold) < 1e-3
    eng.step((m * tr.dv_arrive / dt)[None, :], z)
    assert np.linalg.norm(eng.rows()[0][1]) < 1e-6  # at rest at the hold point after the second burn


def test_limited_thrusters_never_exceed_their_limits_and_deliver_whole_bits() -> None:
    """Saturation per axis, the deadband, and the minimum impulse bit: whole bits, the nearest to the command
    (below half a bit nothing, from half a bit one bit), never more than fits in the period."""
    th = ThrusterModel((0.05, 0.08, 0.02), min_impulse_ns=0.002, deadband_mps=1e-4)
    lim = np.array(th.max_force_n)
    rng = np.random.default_rng(4)
    mass, period = 1.5, 0.1
    for _ in range(2000):
        j = rng.normal(scale=0.006, size=3)
        f = th.force(j, mass, period)
        assert np.all(np.abs(f) <= lim)
        got = th.impulse(j, mass, period)
        for k in range(3):
            bits = got[k] / 0.002
            assert abs(bits - round(bits)) < 1e-9  # whole bits
            if got[k] != 0.0:
                assert np.sign(got[k]) == np.sign(j[k]) and abs(j[k]) / mass > 1e-4
            if abs(j[k]) < lim[k] * period and abs(j[k]) / mass > 1e-4:
                assert abs(got[k] - j[k]) <= 0.001 + 1e-12  # within half a bit of an unsaturated command
    assert np.all(th.impulse(np.array([1e-4, -1e-4, 0.0]), 1.0, 0.1) == 0.0)  # deadband: 1e-4 m/s
    assert th.impulse(np.array([0.00099, 0.0, 0.0]), 1.0, 0.1)[0] == 0.0  # below half a bit: nothing
    assert th.impulse(np.array([0.0011, 0.0, 0.0]), 1.0, 0.1)[0] == 0.002  # from half a bit: one bit
    assert th.impulse(np.array([0.0, 0.0, 1.0]), 1.0, 0.1)[2] == 0.002  # saturated: the one bit that fits
    with pytest.raises(ValueError, match="min_impulse_ns"):
        ThrusterModel((0.01, 0.1, 0.1), min_impulse_ns=0.002).check_period(0.1)


def test_braking_profile() -> None:
    assert braking_speed(1.0, 0.1, 0.02, 0.001) == 0.02
    assert braking_speed(0.1, 0.1, 0.02, 0.001) == 0.0
    d = 0.1 + 0.5 * 0.01**2 / 0.001  # where √(2 a (d − stop)) = 0.01
    assert braking_speed(d, 0.1, 0.02, 0.001) == pytest.approx(0.01, rel=1e-12)


def test_singular_transfer_time_is_refused() -> None:
    with pytest.raises(ValueError, match="singular"):
        two_impulse_transfer(OMEGA, np.ones(3), np.zeros(3), np.zeros(3), 2 * np.pi / OMEGA)
