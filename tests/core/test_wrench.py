"""Tests for services.core.wrench: adjoint transform, tare, gravity compensation, identification, filter,
chain."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from services.core.wrench import (
    STANDARD_GRAVITY_LAB,
    LowPassFilter,
    OverloadDetector,
    ProcessorConfig,
    Tare,
    WrenchProcessor,
    gravity_wrench_in_sensor,
    identify_payload,
    transform_wrench,
    wrench_sensor_to_com,
)


def test_adjoint_matches_pinocchio_and_hand_formula() -> None:
    """Truth: pinocchio `SE3.act(Force)` and the independent hand formula f_A = R f_B, τ_A = R τ_B + p × f_A;
    and the round trip through actInv is the identity."""
    rng = np.random.default_rng(1)
    for _ in range(20):
        A_T_B = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3))
        f, t = rng.normal(size=3), rng.normal(size=3)
        fa, ta = transform_wrench(A_T_B, f, t)
        F = A_T_B.act(pin.Force(f, t))
        np.testing.assert_allclose(fa, F.linear, atol=1e-12)
        np.testing.assert_allclose(ta, F.angular, atol=1e-12)
        R, p = A_T_B.rotation, A_T_B.translation
        np.testing.assert_allclose(fa, R @ f, atol=1e-12)
        np.testing.assert_allclose(ta, R @ t + np.cross(p, R @ f), atol=1e-12)
        back = A_T_B.actInv(pin.Force(fa, ta))
        np.testing.assert_allclose(back.linear, f, atol=1e-12)
        np.testing.assert_allclose(back.angular, t, atol=1e-12)


def test_sensor_to_com_matches_physics_notes_formula() -> None:
    """Truth: docs/physics.md hand formula f_C = R_CS f_S, τ_C = R_CS τ_S + r × f_C (r = sensor origin in C),
    computed from com_T_sensor without pinocchio's Force algebra."""
    rng = np.random.default_rng(8)
    for _ in range(20):
        sensor_T_com = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3) * 0.1)
        f_s, t_s = rng.normal(size=3), rng.normal(size=3)
        f_c, t_c = wrench_sensor_to_com(sensor_T_com, f_s, t_s)
        R_CS = sensor_T_com.rotation.T
        r = -R_CS @ sensor_T_com.translation
        np.testing.assert_allclose(f_c, R_CS @ f_s, atol=1e-12)
        np.testing.assert_allclose(t_c, R_CS @ t_s + np.cross(r, R_CS @ f_s), atol=1e-12)


def test_adjoint_physical_example() -> None:
    """Truth: hand statics — a 1 N force along sensor z applied at a COM 0.1 m along sensor x gives, about the
    sensor origin, τ = r × f = (0.1, 0, 0) × (0, 0, 1) = (0, −0.1, 0)."""
    sensor_T_com = pin.SE3(np.eye(3), np.array([0.1, 0.0, 0.0]))
    f_s, t_s = transform_wrench(sensor_T_com, np.array([0, 0, 1.0]), np.zeros(3))
    np.testing.assert_allclose(f_s, [0, 0, 1.0])
    np.testing.assert_allclose(t_s, [0, -0.1, 0], atol=1e-15)


def test_tare_needs_100_samples_and_averages() -> None:
    """Truth: the arithmetic mean of the samples; refused below the minimum count."""
    tare = Tare()
    rng = np.random.default_rng(2)
    bias = np.array([0.3, -0.2, 0.1, 0.01, 0.02, -0.03])
    samples = bias + rng.normal(0, 0.01, (150, 6))
    for s in samples[:99]:
        tare.add(s[:3], s[3:])
    with pytest.raises(ValueError, match="100"):
        tare.finish()
    for s in samples[99:]:
        tare.add(s[:3], s[3:])
    f, t = tare.finish()
    np.testing.assert_allclose(np.concatenate([f, t]), samples.mean(axis=0), atol=1e-14)


def _sweep_rotations(n: int = 60) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    rots = [pin.exp3(rng.normal(size=3) * 2.0) for _ in range(n)]
    rots += [pin.exp3(np.array([0, 1.0, 0]) * a) for a in np.linspace(0, 2 * math.pi, 12)]
    return rots


def test_gravity_compensation_leaves_under_one_percent() -> None:
    """Truth: the sensor model f = m Rᵀg, τ = c × f with the mass and COM misidentified by 0.3 % / 0.2 mm
    per axis (a realistic identification error); over a sweep of orientations the residual force stays < 1 %
    of m·g."""
    m_true, c_true = 1.2, np.array([0.01, -0.02, 0.08])
    cfg = ProcessorConfig(
        sensor_T_com=pin.SE3(np.eye(3), c_true),
        payload_mass_kg=m_true * 1.003,
        payload_com_sensor_m=c_true + 0.0002,
    )
    proc = WrenchProcessor(cfg)
    weight = m_true * 9.80665
    worst_f, worst_t = 0.0, 0.0
    for R in _sweep_rotations():
        f, t = gravity_wrench_in_sensor(R, m_true, c_true, STANDARD_GRAVITY_LAB)
        out = proc.process(f, t, 0.0, pin.SE3(R, np.zeros(3)), pin.SE3.Identity())
        assert out.usable
        worst_f = max(worst_f, float(np.linalg.norm(out.force_R)))
        worst_t = max(worst_t, float(np.linalg.norm(out.torque_R)))
    assert worst_f < 0.01 * weight
    assert worst_t < 0.01 * weight * np.linalg.norm(c_true)


def test_identify_payload_recovers_mass_and_com() -> None:
    """Truth: a known mass (1.35 kg), COM and bias used to synthesise readings at 12 poses with noise
    (σ 0.05 N, 0.002 N·m); least squares recovers m within 1 %, the COM within 2 mm, the bias within 0.05
    N."""
    rng = np.random.default_rng(4)
    m, c = 1.35, np.array([0.005, -0.01, 0.07])
    bf, bt = np.array([0.4, -0.3, 1.2]), np.array([0.02, -0.01, 0.005])
    rots = [pin.exp3(rng.normal(size=3) * 1.5) for _ in range(12)]
    readings = []
    for R in rots:
        f, t = gravity_wrench_in_sensor(R, m, c, STANDARD_GRAVITY_LAB)
        readings.append(np.concatenate([f + bf + rng.normal(0, 0.05, 3), t + bt + rng.normal(0, 0.002, 3)]))
    est = identify_payload(rots, readings)
    assert est.mass_kg == pytest.approx(m, rel=0.01)
    np.testing.assert_allclose(est.com_m, c, atol=2e-3)
    np.testing.assert_allclose(est.force_bias, bf, atol=0.05)
    np.testing.assert_allclose(est.torque_bias, bt, atol=0.005)
    assert est.residual < 0.1
    with pytest.raises(ValueError):
        identify_payload(rots[:2], readings[:2])


def test_low_pass_delay_and_step_response() -> None:
    """Truth: first-order filter — step response 1 − exp(−2πf_c t) exactly at the samples; a ramp lags by
    1/(2πf_c) (16 ms at 10 Hz); off passes through."""
    lp = LowPassFilter(10.0)
    assert lp.delay_s == pytest.approx(1 / (2 * math.pi * 10.0))
    assert lp.delay_s == pytest.approx(0.0159, abs=1e-4)
    lp.update(np.zeros(6), 0.0)
    dt = 1e-3
    for k in range(1, 51):
        y = lp.update(np.ones(6), k * dt)
    assert y[0] == pytest.approx(1 - math.exp(-2 * math.pi * 10 * 0.05), rel=1e-9)
    ramp = LowPassFilter(10.0)
    for k in range(2001):
        y = ramp.update(np.full(6, k * dt), k * dt)
    assert (2000 * dt - y[0]) == pytest.approx(ramp.delay_s, rel=0.05)
    off = LowPassFilter(None)
    assert off.delay_s == 0.0
    np.testing.assert_array_equal(off.update(np.arange(6.0), 0.0), np.arange(6.0))


def test_overload_and_saturation_latch_until_cleared() -> None:
    """Truth: the flags' definition — set when a limit is exceeded or saturation reported, kept until
    clear()."""
    det = OverloadDetector(force_limit_n=100.0, torque_limit_nm=5.0)
    assert det.update(np.array([50.0, 0, 0]), np.zeros(3)) == (False, False)
    assert det.update(np.array([150.0, 0, 0]), np.zeros(3)) == (True, False)
    assert det.update(np.zeros(3), np.zeros(3)) == (True, False)
    assert det.update(np.zeros(3), np.zeros(3), saturated=True) == (True, True)
    det.clear()
    assert det.update(np.zeros(3), np.zeros(3)) == (False, False)


def test_processor_chain_gives_contact_wrench_at_com_in_R() -> None:
    """Truth: a synthetic reading built by hand from a known contact wrench at the COM in R axes (forward
    model: rotate R→sensor axes, move to the sensor origin, add weight and bias); the chain inverts it
    exactly."""
    rng = np.random.default_rng(5)
    sensor_T_com = pin.SE3(pin.exp3(np.array([0.0, 0.0, 0.3])), np.array([0.0, 0.01, 0.09]))
    cfg = ProcessorConfig(sensor_T_com=sensor_T_com, payload_mass_kg=0.9)
    bias_f, bias_t = np.array([0.5, -0.1, 0.2]), np.array([0.01, 0.0, -0.02])
    proc = WrenchProcessor(cfg, force_bias=bias_f, torque_bias=bias_t)
    lab_T_R = pin.SE3(pin.exp3(np.array([0.0, 0.0, math.pi / 2])), np.array([1.0, 0.0, 1.0]))
    for _ in range(10):
        lab_T_sensor = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3))
        f_R, t_R = rng.normal(size=3), rng.normal(size=3) * 0.1
        # forward, by hand
        R_lab_com = (lab_T_sensor * sensor_T_com).rotation
        R_R_com = lab_T_R.rotation.T @ R_lab_com
        f_com, t_com = R_R_com.T @ f_R, R_R_com.T @ t_R
        Rsc, r = sensor_T_com.rotation, sensor_T_com.translation
        f_s = Rsc @ f_com
        t_s = Rsc @ t_com + np.cross(r, f_s)
        g_s = lab_T_sensor.rotation.T @ STANDARD_GRAVITY_LAB
        f_s = f_s + 0.9 * g_s + bias_f
        t_s = t_s + np.cross(r, 0.9 * g_s) + bias_t
        out = proc.process(f_s, t_s, 0.0, lab_T_sensor, lab_T_R)
        np.testing.assert_allclose(out.force_R, f_R, atol=1e-12)
        np.testing.assert_allclose(out.torque_R, t_R, atol=1e-12)
        assert out.usable and out.delay_s == 0.0


def test_processor_tare_and_faults() -> None:
    """Truth: after a tare at rest the contact wrench is zero (tare removes the offset but not the modelled
    weight, so compensation still works at a new orientation); NaN input or a backend fault marks the output
    faulty."""
    m, c = 1.0, np.array([0.0, 0.0, 0.05])
    cfg = ProcessorConfig(sensor_T_com=pin.SE3(np.eye(3), c), payload_mass_kg=m, tare_samples=100)
    proc = WrenchProcessor(cfg)
    offset = np.array([0.7, -0.4, 2.0, 0.03, 0.01, -0.02])
    R0 = pin.exp3(np.array([0.3, 0.0, 0.0]))
    f0, t0 = gravity_wrench_in_sensor(R0, m, c, STANDARD_GRAVITY_LAB)
    proc.start_tare()
    for k in range(100):
        proc.process(f0 + offset[:3], t0 + offset[3:], k * 2e-3, pin.SE3(R0, np.zeros(3)), pin.SE3.Identity())
    assert not proc.taring
    np.testing.assert_allclose(proc.force_bias, offset[:3], atol=1e-12)
    R1 = pin.exp3(np.array([0.0, 1.2, 0.4]))
    f1, t1 = gravity_wrench_in_sensor(R1, m, c, STANDARD_GRAVITY_LAB)
    out = proc.process(f1 + offset[:3], t1 + offset[3:], 1.0, pin.SE3(R1, np.zeros(3)), pin.SE3.Identity())
    np.testing.assert_allclose(out.force_R, 0.0, atol=1e-12)
    bad = proc.process(np.array([np.nan, 0, 0]), np.zeros(3), 1.1, pin.SE3.Identity(), pin.SE3.Identity())
    assert bad.faulty and not bad.usable
    np.testing.assert_array_equal(bad.force_R, 0.0)
    flagged = proc.process(f1, t1, 1.2, pin.SE3(R1, np.zeros(3)), pin.SE3.Identity(), faulty=True)
    assert flagged.faulty
    sat = proc.process(f1, t1, 1.3, pin.SE3(R1, np.zeros(3)), pin.SE3.Identity(), saturated=True)
    assert sat.saturated and not sat.usable
    proc.clear_faults()
    ok = proc.process(f1, t1, 1.4, pin.SE3(R1, np.zeros(3)), pin.SE3.Identity())
    assert ok.usable
