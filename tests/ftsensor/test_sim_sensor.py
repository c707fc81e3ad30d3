"""Tests for services.ftsensor.sim_backend.SimSensor."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from services.core.contact import ContactParams
from services.core.wrench import ProcessorConfig, WrenchProcessor
from services.ftsensor.sim_backend import OtherBody, Push, SimSensor, SimSensorParams

G = 9.80665
ZERO_TWIST = (np.zeros(3), np.zeros(3))
# sensor pointing down (tool z along lab −z), as on a flange looking at the floor
SENSOR_DOWN = pin.SE3(pin.exp3(np.array([math.pi, 0.0, 0.0])), np.array([0.5, 0.0, 1.0]))
SENSOR_T_COM = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.1]))


def test_weight_and_bias_at_rest() -> None:
    """Truth: statics — a 1 kg mockup 0.1 m below a downward-pointing sensor pulls along sensor +z (lab −z)
    with m·g and no moment (COM on the sensor axis); a tilted sensor sees τ = c × m Rᵀg; plus the constant
    bias."""
    bias_f, bias_t = np.array([0.1, 0.2, 0.3]), np.array([0.01, 0.02, 0.03])
    sim = SimSensor(SimSensorParams(mass_kg=1.0, force_bias_n=bias_f, torque_bias_nm=bias_t), rng_seed=0)
    f, t = sim.read(0.0, SENSOR_DOWN, SENSOR_T_COM, ZERO_TWIST, None, pin.SE3.Identity())
    np.testing.assert_allclose(f, [0.1, 0.2, 0.3 + G], atol=1e-12)
    np.testing.assert_allclose(t, bias_t, atol=1e-12)
    tilted = pin.SE3(pin.exp3(np.array([math.pi / 2, 0.0, 0.0])), np.zeros(3))  # sensor z along lab −y
    sim0 = SimSensor(SimSensorParams(mass_kg=1.0), rng_seed=0)
    f, t = sim0.read(0.0, tilted, SENSOR_T_COM, ZERO_TWIST, None, pin.SE3.Identity())
    g_s = tilted.rotation.T @ np.array([0, 0, -G])
    np.testing.assert_allclose(f, g_s, atol=1e-12)
    np.testing.assert_allclose(t, np.cross([0, 0, 0.1], g_s), atol=1e-12)
    assert abs(t[0]) == pytest.approx(0.1 * G)


def test_scripted_push_in_R_round_trips_through_processor() -> None:
    """Truth: a scripted push (given at the COM in R axes) read by the sensor and processed by WrenchProcessor
    (independently tested against pinocchio and hand formulas) comes back as the same wrench in R, only while
    the push is active."""
    lab_T_R = pin.SE3(pin.exp3(np.array([0.0, 0.0, 0.7])), np.array([1.0, 2.0, 0.5]))
    push = Push(t_s=1.0, duration_s=0.5, force_n=(1.5, -0.5, 0.2), torque_nm=(0.02, 0.0, -0.01), frame="R")
    sim = SimSensor(SimSensorParams(mass_kg=1.0, pushes=(push,)), rng_seed=0)
    sensor_T_com = pin.SE3(pin.exp3(np.array([0.0, 0.0, 0.4])), np.array([0.01, 0.0, 0.1]))
    proc = WrenchProcessor(ProcessorConfig(sensor_T_com=sensor_T_com, payload_mass_kg=1.0))
    for now, active in ((0.5, False), (1.0, True), (1.49, True), (1.5, False)):
        f, t = sim.read(now, SENSOR_DOWN, sensor_T_com, ZERO_TWIST, None, lab_T_R)
        out = proc.process(f, t, now, SENSOR_DOWN, lab_T_R)
        expect_f = push.force_n if active else np.zeros(3)
        expect_t = push.torque_nm if active else np.zeros(3)
        np.testing.assert_allclose(out.force_R, expect_f, atol=1e-12)
        np.testing.assert_allclose(out.torque_R, expect_t, atol=1e-12)


def test_operator_push_in_lab_axes() -> None:
    """Truth: hand statics — a 2 N operator push along lab +x at a COM 0.1 m below a downward sensor reads, in
    sensor axes (x same, y, z flipped), f = (2, 0, 0) and τ = (0, 0, 0.1) × (2, 0, 0) = (0, 0.2, 0)."""
    sim = SimSensor(SimSensorParams(mass_kg=0.0), rng_seed=0)
    sim.operator_push(np.array([3.0, 0.0, 0.0]), 2.0, start_s=0.0, duration_s=1.0)
    f, t = sim.read(0.5, SENSOR_DOWN, SENSOR_T_COM, ZERO_TWIST, None, pin.SE3.Identity())
    np.testing.assert_allclose(f, [2.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(t, [0.0, 0.2, 0.0], atol=1e-12)
    with pytest.raises(ValueError):
        sim.operator_push(np.zeros(3), 1.0, 0.0, 1.0)


def test_noise_is_seeded_and_has_requested_std() -> None:
    """Truth: numpy Generator semantics — the same seed gives bit-identical readings, another seed differs;
    the sample standard deviation over 4000 readings is within 5 % of the requested σ."""
    params = SimSensorParams(mass_kg=0.0, force_noise_std_n=0.05, torque_noise_std_nm=0.002)

    def run(seed: int) -> np.ndarray:
        sim = SimSensor(params, rng_seed=seed)
        lab_T_R = pin.SE3.Identity()
        return np.array(
            [
                np.concatenate(sim.read(k * 2e-3, SENSOR_DOWN, SENSOR_T_COM, ZERO_TWIST, None, lab_T_R))
                for k in range(4000)
            ]
        )

    a, b, c = run(1), run(1), run(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a[:, :3].std() == pytest.approx(0.05, rel=0.05)
    assert a[:, 3:].std() == pytest.approx(0.002, rel=0.05)


def test_two_sensors_see_equal_and_opposite_contact() -> None:
    """Truth: Newton's third law and the contact direction — two sensors, each modelling the same pair from
    its own side, see equal and opposite external forces; the mockup on the left is pushed towards −x. The
    processed wrench of each sensor equals its true external force (lab = R here)."""
    size = np.array([0.2, 0.2, 0.1])
    params = SimSensorParams(box_size_m=size, mass_kg=1.0, contact=ContactParams())
    left, right = SimSensor(params, 0), SimSensor(params, 0)
    sensor_T_com = pin.SE3(np.eye(3), np.array([0.0, 0.0, -0.1]))  # sensor above the mockup, pointing up
    lab_T_sensor_l = pin.SE3(np.eye(3), np.array([0.0, 0.0, 1.1]))
    lab_T_sensor_r = pin.SE3(np.eye(3), np.array([0.195, 0.0, 1.1]))  # 5 mm overlap along x
    com_l, com_r = lab_T_sensor_l * sensor_T_com, lab_T_sensor_r * sensor_T_com
    tw_l = (np.array([0.05, 0.0, 0.0]), np.zeros(3))
    tw_r = (np.array([-0.05, 0.0, 0.0]), np.zeros(3))
    proc = WrenchProcessor(ProcessorConfig(sensor_T_com=sensor_T_com, payload_mass_kg=1.0))
    for k in range(3):
        now = k * 2e-3
        rl = left.read_detailed(now, lab_T_sensor_l, sensor_T_com, tw_l, OtherBody(com_r, *tw_r, size),
                                pin.SE3.Identity())
        rr = right.read_detailed(now, lab_T_sensor_r, sensor_T_com, tw_r, OtherBody(com_l, *tw_l, size),
                                 pin.SE3.Identity())
        np.testing.assert_allclose(rl.external_force_lab, -rr.external_force_lab, atol=1e-12)
        assert rl.external_force_lab[0] < -1.0  # ~ k·δ·(1 + χ δ̇) = 1e3·5e-3·(...) > 5 N
        out = proc.process(rl.force, rl.torque, now, lab_T_sensor_l, pin.SE3.Identity())
        np.testing.assert_allclose(out.force_R, rl.external_force_lab, atol=1e-12)
        np.testing.assert_allclose(out.torque_R, rl.external_torque_lab, atol=1e-12)
    assert rl.contact is not None and rl.contact.substeps == 2


def test_no_contact_when_apart() -> None:
    """Truth: separating-axis test — boxes 1 cm apart exert nothing; the reading is the weight alone."""
    size = np.array([0.2, 0.2, 0.1])
    sim = SimSensor(SimSensorParams(box_size_m=size, mass_kg=1.0), 0)
    other = OtherBody(pin.SE3(np.eye(3), np.array([0.21, 0.0, 1.0])), np.zeros(3), np.zeros(3), size)
    lab_T_sensor = pin.SE3(np.eye(3), np.array([0, 0, 1.1]))
    sensor_T_com = pin.SE3(np.eye(3), np.array([0, 0, -0.1]))
    r = sim.read_detailed(0.0, lab_T_sensor, sensor_T_com, ZERO_TWIST, other, pin.SE3.Identity())
    np.testing.assert_array_equal(r.external_force_lab, 0.0)
    np.testing.assert_allclose(r.force, [0, 0, -G], atol=1e-12)
