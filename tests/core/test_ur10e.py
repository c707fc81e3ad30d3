"""UR10e model tests.

Independent truths: a plain-numpy product of UR's classic DH transforms Rz(θ)Tz(d)Tx(a)Rx(α) written here from the
published table; UR's known zero pose (PolyScope shows X −1184.3, Y −290.7, Z 60.9 mm with the tool along −y);
the upright pose derived by hand from the link lengths; central finite differences for the Jacobian.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from services.controller.ur10e import build_ur10e

A = [0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0]
D = [0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655]
ALPHA = [np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0]


def numpy_dh_fk(q: np.ndarray) -> np.ndarray:
    """Independent UR DH forward kinematics (4×4 base_T_flange)."""
    T = np.eye(4)
    for a, d, al, th in zip(A, D, ALPHA, q, strict=True):
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        Rz = np.array([[ct, -st, 0, 0], [st, ct, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        Tz = np.eye(4)
        Tz[2, 3] = d
        Tx = np.eye(4)
        Tx[0, 3] = a
        Rx = np.array([[1, 0, 0, 0], [0, ca, -sa, 0], [0, sa, ca, 0], [0, 0, 0, 1]])
        T = T @ Rz @ Tz @ Tx @ Rx
    return T


@pytest.fixture(scope="module")
def robot():
    return build_ur10e()


def test_fk_matches_numpy_dh_at_many_configurations(robot) -> None:
    """pinocchio FK of the flange == independent numpy DH product (1e-12 m / rad), 20 seeded configs."""
    rng = np.random.default_rng(4)
    configs = [np.zeros(6), np.array([0, -np.pi / 2, 0, -np.pi / 2, 0, 0]), np.array([1, -2, 2.5, -1, 0.5, 3])]
    configs += list(rng.uniform(-np.pi, np.pi, size=(20, 6)))
    for q in configs:
        M = robot.flange_pose(q)
        T = numpy_dh_fk(q)
        np.testing.assert_allclose(M.translation, T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(M.rotation, T[:3, :3], atol=1e-12)


def test_known_zero_and_upright_poses(robot) -> None:
    """UR's zero pose (−1.18425, −0.2907, 0.06085) with the flange z along −y; upright pose z = 1.4848 m."""
    M0 = robot.flange_pose(np.zeros(6))
    np.testing.assert_allclose(M0.translation, [-1.18425, -0.2907, 0.06085], atol=1e-9)
    np.testing.assert_allclose(M0.rotation[:, 2], [0.0, -1.0, 0.0], atol=1e-12)
    Mu = robot.flange_pose(np.array([0, -np.pi / 2, 0, -np.pi / 2, 0, 0]))
    np.testing.assert_allclose(Mu.translation, [0.0, -0.2907, 0.1807 + 0.6127 + 0.57155 + 0.11985], atol=1e-9)


def test_tcp_frame_is_flange_times_tool() -> None:
    """tcp = flange ∘ flange_T_tcp for a calibration SE3 (independent: SE3 product of the two)."""
    tool = pin.SE3(pin.exp3(np.array([0.1, -0.2, 0.3])), np.array([0.01, 0.02, 0.15]))
    robot = build_ur10e(tool)
    q = np.array([0.4, -1.1, 1.3, -1.5, -1.2, 0.7])
    np.testing.assert_allclose(robot.tcp_pose(q).homogeneous, (robot.flange_pose(q) * tool).homogeneous, atol=1e-12)


def test_limits_and_published_masses(robot) -> None:
    """Limits: ±2π (elbow ±π), 120/180 °/s; masses as UR publishes them (sum 29.104 kg)."""
    np.testing.assert_allclose(robot.q_max_rad, [2 * np.pi] * 2 + [np.pi] + [2 * np.pi] * 3)
    np.testing.assert_allclose(np.rad2deg(robot.dq_max_rad_s), [120, 120, 180, 180, 180, 180])
    masses = [robot.model.inertias[j].mass for j in range(1, 7)]
    np.testing.assert_allclose(masses, [7.369, 13.051, 3.989, 2.1, 1.98, 0.615])
    assert np.all(robot.ddq_max_rad_s2 > 0)


def test_tcp_jacobian_matches_finite_differences() -> None:
    """LOCAL_WORLD_ALIGNED TCP Jacobian == central differences of FK (position, and log3 for rotation)."""
    robot = build_ur10e(pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.12])))
    data = robot.model.createData()
    q = np.array([0.3, -1.2, 1.5, -1.8, -1.5, 0.2])
    J = pin.computeFrameJacobian(robot.model, data, q, robot.tcp_frame_id, pin.LOCAL_WORLD_ALIGNED)
    h = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        Mp, Mm = robot.tcp_pose(q + dq), robot.tcp_pose(q - dq)
        np.testing.assert_allclose((Mp.translation - Mm.translation) / (2 * h), J[:3, i], atol=1e-7)
        np.testing.assert_allclose(pin.log3(Mp.rotation @ Mm.rotation.T) / (2 * h), J[3:, i], atol=1e-7)
