"""Classical IK baselines tests.

Independent truths: the linearised per-iteration decay 1 − s·K_P·step of Gauss–Newton (pinv, DLS with small λ)
in a regular configuration; the DLS bound ‖Δq‖ ≤ step·‖K e‖/(2λ) (max of σ/(σ²+λ²)); monotone decrease of the
transpose method's error (it is gradient descent on ½‖e‖² for small steps).
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from services.controller.ur10e import build_ur10e
from services.core.ik import IKGains
from services.core.ik_baselines import BaselineParams, BaselineSolver, make_baseline

Q_REG = np.array([0.3, -1.2, 1.5, -1.8, -1.5, 0.2])
Q_WRIST_SING = np.array([0.0, -1.3, 1.6, -1.9, 0.0, 0.0])


@pytest.fixture(scope="module")
def robot():
    return build_ur10e(pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.1])))


def _target(robot, q, d=(1e-3, -0.5e-3, 0.8e-3)) -> pin.SE3:
    T = robot.tcp_pose(q)
    return pin.SE3(T.rotation, T.translation + np.array(d))


@pytest.mark.parametrize("method", ["pinv", "dls"])
def test_gauss_newton_decay(robot, method) -> None:
    """One iteration per cycle, ideal robot: position error ratio per cycle = 1 − s·K_P·step (± 1e-3)."""
    gains = IKGains(p_translation=10.0, p_rotation=10.0, iterations=1)
    solver = make_baseline(method, robot.model, robot.tcp_frame_id, robot.limits, gains, step_s=0.01,
                           dls_damping=1e-3)
    solver.reset(Q_REG)
    target, q, errs = _target(robot, Q_REG), Q_REG.copy(), []
    for _ in range(30):
        r = solver.solve(q, target, 0.002)
        errs.append(r.position_error_m)
        q = r.q_cmd
    errs = np.array(errs)
    np.testing.assert_allclose(errs[1:] / errs[:-1], 1 - 10.0 * 0.01, atol=1e-3)


def test_transpose_monotone(robot) -> None:
    """Jacobian transpose: error strictly decreases on a small step target."""
    solver = make_baseline("transpose", robot.model, robot.tcp_frame_id, robot.limits, step_s=0.01)
    solver.reset(Q_REG)
    target, q, errs = _target(robot, Q_REG), Q_REG.copy(), []
    for _ in range(50):
        r = solver.solve(q, target, 0.002)
        errs.append(r.position_error_m)
        q = r.q_cmd
    assert np.all(np.diff(errs) < 0) and errs[-1] < 0.5 * errs[0]


def test_dls_bounded_at_exact_singularity_pinv_not(robot) -> None:
    """At q5 = 0 with an error along the lost direction: ‖Δq_DLS‖ ≤ step·‖Ke‖/(2λ); pinv's step is far larger."""
    data = robot.model.createData()
    J = pin.computeFrameJacobian(robot.model, data, Q_WRIST_SING, robot.tcp_frame_id, pin.LOCAL_WORLD_ALIGNED)
    U, S, _ = np.linalg.svd(J)
    assert S[-1] < 1e-12
    e = 1e-3 * U[:, -1] + 1e-3 * U[:, 0]  # mostly unreachable direction
    dls = BaselineSolver(robot.model, robot.tcp_frame_id, robot.limits, params=BaselineParams(method="dls"))
    pinv = BaselineSolver(robot.model, robot.tcp_frame_id, robot.limits,
                          params=BaselineParams(method="pinv", pinv_rcond=1e-18))
    dq_dls = dls.step_matrix(J) @ e
    assert np.linalg.norm(dq_dls) <= np.linalg.norm(e) / (2 * 0.05) + 1e-12
    assert np.linalg.norm(pinv.step_matrix(J) @ e) > 1e3 * np.linalg.norm(dq_dls)


def test_raw_by_default_limiting_on_request(robot) -> None:
    """Default: output not limited (raw speeds); limit_setpoints=True keeps speeds and accelerations in limits."""
    far = _target(robot, Q_REG, d=(0.2, 0.0, 0.0))
    raw = make_baseline("pinv", robot.model, robot.tcp_frame_id, robot.limits)
    raw.reset(Q_REG)
    r = raw.solve(Q_REG, far, 0.002)
    assert not r.limited and np.max(np.abs(r.dq_cmd) / robot.dq_max_rad_s) > 1.0
    lim = make_baseline("pinv", robot.model, robot.tcp_frame_id, robot.limits, limit_setpoints=True)
    lim.reset(Q_REG)
    q, dq_prev = Q_REG.copy(), np.zeros(6)
    for _ in range(100):
        r = lim.solve(q, far, 0.002)
        assert np.all(np.abs(r.dq_cmd) <= robot.dq_max_rad_s + 1e-9)
        assert np.all(np.abs(r.dq_cmd - dq_prev) <= robot.ddq_max_rad_s2 * 0.002 + 1e-9)
        q, dq_prev = r.q_cmd, r.dq_cmd


def test_interface_and_nan(robot) -> None:
    """Gains interface as the VFDM's; a NaN target gives a finite hold with finite=False."""
    s = make_baseline("dls", robot.model, robot.tcp_frame_id, robot.limits)
    assert s.name == "dls"
    assert s.set_gains(iterations=3).iterations == 3
    s.reset(Q_REG)
    r = s.solve(Q_REG, pin.SE3(np.eye(3), np.array([np.nan, 0.0, 0.0])), 0.002)
    assert not r.finite and np.all(np.isfinite(r.q_cmd))
    with pytest.raises(ValueError, match="method"):
        BaselineParams(method="newton")  # type: ignore[arg-type]
