"""ControllerCore tests with the simulated UR10e.

Independent truths: the analytic target trajectory (a smooth-start line with a steady rotation) the TCP must
follow; the e-stop / safety-stop state machine as specified (latched, held until back inside); the joint
acceleration limit during stops; pin.exp3 of the constant-velocity extrapolation.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from services.controller.backends.sim import SimRobot
from services.controller.core import ControllerCore, ControllerParams, Target, extrapolate_target
from services.controller.ur10e import build_ur10e
from services.core.vfdm import VfdmSolver

DT = 0.002
Q0 = np.array([0.3, -1.2, 1.5, -1.8, -1.5, 0.2])


@pytest.fixture(scope="module")
def robot():
    return build_ur10e(pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.1])))


def _core(robot, **params) -> ControllerCore:
    return ControllerCore(robot, VfdmSolver(robot.model, robot.tcp_frame_id, robot.limits), ControllerParams(**params))


def _line_target(T0: pin.SE3, t: float, v: np.ndarray, w: np.ndarray, t_acc: float = 1.0) -> Target:
    """Smooth start (constant acceleration for t_acc) then constant velocity v, angular rate w."""
    s = 0.5 * t * t / t_acc if t < t_acc else t - 0.5 * t_acc
    k = min(t / t_acc, 1.0)
    return Target(t, pin.SE3(pin.exp3(w * s) @ T0.rotation, T0.translation + v * s), v * k, w * k)


def test_tracks_moving_target_sub_millimetre(robot) -> None:
    """0.1 m/s line + 0.05 rad/s rotation with the sim servo (0.1 s lag) and feed-forward: RMS < 1 mm."""
    core, sim = _core(robot), SimRobot(robot, Q0)
    T0 = robot.tcp_pose(Q0)
    v, w = np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.0, 0.05])
    errs = []
    for k in range(1250):
        t = k * DT
        out = core.update(t, sim.read().q, _line_target(T0, t, v, w), estop=False)
        assert out.mode == "tracking" and np.all(np.isfinite(out.q_cmd))
        sim.send(out.q_cmd, out.dq_cmd, DT)
        if t > 1.5:
            truth = _line_target(T0, t + DT, v, w).base_T_tcp
            errs.append(np.linalg.norm(truth.translation - robot.tcp_pose(sim.read().q).translation))
    assert not sim.read().protective_stop
    assert np.sqrt(np.mean(np.square(errs))) < 1e-3


def _track_until(core, sim, target_fn, t0: float, n: int) -> list:
    outs = []
    for k in range(n):
        t = t0 + k * DT
        out = core.update(t, sim.read().q, target_fn(t), estop=False)
        sim.send(out.q_cmd, out.dq_cmd, DT)
        outs.append(out)
    return outs


def test_stale_target_holds_with_limited_deceleration(robot) -> None:
    """Target stops updating while moving: hold "stale_target" after 0.1 s; |Δdq_cmd| ≤ a·dt; comes to rest."""
    core, sim = _core(robot), SimRobot(robot, Q0)
    T0 = robot.tcp_pose(Q0)
    v = np.array([0.0, 0.1, 0.0])
    _track_until(core, sim, lambda t: _line_target(T0, t, v, np.zeros(3), 0.3), 0.0, 300)
    last = _line_target(T0, 0.598, v, np.zeros(3), 0.3)
    outs = _track_until(core, sim, lambda t: last, 0.6, 300)
    reasons = [o.hold_reason for o in outs]
    assert reasons[0] == "" and "stale_target" in reasons and reasons[-1] == "stale_target"
    dq = np.array([o.dq_cmd for o in outs])
    assert np.all(np.abs(np.diff(dq, axis=0)) <= robot.ddq_max_rad_s2 * DT + 1e-9)
    np.testing.assert_array_equal(outs[-1].dq_cmd, 0.0)
    assert not sim.read().protective_stop


def test_workspace_violation_safety_stop_and_resume(robot) -> None:
    """Target leaving the box → hold "workspace_limit", safety_limit_stop; resumes once back inside."""
    T0 = robot.tcp_pose(Q0)
    box_max = tuple(T0.translation + 0.02)
    core, sim = _core(robot, workspace_max_m=box_max), SimRobot(robot, Q0)
    inside = Target(0.0, T0)
    outside = pin.SE3(T0.rotation, T0.translation + np.array([0.05, 0.0, 0.0]))
    out = core.update(0.0, sim.read().q, inside, False)
    assert out.mode == "tracking"
    out = core.update(0.002, sim.read().q, Target(0.002, outside), False)
    assert out.mode == "holding" and out.hold_reason == "workspace_limit" and out.safety_limit_stop
    out = core.update(0.004, sim.read().q, Target(0.004, T0), False)
    assert out.mode == "tracking" and out.hold_reason == ""


def test_joint_limit_safety_stop_and_resume(robot) -> None:
    """Target needing the base joint past +2π → hold "joint_limit"; target back in range → tracking again."""
    q0 = Q0.copy()
    q0[0] = 2 * np.pi - 0.02
    core, sim = _core(robot), SimRobot(robot, q0)
    T0 = robot.tcp_pose(q0)
    beyond = pin.SE3(pin.exp3(np.array([0, 0, 0.1])), np.zeros(3)) * T0  # base yaw +0.1 rad
    back = pin.SE3(pin.exp3(np.array([0, 0, -0.01])), np.zeros(3)) * T0
    outs = _track_until(core, sim, lambda t: Target(t, beyond), 0.0, 200)
    assert outs[-1].hold_reason == "joint_limit" and outs[-1].safety_limit_stop
    assert max(o.q_cmd[0] for o in outs) <= 2 * np.pi + 1e-9
    outs = _track_until(core, sim, lambda t: Target(t, back), 0.4, 200)
    assert outs[-1].mode == "tracking"


def test_estop_latched_until_released(robot) -> None:
    """One e-stop cycle latches the hold; only release_estop() resumes tracking."""
    core, sim = _core(robot), SimRobot(robot, Q0)
    T0 = robot.tcp_pose(Q0)
    assert core.update(0.0, sim.read().q, Target(0.0, T0), estop=False).mode == "tracking"
    out = core.update(0.002, sim.read().q, Target(0.002, T0), estop=True)
    assert out.hold_reason == "estop" and out.estop_latched
    out = core.update(0.004, sim.read().q, Target(0.004, T0), estop=False)
    assert out.hold_reason == "estop"
    core.release_estop()
    assert core.update(0.006, sim.read().q, Target(0.006, T0), estop=False).mode == "tracking"


def test_no_target_protective_stop_and_never_nan(robot) -> None:
    """No target → "no_target"; robot protective stop → "protective_stop"; NaN joints/target → finite hold."""
    core = _core(robot)
    out = core.update(0.0, Q0, None, False)
    assert out.hold_reason == "no_target" and np.all(np.isfinite(out.q_cmd))
    out = core.update(0.002, Q0, Target(0.002, robot.tcp_pose(Q0)), False, protective_stop=True)
    assert out.hold_reason == "protective_stop"
    out = core.update(0.004, np.full(6, np.nan), Target(0.004, robot.tcp_pose(Q0)), False)
    assert out.hold_reason == "solver_fault" and np.all(np.isfinite(out.q_cmd))
    nan_target = Target(0.006, pin.SE3(np.eye(3), np.array([np.nan, 0, 0])))
    out = core.update(0.006, Q0, nan_target, False)
    assert out.mode == "holding" and np.all(np.isfinite(out.q_cmd)) and np.all(np.isfinite(out.dq_cmd))


def test_feedforward_extrapolation_uses_exp3(robot) -> None:
    """Tracked pose = stamp pose advanced by v·h and exp3(ω·h), h = age + feedforward_s."""
    core = _core(robot, feedforward_s=0.05)
    T0 = robot.tcp_pose(Q0)
    v, w = np.array([0.1, -0.05, 0.02]), np.array([0.0, 0.1, 0.2])
    out = core.update(1.02, Q0, Target(1.0, T0, v, w), False)
    h = 0.02 + 0.05
    np.testing.assert_allclose(out.target_tracked.translation, T0.translation + v * h, atol=1e-12)
    np.testing.assert_allclose(out.target_tracked.rotation, pin.exp3(w * h) @ T0.rotation, atol=1e-12)
    np.testing.assert_allclose(extrapolate_target(Target(0.0, T0, v, w), 0.0).homogeneous, T0.homogeneous)


def test_tcp_pose_and_twist(robot) -> None:
    """tcp_twist == finite difference of tcp_pose along dq."""
    core = _core(robot)
    dq = np.array([0.1, -0.2, 0.3, 0.1, 0.05, -0.1])
    h = 1e-6
    lin, ang = core.tcp_twist(Q0, dq)
    Mp, Mm = core.tcp_pose(Q0 + h * dq), core.tcp_pose(Q0 - h * dq)
    np.testing.assert_allclose(lin, (Mp.translation - Mm.translation) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(ang, pin.log3(Mp.rotation @ Mm.rotation.T) / (2 * h), atol=1e-7)
