"""The controller node: satellite state (R) → TCP target (base) → VFDM → joint set-points → robot (paper Fig. 3).

Transport-agnostic (live `controller` service over Zenoh, or `orbitemu simulate` in-process). One node per robot.
The frame-transformation block of Fig. 3 is `base_T_R` from the lab calibration; the satellite's velocity is
carried along for the latency feed-forward in `ControllerCore`. Parameters come in as a `ControllerPlan`
(`services.plan`): solver, gains, safety box, initial pose, backend.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Sequence

import numpy as np
import pinocchio as pin

from services.controller.approach import (
    AT_START_POSITION_M,
    AT_START_ROTATION_RAD,
    ApproachPlan,
    plan_approach,
    pose_error,
)
from services.controller.backends.base import RobotBackend, RobotMeasurement
from services.controller.core import ControllerCore, ControlOutput, Target, make_solver
from services.controller.ur10e import Ur10eModel, build_ur10e
from services.core.frames import pose_mul, pose_of_se3, quat_of_rotation
from services.core.ik import IKSolver
from services.estop_latch import newest, serve_estop_latch
from services.interfaces.convert import gains_changes, gains_msg, pose_msg, pose_se3, twist_msg, vec
from services.interfaces.keys import Keys
from services.interfaces.messages import (
    ApproachReply,
    ApproachRequest,
    EStop,
    GainsReply,
    GainsRequest,
    Pose,
    Quaternion,
    RobotState,
    RobotTarget,
    SatelliteState,
    Time,
    Vector3,
)
from services.plan import ControllerPlan, RunPlan, ScenarioVersion
from services.reload import PlanLoader, PlanServer, serve_plan
from services.runtime.bus import Bus, Latest, Received
from services.runtime.service import Node, arrived_this_period
from services.scenario_loader import ScenarioLoader

log = logging.getLogger("orbitemu.controller")

#: Publish the tracked target every N control cycles (state goes out every cycle).
TARGET_EVERY = 5
#: Run states of the ODS in which the controller holds instead of tracking.
HOLD_RUN_STATES = ("paused", "stopped")
#: A robot whose joints turn faster than this is moving: it does not switch scenario [rad/s].
MOVING_RAD_S = 1e-3
#: How far a satellite state's stamp may lie after its receipt [s]: the two lab machines' clocks agree to well
#: under a millisecond when synchronised (docs/fault_tolerance.md); more is a wrong clock or a forged stamp.
STAMP_AHEAD_TOLERANCE_S = 0.05
#: How far before its receipt a stamp may lie and still be a plausible clock [s] (older but plausible states
#: are accepted and held as stale by the core; this bound only flags absurd clocks).
STAMP_BEHIND_TOLERANCE_S = 10.0
#: The liveliness identity of the only publisher of satellite states.
ODS_PEER = ("ods", "ods")
#: Run state of the ODS while a resume waits for the robots: move onto the paused pose at the bounded speed.
RESUMING_RUN_STATE = "resuming"


def solver_for(plan: ControllerPlan, model: Ur10eModel) -> IKSolver:
    """The solver the plan names, with its gains and parameters. On a robot the classical solvers get the same
    set-point limiter as the VFDM (never raw set-points: `SolverPlan.baseline`)."""
    sp = plan.solver
    return make_solver(sp.name, model, sp.gains, sp.vfdm, sp.baseline)


def pose_msg_floats(P: tuple[tuple[float, ...], tuple[float, ...]]) -> Pose:
    """Plain-float pose (row-major rotation 9-tuple, translation) → Pose: ``pose_msg`` of the same SE3, bit for bit
    (the same quaternion formula, `quat_of_rotation`), without building the SE3."""
    x, y, z = P[1]
    qx, qy, qz, qw = quat_of_rotation(P[0])  # type: ignore[arg-type]
    return Pose(position=Vector3(x, y, z), orientation=Quaternion(qx, qy, qz, qw))


def initial_joints(model: Ur10eModel, base_T_tcp: pin.SE3, seed: np.ndarray, iterations: int = 400) -> np.ndarray:
    """Joints that put the TCP at `base_T_tcp`, from `seed` (damped least squares, pinocchio Jacobians).

    Used once at start-up to place a simulated robot at its satellite's initial pose (a real robot is moved
    there by the controller itself). Raises ValueError if the pose is not reached within 0.1 mm / 1 mrad.
    """
    m, d = model.model, model.model.createData()
    q = np.array(seed, float)
    damping = 1e-4
    for _ in range(iterations):
        pin.framesForwardKinematics(m, d, q)
        err = pin.log6(d.oMf[model.tcp_frame_id].actInv(base_T_tcp)).vector  # in TCP frame
        if np.linalg.norm(err[:3]) < 1e-7 and np.linalg.norm(err[3:]) < 1e-7:
            break
        J = pin.computeFrameJacobian(m, d, q, model.tcp_frame_id, pin.ReferenceFrame.LOCAL)
        dq = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), err)
        q = np.clip(q + dq, model.q_min_rad, model.q_max_rad)
    pin.framesForwardKinematics(m, d, q)
    err = pin.log6(d.oMf[model.tcp_frame_id].actInv(base_T_tcp)).vector
    if np.linalg.norm(err[:3]) > 1e-4 or np.linalg.norm(err[3:]) > 1e-3:
        raise ValueError(
            f"initial pose not reachable from seed {np.round(seed, 3).tolist()} "
            f"(left {np.linalg.norm(err[:3]) * 1e3:.1f} mm, {np.degrees(np.linalg.norm(err[3:])):.2f} deg)"
        )
    return q


class ControllerNode(Node):
    """One robot's controller: ODS target in, joint set-points out, robot state published."""

    service = "controller"

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        plan: ControllerPlan,
        backend_factory: Callable[[Ur10eModel, np.ndarray], RobotBackend],
        loader: PlanLoader | None = None,
    ) -> None:
        """`backend_factory(model, q0)`: the robot; `loader`: where a reload reads another scenario's run plan
        (`services.reload`; default: the shipped scenarios, in their own lab)."""
        self.bus, self.keys = bus, keys
        robot_id = plan.robot_id
        self.ident = robot_id
        self._sat_states: dict[str, Latest[SatelliteState]] = {}
        self._version = plan.scenario
        #: the scenario loaded last does not use this robot: hold, track nothing
        self.unassigned = False
        self._configure(plan)
        self._servo_backlog_s = 0.0
        seed = np.asarray(plan.q_seed_rad, float)
        base_T_tcp0 = self.base_T_R * pose_se3(
            pose_msg(pin.SE3(pin.Quaternion(np.asarray(plan.initial_orientation_xyzw)).matrix(),
                             np.asarray(plan.initial_position_m, float)))
        )
        q0 = initial_joints(self.model, base_T_tcp0, seed) if plan.start_at_target else seed
        self.backend: RobotBackend = backend_factory(self.model, q0)
        self._estop = bus.latest(keys.estop, EStop)
        self._recalled_estop: EStop | None = None  # the lab's e-stop as the peers knew it at start (`recall_estop`)
        serve_estop_latch(bus, keys, "controller", robot_id, self.last_estop)
        self._pub_state = bus.publisher(keys.robot_state(robot_id))
        self._pub_target = bus.publisher(keys.robot_target(robot_id))
        bus.queryable(keys.robot_gains(robot_id), GainsRequest, self.gains_query,
                      reject=lambda reason: GainsReply(ok=False, gains=gains_msg(self.solver.gains), message=reason))
        bus.queryable(keys.robot_approach(robot_id), ApproachRequest, self.approach_query)
        self._init_safe_start(q0)
        #: The one load path of a reload: allowed files, read off the loop (`services.reload`).
        self.plans = PlanServer(bus, loader or ScenarioLoader())
        serve_plan(bus, keys, self, self.plans)
        self.cycle = 0
        self.overruns = 0
        self._last_ns: int | None = None
        self._estop_engaged = False
        self._last_wrench_stamp = -1
        self.latency_s = 0.0
        self.last_output: ControlOutput | None = None
        self._mode, self._reason = "holding", "no_target"
        log.info("controller ready", extra={"robot": robot_id, "satellite": self.sat_id, "scenario":
                                            plan.scenario.label(), "solver": self.solver.name,
                                            "q0": np.round(q0, 4).tolist(),
                                            "servo_model": repr(plan.control.servo_model)})

    def _configure(self, plan: ControllerPlan) -> None:
        """Everything that follows from the plan: frames, model, solver, control logic, the satellite followed."""
        self.plan = plan
        self.phase_s = plan.phase_s
        self.sat_id = plan.sat_id
        self.rate_hz = plan.rate_hz
        self.cycle_s = 1.0 / self.rate_hz
        self.base_T_R = plan.base_T_R
        self.R_T_base = self.base_T_R.inverse()
        # Constant pieces of the frame transformations, cached (the arrays are pinocchio's own, so the products
        # with them are computed exactly as before).
        self._base_R_R = self.base_T_R.rotation
        self._R_R_base = self.R_T_base.rotation
        self._R_T_base_f = pose_of_se3(self.R_T_base)
        self._zeros3 = np.zeros(3)
        self.model = build_ur10e(plan.flange_T_com)
        self._data = self.model.model.createData()
        self.solver = solver_for(plan, self.model)
        self.core = ControllerCore(self.model, self.solver, plan.control)
        old = getattr(self, "_sat_state", None)
        latest = self._sat_states.get(self.sat_id)
        if latest is None:
            latest = self._sat_states[self.sat_id] = self.bus.latest(self.keys.sat_state(self.sat_id),
                                                                     SatelliteState)
            latest.validate = self._plausible  # every state checked at its receipt
        if old is not None and old is not latest:
            latest.notify = old.notify  # the live loop's wake-up follows the satellite
        self._sat_state = latest

    # ---- the run plan (services.reload) ----------------------------------------------------------------------
    def plan_version(self) -> ScenarioVersion:
        """The scenario version this controller runs."""
        return self._version

    def check_reload(self, plan: RunPlan) -> str:
        """Refuse while the robot moves: tracking a running scenario, or its joints still turning."""
        if f"controller/{self.ident}" in plan.problems:
            return plan.problems[f"controller/{self.ident}"]
        rec = self._sat_state.get()
        if self._mode == "tracking" and rec is not None and rec.msg.run_state == "running" and not self.unassigned:
            return f"robot {self.ident} is tracking a running scenario: pause or stop it first"
        dq = self.backend.read().dq
        if float(np.max(np.abs(dq))) > MOVING_RAD_S:
            return f"robot {self.ident} is moving (|dq| up to {float(np.max(np.abs(dq))):.3f} rad/s)"
        cp = plan.controllers.get(self.ident)
        if cp is not None and cp.rate_hz != self.rate_hz:
            return f"robot {self.ident}: the new scenario's rate {cp.rate_hz:g} Hz needs a restart"
        return ""

    def apply_reload(self, plan: RunPlan) -> str:
        """Take the new plan (the robot stays where it is: the controller drives it to the new target), or hold
        if the new scenario does not use this robot."""
        self._version = plan.scenario
        cp = plan.controllers.get(self.ident)
        if cp is None:
            self.unassigned = True
            return f"robot {self.ident} is not used by {plan.scenario.name}: holding"
        self.unassigned = False
        self._configure(cp)
        return ""

    # ---- the lab's e-stop latch (services.estop_latch) ---------------------------------------------------------
    def last_estop(self) -> EStop | None:
        """The newest e-stop message this controller knows of (what it answers a late joiner)."""
        rec = self._estop.get()
        return newest(rec.msg if rec is not None else None, self._recalled_estop)

    def recall_estop(self, msg: EStop | None) -> None:
        """Start latched if the lab's e-stop is engaged (`msg`: the peers' newest e-stop message, before the loop
        runs): a controller (re)started during an e-stop never tracks; only a release moves it on."""
        if msg is None:
            return
        self._recalled_estop = msg
        if msg.engaged and not self._estop_engaged:
            self._estop_engaged = True
            log.warning("e-stop engaged (recalled at start)", extra={"source": msg.source, "reason": msg.reason})

    # ---- gains queryable ---------------------------------------------------------------------------------------
    def gains_query(self, req: GainsRequest) -> GainsReply:
        """get / set P, D (translation, rotation), error scale, iterations; replies with the gains in force."""
        if req.op == "get":
            return GainsReply(ok=True, gains=gains_msg(self.solver.gains))
        if req.op != "set":
            return GainsReply(ok=False, gains=gains_msg(self.solver.gains), message="op must be get or set")
        changes = gains_changes(req)
        try:
            new = self.core.set_gains(None, **changes)
        except (ValueError, TypeError) as err:
            return GainsReply(ok=False, gains=gains_msg(self.solver.gains), message=str(err))
        log.info("gains changed", extra={"robot": self.ident, **{k: v for k, v in changes.items()}})
        return GainsReply(ok=True, gains=gains_msg(new))

    # ---- the cycle --------------------------------------------------------------------------------------------
    def _target(self, st: SatelliteState, recv_ns: int | None = None) -> Target:
        """The satellite state as a TCP target in the base frame. Its velocity feeds the latency feed-forward
        only while the scenario clock runs: a loaded or paused satellite does not move. The target is valid at
        its stamp, but never later than its receipt: a stamp from the future cannot make it fresher."""
        R = self._base_R_R
        moving = st.run_state == "running"
        la, aa = st.linear_acceleration, st.angular_acceleration
        use_acc = moving and self.core.params.servo_model is not None and la is not None and aa is not None
        stamp_ns = st.timestamp.to_ns()
        return Target(
            stamp_s=st.timestamp.to_s() if recv_ns is None or stamp_ns <= recv_ns else recv_ns * 1e-9,
            base_T_tcp=self.base_T_R * pose_se3(st.pose),
            linear_velocity_base=R.dot(vec(st.twist.linear)) if moving else np.zeros(3),  # = R @ v (same BLAS call)
            angular_velocity_base=R.dot(vec(st.twist.angular)) if moving else np.zeros(3),
            linear_acceleration_base=R.dot(vec(la)) if use_acc else None,  # type: ignore[arg-type]
            angular_acceleration_base=R.dot(vec(aa)) if use_acc else None,  # type: ignore[arg-type]
        )

    def wake_sources(self) -> Sequence[Latest[SatelliteState]]:
        """Live: tick as soon as this period's satellite state is in (the slot is the deadline)."""
        return [self._sat_state]

    def ready(self, period_start_ns: int) -> bool:
        """The ODS state of this period has arrived."""
        return arrived_this_period(self._sat_state.get(), period_start_ns, self.rate_hz)

    def _plausible(self, st: SatelliteState, recv_ns: int) -> str:
        """Checked at the receipt of every satellite state (`Latest.validate`): freshness is the receiver's
        business (receive time), the sender's stamp must be plausible against it, and only a live ODS's states
        count (a state arriving while the ODS has no liveliness token is refused). "" = accepted, else why not."""
        alive = self.bus.alive_peers()
        if alive is not None and ODS_PEER not in alive:
            return "publisher not alive (no ods liveliness token)"
        latency_s = (recv_ns - st.timestamp.to_ns()) * 1e-9
        if latency_s < -STAMP_AHEAD_TOLERANCE_S:
            return f"stamp {-latency_s:.3g} s after its receipt (allowed {STAMP_AHEAD_TOLERANCE_S} s)"
        if latency_s > STAMP_BEHIND_TOLERANCE_S:
            return f"stamp {latency_s:.3g} s before its receipt (allowed {STAMP_BEHIND_TOLERANCE_S} s)"
        return ""

    def tick(self, now_ns: int) -> None:
        """Read the robot, solve, command, publish."""
        self.plans.poll()  # a reload read off the loop switches here
        now_s = now_ns * 1e-9
        period = self.cycle_s if self._last_ns is None else min(max((now_ns - self._last_ns) * 1e-9, 0.0),
                                                                 5 * self.cycle_s)
        if self._last_ns is not None and period > 1.5 * self.cycle_s:
            self.overruns += 1
        self._last_ns = now_ns
        es = self._estop.take_new()
        if es is not None:
            if es.msg.engaged and not self._estop_engaged:
                log.warning("e-stop engaged", extra={"source": es.msg.source, "reason": es.msg.reason})
            if not es.msg.engaged and self._estop_engaged:
                self.core.release_estop()
                log.info("e-stop released", extra={"source": es.msg.source})
            self._estop_engaged = es.msg.engaged
            if not es.msg.engaged:
                self._operator_release()
        meas = self.backend.read()
        # only states that passed `_plausible` at their receipt
        robot_hold = self._robot_mode_update(meas)
        rec = self._sat_state.get() if not self.unassigned else None
        target = None
        hold = ""
        converge = False
        if rec is not None:
            st = rec.msg
            target = self._target(st, rec.recv_ns)
            fresh = (now_ns - rec.recv_ns) * 1e-9 <= self.plan.control.stale_timeout_s
            if st.run_state in HOLD_RUN_STATES and fresh:  # a stale state says nothing: the core reports stale
                hold = "paused"
            converge = st.run_state == RESUMING_RUN_STATE
            ws = st.wrench_stamp.to_ns() if st.wrench_stamp is not None else -1
            if ws != self._last_wrench_stamp and ws > 0:
                self._last_wrench_stamp = ws
                self.latency_s = now_s - ws * 1e-9
        gate = "" if robot_hold else self._start_gate(now_s, meas.q, target, rec)
        out = self.core.update(now_s, meas.q, target, self._estop_engaged,
                               meas.protective_stop or robot_hold or gate == "approaching",
                               hold=hold or ("approach_required" if gate == "approach_required" else ""),
                               dq_measured=meas.dq, converge=converge)
        out = self._safe_start_output(now_s, out, robot_hold, gate)
        self.last_output = out
        # The robot's servo consumes one set-point per nominal cycle (UR: RTDE at 500 Hz on the robot's clock);
        # a late tick means the servo kept following the previous set-point for the extra time.
        if robot_hold:
            self.backend.hold()  # a robot not in normal mode gets no set-points (servoStop once)
        else:
            self.backend.send(out.q_cmd, out.dq_cmd, self.cycle_s)
        # A simulated robot follows the wall clock: a late tick leaves it on the old set-point for the extra time,
        # an early one (event-driven ticks jitter around the grid) is paid back by the next late one.
        self._servo_backlog_s = max(self._servo_backlog_s + period - self.cycle_s, -self.cycle_s)
        if self._servo_backlog_s > 1e-9 and hasattr(self.backend, "advance"):
            self.backend.advance(self._servo_backlog_s)
            self._servo_backlog_s = 0.0
        if out.mode != self._mode or out.hold_reason != self._reason:
            (log.info if out.mode == "tracking" else log.warning)(
                "mode %s", out.mode, extra={"robot": self.ident, "reason": out.hold_reason, "detail": out.message}
            )
            self._mode, self._reason = out.mode, out.hold_reason
        self._publish(now_ns, meas.q, meas.dq, out, rec.msg if rec else None)
        self.cycle += 1

    def _publish(self, now_ns: int, q: np.ndarray, dq: np.ndarray, out: ControlOutput,
                 st: SatelliteState | None) -> None:
        if not (self._pub_state.matching or self._pub_target.matching):
            return  # nobody listens (headless, no recorder): nothing to build
        # TCP pose and twist at the measured joints: the kinematics the solver already computed there this cycle
        # (the numbers of `Ur10eModel.tcp_pose` and `ControllerCore.tcp_twist`); R_T_base · base_T_tcp in plain
        # floats (`pose_mul`: pinocchio's SE3 product, bit for bit).
        base_T_tcp, J = self.core.measured_kinematics(q)
        v = J.dot(np.asarray(dq, dtype=float))  # = J @ dq; `ndarray.dot` reaches the same BLAS call as `@`
        lin, ang = v[:3].copy(), v[3:].copy()
        R = self._R_R_base
        stamp = Time.from_ns(now_ns)
        self._pub_state.put(
            RobotState(
                timestamp=stamp,
                robot_id=self.ident,
                sat_id=self.sat_id,
                q=q.tolist(),
                dq=dq.tolist(),
                q_cmd=out.q_cmd.tolist(),
                tcp_base=pose_msg_floats(base_T_tcp),
                tcp_R=pose_msg_floats(pose_mul(self._R_T_base_f, base_T_tcp)),  # type: ignore[arg-type]
                tcp_twist_R=twist_msg(R.dot(lin), R.dot(ang)),
                mode=out.mode,
                hold_reason=out.hold_reason,
                position_error_m=float(out.position_error_m),
                rotation_error_rad=float(out.rotation_error_rad),
                cycle=self.cycle,
                overruns=self.overruns,
                target_stamp=st.timestamp if st is not None else None,
                latency_s=self.latency_s,
                backend=type(self.backend).__name__,
                robot_mode=self.robot_mode,
                approach_progress=self._approach_progress(),
            )
        )
        tracked = out.target_tracked
        if tracked is not None and self.cycle % TARGET_EVERY == 0:
            v = vec(st.twist.linear) if st is not None else np.zeros(3)
            w = vec(st.twist.angular) if st is not None else np.zeros(3)
            Rb = self._base_R_R
            self._pub_target.put(
                RobotTarget(
                    timestamp=stamp, robot_id=self.ident, pose=pose_msg(tracked), twist=twist_msg(Rb @ v, Rb @ w),
                    source_stamp=st.timestamp if st is not None else None, frame_id=f"base/{self.ident}",
                )
            )

    def status(self) -> tuple[str, str, dict[str, float | int | str | bool]]:
        """Mode, hold reason, tracking error, latency."""
        out = self.last_output
        details: dict[str, float | int | str | bool] = {
            "hold_reason": self._reason,
            "solver": self.solver.name,
            "estop": self._estop_engaged,
            "latency_ms": round(self.latency_s * 1e3, 3),
            "overruns": self.overruns,
        }
        if out is not None:
            details["position_error_mm"] = round(float(out.position_error_m) * 1e3, 3)
            details["safety_limit_stop"] = bool(out.safety_limit_stop)
        details["robot_mode"] = self.robot_mode
        details["robot_fault"] = self._robot_fault
        details["approach"] = self._approach_state
        return self._mode, self._reason, details

    # ---- robot modes and the safe start (issue 16; docs/controller.md) -------------------------------------------
    def _init_safe_start(self, q0: np.ndarray) -> None:
        """A real arm (backend `requires_approach`) tracks only once it is at its start pose; it gets there only by
        the operator's approach command. Any robot mode but normal latches a hold until the operator's release."""
        self.robot_mode = "normal"
        self._robot_fault = ""
        self._needs_approach = bool(getattr(self.backend, "requires_approach", False))
        self._at_start = not self._needs_approach
        self._approach_state = "required" if self._needs_approach else "idle"
        self._approach_plan: ApproachPlan | None = None
        self._approach_t0: float | None = None
        self._approach_elapsed = 0.0
        self._last_q = np.array(q0, float)

    def _robot_mode_update(self, meas: RobotMeasurement) -> bool:
        """Latch the first abnormal robot mode (held until `_operator_release`); True while latched."""
        self.robot_mode = meas.robot_mode
        self._last_q = np.asarray(meas.q, float)
        if meas.robot_mode != "normal" and not self._robot_fault:
            self._robot_fault = meas.robot_mode
            log.warning("robot mode %s: holding until the operator's release", meas.robot_mode,
                        extra={"robot": self.ident, "detail": meas.message})
            if self._approach_state == "approaching":
                self._abort_approach(f"robot mode {meas.robot_mode}")
        return bool(self._robot_fault)

    def _operator_release(self) -> None:
        """The operator's release (`orbitemu ctl release`, the dashboard): clears a latched robot mode once the robot
        itself is normal again (its control script restarted); tracking resumes with the scenario (ODS resume)."""
        if not self._robot_fault:
            return
        recover = getattr(self.backend, "recover", None)
        ok, why = recover() if recover is not None else (self.robot_mode == "normal", self.robot_mode)
        if ok:
            log.info("robot released", extra={"robot": self.ident, "was": self._robot_fault})
            self._robot_fault = ""
        else:
            log.warning("release refused: robot is %s", why, extra={"robot": self.ident, "latched": self._robot_fault})

    def _start_gate(self, now_s: float, q: np.ndarray, target: Target | None,
                    rec: Received[SatelliteState] | None) -> str:
        """"approaching" while an approach runs, "approach_required" while a real arm is away from its start pose,
        "" otherwise."""
        if self._approach_state == "approaching":
            if self._estop_engaged:
                self._abort_approach("e-stop")
            else:
                return "approaching"
        if not self._needs_approach or target is None or rec is None:
            return ""
        st = rec.msg
        if st.run_state == "loaded" or not self._at_start:
            ep, er = pose_error(self.model, q, target.base_T_tcp)
            self._at_start = ep <= AT_START_POSITION_M and er <= AT_START_ROTATION_RAD
        if self._at_start:
            if self._approach_state != "done":
                self._approach_state = "idle"
            return ""
        if self._approach_state not in ("aborted",):
            self._approach_state = "required"
        return "approach_required"

    def _safe_start_output(self, now_s: float, out: ControlOutput, robot_hold: bool, gate: str) -> ControlOutput:
        """The control output with the robot mode reported by name, or the approach's set-point."""
        if robot_hold:
            return dataclasses.replace(out, mode="holding", hold_reason="robot_mode",
                                       message=f"robot {self._robot_fault}: holds until the operator's release")
        if gate != "approaching" or self._approach_plan is None or out.hold_reason == "estop":
            if gate == "approach_required":
                return dataclasses.replace(out, hold_reason="approach_required",
                                           message="away from the start pose: approach on operator command")
            return out
        if self._approach_t0 is None:
            self._approach_t0 = now_s
        self._approach_elapsed = now_s - self._approach_t0
        q_set, dq_set = self._approach_plan.at(self._approach_elapsed)
        if self._approach_elapsed >= self._approach_plan.duration_s:
            self._approach_state = "done"
            log.info("approach done", extra={"robot": self.ident, "duration_s": self._approach_plan.duration_s})
        return dataclasses.replace(out, q_cmd=q_set, dq_cmd=dq_set, mode="holding",
                                   hold_reason="approaching", message="approaching the start pose")

    def _abort_approach(self, why: str) -> None:
        self._approach_state, self._approach_plan = "aborted", None
        self.backend.hold()
        log.warning("approach aborted: %s", why, extra={"robot": self.ident})

    def _approach_progress(self) -> float:
        plan = self._approach_plan
        if self._approach_state != "approaching" or plan is None:
            return -1.0
        return plan.progress(self._approach_elapsed)

    def _approach_reply(self, ok: bool, message: str = "") -> ApproachReply:
        plan = self._approach_plan
        return ApproachReply(ok=ok, state=self._approach_state, message=message,
                             progress=max(0.0, self._approach_progress()) if plan else 0.0,
                             duration_s=plan.duration_s if plan else 0.0, distance_m=plan.distance_m if plan else 0.0)

    def approach_query(self, req: ApproachRequest) -> ApproachReply:
        """start / abort / status of the approach to the start pose (operator command; docs/controller.md)."""
        if req.op == "status":
            return self._approach_reply(True)
        if req.op == "abort":
            if self._approach_state != "approaching":
                return self._approach_reply(True, "no approach running")
            self._abort_approach("operator")
            return self._approach_reply(True, "aborted")
        if req.op != "start":
            return self._approach_reply(False, "op must be status, start or abort")
        if self._robot_fault or self._estop_engaged:
            return self._approach_reply(False, f"refused: {self._robot_fault or 'e-stop'} (release first)")
        if self._approach_state == "approaching":
            return self._approach_reply(True, "already approaching")
        rec = self._sat_state.get()
        if rec is None or rec.msg.run_state != "loaded":
            state = "no satellite state" if rec is None else f"the scenario is {rec.msg.run_state}"
            return self._approach_reply(False, f"refused: approach only to a loaded scenario's start pose ({state})")
        fraction = self.plan.approach_speed_fraction if req.speed_fraction is None else req.speed_fraction
        sf = self.plan.control
        try:
            if not 0.0 < float(fraction) <= 1.0:
                raise ValueError(f"speed_fraction must be in (0, 1], got {fraction}")
            goal = self._target(rec.msg).base_T_tcp
            q_to = initial_joints(self.model, goal, self._last_q)
            plan = plan_approach(self.model, self._last_q, q_to, float(fraction), sf.workspace_min_m,
                                 sf.workspace_max_m)
        except ValueError as err:
            return self._approach_reply(False, str(err))
        self._approach_plan, self._approach_t0, self._approach_elapsed = plan, None, 0.0
        self._approach_state = "approaching"
        log.info("approach started", extra={"robot": self.ident, "duration_s": round(plan.duration_s, 3),
                                            "distance_m": round(plan.distance_m, 4), "speed_fraction": fraction})
        return self._approach_reply(True, f"approaching: {plan.distance_m * 1e3:.0f} mm in {plan.duration_s:.1f} s")

    def close(self) -> None:
        """Hold the robot and release the backend (and the scenario loader's thread)."""
        try:
            self.backend.hold()
        finally:
            self.backend.close()
            self.plans.close()
