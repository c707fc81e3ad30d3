"""ODS engine: pushes against closed form and solve_ivp, batching, reset, determinism, frames of the state."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest
from scipy.integrate import solve_ivp

from services.core.attitude import box_inertia
from services.core.cw import cw_input_matrix, cw_rhs, cw_stm
from services.core.orbit import mean_motion
from services.ods.engine import OdsEngine, SatelliteSpec
from services.ods.wrench_input import Push, PushSchedule

OMEGA = mean_motion(800e3)
STEP_S = 1e-3
RNG_SEED = 11


def _spec(
    sat_id: str = "sat1",
    mass_kg: float = 1.0,
    position: tuple[float, float, float] = (0.0, 0.0, 0.0),
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
    q: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
    rate: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> SatelliteSpec:
    return SatelliteSpec(
        id=sat_id,
        mass_kg=mass_kg,
        inertia_kgm2=box_inertia(mass_kg, [0.2, 0.2, 0.1]),
        position_m=np.array(position),
        velocity_mps=np.array(velocity),
        orientation_xyzw=np.array(q),
        angular_velocity_radps=np.array(rate),
    )


def _run_pushes(engine: OdsEngine, schedule: PushSchedule, n_steps: int) -> None:
    for k in range(n_steps):
        f, t = schedule.mean_wrench(k * STEP_S, (k + 1) * STEP_S)
        engine.step(f, t)


def test_push_free_floating_delta_v() -> None:
    """Truth: impulse–momentum, Δv = F·Δt/m = 0.5 N · 0.5 s / 1 kg = 0.25 m/s (Ω = 0: no CW effects)."""
    engine = OdsEngine([_spec()], omega=0.0, step_s=STEP_S)
    schedule = PushSchedule([[Push(2.0, 0.5, np.array([0.0, 0.5, 0.0]), np.zeros(3))]])
    _run_pushes(engine, schedule, 3000)
    snap = engine.snapshot()
    assert snap.time_s == pytest.approx(3.0, abs=1e-12)
    np.testing.assert_allclose(snap.velocity[0], [0.0, 0.25, 0.0], rtol=0, atol=1e-9)
    # position: ½·a·Δt² during the push, then coasting 0.5 s at 0.25 m/s
    assert snap.position[0, 1] == pytest.approx(0.5 * 0.5 * 0.5**2 + 0.25 * 0.5, abs=1e-9)


def _closed_form_push(s0: np.ndarray, accel: np.ndarray, t_on: float, t_off: float, t_end: float) -> np.ndarray:
    s = cw_stm(OMEGA, t_on) @ s0
    s = cw_stm(OMEGA, t_off - t_on) @ s + cw_input_matrix(OMEGA, t_off - t_on) @ accel
    return cw_stm(OMEGA, t_end - t_off) @ s


def test_misaligned_push_with_cw_vs_closed_form_and_solve_ivp() -> None:
    """Truth: closed-form CW (Φ, Γ) and scipy solve_ivp (rtol 1e-12) on eqs. (1)–(3), push inside 1 ms steps.

    The push schedule averages the force over each step, so the impulse is exact; the position differs by
    at most |a|·dt²/8 per misaligned edge (6.3e-8 m here), below the 1e-7 m acceptance.
    """
    t_on, dur, t_end = 0.20037, 0.49971, 2.0
    force = np.array([0.1, 0.5, -0.2])
    s0 = np.array([0.3, -0.1, 0.05, 0.0, 0.01, 0.0])
    engine = OdsEngine([_spec(position=tuple(s0[:3]), velocity=tuple(s0[3:]))], OMEGA, STEP_S)
    schedule = PushSchedule([[Push(t_on, dur, force, np.zeros(3))]])
    _run_pushes(engine, schedule, round(t_end / STEP_S))
    snap = engine.snapshot()
    got = np.r_[snap.position[0], snap.velocity[0]]

    closed = _closed_form_push(s0, force, t_on, t_on + dur, t_end)
    s = s0
    for t0, t1, a in ((0.0, t_on, 0 * force), (t_on, t_on + dur, force), (t_on + dur, t_end, 0 * force)):
        s = solve_ivp(lambda _t, y, a=a: cw_rhs(y, a, OMEGA), (t0, t1), s, method="DOP853",
                      rtol=1e-12, atol=1e-15).y[:, -1]
    bound = np.linalg.norm(force) * STEP_S**2 / 8 * 2
    assert np.abs(got[:3] - closed[:3]).max() <= min(bound, 1e-7)
    assert np.abs(got[:3] - s[:3]).max() <= 1e-7
    assert np.abs(got[3:] - closed[3:]).max() <= 1e-9
    # the impulse part: Δv along the push ≈ F·Δt/m, up to the CW coupling (~2Ω·Δẋ·t ≈ 2e-4 m/s in 2 s)
    assert got[4] - s0[4] == pytest.approx(0.25, abs=1e-3)


def test_force_free_engine_matches_stm() -> None:
    """Truth: closed-form STM; 1 ms steps for 20 s, and 1 s steps for 6052 s (~one orbit), ≤ 1e-9 m.

    Both are the exact Φ(dt) repeated, so their difference to Φ(t) is round-off only; the 6e6-step 1 ms
    orbit is left to docs/ods.md (too slow for a unit test).
    """
    s0 = np.array([1.0, 0.5, -0.3, 0.001, -0.002, 0.0005])
    spec = _spec(position=tuple(s0[:3]), velocity=tuple(s0[3:]))
    for step_s, n in ((STEP_S, 20_000), (1.0, 6052)):
        engine = OdsEngine([spec], OMEGA, step_s)
        zero = np.zeros((1, 3))
        for _ in range(n):
            engine.step(zero, zero)
        snap = engine.snapshot()
        truth = cw_stm(OMEGA, n * step_s) @ s0
        assert np.abs(snap.position[0] - truth[:3]).max() <= 1e-9
        assert np.abs(snap.velocity[0] - truth[3:]).max() <= 1e-12


def _three_specs() -> list[SatelliteSpec]:
    rng = np.random.default_rng(RNG_SEED)
    specs = []
    for i in range(3):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        specs.append(
            SatelliteSpec(
                id=f"sat{i}",
                mass_kg=float(rng.uniform(0.5, 2.0)),
                inertia_kgm2=rng.uniform(1e-3, 5e-3, size=3),
                position_m=rng.normal(size=3),
                velocity_mps=rng.normal(scale=0.01, size=3),
                orientation_xyzw=q,
                angular_velocity_radps=rng.normal(scale=0.1, size=3),
            )
        )
    return specs


def test_batch_equals_single_engines_bit_for_bit() -> None:
    """Truth: N independent single-satellite engines fed the same wrenches (must match to the last bit)."""
    specs = _three_specs()
    rng = np.random.default_rng(RNG_SEED)
    forces = rng.normal(scale=0.3, size=(400, 3, 3))
    torques = rng.normal(scale=1e-3, size=(400, 3, 3))
    batch = OdsEngine(specs, OMEGA, STEP_S)
    for f, t in zip(forces, torques, strict=True):
        batch.step(f, t)
    b = batch.snapshot()
    for i, spec in enumerate(specs):
        single = OdsEngine([spec], OMEGA, STEP_S)
        for f, t in zip(forces, torques, strict=True):
            single.step(f[i : i + 1], t[i : i + 1])
        s = single.snapshot()
        for field in ("position", "velocity", "orientation_xyzw", "angular_velocity_body"):
            assert np.array_equal(getattr(s, field)[0], getattr(b, field)[i]), field


def test_reset_restores_initial_state_and_runs_are_deterministic() -> None:
    """Truth: the initial snapshot (exact equality) and a second identical run (bit-for-bit)."""
    specs = _three_specs()
    rng = np.random.default_rng(RNG_SEED)
    forces = rng.normal(scale=0.3, size=(200, 3, 3))
    torques = rng.normal(scale=1e-3, size=(200, 3, 3))
    engine = OdsEngine(specs, OMEGA, STEP_S)
    initial = engine.snapshot()

    def run() -> list[np.ndarray]:
        for f, t in zip(forces, torques, strict=True):
            engine.step(f, t)
        s = engine.snapshot()
        return [s.position, s.velocity, s.orientation_xyzw, s.angular_velocity_R]

    first = run()
    assert engine.time_s == pytest.approx(0.2, abs=1e-15)
    engine.reset()
    again = engine.snapshot()
    assert again.time_s == 0.0
    for field in ("position", "velocity", "orientation_xyzw", "angular_velocity_R", "angular_velocity_body"):
        assert np.array_equal(getattr(again, field), getattr(initial, field)), field
    second = run()
    for a, b in zip(first, second, strict=True):
        assert np.array_equal(a, b)


def test_initial_state_frames_and_rest_in_R() -> None:
    """Truth: spec semantics — body rate relative to R in body axes; R-axes rate = ℂ·ω_body (pinocchio ℂ)."""
    q = np.array([0.1, -0.2, 0.3, 0.9])
    q /= np.linalg.norm(q)
    rate = np.array([0.01, -0.02, 0.03])
    engine = OdsEngine([_spec(q=tuple(q), rate=tuple(rate)), _spec("rest", q=tuple(q))], OMEGA, STEP_S)
    snap = engine.snapshot()
    np.testing.assert_allclose(snap.angular_velocity_body[0], rate, atol=1e-17)
    np.testing.assert_allclose(snap.angular_velocity_R[0], pin.Quaternion(q).matrix() @ rate, atol=1e-17)
    assert not snap.position.flags.writeable
    # the second one, "at rest in the lab" (zeros), has inertial rate Ω ĥ and keeps its attitude
    np.testing.assert_allclose(engine.angular_velocity_inertial_body[1], OMEGA * pin.Quaternion(q).matrix()[2],
                               atol=1e-18)
    zero = np.zeros((2, 3))
    for _ in range(1000):
        engine.step(zero, zero)
    later = engine.snapshot()
    # it moves only by the gravity gradient, ½·(3Ω²ΔI/I)·t² ≈ 1e-6 rad in 1 s (not tilted onto R's axes);
    # eq. (7) driven by the inertial ω would have turned it by Ω·t ≈ 1e-3 rad
    np.testing.assert_allclose(later.orientation_xyzw[1], q, atol=3e-6)
    np.testing.assert_allclose(later.angular_velocity_body[1], 0.0, atol=3e-6)


def test_torque_in_R_is_rotated_into_body_axes() -> None:
    """Truth: Euler's equation from rest, ω̇ = I⁻¹ ℂᵀ T_R (Ω = 0, one short step), ℂ from pinocchio."""
    angle = math.radians(90.0)
    q = np.array([0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)])  # body x along R y
    engine = OdsEngine([_spec(q=tuple(q))], 0.0, 1e-6)
    torque_R = np.array([[0.0, 1e-3, 0.0]])
    engine.step(np.zeros((1, 3)), torque_R)
    inertia = box_inertia(1.0, [0.2, 0.2, 0.1])
    expected = pin.Quaternion(q).matrix().T @ torque_R[0] / inertia * 1e-6
    np.testing.assert_allclose(engine.snapshot().angular_velocity_body[0], expected, rtol=1e-12, atol=1e-20)
    assert expected[0] > 0.0  # about body x


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"mass_kg": -1.0}, "mass_kg"),
        ({"orientation_xyzw": np.array([0.0, 0.0, 0.0, 2.0])}, "unit quaternion"),
        ({"inertia_kgm2": np.array([1.0, 0.0, 1.0])}, "inertia"),
        ({"position_m": np.array([0.0, np.nan, 0.0])}, "position_m"),
    ],
)
def test_bad_specs_are_rejected(changes: dict, match: str) -> None:
    """Truth: the SatelliteSpec contract (positive mass and inertias, unit quaternion, finite vectors)."""
    spec = _spec()
    bad = SatelliteSpec(**{**spec.__dict__, **changes})
    with pytest.raises(ValueError, match=match):
        OdsEngine([bad], OMEGA, STEP_S)


def test_duplicate_ids_rejected() -> None:
    """Truth: ids name the satellites' keys, so they must be unique."""
    with pytest.raises(ValueError, match="unique"):
        OdsEngine([_spec(), _spec()], OMEGA, STEP_S)


def test_rows_are_the_snapshot_and_the_rate_in_R_is_C_times_the_relative_rate() -> None:
    """`rows()` (what the ODS publishes) carries the snapshot's numbers exactly, and the body rate in R axes is
    ℂ·ω_rel (numpy's matmul, to rounding) for tumbling, pushed satellites."""
    qa = np.array([0.1, 0.2, 0.3, 0.9]) / np.linalg.norm([0.1, 0.2, 0.3, 0.9])
    specs = [_spec("a", position=(1.0, 0.0, 0.0), q=tuple(qa.tolist()), rate=(0.01, -0.02, 0.03)),
             _spec("b", mass_kg=3.0, velocity=(0.0, 0.01, 0.0), q=(0.5, -0.5, 0.5, 0.5), rate=(0.2, 0.0, -0.1))]
    engine = OdsEngine(specs, mean_motion(400e3), STEP_S)
    rng = np.random.default_rng(2)
    for _ in range(200):
        engine.step(rng.normal(size=(2, 3)), rng.normal(size=(2, 3)) * 0.01)
    snap, rows = engine.snapshot(), engine.rows()
    for i, (p, v, q, w) in enumerate(rows):
        assert p == snap.position[i].tolist() and v == snap.velocity[i].tolist()
        assert q == snap.orientation_xyzw[i].tolist() and w == snap.angular_velocity_R[i].tolist()
    C = engine._attitude.rotation_R_body  # body → R
    expected = np.einsum("nij,nj->ni", C, snap.angular_velocity_body)
    np.testing.assert_allclose(snap.angular_velocity_R, expected, rtol=0, atol=1e-15)
    assert np.abs(snap.angular_velocity_R).max() > 0.01  # the satellites do tumble
