"""The compiled VFDM kernel (services.core.vfdm_kernel) against pinocchio's own algorithms.

Truths: `framesForwardKinematics` (TCP pose), `computeFrameJacobian` LOCAL_WORLD_ALIGNED, `aba` with zero
velocity on the virtual model (q̈ = H⁻¹τ, Eq. 10), `log3`, and the whole paper-variant iteration run through
pinocchio's bindings (`VfdmParams(compiled=False)`). Tolerances: FK/Jacobian are a few products of unit-norm
rotations (1e-12 m); H⁻¹τ is relative to |q̈| (rounding times the conditioning of the virtual model's H, which
grows without bound towards singularities: 1e-8 relative covers the wrist singularity tested); whole iterations
see the tolerance in the test.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from services.controller.ur10e import build_ur10e
from services.core import vfdm_kernel
from services.core.ik import IKGains
from services.core.vfdm import VfdmParams, VfdmSolver, VirtualModel
from services.core.vfdm_kernel import CompiledChain, SerialChain

TOOL = pin.SE3(np.eye(3), np.array([0.0, 0.02, 0.1]))
Q_REG = np.array([0.3, -1.2, 1.5, -1.8, -1.5, 0.2])


@pytest.fixture(scope="module")
def robot():  # type: ignore[no-untyped-def]
    return build_ur10e(TOOL)


@pytest.fixture(scope="module")
def chain(robot):  # type: ignore[no-untyped-def]
    vm = VirtualModel(robot.model, robot.tcp_frame_id)
    ch = SerialChain.from_model(vm.model, robot.tcp_frame_id)
    assert ch is not None and ch.nq == 6
    return vm, CompiledChain(ch)


def test_forward_kinematics_and_jacobian_equal_pinocchio(robot, chain) -> None:  # type: ignore[no-untyped-def]
    """TCP pose and LOCAL_WORLD_ALIGNED Jacobian at 200 random configurations over the whole joint range."""
    vm, ch = chain
    rng = np.random.default_rng(1)
    for q in rng.uniform(-2 * np.pi, 2 * np.pi, (200, 6)):
        R, p, J = ch.fk_jacobian(q)
        pin.framesForwardKinematics(vm.model, vm.data, q)
        M = vm.data.oMf[robot.tcp_frame_id]
        Jp = pin.computeFrameJacobian(vm.model, vm.data, q, robot.tcp_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose(R, M.rotation, atol=1e-12)
        np.testing.assert_allclose(p, M.translation, atol=1e-12)
        np.testing.assert_allclose(J, Jp, atol=1e-12)


def test_joint_acceleration_equals_aba(chain) -> None:  # type: ignore[no-untyped-def]
    """q̈ = H⁻¹τ (Eq. 10) equals pin.aba(q, 0, τ) on the virtual model, also at the wrist singularity."""
    vm, ch = chain
    rng = np.random.default_rng(2)
    qs = [*rng.uniform(-np.pi, np.pi, (100, 6)), np.array([0.0, -1.3, 1.6, -1.9, 0.0, 0.0])]
    for q in qs:
        tau = rng.normal(size=6)
        ref = pin.aba(vm.model, vm.data, q, np.zeros(6), tau)
        np.testing.assert_allclose(ch.joint_acceleration(q, tau), ref, rtol=0, atol=1e-8 * np.abs(ref).max())


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-6, 1e-3, 0.5, 2.0, 3.0, np.pi - 1e-2, np.pi - 1e-5, np.pi])
def test_log3_equals_pinocchio(angle: float) -> None:
    """Axis·angle of exp3(axis·angle) = pin.log3 (and the input) from 0 to π, both sides of the branch at π − 1e-2."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = pin.exp3(axis * angle)
        out = np.zeros(3)
        vfdm_kernel.log3(R, out)
        ref = pin.log3(R)
        if angle < np.pi - 1e-6:
            np.testing.assert_allclose(out, ref, atol=1e-9)
        else:  # at π, ±axis·π are the same rotation
            assert min(np.abs(out - ref).max(), np.abs(out + ref).max()) < 1e-6
        assert abs(np.linalg.norm(out) - angle) < 1e-6


def test_compiled_iteration_equals_the_pinocchio_path(robot) -> None:  # type: ignore[no-untyped-def]
    """Ten paper-variant iterations, compiled vs pinocchio's bindings: the same joints, first errors, first-step
    kinematics and full solve() results, for 200 targets up to 0.3 m / 0.5 rad away (error clamps active)."""
    compiled = VfdmSolver(robot.model, robot.tcp_frame_id, robot.limits)
    python = VfdmSolver(robot.model, robot.tcp_frame_id, robot.limits, params=VfdmParams(compiled=False))
    assert compiled.kernel is not None and python.kernel is None
    data = robot.model.createData()
    rng = np.random.default_rng(4)
    for _ in range(200):
        q = Q_REG + rng.normal(size=6) * 0.3
        pin.framesForwardKinematics(robot.model, data, q)
        scale = rng.choice([0.01, 0.3, 3.0])
        target = data.oMf[robot.tcp_frame_id] * pin.exp6(pin.Motion(rng.normal(size=6) * scale * 0.1))
        # Near targets (tracking: ≤ 3 cm) agree to rounding; a far one walks the virtual model across the
        # workspace in 10 steps, where near-singular intermediate poses amplify rounding (1e-6 rad ≈ 1 µm).
        tol = 1e-11 if scale < 1.0 else 1e-6
        np.testing.assert_allclose(compiled.iterate(q, target, 10), python.iterate(q, target, 10), atol=tol)
        np.testing.assert_allclose(compiled._first_error, python._first_error, atol=1e-12)
        kc, kp = compiled.kinematics_at(q), python.kinematics_at(q)
        assert kc is not None and kp is not None
        np.testing.assert_allclose(kc[0][0], kp[0][0], atol=1e-12)
        np.testing.assert_allclose(kc[1], kp[1], atol=1e-12)
    compiled.reset(Q_REG)
    python.reset(Q_REG)
    q = Q_REG.copy()
    for _ in range(50):  # closed loop through the limiter: the set-points stay together
        pin.framesForwardKinematics(robot.model, data, q)
        target = data.oMf[robot.tcp_frame_id] * pin.exp6(pin.Motion(np.array([0.002, 0, 0.001, 0, 0.002, 0])))
        a, b = compiled.solve(q, target, 0.002), python.solve(q, target, 0.002)
        np.testing.assert_allclose(a.q_cmd, b.q_cmd, atol=1e-9)
        assert a.limited == b.limited
        q = a.q_cmd


def test_one_compiled_signature_whatever_the_gain_types(robot) -> None:  # type: ignore[no-untyped-def]
    """Integer gains (as a TOML file may give them) do not compile a second specialisation mid-loop."""
    solver = VfdmSolver(robot.model, robot.tcp_frame_id, robot.limits,
                        gains=IKGains(p_translation=10, p_rotation=1, iterations=10))
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, Q_REG)
    solver.solve(Q_REG, data.oMf[robot.tcp_frame_id], 0.002)
    assert len(vfdm_kernel.paper_iterate.signatures) == 1
    assert len(vfdm_kernel.joint_acceleration.signatures) == 1


def test_unsupported_models_use_the_pinocchio_path() -> None:
    """A free-flyer root or a prismatic joint is not a serial revolute chain: from_model says None."""
    m = pin.Model()
    j = m.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "ff")
    m.appendBodyToJoint(j, pin.Inertia.Random(), pin.SE3.Identity())
    m.addFrame(pin.Frame("tcp", j, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    assert SerialChain.from_model(m, m.getFrameId("tcp")) is None
    m2 = pin.Model()
    j1 = m2.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "r")
    j2 = m2.addJoint(j1, pin.JointModelPX(), pin.SE3.Identity(), "p")
    for jj in (j1, j2):
        m2.appendBodyToJoint(jj, pin.Inertia.Random(), pin.SE3.Identity())
    m2.addFrame(pin.Frame("tcp", j2, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    assert SerialChain.from_model(m2, m2.getFrameId("tcp")) is None
