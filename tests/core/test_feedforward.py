"""Predicted feed-forward (services.core.feedforward), the paper variant's D term, and `orbitemu track` with it.

Truths: the VFDM solver itself (the residual fraction ρ = (1 − ½·K_P·dt²)^N is what it leaves of a small error;
scaled by 1/(1 − ρ) it lands on the command), the servo's continuous model (a joint set-point
q + a₁q̇ + a₂q̈ makes the sim servo follow q; "the pose at t + a₁" leaves (½a₁² − a₂)·q̈), the closed-form path
(reference_paths: positions, velocities and accelerations checked by central differences), and the issue's
acceptance bounds on a shortened path.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from services.controller import reference_paths as rp
from services.controller.backends.sim import SimRobot, SimRobotParams
from services.controller.core import ControllerCore, ControllerParams, Target, make_solver
from services.controller.identify import ExcitationParams, identify
from services.controller.track import read_trajectory, simulate_tracking, track_main
from services.controller.ur10e import build_ur10e
from services.core import feedforward as ff
from services.core.ik import IKGains
from services.core.vfdm import PAPER_INTERNAL_DT_S, VfdmParams, VfdmSolver

MODEL = build_ur10e()
Q = rp.Q_REGULAR


def _solver(**kw: object) -> VfdmSolver:
    return VfdmSolver(MODEL.model, MODEL.tcp_frame_id, MODEL.limits, IKGains(), VfdmParams(limit_setpoints=False, **kw))


def test_residual_fraction_is_what_the_vfdm_leaves() -> None:
    """A 2 mrad rotation error (linear regime): the VFDM leaves ρ_rot = (1 − ½·1·0.44²)^10 = 0.3613 of it (to 2 %:
    the link terms of H and log3's curvature), the translation ρ_t ≈ 1e-15 of a 1 mm error."""
    rho_r = ff.residual_fraction(1.0, 1.0, PAPER_INTERNAL_DT_S, 10)
    rho_t = ff.residual_fraction(10.0, 1.0, PAPER_INTERNAL_DT_S, 10)
    assert rho_r == pytest.approx((1 - 0.5 * 0.44**2) ** 10) and rho_r == pytest.approx(0.3613, abs=1e-4)
    assert abs(rho_t) < 1e-14
    M = MODEL.tcp_pose(Q)
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    target = pin.SE3(pin.exp3(0.002 * axis) @ M.rotation, M.translation + np.array([0.001, 0.0, 0.0]))
    s = _solver()
    q = s.iterate(Q.copy(), target, 10)
    Mq = MODEL.tcp_pose(q)
    left_r = np.linalg.norm(pin.log3(target.rotation @ Mq.rotation.T)) / 0.002
    assert left_r == pytest.approx(rho_r, rel=0.02)
    assert np.linalg.norm(target.translation - Mq.translation) < 2e-6  # the rotation's residual couples in a little
    # scaled by the convergence gain, the solver lands on the command
    goal = ff.convergence_target(target, M.translation, M.rotation, ff.convergence_gain(rho_t),
                                 ff.convergence_gain(rho_r))
    q2 = s.iterate(Q.copy(), goal, 10)
    M2 = MODEL.tcp_pose(q2)
    assert np.linalg.norm(pin.log3(target.rotation @ M2.rotation.T)) < 0.02 * 0.002 * left_r
    assert ff.convergence_gain(0.95) == 1.0 and ff.convergence_gain(0.5) == 2.0


def test_servo_inverse_makes_the_sim_servo_follow() -> None:
    """Joint sinusoids of 2 mrad at 2 Hz: commanding q + a₁q̇ + a₂q̈ with the continuous model's a₁ = τ + 1/g,
    a₂ = τ/g leaves at most the discretisation (one 2 ms hold, < 5 % of the alternative's error); commanding
    q + a₁q̇ + ½a₁²q̈ (the pose at t + a₁ to second order) leaves |G·C − 1|·A of the continuous servo G (to 20 %:
    the sim's 2 kHz discretisation and the 2 ms set-point hold)."""
    p = SimRobotParams()
    a1, a2 = p.lag_s, 0.1 / 300.0
    w, A, dt = 2 * math.pi * 2.0, 0.002, 0.002
    errs = {}
    for label, c2 in (("full", a2), ("lag only", 0.5 * a1 * a1)):
        r = SimRobot(MODEL, Q, p)
        e = []
        for k in range(1500):
            t = k * dt
            env = min(1.0, t / 0.5)  # soft start; errors measured after 1.5 s
            qd = A * env * np.sin(w * t)
            dq = A * env * w * np.cos(w * t)
            ddq = -A * env * w * w * np.sin(w * t)
            r.send(Q + qd + a1 * dq + c2 * ddq, np.zeros(6), dt)
            tt = t + dt
            if tt > 1.5:
                e.append(r.read().q - (Q + A * np.sin(w * tt)))
        errs[label] = float(np.max(np.abs(e)))
    s = 1j * w  # the continuous servo G(s) = 1/((τs + 1)(s/g + 1)) under the command C(s) = 1 + a₁s + c₂s²
    G = 1.0 / ((0.1 * s + 1.0) * (s / 300.0 + 1.0))
    predicted = A * abs(G * (1 + a1 * s + 0.5 * a1 * a1 * s * s) - 1.0)
    assert errs["lag only"] == pytest.approx(predicted, rel=0.2)
    assert errs["full"] < A * w * 0.002  # what is left: the discretisation, at most one 2 ms set-point hold
    assert errs["full"] < 0.05 * errs["lag only"]


def test_paths_are_their_own_derivatives() -> None:
    """Central differences (h = 1e-5 s) of the closed-form positions and velocities equal the given velocities
    and accelerations (1e-8: truncation h²·jerk); peaks within 10 % under 0.25 m/s and 0.5 rad/s (a 4 s path
    need not reach the peak phase), never above; at rest at both ends."""
    for name in rp.PATHS:
        path = rp.make_path(name, MODEL, duration_s=4.0)
        h, vmax, wmax = 1e-5, 0.0, 0.0
        for t in np.linspace(0.01, 3.99, 400):
            _, v, w, a, al = path.at(t)
            Mp, vp, wp, *_ = path.at(t + h)
            Mm, vm, wm, *_ = path.at(t - h)
            assert np.allclose((Mp.translation - Mm.translation) / (2 * h), v, atol=1e-8)
            assert np.allclose(pin.log3(Mp.rotation @ Mm.rotation.T) / (2 * h), w, atol=1e-8)
            assert np.allclose((vp - vm) / (2 * h), a, atol=1e-7)
            assert np.allclose((wp - wm) / (2 * h), al, atol=1e-7)
            vmax, wmax = max(vmax, float(np.linalg.norm(v))), max(wmax, float(np.linalg.norm(w)))
        assert 0.9 * 0.25 <= vmax <= 0.25 * (1 + 1e-9) and 0.9 * 0.5 <= wmax <= 0.5 * (1 + 1e-9)
        assert np.linalg.norm(path.at(0.0)[1]) == 0.0 and np.linalg.norm(path.at(4.0)[1]) == 0.0


def test_d_gain_acts_in_the_paper_variant() -> None:
    """Eq. (13)'s K_D in the paper variant: the VFDM settles where K_P·e + K_D·ė = 0, i.e. the command shifted by
    (K_D/K_P)·ė, ė = target velocity − measured TCP velocity. Robot at rest, target moving at v: the set-point's
    TCP moves (K_D/K_P)·v further than with K_D = 0 (limiter off, so the set-point is the solution); with the
    measured TCP moving at v too, ė = 0 and K_D changes nothing. K_D without dq_measured: no effect (as before)."""
    M = MODEL.tcp_pose(Q)
    v = np.array([0.05, -0.02, 0.01])
    target = Target(0.0, M, v, np.zeros(3))
    out = {}
    for kd, dq in ((0.0, None), (2.0, np.zeros(6)), (2.0, "moving"), (2.0, None)):
        solver = VfdmSolver(MODEL.model, MODEL.tcp_frame_id, MODEL.limits, IKGains(d_translation=kd),
                            VfdmParams(limit_setpoints=False))
        core = ControllerCore(MODEL, solver, ControllerParams())
        if isinstance(dq, str):
            J = pin.computeFrameJacobian(MODEL.model, MODEL.model.createData(), Q, MODEL.tcp_frame_id,
                                         pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            dq = np.linalg.lstsq(J, np.concatenate([v, np.zeros(3)]), rcond=None)[0]
        res = core.update(0.0, Q, target, False, dq_measured=dq)
        out[(kd, None if dq is None else ("rest" if not np.any(dq) else "moving"))] = \
            MODEL.tcp_pose(res.q_cmd).translation
    base = out[(0.0, None)]
    assert np.allclose(out[(2.0, "rest")] - base, (2.0 / 10.0) * v, atol=1e-7)
    assert np.allclose(out[(2.0, "moving")], base, atol=1e-7)
    assert np.array_equal(out[(2.0, None)], base)


def test_identify_finds_the_sim_servo() -> None:
    """`identify` on the sim robot: a₁ within 1.5 ms of the continuous model τ + 1/g and a₂ within 30 % of τ/g
    (the 2 ms set-point hold and the 2 kHz servo steps shift both by O(period)); with the servo lag scaled by
    1.3 the identified a₁ scales by 1.3 (2 %); the TCP moved ≤ the excitation's bound; the fit residual is tiny
    (the model is exact up to discretisation)."""
    ex = ExcitationParams(duration_s=3.0, ramp_s=0.5)
    found = {}
    for scale in (1.0, 1.3):
        p = SimRobotParams(lookahead_time_s=0.1 * scale, gain=300.0 / scale)
        r = SimRobot(MODEL, Q, p)
        ident = identify(r, MODEL, ex)
        assert ident.model.lag_s == pytest.approx(p.lag_s, abs=1.5e-3)
        assert ident.model.lag2_s2 == pytest.approx(p.lookahead_time_s / p.gain, rel=0.3)
        assert ident.peak_tcp_mm <= ex.tcp_mm and ident.fit_rms_rad < 1e-5
        assert np.allclose(r.read().q, Q, atol=1e-4)  # back where it started
        found[scale] = ident.model.lag_s
    assert found[1.3] / found[1.0] == pytest.approx(1.3, rel=0.02)


def _track(path: Path, servo: ff.ServoModel | None, scale: float) -> tuple[float, float, float, bool, float]:
    traj = read_trajectory(path)
    params = ControllerParams() if servo is None else ControllerParams(servo_model=servo)
    core = ControllerCore(MODEL, make_solver("vfdm", MODEL), params)
    robot = SimRobot(MODEL, traj.q0, SimRobotParams(lookahead_time_s=0.1 * scale, gain=300.0 / scale))
    log = simulate_tracking(traj, core, robot, float(traj.t_s[-1]) + 0.3)
    pe, re = log.position_error_m, log.rotation_error_rad
    return (float(np.sqrt(np.mean(pe**2))), float(pe.max()), float(np.degrees(np.sqrt(np.mean(re**2)))),
            log.protective_stop, float(np.max(np.abs(log.dq_cmd) / MODEL.dq_max_rad_s)))


def test_track_acceptance_on_a_shortened_circle(tmp_path: Path) -> None:
    """The issue's bounds (≤ 1 mm RMS, ≤ 3 mm max, ≤ 0.2° RMS, within joint limits) on the circle at 0.25 m/s and
    0.5 rad/s (4 s), for the nominal sim servo and for its lag +30 % after re-identification; the +30 % robot
    with the nominal model (not re-identified) and today's extrapolation are worse."""
    path = rp.write_csv(rp.make_path("circle", MODEL, duration_s=4.0), tmp_path / "circle.csv")
    ex = ExcitationParams(duration_s=3.0, ramp_s=0.5)
    models = {s: identify(SimRobot(MODEL, Q, SimRobotParams(lookahead_time_s=0.1 * s, gain=300.0 / s)), MODEL,
                          ex).model for s in (1.0, 1.3)}
    for scale in (1.0, 1.3):
        rms, mx, rot, stop, speed = _track(path, models[scale], scale)
        assert rms <= 1e-3 and mx <= 3e-3 and rot <= 0.2 and not stop and speed < 1.0, (scale, rms, mx, rot)
    wrong = _track(path, models[1.0], 1.3)
    today = _track(path, None, 1.0)
    good = _track(path, models[1.3], 1.3)
    assert wrong[0] > 2 * good[0] and today[0] > 2 * good[0]


def test_track_cli_with_lab_and_servo_model(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """`orbitemu track --servo-model` and `--lab/--robot` (a lab without [robot.servo] is refused with the
    command that fixes it); the summary prints the rotation RMS."""
    path = rp.write_csv(rp.make_path("lissajous", MODEL, duration_s=2.0, ramp_s=0.5), tmp_path / "l.csv")
    out = tmp_path / "r.csv"
    assert track_main([str(path), "--out", str(out), "--servo-model", "0.1038,3.86e-4"]) == 0
    assert "rotation RMS" in capsys.readouterr().out
    lab = tmp_path / "lab.toml"
    lab.write_text((Path(__file__).resolve().parents[2] / "deploy/labs/default.toml").read_text())
    with pytest.raises(SystemExit) as exc:
        track_main([str(path), "--out", str(out), "--force", "--lab", str(lab), "--robot", "robot_1"])
    assert exc.value.code == 2 and "orbitemu identify --robot robot_1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        track_main([str(path), "--out", str(out), "--force", "--servo-model", "0.9"])  # beyond 0.5 s


def test_compiled_command_equals_the_formulas() -> None:
    """`CommandKernel` (the 500 Hz path) against `predict`, `servo_command` and `convergence_target` (numpy and
    pinocchio's exp3/log3) on random states: equal to 1e-12 (different but exact-in-theory arithmetic)."""
    rng = np.random.default_rng(7)
    kern = ff.CommandKernel()
    for _ in range(50):
        p, v, w, a, al = (rng.normal(size=3) * s for s in (0.5, 0.3, 0.5, 1.0, 1.0))
        R = pin.exp3(rng.normal(size=3))
        Rm, pm = pin.exp3(rng.normal(size=3) * 0.1) @ R, p + rng.normal(size=3) * 0.01
        h, a1, a2, kt, kr = rng.uniform(0, 0.02), rng.uniform(0.05, 0.15), rng.uniform(0, 1e-3), 1.0, 1.57
        pp, Rp, vp, wp = ff.predict(p, R, v, w, a, al, h)
        cmd = ff.servo_command(pp, Rp, vp, wp, a, al, ff.ServoModel(a1, a2))
        goal = ff.convergence_target(cmd, pm, Rm, kt, kr)
        kern(p, np.ascontiguousarray(R), v, w, a, al, h, a1, a2, True, np.ascontiguousarray(Rm), pm, kt, kr)
        assert np.allclose(kern.cmd_R, cmd.rotation, atol=1e-12) and np.allclose(kern.cmd_p, cmd.translation,
                                                                                  atol=1e-12)
        assert np.allclose(kern.goal_R, goal.rotation, atol=1e-12) and np.allclose(kern.goal_p, goal.translation,
                                                                                    atol=1e-12)
        assert np.allclose(kern.v, vp, atol=1e-15) and np.allclose(kern.w, wp, atol=1e-15)
    kern(p, np.ascontiguousarray(R), v, w, a, al, h, a1, a2, False, np.eye(3), np.zeros(3), 1.0, 1.0)
    assert np.array_equal(kern.goal_R, kern.cmd_R) and np.array_equal(kern.goal_p, kern.cmd_p)
