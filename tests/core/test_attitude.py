"""Attitude core (paper eqs. 4–7 with the relative-rate kinematics): references, invariants, libration."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from services.core.attitude import (
    AttitudePropagator,
    attitude_energy_integral,
    attitude_rhs,
    box_inertia,
    gravity_gradient_torque,
    inertial_to_relative_rate,
    quaternion_rate,
    quaternion_to_matrix,
    relative_to_inertial_rate,
)
from services.core.orbit import mean_motion, orbital_period

OMEGA = mean_motion(800e3)
PERIOD = orbital_period(800e3)
RNG_SEED = 7


def _random_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1)[:, None]


def _about_z(angle_rad: float) -> np.ndarray:
    return np.array([0.0, 0.0, math.sin(angle_rad / 2), math.cos(angle_rad / 2)])


def _run(prop: AttitudePropagator, n_steps: int, torque_body: np.ndarray | None = None) -> None:
    for _ in range(n_steps):
        prop.step(torque_body)


def test_box_inertia_4u_cubesat() -> None:
    """Truth: docs/physics.md (1 kg, 0.2 × 0.2 × 0.1 m → 4.1667e-3, 4.1667e-3, 6.6667e-3 kg·m²)."""
    np.testing.assert_allclose(box_inertia(1.0, [0.2, 0.2, 0.1]), [0.05 / 12, 0.05 / 12, 0.08 / 12], rtol=1e-15)
    with pytest.raises(ValueError, match="mass_kg"):
        box_inertia(-1.0, [0.1, 0.1, 0.1])


def test_quaternion_to_matrix_equals_pinocchio() -> None:
    """Truth: pinocchio `Quaternion(xyzw).matrix()`."""
    q = _random_quaternions(np.random.default_rng(RNG_SEED), 20)
    ours = quaternion_to_matrix(q)
    for qi, m in zip(q, ours, strict=True):
        np.testing.assert_allclose(m, pin.Quaternion(qi).matrix(), atol=1e-15)


def test_gravity_gradient_torque_is_eqs_4_to_6() -> None:
    """Truth: the gravity terms of eqs. (4)–(6) written out component by component, ℂ from pinocchio."""
    rng = np.random.default_rng(RNG_SEED)
    q = _random_quaternions(rng, 5)
    inertia = rng.uniform(1.0, 3.0, size=(5, 3))
    tau = gravity_gradient_torque(q, inertia, OMEGA)
    for qi, i, t in zip(q, inertia, tau, strict=True):
        c = pin.Quaternion(qi).matrix()
        i1, i2, i3 = i
        expected = [
            (i3 - i2) * 3 * c[0, 1] * c[0, 2] * OMEGA**2,
            (i1 - i3) * 3 * c[0, 0] * c[0, 2] * OMEGA**2,
            (i2 - i1) * 3 * c[0, 0] * c[0, 1] * OMEGA**2,
        ]
        np.testing.assert_allclose(t, expected, rtol=1e-12, atol=1e-22)


def test_rate_conversions_round_trip_and_rest_in_R() -> None:
    """Truth: ω = ω_rel + Ω·(ℂ₃₁, ℂ₃₂, ℂ₃₃) (docs/physics.md); at rest in R the inertial rate is Ω ĥ."""
    rng = np.random.default_rng(RNG_SEED)
    q = _random_quaternions(rng, 4)
    w_rel = rng.normal(size=(4, 3))
    w = relative_to_inertial_rate(q, w_rel, OMEGA)
    np.testing.assert_allclose(inertial_to_relative_rate(q, w, OMEGA), w_rel, atol=1e-15)
    rest = relative_to_inertial_rate(q, np.zeros((4, 3)), OMEGA)
    np.testing.assert_allclose(np.linalg.norm(rest, axis=1), OMEGA, rtol=1e-14)


def test_one_step_equals_rk4_on_reference_equations() -> None:
    """Truth: textbook RK4 on `attitude_rhs` (eqs. 4–6, eq. 7 with ω_rel; torque_R rotated by pinocchio's ℂ)."""
    rng = np.random.default_rng(RNG_SEED)
    n, dt, omega = 4, 0.01, 0.05
    q0 = _random_quaternions(rng, n)
    w0 = rng.normal(scale=0.5, size=(n, 3))
    inertia = rng.uniform(1.0, 3.0, size=(n, 3))
    torque_body = rng.normal(size=(n, 3))
    prop = AttitudePropagator(inertia, omega, dt)
    prop.reset(q0, w0)
    prop.step(torque_body)

    def f(q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return attitude_rhs(q, w, inertia, omega, torque_body)

    k1 = f(q0, w0)
    k2 = f(q0 + dt / 2 * k1[0], w0 + dt / 2 * k1[1])
    k3 = f(q0 + dt / 2 * k2[0], w0 + dt / 2 * k2[1])
    k4 = f(q0 + dt * k3[0], w0 + dt * k3[1])
    q = q0 + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
    w = w0 + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    q /= np.linalg.norm(q, axis=1)[:, None]
    # stages differ only by O(dt⁵) (ℂ rows carried as states vs recomputed from the stage quaternion)
    np.testing.assert_allclose(prop.quaternion_xyzw, q, atol=1e-11)
    np.testing.assert_allclose(prop.angular_velocity, w, atol=1e-11)
    np.testing.assert_allclose(prop.rotation_R_body, quaternion_to_matrix(prop.quaternion_xyzw), atol=1e-15)

    # torque given in R axes acts as ℂᵀ T_R in body axes (held fixed in R, so over a step the two differ
    # by the body's rotation, |ω|·dt ≈ 1e-6 relative here)
    torque_R = rng.normal(size=(n, 3))
    a = AttitudePropagator(inertia, omega, 1e-6)
    b = AttitudePropagator(inertia, omega, 1e-6)
    a.reset(q0, w0)
    b.reset(q0, w0)
    a.step(torque_R=torque_R)
    b.step(torque_body=np.einsum("nji,nj->ni", quaternion_to_matrix(q0), torque_R))
    np.testing.assert_allclose(a.angular_velocity - w0, b.angular_velocity - w0, rtol=1e-5)


def test_torque_free_conserves_energy_and_inertial_momentum() -> None:
    """Truth: Euler's torque-free rigid body (Ω = 0, R inertial): T = ½ωᵀIω and L = ℂIω constant, 1e-9 rel.

    A tumble near the intermediate axis (Dzhanibekov flip) over 60 s at 5 ms steps.
    """
    inertia = np.array([[1.0e-3, 2.0e-3, 3.0e-3]])
    q0 = _random_quaternions(np.random.default_rng(RNG_SEED), 1)
    w0 = np.array([[0.02, 1.0, 0.03]])
    prop = AttitudePropagator(inertia, 0.0, 0.005)
    prop.reset(q0, w0)
    energy0 = attitude_energy_integral(q0, w0, inertia, 0.0)[0]
    mom0 = quaternion_to_matrix(q0)[0] @ (inertia[0] * w0[0])
    energies, moms, flips = [], [], []
    for _ in range(120):
        _run(prop, 100)
        w = prop.angular_velocity
        energies.append(attitude_energy_integral(prop.quaternion_xyzw, w, inertia, 0.0)[0])
        moms.append(prop.rotation_R_body[0] @ (inertia[0] * w[0]))
        flips.append(w[0, 1])
    assert min(flips) < -0.9  # it really tumbles
    assert np.abs(np.array(energies) / energy0 - 1.0).max() <= 1e-9
    assert np.abs(np.array(moms) - mom0).max() <= 1e-9 * np.linalg.norm(mom0)


def test_gravity_gradient_conserves_jacobi_integral() -> None:
    """Truth: E = ½ω_relᵀIω_rel + (3/2)Ω² r̂ᵀIr̂ − ½Ω² ĥᵀIĥ is an integral of eqs. (4)–(7) (docs/physics.md).

    One orbit, 2 s steps, ω_rel ≈ 5Ω: RK4's truncation is (|ω| dt)⁴ ≈ 1e-9 per unit time scale, so we ask
    |ΔE| ≤ 1e-9 of the kinetic scale and check it shrinks ≥ 10× when dt halves (4th order → 16×), i.e. the
    residual is integrator truncation, not a modelling error. The literal eq. (7) (driven by ω) fails it.
    """
    inertia = box_inertia(1.0, [0.3, 0.2, 0.1])[None, :]
    q0 = _random_quaternions(np.random.default_rng(RNG_SEED), 1)
    w0 = relative_to_inertial_rate(q0, OMEGA * np.array([[3.0, -2.0, 4.0]]), OMEGA)
    scale = 0.5 * np.sum(inertia * (w0 - OMEGA * quaternion_to_matrix(q0)[:, 2, :]) ** 2)

    def drift(dt: float) -> float:
        prop = AttitudePropagator(inertia, OMEGA, dt)
        prop.reset(q0, w0)
        e0 = attitude_energy_integral(q0, w0, inertia, OMEGA)[0]
        worst = 0.0
        n = round(PERIOD / dt)
        for _ in range(20):
            _run(prop, n // 20)
            e = attitude_energy_integral(prop.quaternion_xyzw, prop.angular_velocity, inertia, OMEGA)[0]
            worst = max(worst, abs(e - e0))
        return worst / scale

    coarse, fine = drift(4.0), drift(2.0)
    assert fine <= 1e-9
    assert fine <= coarse / 10.0


def test_small_angle_pitch_libration_frequency() -> None:
    """Truth: linearised pitch libration ω_p = Ω√(3(I_y−I_x)/I_z) (docs/physics.md), within 0.1 %.

    1 mrad pitch (nonlinear shift ~θ²/16 ≈ 1e-7), 5 libration periods at 2 s steps; the period is fitted
    from linearly interpolated zero crossings of the pitch angle 2·atan2(q_z, q_w).
    """
    inertia = box_inertia(1.0, [0.3, 0.2, 0.1])  # I_z > I_y > I_x: Lagrange-stable
    ix, iy, iz = inertia
    expected = OMEGA * math.sqrt(3 * (iy - ix) / iz)
    dt = 2.0
    prop = AttitudePropagator(inertia[None, :], OMEGA, dt)
    q0 = _about_z(1e-3)[None, :]
    prop.reset(q0, relative_to_inertial_rate(q0, np.zeros((1, 3)), OMEGA))
    n = round(5 * 2 * math.pi / expected / dt)
    pitch = np.empty(n)
    for k in range(n):
        prop.step()
        q = prop.quaternion_xyzw[0]
        pitch[k] = 2 * math.atan2(q[2], q[3])
    t = dt * np.arange(1, n + 1)
    idx = np.nonzero(np.sign(pitch[:-1]) != np.sign(pitch[1:]))[0]
    crossings = t[idx] - pitch[idx] * dt / (pitch[idx + 1] - pitch[idx])
    half_period = (crossings[-1] - crossings[0]) / (len(crossings) - 1)
    measured = math.pi / half_period
    assert len(crossings) >= 9
    assert measured == pytest.approx(expected, rel=1e-3)
    assert abs(measured / expected - 1) < 1e-5  # what it actually achieves (docs/ods.md)


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, 180.0])
def test_body_at_rest_in_R_with_largest_inertia_on_normal_stays_at_rest(yaw_deg: float) -> None:
    """Truth: gravity-gradient equilibrium (principal axes on R axes, ω_rel = 0) — stays at rest for an orbit."""
    inertia = box_inertia(1.0, [0.3, 0.2, 0.1])[None, :]  # largest inertia on body z = orbit normal
    q0 = _about_z(math.radians(yaw_deg))[None, :]
    prop = AttitudePropagator(inertia, OMEGA, 5.0)
    prop.reset(q0, relative_to_inertial_rate(q0, np.zeros((1, 3)), OMEGA))
    _run(prop, round(PERIOD / 5.0))
    np.testing.assert_allclose(prop.quaternion_xyzw, q0, atol=1e-12)
    np.testing.assert_allclose(prop.relative_rate_body, 0.0, atol=1e-15)


def test_quarter_orbit_pitch_stays_when_at_rest_in_R() -> None:
    """Truth: docs/physics.md — a pitch-neutral 4U box at 10° pitch, at rest in R, still shows 10° after T/4.

    Eq. (7) read literally (quaternion driven by the inertial ω) shows 100° instead: checked here too.
    """
    inertia = box_inertia(1.0, [0.2, 0.2, 0.1])[None, :]  # plate normal on the orbit normal: I_x = I_y
    q0 = _about_z(math.radians(10.0))[None, :]
    w0 = relative_to_inertial_rate(q0, np.zeros((1, 3)), OMEGA)
    n = 1500
    dt = PERIOD / 4 / n
    prop = AttitudePropagator(inertia, OMEGA, dt)
    prop.reset(q0, w0)
    _run(prop, n)
    q = prop.quaternion_xyzw[0]
    assert math.degrees(2 * math.atan2(q[2], q[3])) == pytest.approx(10.0, abs=1e-9)

    # literal eq. (7): q̇ = ½ q ⊗ ω with ω inertial (a constant Ω about z here)
    lit = q0.copy()
    for _ in range(n):  # ω is constant here: RK4 + renormalisation is accurate to ~(Ω·dt)⁴
        k1 = quaternion_rate(lit, w0)
        k2 = quaternion_rate(lit + dt / 2 * k1, w0)
        k3 = quaternion_rate(lit + dt / 2 * k2, w0)
        k4 = quaternion_rate(lit + dt * k3, w0)
        lit = lit + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        lit /= np.linalg.norm(lit)
    assert math.degrees(2 * math.atan2(lit[0, 2], lit[0, 3])) == pytest.approx(100.0, abs=1e-6)


def test_batch_equals_single_runs_bit_for_bit() -> None:
    """Truth: N independent single-satellite runs (vectorisation must not change a single bit)."""
    rng = np.random.default_rng(RNG_SEED)
    n = 5
    inertia = rng.uniform(1e-3, 3e-3, size=(n, 3))
    q0 = _random_quaternions(rng, n)
    w0 = rng.normal(scale=0.2, size=(n, 3))
    torques = rng.normal(scale=1e-4, size=(50, n, 3))
    batch = AttitudePropagator(inertia, OMEGA, 1e-3)
    batch.reset(q0, w0)
    for t in torques:
        batch.step(torque_R=t)
    for i in range(n):
        single = AttitudePropagator(inertia[i : i + 1], OMEGA, 1e-3)
        single.reset(q0[i : i + 1], w0[i : i + 1])
        for t in torques:
            single.step(torque_R=t[i : i + 1])
        assert np.array_equal(single.quaternion_xyzw[0], batch.quaternion_xyzw[i])
        assert np.array_equal(single.angular_velocity[0], batch.angular_velocity[i])


def test_propagator_rejects_bad_inputs() -> None:
    """Truth: the documented contract — positive inertias, non-zero quaternions, matching shapes."""
    with pytest.raises(ValueError, match="inertia"):
        AttitudePropagator(np.array([[1.0, -1.0, 1.0]]), OMEGA, 0.01)
    prop = AttitudePropagator(np.ones((2, 3)), OMEGA, 0.01)
    with pytest.raises(ValueError, match="need q"):
        prop.reset(np.zeros((1, 4)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="non-zero"):
        prop.reset(np.zeros((2, 4)), np.zeros((2, 3)))
