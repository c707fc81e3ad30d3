"""CW translation core (paper eqs. 1–3): closed forms, exact discretisation, invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from services.core.cw import CWPropagator, cw_input_matrix, cw_rhs, cw_stm, jacobi_integral
from services.core.orbit import mean_motion, orbital_period

ALT_M = 800e3
OMEGA = mean_motion(ALT_M)
PERIOD = orbital_period(ALT_M)


def _augmented_generator(omega: float) -> np.ndarray:
    """[[A, B], [0, 0]] (9, 9) of eqs. (1)–(3): its exponential holds Φ and Γ."""
    a = np.zeros((9, 9))
    a[0:3, 3:6] = np.eye(3)
    a[3, 0], a[3, 4] = 3.0 * omega**2, 2.0 * omega
    a[4, 3] = -2.0 * omega
    a[5, 2] = -(omega**2)
    a[3:6, 6:9] = np.eye(3)
    return a


def test_mean_motion_800km() -> None:
    """Truth: docs/physics.md (Ω = 1.038128881280236e-3 rad/s, period 6052.413549 s at 800 km)."""
    assert OMEGA == pytest.approx(1.038128881280236e-3, rel=1e-14)
    assert PERIOD == pytest.approx(6052.413549, abs=1e-6)


@pytest.mark.parametrize(("omega", "t"), [(OMEGA, 1e-3), (OMEGA, 0.37), (OMEGA, 600.0), (0.0, 2.5), (0.9, 3.0)])
def test_stm_and_input_matrix_equal_matrix_exponential(omega: float, t: float) -> None:
    """Truth: scipy.linalg.expm of the augmented linear system of eqs. (1)–(3)."""
    e = expm(_augmented_generator(omega) * t)
    np.testing.assert_allclose(cw_stm(omega, t), e[:6, :6], rtol=0, atol=1e-14 * np.abs(e[:6, :6]).max())
    gamma = cw_input_matrix(omega, t)
    np.testing.assert_allclose(gamma, e[:6, 6:], rtol=1e-13, atol=1e-14 * np.abs(e[:6, 6:]).max())


def test_input_matrix_tiny_step_series() -> None:
    """Truth: Taylor expansion Γ ≈ [I t²/2 + A-terms t³/6; I t + ...] at θ = Ωt = 1e-6 (no cancellation)."""
    t = 1e-3
    g = cw_input_matrix(OMEGA, t)
    assert g[0, 0] == pytest.approx(t**2 / 2 * (1 - (OMEGA * t) ** 2 / 12), rel=1e-15)
    assert g[0, 1] == pytest.approx(OMEGA * t**3 / 3, rel=1e-9)  # 2Ω t³/6
    assert g[4, 1] == pytest.approx(t * (1 - 2 * (OMEGA * t) ** 2 / 3), rel=1e-15)


def test_stm_semigroup() -> None:
    """Truth: Φ(a)Φ(b) = Φ(a + b) (time-invariant linear flow)."""
    np.testing.assert_allclose(cw_stm(OMEGA, 1234.5) @ cw_stm(OMEGA, 987.6), cw_stm(OMEGA, 2222.1), atol=1e-12)


def test_cw_rhs_is_the_derivative_of_the_stm() -> None:
    """Truth: eqs. (1)–(3) as written (cw_rhs) vs a central difference of the closed-form flow."""
    s0 = np.array([1.0, -2.0, 0.5, 0.01, -0.02, 0.03])
    t, h = 500.0, 1e-3
    deriv = (cw_stm(OMEGA, t + h) @ s0 - cw_stm(OMEGA, t - h) @ s0) / (2 * h)
    np.testing.assert_allclose(cw_rhs(cw_stm(OMEGA, t) @ s0, np.zeros(3), OMEGA), deriv, rtol=0, atol=1e-10)


def test_force_free_one_orbit_matches_closed_form() -> None:
    """Truth: closed-form STM Φ(T) applied once; ≤ 1e-9 m over one orbit for 1 m offsets.

    The stepped propagator repeats the exact Φ(dt), so its only error is round-off growing with the
    number of steps. 6000 steps cover one orbit here; the 1 ms / 6e6-step orbit is out of test budget
    (and in docs/ods.md), a 1 ms × 20 000 step run checks the small-step end of the same argument.
    """
    states = np.vstack([np.eye(6)[:3], [[1.0, 0.0, 0.0, 0.0, -2 * OMEGA, 0.0]]])
    states[:, 3:] += 0.001  # add a mm/s drift so no component is trivially zero
    n_steps = 6000
    prop = CWPropagator(OMEGA, PERIOD / n_steps)
    s = states.copy()
    zero = np.zeros((len(s), 3))
    for _ in range(n_steps):
        s = prop.step(s, zero)
    truth = states @ cw_stm(OMEGA, PERIOD).T
    assert np.abs(s[:, :3] - truth[:, :3]).max() <= 1e-9
    assert np.abs(s[:, 3:] - truth[:, 3:]).max() <= 1e-12

    fine = CWPropagator(OMEGA, 1e-3)
    s = states.copy()
    for _ in range(20_000):
        s = fine.step(s, zero)
    truth = states @ cw_stm(OMEGA, 20.0).T
    assert np.abs(s[:, :3] - truth[:, :3]).max() <= 1e-11


def test_drift_free_orbit_closes_after_one_period() -> None:
    """Truth: CW theory — ẏ₀ = −2Ωx₀ gives a closed 2:1 ellipse with period 2π/Ω."""
    x0 = np.array([[1.0, 0.3, -0.4, 0.002, -2 * OMEGA * 1.0, 0.001]])
    prop = CWPropagator(OMEGA, PERIOD / 1000)
    s = x0.copy()
    ys = []
    for _ in range(1000):
        s = prop.step(s, np.zeros((1, 3)))
        ys.append(s[0, 1])
    np.testing.assert_allclose(s, x0, rtol=0, atol=1e-9)
    # bounded 2:1 ellipse: along-track extent 4·A with radial amplitude A = √(x₀² + (ẋ₀/Ω)²)
    assert np.ptp(ys) == pytest.approx(4.0 * math.hypot(1.0, 0.002 / OMEGA), rel=1e-4)


def test_jacobi_integral_is_constant() -> None:
    """Truth: ẋ²+ẏ²+ż²−3Ω²x²+Ω²z² is an integral of force-free eqs. (1)–(3) (docs/physics.md)."""
    s = np.array([[1.0, -0.5, 0.7, 0.01, 0.003, -0.02]])
    prop = CWPropagator(OMEGA, 7.3)
    j0 = jacobi_integral(s, OMEGA)[0]
    values = []
    for _ in range(1000):
        s = prop.step(s, np.zeros((1, 3)))
        values.append(jacobi_integral(s, OMEGA)[0])
    assert np.abs(np.array(values) - j0).max() <= 1e-12 * abs(j0)


def _piecewise_exact(omega: float, s0: np.ndarray, accel: np.ndarray, t_on: float, t_off: float, t_end: float):
    """Closed form: Φ to t_on, then Φ and Γ over the push, then Φ to t_end (one satellite)."""
    s = cw_stm(omega, t_on) @ s0
    s = cw_stm(omega, t_off - t_on) @ s + cw_input_matrix(omega, t_off - t_on) @ accel
    return cw_stm(omega, t_end - t_off) @ s


def _solve_ivp_push(omega: float, s0: np.ndarray, accel: np.ndarray, t_on: float, t_off: float, t_end: float):
    """Independent truth: DOP853 at rtol 1e-12 on eqs. (1)–(3), restarted at the force discontinuities."""
    s = s0
    for t0, t1, a in ((0.0, t_on, 0 * accel), (t_on, t_off, accel), (t_off, t_end, 0 * accel)):
        sol = solve_ivp(lambda _t, y, a=a: cw_rhs(y, a, omega), (t0, t1), s, method="DOP853", rtol=1e-12, atol=1e-15)
        s = sol.y[:, -1]
    return s


def test_constant_force_over_mid_step_interval_matches_solve_ivp() -> None:
    """Truth: scipy solve_ivp (rtol 1e-12, atol 1e-15); force starts and ends inside 10 ms steps; ≤ 1e-7 m.

    The propagator handles the partial steps exactly with `propagate(dt)`; the measured error is ~2e-15 m.
    """
    dt, t_on, t_off, t_end = 0.01, 1.23456, 3.45678, 10.0
    mass = 2.0
    force = np.array([0.2, 0.3, -0.1])
    accel = force / mass
    s0 = np.array([0.5, -0.2, 0.1, 0.01, -0.004, 0.002])
    prop = CWPropagator(OMEGA, dt)
    s = s0[None, :]
    zero = np.zeros((1, 3))
    t = 0.0
    k = 0
    while t < t_end - 1e-12:
        t_next = min((k + 1) * dt, t_end)
        a_seg = [(t, min(t_next, t_on), zero), (max(t, t_on), min(t_next, t_off), accel[None]),
                 (max(t, t_off), t_next, zero)]
        for a, b, acc in a_seg:
            if b > a:
                s = prop.step(s, acc) if b - a == dt else prop.propagate(s, acc, b - a)
        t, k = t_next, k + 1
    truth = _solve_ivp_push(OMEGA, s0, accel, t_on, t_off, t_end)
    closed = _piecewise_exact(OMEGA, s0, accel, t_on, t_off, t_end)
    assert np.abs(s[0, :3] - truth[:3]).max() <= 1e-7
    assert np.abs(s[0, :3] - closed[:3]).max() <= 1e-11
    assert np.abs(s[0, 3:] - truth[3:]).max() <= 1e-9


def test_propagator_rejects_bad_shapes_and_steps() -> None:
    """Truth: the documented input contract (N, 6) and (N, 3), dt > 0."""
    prop = CWPropagator(OMEGA, 0.1)
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        prop.step(np.zeros((2, 5)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="accel"):
        prop.step(np.zeros((2, 6)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="dt"):
        CWPropagator(OMEGA, 0.0)
    assert math.isfinite(prop.phi.sum())
