"""ControllerCore: the per-robot 500 Hz control logic, shared by the Zenoh service and the deterministic simulation.

Per cycle: check e-stop (latched), protective stop, target presence and age; extrapolate the target pose to
``now + feedforward_s`` with its velocity (latency feed-forward: the mockup is where the satellite is *now*,
despite transport and servo lag); check the workspace box; run the IK solver from the measured joints; check its
output (finite, joint limits). Any failed check holds position: the commanded trajectory decelerates to rest
within the joint acceleration limits and stays there. A workspace or joint-limit violation is the paper's
"safety limit stop": held until the target comes back inside, reported in ``hold_reason``.

No I/O, no clock: time is passed in.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal, cast

import numpy as np
import pinocchio as pin

from services.controller.reconverge import Reconvergence
from services.controller.ur10e import Ur10eModel
from services.core import feedforward as ff
from services.core.feedforward import ServoModel
from services.core.finite import all_finite
from services.core.ik import IKGains, IKSolver
from services.core.ik_baselines import BaselineParams, BaselineSolver, Method
from services.core.vfdm import VfdmParams, VfdmSolver

Mode = Literal["tracking", "holding", "converging"]
#: A TCP pose as plain floats: (row-major rotation 9-tuple, translation 3-tuple), see services.core.frames.
PoseFloats = tuple[tuple[float, ...], tuple[float, ...]]
HOLD_REASONS = (
    "",
    "no_target",
    "stale_target",
    "workspace_limit",
    "joint_limit",
    "estop",
    "solver_fault",
    "protective_stop",
    "reconverging",
    "converged",
)


@dataclass(frozen=True)
class Target:
    """A TCP target with its velocity, all in the robot's base frame.

    Attributes:
        stamp_s: time at which the pose is valid [s] (same clock as ``now_s``).
        base_T_tcp: desired TCP pose.
        linear_velocity_base: TCP linear velocity [m/s], shape (3,).
        angular_velocity_base: TCP angular velocity in base axes [rad/s], shape (3,).
        linear_acceleration_base, angular_acceleration_base: [m/s², rad/s², base axes] for the predicted
            feed-forward (`ControllerParams.servo_model`); None = constant velocity.
    """

    stamp_s: float
    base_T_tcp: pin.SE3
    linear_velocity_base: np.ndarray = field(default_factory=lambda: np.zeros(3))
    angular_velocity_base: np.ndarray = field(default_factory=lambda: np.zeros(3))
    linear_acceleration_base: np.ndarray | None = None
    angular_acceleration_base: np.ndarray | None = None


@dataclass(frozen=True)
class ControllerParams:
    """Parameters of the control logic.

    Attributes:
        cycle_s: control period [s] (500 Hz).
        stale_timeout_s: a target older than this is stale → hold [s].
        workspace_min_m, workspace_max_m: allowed TCP box in the base frame [m] (checked on the extrapolated
            target).
        feedforward_s: horizon added to the target's age for extrapolation [s]; default = the sim servo lag
            (lookahead 0.1 s + 1/gain) plus ≈ 2 cycles of solver/transport delay.
        max_extrapolation_s: cap on the total extrapolation (age + feed-forward) [s].
        hold_deceleration_scale: fraction of the joint acceleration limits used when stopping [-].
        servo_model: the identified servo lag model (`orbitemu identify`, lab file `[robot.servo]`): when set,
            the *predicted* feed-forward replaces the extrapolation by ``feedforward_s`` (services.core.
            feedforward: prediction to now, servo inverse, VFDM convergence); None = extrapolation (default).
        reconverge_speed_mps, reconverge_rate_radps: bounds of the re-convergence reference (resume after a pause
            or an e-stop: `services.controller.reconverge`) [m/s], [rad/s].
        reconverge_tolerance_m, reconverge_tolerance_rad: "converged" within these of the goal [m], [rad].
        reconverge_accel_time_s: the reference reaches its full speed (and brakes) within this time [s].
    """

    cycle_s: float = 0.002
    stale_timeout_s: float = 0.1
    workspace_min_m: tuple[float, float, float] = (-1.3, -1.3, -0.5)
    workspace_max_m: tuple[float, float, float] = (1.3, 1.3, 1.5)
    feedforward_s: float = 0.1073
    max_extrapolation_s: float = 0.3
    hold_deceleration_scale: float = 1.0
    servo_model: ServoModel | None = None
    reconverge_speed_mps: float = 0.02
    reconverge_rate_radps: float = 0.2
    reconverge_tolerance_m: float = 0.001
    reconverge_tolerance_rad: float = 0.01
    reconverge_accel_time_s: float = 0.25


@dataclass(frozen=True)
class ControlOutput:
    """Result of one control cycle.

    Attributes:
        q_cmd: joint set-point [rad] (always finite).
        dq_cmd: joint set-point velocity [rad/s].
        mode: "tracking" or "holding".
        hold_reason: one of :data:`HOLD_REASONS` ("" while tracking).
        target_tracked: the extrapolated target pose actually tracked (None if none).
        position_error_m: TCP position error at the measured joints vs the tracked target [m] (0 if none).
        rotation_error_rad: TCP rotation error at the measured joints [rad] (0 if none).
        limited: the solver's set-point limiter was active.
        safety_limit_stop: holding because of the workspace box or a joint limit (paper's "safety limit stop").
        estop_latched: the e-stop is latched (release with :meth:`ControllerCore.release_estop`).
        message: human-readable detail.
    """

    q_cmd: np.ndarray
    dq_cmd: np.ndarray
    mode: Mode
    hold_reason: str
    target_tracked: pin.SE3 | None
    position_error_m: float
    rotation_error_rad: float
    limited: bool = False
    safety_limit_stop: bool = False
    estop_latched: bool = False
    message: str = ""


def extrapolate_target(target: Target, horizon_s: float) -> pin.SE3:
    """Pose of ``target`` ``horizon_s`` seconds after its stamp, at constant velocity (rotation via exp3)."""
    M = target.base_T_tcp
    p = M.translation + np.asarray(target.linear_velocity_base, dtype=float) * horizon_s
    R = pin.exp3(np.asarray(target.angular_velocity_base, dtype=float) * horizon_s) @ M.rotation
    return pin.SE3(R, p)


class ControllerCore:
    """Per-robot control logic (see module docstring).

    Args:
        model: the UR10e model (TCP frame, limits).
        solver: the IK solver (VFDM or a baseline).
        params: control-logic parameters.
    """

    def __init__(self, model: Ur10eModel, solver: IKSolver, params: ControllerParams | None = None) -> None:
        self.model = model
        self.solver = solver
        self.params = params if params is not None else ControllerParams()
        self._data = model.model.createData()
        self._ws_min = np.array(self.params.workspace_min_m, dtype=float)
        self._ws_max = np.array(self.params.workspace_max_m, dtype=float)
        self._estop_latched = False
        self._q_cmd: np.ndarray | None = None
        self._dq_cmd: np.ndarray | None = None
        self._tracking = False
        self._last_reason = "no_target"  # why the last hold happened (reported while a stop completes)
        self._reconvergence: Reconvergence | None = None
        self._ws_min_f = tuple(self._ws_min.tolist())
        self._ws_max_f = tuple(self._ws_max.tolist())
        # The VFDM's first internal step computes the TCP pose and Jacobian at the measured joints: reuse them for
        # `measured_kinematics` when its model has this model's kinematics (then they are the same numbers).
        self._solver_kinematics = None
        if isinstance(solver, VfdmSolver) and _same_kinematics(
            model.model, solver.virtual.model, model.tcp_frame_id, solver.virtual.tcp_frame_id
        ):
            self._solver_kinematics = solver.kinematics_at
        self._k_conv = (1.0, 1.0)
        self._ff_kernel: ff.CommandKernel | None = None
        self._goal: pin.SE3 | None = None
        self._eye3, self._zero3 = np.eye(3), np.zeros(3)
        self._update_convergence()

    def _update_convergence(self) -> None:
        """Convergence gains 1/(1 − ρ) of the paper-variant VFDM for its current gains (services.core.feedforward,
        item 3); (1, 1) for other solvers (their own convergence is not this model's)."""
        s = self.solver
        if not (isinstance(s, VfdmSolver) and s.params.variant == "paper"):
            self._k_conv = (1.0, 1.0)
            return
        g, dt = s.gains, float(s.params.internal_dt_s)  # type: ignore[arg-type]
        self._k_conv = (ff.convergence_gain(ff.residual_fraction(g.p_translation, g.error_scale, dt, g.iterations)),
                        ff.convergence_gain(ff.residual_fraction(g.p_rotation, g.error_scale, dt, g.iterations)))

    # -- public helpers ------------------------------------------------------------------------------------
    @property
    def gains(self) -> IKGains:
        """The solver's gains."""
        return self.solver.gains

    def set_gains(self, gains: IKGains | None = None, **changes: float) -> IKGains:
        """Change the solver's gains live (P, D, error scale, iterations)."""
        out = self.solver.set_gains(gains, **changes)
        self._update_convergence()
        return out

    @property
    def estop_latched(self) -> bool:
        """True while the e-stop is latched."""
        return self._estop_latched

    def release_estop(self) -> None:
        """Release the latched e-stop (tracking resumes at the next update with a valid target)."""
        self._estop_latched = False

    def tcp_pose(self, q: np.ndarray) -> pin.SE3:
        """base_T_tcp at joints ``q`` [rad]."""
        pin.framesForwardKinematics(self.model.model, self._data, np.asarray(q, dtype=float))
        return self._data.oMf[self.model.tcp_frame_id].copy()

    def tcp_twist(self, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP (linear [m/s], angular [rad/s]) velocity in base axes at joints q, dq."""
        J = pin.computeFrameJacobian(
            self.model.model, self._data, np.asarray(q, dtype=float), self.model.tcp_frame_id,
            pin.ReferenceFrame.LOCAL_WORLD_ALIGNED,
        )
        v = J @ np.asarray(dq, dtype=float)
        return v[:3].copy(), v[3:].copy()

    def measured_kinematics(self, q: np.ndarray) -> tuple[PoseFloats, np.ndarray]:
        """(base_T_tcp as plain floats, TCP Jacobian in base axes (LOCAL_WORLD_ALIGNED)) at joints ``q`` [rad].

        The same numbers as :meth:`tcp_pose` and the Jacobian of :meth:`tcp_twist`; taken from this cycle's solver
        run when it started at exactly ``q``, else one pinocchio call (pose and Jacobian together). The Jacobian
        may be shared: do not modify it.
        """
        q = np.asarray(q, dtype=float)
        if self._solver_kinematics is not None:
            kin = self._solver_kinematics(q)
            if kin is not None:
                return kin
        J = pin.computeFrameJacobian(
            self.model.model, self._data, q, self.model.tcp_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        M = self._data.oMf[self.model.tcp_frame_id]  # = framesForwardKinematics' placement, bit for bit
        return (tuple(M.rotation.reshape(9).tolist()), tuple(M.translation.tolist())), J

    # -- the cycle -----------------------------------------------------------------------------------------
    def update(
        self,
        now_s: float,
        q_measured: np.ndarray,
        target: Target | None,
        estop: bool,
        protective_stop: bool = False,
        hold: str = "",
        dq_measured: np.ndarray | None = None,
        converge: bool = False,
    ) -> ControlOutput:
        """One control cycle at time ``now_s`` [s] from the measured joints [rad].

        ``hold``: a reason to hold from outside the controller (e.g. "paused": the scenario clock is stopped);
        empty to track. ``dq_measured``: the measured joint velocities [rad/s], for the K_D term of the paper
        variant (ė = target velocity − measured TCP velocity; ignored while K_D = 0). ``converge``: the scenario
        is resuming: move onto the target's pose (not extrapolated) at the bounded re-convergence speed, mode
        "converging", hold reason "reconverging" then "converged".
        """
        q_meas = np.asarray(q_measured, dtype=float)
        meas_finite = all_finite(q_meas)
        if self._q_cmd is None or self._dq_cmd is None:
            start = q_meas if meas_finite else np.zeros(self.model.nq)
            self._q_cmd = start.copy()
            self._dq_cmd = np.zeros_like(start)
        if estop:
            self._estop_latched = True
        if not converge:
            self._reconvergence = None
        if not meas_finite:
            return self._hold("solver_fault", None, "non-finite measured joints")
        if self._estop_latched:
            return self._hold("estop", None, "e-stop latched")
        if protective_stop:
            self._q_cmd = q_meas.copy()  # the robot stopped itself: follow it, do not pull
            self._dq_cmd = np.zeros_like(q_meas)
            return self._hold("protective_stop", None, "robot protective stop")
        if hold:
            return self._hold(hold, None, f"held: {hold}")
        if target is None:
            return self._hold("no_target", None, "no target received")
        age_s = now_s - target.stamp_s
        if age_s > self.params.stale_timeout_s:
            return self._hold("stale_target", None, f"target age {age_s:.3f} s > {self.params.stale_timeout_s} s")
        if not _target_finite(target):
            return self._hold("solver_fault", None, "non-finite target")
        if converge:
            return self._reconverge(q_meas, target.base_T_tcp)
        servo = self.params.servo_model
        if servo is None:
            horizon = min(age_s + self.params.feedforward_s, self.params.max_extrapolation_s)
            tracked = extrapolate_target(target, horizon)
            v_pred, w_pred = target.linear_velocity_base, target.angular_velocity_base
        else:
            tracked, v_pred, w_pred = self._predicted_command(target, age_s, servo, q_meas, dq_measured)
        p = tracked.translation
        if _outside_box(p, self._ws_min_f, self._ws_max_f):
            return self._hold(
                "workspace_limit", tracked, f"target {np.round(p, 4).tolist()} outside workspace box", q_meas
            )
        if not self._tracking:
            if float(np.max(np.abs(self._dq_cmd))) > 0.0:
                return self._hold(self._last_reason, tracked, "stopping before resuming", q_meas)
            self.solver.reset(self._q_cmd)
        if servo is not None and self._goal is not None:
            goal = self._goal  # the compiled path computed it with the command
        else:
            goal = self._solver_goal(tracked, q_meas, v_pred, w_pred, dq_measured, servo is not None)
        if servo is not None and isinstance(self.solver, VfdmSolver):
            result = self.solver.solve(q_meas, goal, self.params.cycle_s, moving_target=True)
        else:
            result = self.solver.solve(q_meas, goal, self.params.cycle_s)
        if not result.finite:
            return self._hold("solver_fault", tracked, result.message, q_meas)
        if result.joint_limit_clamped:
            if self._tracking:
                self._tracking = False
            return self._hold("joint_limit", tracked, "target needs a joint beyond its limit", q_meas)
        self._tracking = True
        self._last_reason = ""
        self._q_cmd = result.q_cmd.copy()
        self._dq_cmd = result.dq_cmd.copy()
        return ControlOutput(
            q_cmd=result.q_cmd.copy(),
            dq_cmd=result.dq_cmd.copy(),
            mode="tracking",
            hold_reason="",
            target_tracked=tracked,
            position_error_m=result.position_error_m,
            rotation_error_rad=result.rotation_error_rad,
            limited=result.limited,
            estop_latched=False,
            message=result.message,
        )

    def _predicted_command(
        self, target: Target, age_s: float, servo: ServoModel, q_meas: np.ndarray, dq_measured: np.ndarray | None
    ) -> tuple[pin.SE3, np.ndarray, np.ndarray]:
        """The predicted feed-forward's command (services.core.feedforward items 1–2): the target predicted to
        now at constant acceleration, then the servo inverse; returns it with the predicted velocities. Without
        a D term the compiled form (`feedforward.CommandKernel`) also computes the solver's goal (item 3) into
        `self._goal`; else `_goal` is None and `_solver_goal` runs."""
        self._goal = None
        g = self.solver.gains
        if not (g.d_translation > 0.0 or g.d_rotation > 0.0) or dq_measured is None:
            return self._predicted_command_compiled(target, age_s, servo, q_meas)
        M = target.base_T_tcp
        zero = np.zeros(3)
        a = target.linear_acceleration_base if target.linear_acceleration_base is not None else zero
        alpha = target.angular_acceleration_base if target.angular_acceleration_base is not None else zero
        h = min(max(age_s, 0.0), self.params.max_extrapolation_s)
        p, R, v, w = ff.predict(M.translation, M.rotation, np.asarray(target.linear_velocity_base, float),
                                np.asarray(target.angular_velocity_base, float), np.asarray(a, float),
                                np.asarray(alpha, float), h)
        return ff.servo_command(p, R, v, w, a, alpha, servo), v, w

    def _predicted_command_compiled(
        self, target: Target, age_s: float, servo: ServoModel, q_meas: np.ndarray
    ) -> tuple[pin.SE3, np.ndarray, np.ndarray]:
        """`_predicted_command` and the convergence goal in one compiled call (the same formulas)."""
        kern = self._ff_kernel
        if kern is None:
            kern = self._ff_kernel = ff.CommandKernel()
        M = target.base_T_tcp
        a = target.linear_acceleration_base
        alpha = target.angular_acceleration_base
        k_t, k_r = self._k_conv
        conv = k_t != 1.0 or k_r != 1.0
        if conv:
            fk = self.solver.kernel.fk_jacobian if isinstance(self.solver, VfdmSolver) and self.solver.kernel else None
            if fk is not None:
                R_meas, p_meas, _ = fk(q_meas)
            else:
                pin.framesForwardKinematics(self.model.model, self._data, q_meas)
                Mm = self._data.oMf[self.model.tcp_frame_id]
                R_meas, p_meas = np.ascontiguousarray(Mm.rotation), np.array(Mm.translation)
        else:
            R_meas, p_meas = self._eye3, self._zero3
        h = min(max(age_s, 0.0), self.params.max_extrapolation_s)
        f64 = np.float64
        kern(np.ascontiguousarray(M.translation, f64), np.ascontiguousarray(M.rotation, f64),
             np.ascontiguousarray(target.linear_velocity_base, f64),
             np.ascontiguousarray(target.angular_velocity_base, f64),
             self._zero3 if a is None else np.ascontiguousarray(a, f64),
             self._zero3 if alpha is None else np.ascontiguousarray(alpha, f64),
             h, servo.lag_s, servo.lag2_s2, conv, R_meas, p_meas, k_t, k_r)
        tracked = pin.SE3(kern.cmd_R.copy(), kern.cmd_p.copy())
        self._goal = pin.SE3(kern.goal_R.copy(), kern.goal_p.copy()) if conv else tracked
        return tracked, kern.v.copy(), kern.w.copy()

    def _solver_goal(self, cmd: pin.SE3, q_meas: np.ndarray, v: np.ndarray, w: np.ndarray,
                     dq_measured: np.ndarray | None, converge: bool) -> pin.SE3:
        """What the solver is handed for the command `cmd`: with K_D > 0 in the paper variant, `cmd` shifted by
        (K_D/K_P)·ė, ė = target velocity − measured TCP velocity (Eq. 13's D term: the VFDM then settles where
        K_P·e + K_D·ė = 0); with `converge` (the predicted feed-forward) the VFDM's error scaled by its
        convergence gains (feedforward item 3). `cmd` itself when neither applies (the default)."""
        k_t, k_r = self._k_conv if converge else (1.0, 1.0)
        g = self.solver.gains
        use_d = (dq_measured is not None and isinstance(self.solver, VfdmSolver)
                 and self.solver.params.variant == "paper" and (g.d_translation > 0.0 or g.d_rotation > 0.0))
        if k_t == 1.0 and k_r == 1.0 and not use_d:
            return cmd
        pin.framesForwardKinematics(self.model.model, self._data, q_meas)
        Mm = self._data.oMf[self.model.tcp_frame_id]
        p_meas, R_meas = Mm.translation.copy(), Mm.rotation.copy()
        if use_d:
            cmd = self._d_shift(cmd, q_meas, np.asarray(dq_measured, float), np.asarray(v, float),
                                np.asarray(w, float))
        return ff.convergence_target(cmd, p_meas, R_meas, k_t, k_r)

    def _d_shift(self, cmd: pin.SE3, q: np.ndarray, dq: np.ndarray, v: np.ndarray, w: np.ndarray) -> pin.SE3:
        """Eq. (13)'s D term for the paper variant as a shift of the target by (K_D/K_P)·ė (per part; a part with
        K_P = 0 gets none)."""
        g = self.solver.gains
        J = pin.computeFrameJacobian(self.model.model, self._data, q, self.model.tcp_frame_id,
                                     pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        tw = J @ dq
        de_p, de_r = v - tw[:3], w - tw[3:]
        kt = g.d_translation / g.p_translation if g.p_translation > 0.0 else 0.0
        kr = g.d_rotation / g.p_rotation if g.p_rotation > 0.0 else 0.0
        return pin.SE3(pin.exp3(kr * de_r) @ cmd.rotation, cmd.translation + kt * de_p)

    def _reconverge(self, q_meas: np.ndarray, goal: pin.SE3) -> ControlOutput:
        """One cycle of re-convergence onto `goal`: the solver tracks a bounded-speed reference from the TCP's pose
        at the start (`Reconvergence`); "converged" once the reference is there and the TCP within tolerance."""
        p = self.params
        if _outside_box(goal.translation, self._ws_min_f, self._ws_max_f):
            return self._hold("workspace_limit", goal, f"target {np.round(goal.translation, 4).tolist()} outside "
                              "workspace box", q_meas)
        assert self._q_cmd is not None and self._dq_cmd is not None  # set by `update` before it calls this
        if not self._tracking:
            if float(np.max(np.abs(self._dq_cmd))) > 0.0:
                return self._hold(self._last_reason, goal, "stopping before re-converging", q_meas)
            self.solver.reset(self._q_cmd)
        rc = self._reconvergence
        if rc is None or not (np.array_equal(rc.goal.translation, goal.translation)
                              and np.array_equal(rc.goal.rotation, goal.rotation)):
            start = rc.pose() if rc is not None else self.tcp_pose(q_meas)  # a new goal: on from the reference
            rc = self._reconvergence = Reconvergence(start, goal, p.reconverge_speed_mps, p.reconverge_rate_radps,
                                                     p.reconverge_accel_time_s)
        ref = rc.step(p.cycle_s)
        result = self.solver.solve(q_meas, ref, p.cycle_s)
        if not result.finite:
            return self._hold("solver_fault", ref, result.message, q_meas)
        if result.joint_limit_clamped:
            return self._hold("joint_limit", ref, "re-convergence needs a joint beyond its limit", q_meas)
        self._tracking = True
        self._last_reason = ""
        self._q_cmd = result.q_cmd.copy()
        self._dq_cmd = result.dq_cmd.copy()
        M = self.tcp_pose(q_meas)
        err_p = float(np.linalg.norm(goal.translation - M.translation))
        err_r = float(np.linalg.norm(pin.log3(goal.rotation @ M.rotation.T)))
        converged = rc.done and err_p <= p.reconverge_tolerance_m and err_r <= p.reconverge_tolerance_rad
        return ControlOutput(
            q_cmd=result.q_cmd.copy(),
            dq_cmd=result.dq_cmd.copy(),
            mode="converging",
            hold_reason="converged" if converged else "reconverging",
            target_tracked=ref,
            position_error_m=err_p,
            rotation_error_rad=err_r,
            limited=result.limited,
            message=f"re-converging: {err_p * 1e3:.2f} mm, {math.degrees(err_r):.2f} deg from the paused target",
        )

    def _hold(
        self, reason: str, tracked: pin.SE3 | None, message: str, q_meas: np.ndarray | None = None
    ) -> ControlOutput:
        """Decelerate the commanded trajectory to rest within the acceleration limits and stay there."""
        assert self._q_cmd is not None and self._dq_cmd is not None
        self._tracking = False
        self._last_reason = reason
        dt = self.params.cycle_s
        a_max = self.model.ddq_max_rad_s2 * self.params.hold_deceleration_scale
        dv = -self._dq_cmd
        over = np.abs(dv) > a_max * dt
        scale = 1.0 if not np.any(over) else float(np.min(a_max[over] * dt / np.abs(dv[over])))
        self._dq_cmd = self._dq_cmd + scale * dv  # uniform: the joints stop together, on the path
        self._q_cmd = self._q_cmd + self._dq_cmd * dt
        err_p = err_r = 0.0
        if tracked is not None and q_meas is not None:
            M = self.tcp_pose(q_meas)
            err_p = float(np.linalg.norm(tracked.translation - M.translation))
            err_r = float(np.linalg.norm(pin.log3(tracked.rotation @ M.rotation.T)))
        return ControlOutput(
            q_cmd=self._q_cmd.copy(),
            dq_cmd=self._dq_cmd.copy(),
            mode="holding",
            hold_reason=reason,
            target_tracked=tracked,
            position_error_m=err_p,
            rotation_error_rad=err_r,
            safety_limit_stop=reason in ("workspace_limit", "joint_limit"),
            estop_latched=self._estop_latched,
            message=message,
        )


def make_solver(
    name: str,
    model: Ur10eModel,
    gains: IKGains | None = None,
    vfdm_params: VfdmParams | None = None,
    baseline_params: BaselineParams | None = None,
) -> IKSolver:
    """Build an IK solver by name: "vfdm" (Table 1 gains by default), "pinv", "dls" or "transpose" (raw)."""
    if name == "vfdm":
        return VfdmSolver(model.model, model.tcp_frame_id, model.limits, gains, vfdm_params)
    if name in ("pinv", "dls", "transpose"):
        bp = dataclasses.replace(baseline_params or BaselineParams(), method=cast(Method, name))
        return BaselineSolver(model.model, model.tcp_frame_id, model.limits, gains, bp)
    raise ValueError(f"unknown solver {name!r}; valid: vfdm, pinv, dls, transpose")


def _outside_box(p: np.ndarray, lo: tuple[float, ...], hi: tuple[float, ...]) -> bool:
    """``np.any(p < lo) or np.any(p > hi)`` (plain-float comparisons: the same ones)."""
    if type(p) is np.ndarray and p.shape == (len(lo),) == (len(hi),) and p.dtype == np.float64:
        return any([x < a or x > b for x, a, b in zip(p.tolist(), lo, hi, strict=True)])
    return bool(np.any(p < np.asarray(lo)) or np.any(p > np.asarray(hi)))


def _same_kinematics(a: pin.Model, b: pin.Model, frame_a: int, frame_b: int) -> bool:
    """True if frame ``frame_a`` of ``a`` and ``frame_b`` of ``b`` have the same forward kinematics and Jacobian,
    computed with the same arithmetic: same joint tree, joint types (axis-aligned ones only) and placements, and
    the same frame placement on the same parent joint (inertias do not enter the kinematics)."""
    try:
        if a.nq != b.nq or a.nv != b.nv or a.njoints != b.njoints or list(a.parents) != list(b.parents):
            return False
        aligned = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelPX", "JointModelPY", "JointModelPZ"}
        for i in range(1, a.njoints):
            ja, jb = a.joints[i], b.joints[i]
            if ja.shortname() != jb.shortname() or ja.shortname() not in aligned:
                return False
            if ja.idx_q != jb.idx_q or ja.idx_v != jb.idx_v:
                return False
            if a.jointPlacements[i].homogeneous.tobytes() != b.jointPlacements[i].homogeneous.tobytes():
                return False
        fa, fb = a.frames[frame_a], b.frames[frame_b]
        return bool(
            fa.parentJoint == fb.parentJoint
            and fa.placement.homogeneous.tobytes() == fb.placement.homogeneous.tobytes()
        )
    except (AttributeError, IndexError, RuntimeError, TypeError, ValueError):
        return False


def _target_finite(target: Target) -> bool:
    M = target.base_T_tcp
    # Fast path: a finite sum of the entries means every entry is finite.
    v, w = target.linear_velocity_base, target.angular_velocity_base
    if (type(v) is np.ndarray and type(w) is np.ndarray and v.dtype == w.dtype == np.float64
            and v.ndim == w.ndim == 1):
        stamp = target.stamp_s
        total = (stamp if type(stamp) is float else math.nan) + float(M.homogeneous.sum())
        if math.isfinite(total + sum(v.tolist()) + sum(w.tolist())):
            return True
    return bool(
        np.isfinite(target.stamp_s)
        and np.all(np.isfinite(M.translation))
        and np.all(np.isfinite(M.rotation))
        and np.all(np.isfinite(target.linear_velocity_base))
        and np.all(np.isfinite(target.angular_velocity_base))
    )
