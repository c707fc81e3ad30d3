"""VFDM solver tests (paper §3, Eqs. 10–13).

Independent truths: pinocchio's crba and aba on the virtual model (two different algorithms), symmetric positive
definiteness by eigenvalues, the limit J·q̈ → f (Eq. 12) as the virtual link masses vanish, central finite
differences of FK for the Jacobian, and the closed-form linearised closed loop (scalar recurrence) for the
per-step error decay. The singularity test compares against the raw pseudo-inverse run on the same targets.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from services.controller.ur10e import build_ur10e
from services.core.ik import IKGains
from services.core.ik_baselines import make_baseline
from services.core.vfdm import VfdmParams, VfdmSolver, VirtualModel, VirtualModelParams

TOOL = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.1]))
Q_REG = np.array([0.3, -1.2, 1.5, -1.8, -1.5, 0.2])
Q_WRIST_SING = np.array([0.0, -1.3, 1.6, -1.9, 0.0, 0.0])
Q_ELBOW = np.array([0.0, -0.3, 0.3, -1.57, -1.57, 0.0])


@pytest.fixture(scope="module")
def robot():
    return build_ur10e(TOOL)


def test_mass_matrix_symmetric_positive_definite(robot) -> None:
    """H(q) = Hᵀ and eig(H) > 0, also at the wrist and elbow singularities (link masses keep it regular)."""
    vm = VirtualModel(robot.model, robot.tcp_frame_id)
    for q in (Q_REG, Q_WRIST_SING, np.zeros(6), Q_ELBOW):
        H = vm.mass_matrix(q)
        np.testing.assert_allclose(H, H.T, atol=1e-14)
        assert np.min(np.linalg.eigvalsh(H)) > 0.0


def test_eq10_matches_aba_and_crba(robot) -> None:
    """q̈ = H⁻¹Jᵀf: solve(crba, Jᵀf) == pin.aba(q, 0, Jᵀf) == VirtualModel.joint_acceleration; gravity is off."""
    vm = VirtualModel(robot.model, robot.tcp_frame_id)
    rng = np.random.default_rng(1)
    for q in (Q_REG, Q_WRIST_SING, *rng.uniform(-3, 3, size=(5, 6))):
        f = rng.normal(size=6)
        J = vm.jacobian(q)
        tau = J.T @ f
        ddq_crba = np.linalg.solve(vm.mass_matrix(q), tau)
        ddq_aba = pin.aba(vm.model, vm.model.createData(), q, np.zeros(6), tau)
        np.testing.assert_allclose(vm.joint_acceleration(q, tau), ddq_crba, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(ddq_aba, ddq_crba, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(vm.joint_acceleration(q, np.zeros(6)), 0.0, atol=1e-14)


def test_vanishing_link_masses_decouple(robot) -> None:
    """As m_l → 0 (I_l → 0 with it), J·q̈ → f (Eq. 12: unit mass and inertia, decoupled); error decreases."""
    f = np.array([1.0, -2.0, 0.5, 0.3, -0.1, 0.2])
    residuals = []
    for m_l in (1e-1, 1e-2, 1e-4, 1e-6):
        vm = VirtualModel(robot.model, robot.tcp_frame_id, VirtualModelParams(link_mass_kg=m_l, link_inertia_ratio=m_l))
        J = vm.jacobian(Q_REG)
        residuals.append(np.linalg.norm(J @ vm.joint_acceleration(Q_REG, J.T @ f) - f))
    assert np.all(np.diff(residuals) < 0)
    assert residuals[-1] < 1e-4 * np.linalg.norm(f)


def test_virtual_jacobian_matches_finite_differences(robot) -> None:
    """Virtual-model TCP Jacobian == central differences of FK (the virtual copy keeps the kinematics)."""
    vm = VirtualModel(robot.model, robot.tcp_frame_id)
    J = vm.jacobian(Q_REG).copy()
    h = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        Mp, Mm = robot.tcp_pose(Q_REG + dq), robot.tcp_pose(Q_REG - dq)
        np.testing.assert_allclose((Mp.translation - Mm.translation) / (2 * h), J[:3, i], atol=1e-7)
        np.testing.assert_allclose(pin.log3(Mp.rotation @ Mm.rotation.T) / (2 * h), J[3:, i], atol=1e-7)


def _step_errors(solver: VfdmSolver, target: pin.SE3, steps: int) -> np.ndarray:
    q = Q_REG.copy()
    errs = []
    for _ in range(steps):
        q_in = q
        q = solver.iterate(q, target, 1)
        kin = solver.kinematics_at(q_in)  # the TCP pose the step started from
        assert kin is not None
        errs.append(np.linalg.norm(target.translation - np.array(kin[0][1])))
    return np.array(errs)


def test_paper_variant_step_converges_with_predicted_decay(robot) -> None:
    """Small step, paper variant: error strictly decreasing, ratio per step == 1 − ½·s·K_P·dt² (± 2e-3)."""
    params = VfdmParams(variant="paper", internal_dt_s=0.1, virtual=VirtualModelParams(link_mass_kg=1e-4))
    gains = IKGains(p_translation=10.0, p_rotation=10.0, error_scale=1.0)
    solver = VfdmSolver(robot.model, robot.tcp_frame_id, robot.limits, gains, params)
    solver.reset(Q_REG)
    target = robot.tcp_pose(Q_REG)
    target.translation = target.translation + np.array([1e-3, -0.5e-3, 0.8e-3])
    errs = _step_errors(solver, target, 60)  # errs[k]: error before step k's update (errs[0] = initial)
    assert np.all(np.diff(errs) < 0)
    predicted = 1 - 0.5 * 10.0 * 0.1**2
    np.testing.assert_allclose(errs[1:] / errs[:-1], predicted, atol=2e-3)


def test_accumulating_variant_matches_linear_recurrence(robot) -> None:
    """Accumulating variant: error sequence == scalar recurrence x+=v·dt, v=γ(v+K·e·dt) (± 0.5 % of e0)."""
    params = VfdmParams(variant="accumulating", internal_dt_s=0.02, velocity_damping=0.9,
                        virtual=VirtualModelParams(link_mass_kg=1e-4))
    gains = IKGains(p_translation=10.0, p_rotation=10.0)
    solver = VfdmSolver(robot.model, robot.tcp_frame_id, robot.limits, gains, params)
    solver.reset(Q_REG)
    d = np.array([1e-3, 0.5e-3, -0.5e-3])
    target = robot.tcp_pose(Q_REG)
    target.translation = target.translation + d
    errs = _step_errors(solver, target, 150)
    e, v, pred = np.linalg.norm(d), 0.0, []
    for _ in range(150):  # same order as the solver: e measured, then x += v dt, v = γ(v + K e dt)
        e_now = e
        e -= v * 0.02
        v = 0.9 * (v + 10.0 * e_now * 0.02)
        pred.append(e_now)
    # errs[k] is the error at the start of step k+1 (solver.iterate measured it before updating)
    np.testing.assert_allclose(errs, np.abs(pred), atol=0.005 * np.linalg.norm(d))  # overshoot: |e|
    assert errs[-1] < 0.2 * np.linalg.norm(d)


def _run(solver, q0: np.ndarray, traj, n: int, robot) -> tuple[float, bool]:
    """Ideal robot (measured = commanded); returns (peak |dq_cmd|/limit, all finite)."""
    solver.reset(q0)
    q = q0.copy()
    peak, finite = 0.0, True
    for k in range(n):
        r = solver.solve(q, traj(k * 0.002), 0.002)
        q = r.q_cmd
        finite &= bool(np.all(np.isfinite(r.q_cmd)) and np.all(np.isfinite(r.dq_cmd)))
        peak = max(peak, float(np.max(np.abs(r.dq_cmd) / robot.dq_max_rad_s)))
    return peak, finite


def test_singularities_vfdm_bounded_pinv_not(robot) -> None:
    """Wrist singularity (q5 → 0, fixed orientation), stretched elbow pulled beyond reach: VFDM joint set-point
    speeds ≤ UR10e limits and finite; the raw pseudo-inverse exceeds the limits on the same targets."""
    Ts = robot.tcp_pose(Q_WRIST_SING)
    dirq = np.array([0.0, 0.1, -0.1, 0.05, 0.4, 0.0])

    def wrist_line(t: float) -> pin.SE3:  # position from a joint line through q5 = 0, orientation frozen
        return pin.SE3(Ts.rotation, robot.tcp_pose(Q_WRIST_SING + (t - 1.0) * dirq).translation)

    Te = robot.tcp_pose(Q_ELBOW)

    def beyond_reach(t: float) -> pin.SE3:  # pull the TCP 0.3 m outwards, past full stretch
        return pin.SE3(Te.rotation, Te.translation + min(t, 1.0) * np.array([-0.3, 0.0, 0.0]))

    cases = [("wrist", Q_WRIST_SING - dirq, wrist_line, 1000), ("elbow", Q_ELBOW, beyond_reach, 750)]
    for name, q0, traj, n in cases:
        vfdm = VfdmSolver(robot.model, robot.tcp_frame_id, robot.limits)
        pinv = make_baseline("pinv", robot.model, robot.tcp_frame_id, robot.limits)
        peak_v, fin_v = _run(vfdm, q0, traj, n, robot)
        peak_p, _ = _run(pinv, q0, traj, n, robot)
        assert fin_v, name
        assert peak_v <= 1.0 + 1e-9, (name, peak_v)
        assert peak_p > 2.0, (name, peak_p)
    # the elbow target really is out of reach: the solver's final error stays large
    final = vfdm.solve(vfdm._q_last, beyond_reach(2.0), 0.002)
    assert final.position_error_m > 0.05


def test_joint_beyond_limit_starts_smoothly(robot) -> None:
    """A joint starting 0.1 rad beyond its limit comes back with set-point accel ≤ limit (no jump)."""
    q0 = Q_REG.copy()
    q0[2] = np.pi + 0.1  # elbow beyond +π
    solver = VfdmSolver(robot.model, robot.tcp_frame_id, robot.limits)
    solver.reset(q0)
    target = robot.tcp_pose(q0)
    q, dq_prev = q0.copy(), np.zeros(6)
    for _ in range(400):
        r = solver.solve(q, target, 0.002)
        assert np.all(np.abs(r.dq_cmd - dq_prev) <= robot.ddq_max_rad_s2 * 0.002 + 1e-9)
        assert np.all(np.abs(r.dq_cmd) <= robot.dq_max_rad_s + 1e-9)
        q, dq_prev = r.q_cmd, r.dq_cmd
    assert q[2] < np.pi + 1e-3  # brought back to the limit (braking profile), never further out


def test_never_nan_and_reports(robot) -> None:
    """Non-finite target or joints → finite output holding the previous set-point, finite=False."""
    solver = VfdmSolver(robot.model, robot.tcp_frame_id, robot.limits)
    solver.reset(Q_REG)
    good = solver.solve(Q_REG, robot.tcp_pose(Q_REG), 0.002)
    bad_target = pin.SE3(np.eye(3), np.array([np.nan, 0.0, 0.0]))
    r = solver.solve(Q_REG, bad_target, 0.002)
    assert not r.finite and np.all(np.isfinite(r.q_cmd)) and r.message
    np.testing.assert_allclose(r.q_cmd, good.q_cmd)
    r2 = solver.solve(np.full(6, np.nan), robot.tcp_pose(Q_REG), 0.002)
    assert not r2.finite and np.all(np.isfinite(r2.q_cmd))


def test_gains_interface(robot) -> None:
    """set_gains changes named fields, rejects unknown names and invalid values; Table 1 defaults."""
    solver = VfdmSolver(robot.model, robot.tcp_frame_id, robot.limits)
    assert solver.gains == IKGains(10.0, 1.0, 0.0, 0.0, 1.0, 10)
    g = solver.set_gains(p_translation=20.0, iterations=5)
    assert g.p_translation == 20.0 and g.iterations == 5 and solver.gains is g
    with pytest.raises(ValueError, match="valid"):
        solver.set_gains(p_trans=1.0)
    with pytest.raises(ValueError):
        solver.set_gains(error_scale=-1.0)


def test_end_effector_frame_option_equivalent_for_isotropic_gains(robot) -> None:
    """With isotropic gains, expressing e and f in TCP axes gives the same joint solution (frame invariance)."""
    target = robot.tcp_pose(Q_REG) * pin.SE3(pin.exp3(np.array([0.05, 0.0, 0.02])), np.array([0.01, 0.02, 0.0]))
    out = []
    for ee in (False, True):
        s = VfdmSolver(robot.model, robot.tcp_frame_id, robot.limits, params=VfdmParams(end_effector_frame=ee))
        s.reset(Q_REG)
        out.append(s.iterate(Q_REG, target, 10))
    np.testing.assert_allclose(out[0], out[1], atol=1e-10)


def test_pure_core_imports_only_stdlib_numpy_pinocchio() -> None:
    """services/core/{ik,vfdm,ik_baselines}.py import only the standard library, numpy, pinocchio, numba and each
    other (conventions.md: no zenoh, viser, can, mcap, no I/O) — checked on the source's import statements."""
    import ast
    import sys
    from pathlib import Path

    core = Path(__file__).resolve().parents[2] / "services" / "core"
    allowed = {"numpy", "pinocchio", "numba", "services"}
    for name in ("ik.py", "vfdm.py", "ik_baselines.py"):
        tree = ast.parse((core / name).read_text())
        for node in ast.walk(tree):
            mods = []
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                mods = [node.module]
            for mod in mods:
                top = mod.split(".")[0]
                assert top in allowed or top in sys.stdlib_module_names, (name, mod)
                if top == "services":
                    assert mod.startswith("services.core"), (name, mod)


def test_limiter_float_path_equals_the_array_form(robot) -> None:
    """The limiter's plain-float fast path is the array form bit for bit (its docstring's claim), over random
    set-point streams that hit the speed, braking, acceleration and position limits and the resynchronisation."""
    from services.core.ik import JointLimiter

    rng = np.random.default_rng(7)
    fast, ref = JointLimiter(robot.limits), JointLimiter(robot.limits)
    q = np.array([0.3, -1.2, 1.5, -1.8, -1.5, 0.2])
    fast.reset(q)
    ref.reset(q)
    paths = {"fast": 0, "limited": 0}
    for k in range(3000):
        scale = rng.choice([1e-4, 1e-2, 0.3])  # within limits, speed/acceleration-limited, position/resync
        q_raw = q + rng.normal(size=6) * scale
        d = rng.normal(size=6) * scale if k % 3 else None
        q_meas = q + rng.normal(size=6) * (1e-4 if k % 50 else 0.5)
        a = fast._apply_floats(q_meas, q_raw, 0.002, d)
        assert a is not None
        b = ref._apply_arrays(q_meas, q_raw, 0.002, d)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
        assert a[2] == b[2]
        np.testing.assert_array_equal(fast.q_prev, ref.q_prev)
        np.testing.assert_array_equal(fast.dq_prev, ref.dq_prev)
        paths["fast"] += 1
        paths["limited"] += int(a[2])
        q = a[0]
    assert paths["limited"] > 300  # the limits were exercised, not only the pass-through
