"""The ODS node: owns the scenario clock, integrates the satellites, publishes their states (paper Fig. 3).

Transport-agnostic: the live `ods` service ticks it on a wall-clock loop over Zenoh, `orbitemu simulate` ticks it
on a simulated clock over the in-process bus. Scenario time advances only while running; it follows the bus
clock step by step (`step_s` grid), catching up after a late tick, so live and simulated runs integrate the
same steps.

Wrenches: every satellite with a sensor takes its contact wrench from `emu/sat/{sat}/wrench` (zero-order hold,
stale after `wrench_timeout_s`, faulty or non-finite ones rejected). The external forces are a list of force
sources (`services.ods.forces`: held contact wrench, contact packets, scripted pushes). Scripted pushes are
applied here only where the run plan says so (`SatellitePlan.push_applier`: no sensor feels them); a sensor that
feels them measures them instead, so they travel the whole loop like an operator's hand.

Parameters come in as an `OdsPlan` (`services.plan`); `load` compiles the new scenario's plan through the
node's `loader` (the same lab and overrides it was started with).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from concurrent.futures import Future
from dataclasses import dataclass

import numpy as np

from services.estop_latch import newest, serve_estop_latch
from services.interfaces.convert import pose_msg_xyzw
from services.interfaces.keys import Keys
from services.interfaces.messages import (
    ODS_COMMANDS,
    ContactWrench,
    EStop,
    OdsControlReply,
    OdsControlRequest,
    RobotState,
    SatelliteState,
    ServiceStatus,
    Thrust,
    Time,
    Twist,
    Vector3,
    Wrench,
)
from services.ods.docking_engine import DockingEngine, make_engine
from services.ods.engine import OdsEngine
from services.ods.forces import external_forces
from services.ods.initial_pose import take_initial_poses, tcp_pose_R
from services.plan import OdsPlan, RunPlan, ScenarioVersion
from services.reload import PlanLoader, PlanServer, serve_plan
from services.runtime.bus import Bus, Inbox, Latest, Publisher
from services.runtime.service import Node, arrived_this_period
from services.scenario_loader import ScenarioLoader

log = logging.getLogger("orbitemu.ods")

#: How long after the last non-zero wrench the ODS keeps publishing every tick (contact/push in progress) [s].
ACTIVE_WRENCH_HOLD_S = 0.2
#: While an emulated contact is in progress, the ODS waits up to this long [s, bus clock] for the impulse packet
#: of the interval it is about to integrate; the scenario clock stands still meanwhile. Longer than the 1 s
#: liveliness lease, so a sensor that is gone pauses the run as a lost peer first; a sensor alive but silent for
#: this long pauses it too ("contact packets late"). Never integrated on without the packet: the mockups would
#: interpenetrate unopposed and the next packet's force would throw them apart (measured in simulation: a 0.3 s
#: sensor stall with the former 0.2 s limit gave a restitution of 286 instead of 0.2).
PACKET_WAIT_S = 1.5
#: Most bus (wall) time one tick may integrate to catch up with the clock [s] (beyond: time slips, counted). In
#: steps: 200 at the default 1 ms step; a time-scaled run (`[ods] time_scale` k) integrates k times as many steps in
#: it, else any stall of the loop longer than a tick or two would slip its scenario clock (measured at k = 100 on a
#: loaded 2-core machine: 84 scenario seconds per wall second instead of 100).
MAX_CATCHUP_S = 0.2
#: A resume waits at most this long [s] for every robot to re-converge onto its paused target (at the controllers'
#: bounded speed, `[robot.safety] reconverge_speed_mps`: 0.6 m at the default 0.02 m/s), then pauses again.
RECONVERGE_TIMEOUT_S = 30.0
#: A robot state older than this [s] says nothing about the robot's re-convergence (the controllers publish at 500 Hz).
ROBOT_STATE_FRESH_S = 0.1
#: A recorded run starts or resumes only on a recorder status at most this old [s] (it publishes every 0.5 s).
RECORDER_STATUS_FRESH_S = 3.0
#: Hold reasons of a robot that cannot re-converge: the resume is abandoned (paused again, with the reason).
RECONVERGE_FAILURES = ("estop", "protective_stop", "workspace_limit", "joint_limit", "solver_fault")


@dataclass(frozen=True)
class Peer:
    """A service the ODS depends on (its liveliness gates start and pauses the run when lost)."""

    service: str
    ident: str


class OdsNode(Node):
    """Scenario clock + CW/attitude integration + wrench inputs + state publishing."""

    service = "ods"
    ident = "ods"

    def __init__(self, bus: Bus, keys: Keys, plan: OdsPlan, loader: PlanLoader | None = None) -> None:
        """`plan`: what to run; `loader`: where `load` and a reload read another scenario's run plan (default:
        the shipped scenarios, in their own lab, run as the files say)."""
        self.bus, self.keys = bus, keys
        #: The one load path (control "load" and `emu/plan/ods/ods`): allowed files, read off the loop.
        self.plans = PlanServer(bus, loader or ScenarioLoader())
        self._inboxes: dict[str, Inbox[ContactWrench]] = {}
        self._all_inboxes: dict[str, Inbox[ContactWrench]] = {}
        self._pubs: dict[str, Publisher] = {}
        self._thrust_pubs: dict[str, Publisher] = {}
        self._robot_states: dict[str, Latest[RobotState]] = {}
        self._recorder_status: Latest[ServiceStatus] | None = None
        self.pause_reason = ""
        #: Start by itself once every peer is alive (`orbitemu ods --start`).
        self.autostart = False
        self._init_freeze()
        self._load(plan)
        bus.queryable(keys.ods_control, OdsControlRequest, self.control, reject=self._refused)
        serve_plan(bus, keys, self, self.plans)

    # ---- the run plan (services.reload) ----------------------------------------------------------------------
    def plan_version(self) -> ScenarioVersion:
        """The scenario version the ODS runs."""
        return self.plan.scenario

    def check_reload(self, plan: RunPlan) -> str:
        """The ODS switches scenario only while it does not integrate one."""
        return ("pause or stop before loading another scenario" if self.run_state in ("running", "resuming")
                else "")

    def apply_reload(self, plan: RunPlan) -> str:
        """Load the new plan (state `loaded`, scenario time 0)."""
        self._load(plan.ods)
        return ""

    # ---- scenario -------------------------------------------------------------------------------------------
    def _load(self, plan: OdsPlan) -> None:
        self.plan = plan
        self.scenario_name = plan.scenario.name
        self.phase_s = plan.phase_s
        self.rate_hz = plan.loop_hz
        self.step_ns = round(plan.step_s * 1e9)
        self.steps_per_tick = max(1, round(1.0 / (plan.loop_hz * plan.step_s)))
        self.omega = plan.omega_radps
        self.time_scale = plan.time_scale  # scenario seconds per bus second (contact-free scenarios only)
        # docking ports: the docking engine (a capture merges two satellites into one stack)
        self.engine: OdsEngine | DockingEngine = make_engine(plan.specs, self.omega, plan.step_s, plan.dock_pairs)
        n = len(plan.satellites)
        self.forces = external_forces(plan)
        if isinstance(self.engine, DockingEngine):  # docked members: their mutual contact is internal
            self.forces.docked_with = self.engine.partner_of
        # the chasers' guidance reads the engine in use (a start from the robots' TCPs replaces it)
        self.forces.bind_state(lambda: self.engine.rows())
        self.wrenches = self.forces.held.input
        self.packets = self.forces.packets.packets
        self.peers = [Peer(service, ident) for service, ident in plan.peers]
        notify = next((ib.notify for ib in self._inboxes.values()), None)  # the live loop's wake-up
        for s in plan.satellites:
            if s.sensor and s.id not in self._all_inboxes:
                self._all_inboxes[s.id] = self.bus.inbox(self.keys.sat_wrench(s.id), ContactWrench, maxlen=512)
                self._all_inboxes[s.id].notify = notify
        # only this plan's measured satellites are read (a reload to fewer satellites leaves the others unread)
        self._inboxes = {s.id: self._all_inboxes[s.id] for s in plan.satellites if s.sensor}
        for s in plan.satellites:
            if s.id not in self._pubs:
                self._pubs[s.id] = self.bus.publisher(self.keys.sat_state(s.id))
            if s.guidance is not None and s.id not in self._thrust_pubs:
                self._thrust_pubs[s.id] = self.bus.publisher(self.keys.sat_thrust(s.id))
        self.thrust_phase = {s.id: "transfer" for s in plan.satellites if s.guidance is not None}
        self._sat_index = {s.id: i for i, s in enumerate(plan.satellites)}
        self._robots()  # the robots' states (their re-convergence on resume)
        #: a recorded run (`orbitemu up --record`) also needs a live recorder: gates start/resume, lost → pause
        self.extra_peers: list[Peer] = [Peer("recorder", "recorder")] if plan.require_recorder else []
        if plan.require_recorder and self._recorder_status is None:
            self._recorder_status = self.bus.latest(self.keys.status("recorder", "recorder"), ServiceStatus)
        self._load_robot_watch(plan)
        self.run_state = "loaded"
        self.pause_reason = ""
        self._steps_done = 0
        self._origin_ns: int | None = None  # bus time of scenario time 0 (shifted on resume)
        self._next_pub_ns = 0
        self._last_active_ns = -(10**18)
        self._force = np.zeros((n, 3))
        self._torque = np.zeros((n, 3))
        self._applied_f = np.zeros((n, 3))
        self._applied_t = np.zeros((n, 3))
        self._stale = np.zeros(n, bool)
        self._wrench_stamp: list[Time | None] = [None] * n
        #: per satellite: (bus time, sensor, fault) of the newest faulty reading — named in a pause for late packets
        self._last_fault: list[tuple[int, str, str] | None] = [None] * n
        self._in_contact = [False] * n
        self._wait_since_ns: int | None = None
        self.contact_wait_s = 0.0  # scenario-clock standstill waiting for contact packets [s]
        self.packet_timeouts = 0
        self.slipped_steps = 0
        self.lost_peer_events = 0
        log.info(
            "scenario loaded",
            extra={"scenario": plan.scenario.label(), "satellites": n, "omega_radps": self.omega,
                   "force_scale": plan.force_scale, "torque_scale": plan.torque_scale, "step_s": plan.step_s,
                   "pushes_applied_here": [s.id for s in plan.satellites if s.push_applier == "ods"]},
        )

    # ---- control (queryable; runs on the node thread) ---------------------------------------------------------
    def missing_peers(self) -> list[str]:
        """Peers the scenario needs that have no liveliness token ([] in-process)."""
        alive = self.bus.alive_peers()
        if alive is None:
            return []
        return [f"{p.service}/{p.ident}" for p in [*self.peers, *self.extra_peers]
                if (p.service, p.ident) not in alive]

    def recorder_gaps(self) -> list[str]:
        """A recorded run: the services of the scenario (this ODS included) the recorder does not receive from
        yet, by its status's `sources` ([] if the run is not recorded, or in-process). Zenoh's links between
        processes that start together can take seconds to form on a loaded machine (measured: a recorder with no
        ODS key 2 s into a run it was alive for); a run started before would miss its start in the recording."""
        if self._recorder_status is None or not self.extra_peers or self.bus.alive_peers() is None:
            return []
        rec = self._recorder_status.get()
        if rec is None or (self.bus.clock.now_ns() - rec.recv_ns) * 1e-9 > RECORDER_STATUS_FRESH_S:
            return ["recorder/recorder (no recent status)"]
        heard = set(str(rec.msg.details.get("sources", "")).split(","))
        need = [f"ods/{self.ident}", *(f"{p.service}/{p.ident}" for p in self.peers)]
        return [n for n in need if n not in heard]

    def _reply(self, ok: bool, message: str = "") -> OdsControlReply:
        return OdsControlReply(
            ok=ok, state=self.run_state, message=message, scenario=self.scenario_name,
            scenario_time_s=self.engine.time_s, pause_reason=self.pause_reason,
        )

    def _refused(self, reason: str) -> OdsControlReply:
        """The reply to a control request the bus could not decode or that breaks the message's bounds."""
        if "$.command" in reason:
            reason += f" (allowed: {', '.join(ODS_COMMANDS)})"
        return self._reply(False, reason)

    def control(self, req: OdsControlRequest) -> OdsControlReply | Future[OdsControlReply]:
        """load / start / pause / resume / reset / stop / status; replies with the state after the command (live,
        a load replies later: see `_request_load`)."""
        cmd = req.command
        if cmd not in ODS_COMMANDS:
            return self._reply(False, f"unknown command {cmd!r} (allowed: {', '.join(ODS_COMMANDS)})")
        now = self.bus.clock.now_ns()
        if cmd == "status":
            return self._reply(True)
        if cmd == "load":
            return self._request_load(req.scenario or self.scenario_name)
        if cmd in ("start", "resume"):
            if self.run_state in ("running", "resuming"):
                return self._reply(True, f"already {self.run_state}")
            refused = self._refuse_run(cmd)
            if refused:
                return self._reply(False, refused)
            if cmd == "resume" and self.run_state != "paused":
                return self._reply(False, f"resume needs a paused scenario (state is {self.run_state})")
            missing = self.missing_peers()
            if missing:
                return self._reply(False, f"cannot {cmd}: not alive: {', '.join(missing)}")
            unheard = self.recorder_gaps()
            if unheard:
                return self._reply(False, f"cannot {cmd}: the recorder receives nothing yet from "
                                   f"{', '.join(unheard)} (its links are still forming; retry)")
            holding = self.robot_holds(starting=cmd == "start")
            if holding:
                return self._reply(False, f"cannot {cmd}: {'; '.join(holding)}")
            if self.run_state == "stopped":
                self._reset()
            if cmd == "start" and self._steps_done == 0:
                problems = self._take_initial_poses()
                if problems:
                    return self._reply(False, "cannot start: initial pose from the robot: " + "; ".join(problems))
            if cmd == "resume" and self._begin_reconvergence(now):
                return self._reply(True, "re-converging the robots onto the paused targets; the scenario runs once "
                                   "they are there")
            self._run_from(now, "started" if cmd == "start" else "resumed")
            return self._reply(True)
        if cmd == "pause":
            if self.run_state == "resuming":
                self._pause(req.reason or "operator")
                return self._reply(True)
            if self.run_state != "running":
                return self._reply(self.run_state == "paused", f"not running (state is {self.run_state})")
            self._pause(req.reason or "operator")
            return self._reply(True)
        if cmd == "reset":
            self._reset()
            return self._reply(True, "reset to the initial state")
        # stop
        self.run_state = "stopped"
        log.info("scenario stopped", extra={"scenario_time_s": self.engine.time_s})
        return self._reply(True)

    def _request_load(self, name: str) -> OdsControlReply | Future[OdsControlReply]:
        """Load a scenario from the allowed folders (`PlanServer`: live, read off the loop and answered once the
        loop has switched to it; in-process, right away)."""
        if self.run_state in ("running", "resuming"):
            return self._reply(False, "pause or stop before loading another scenario")

        def finish(plan: RunPlan | None, why: str) -> OdsControlReply:
            if plan is None:
                return self._reply(False, why)
            if self.run_state in ("running", "resuming"):  # started while the file was read
                return self._reply(False, "pause or stop before loading another scenario")
            self._load(plan.ods)
            return self._reply(True, f"loaded {self.scenario_name}")

        return self.plans.request(self.keys.ods_control, name, finish)

    def close(self) -> None:
        """Stop the scenario loader's thread."""
        self.plans.close()

    def _pause(self, reason: str) -> None:
        self.run_state, self.pause_reason = "paused", reason
        self._wait_since_ns = None  # a pause is no late packet: the wait starts again after the resume
        log.warning("scenario paused", extra={"reason": reason, "scenario_time_s": round(self.engine.time_s, 4)})

    # ---- e-stop freeze and the re-converging resume ------------------------------------------------------------
    def _init_freeze(self) -> None:
        """Subscriptions of the freeze: the latched e-stop, and the robots' states (their re-convergence)."""
        #: The e-stop as last seen on the bus. While engaged the scenario stands still (paused at the tick after the
        #: message) and will not start or resume: the robots hold, so a running scenario would go on without them.
        self._estop: Latest[EStop] = self.bus.latest(self.keys.estop, EStop)
        self.estop_engaged = False
        self._recalled_estop: EStop | None = None  # the lab's e-stop as the peers knew it at start
        serve_estop_latch(self.bus, self.keys, "ods", self.ident, self.last_estop)
        self._resume_ns = 0
        self.reconvergences = 0
        self.estop_freeze_lag_s = 0.0  # see `_follow_estop`

    def _follow_estop(self) -> None:
        """Engaged → pause a running (or resuming) scenario now; released → stay paused until an operator resumes."""
        es = self._estop.take_new()
        if es is not None and es.msg.engaged != self.estop_engaged:
            self.estop_engaged = es.msg.engaged
            log.log(logging.WARNING if self.estop_engaged else logging.INFO,
                    "e-stop %s", "engaged" if self.estop_engaged else "released",
                    extra={"source": es.msg.source, "reason": es.msg.reason,
                           "scenario_time_s": round(self.engine.time_s, 4)})
            if not self.estop_engaged and self.run_state == "paused" and self.pause_reason == "e-stop":
                self.pause_reason = "e-stop released: resume to continue"
        if self.estop_engaged and self.run_state in ("running", "resuming"):
            if self.run_state == "running" and es is not None and self._origin_ns is not None:
                # scenario time integrated after the e-stop reached this process (≤ one tick: it pauses before
                # integrating the tick that takes it; negative if the clock was behind)
                self.estop_freeze_lag_s = self.engine.time_s - self._scenario_ns(es.recv_ns - self._origin_ns) * 1e-9
            self._pause("e-stop")

    def last_estop(self) -> EStop | None:
        """The newest e-stop message the ODS knows of (what it answers a late joiner: services.estop_latch)."""
        rec = self._estop.get()
        return newest(rec.msg if rec is not None else None, self._recalled_estop)

    def recall_estop(self, msg: EStop | None) -> None:
        """Start latched if the lab's e-stop is engaged (`msg`: the peers' newest e-stop message, before the loop
        runs): a restarted ODS refuses start/resume (and `--start` waits) until the release."""
        if msg is None:
            return
        self._recalled_estop = msg
        if msg.engaged and not self.estop_engaged:
            self.estop_engaged = True
            log.warning("e-stop engaged (recalled at start)", extra={"source": msg.source, "reason": msg.reason})

    def _refuse_run(self, cmd: str) -> str:
        """Why `cmd` (start / resume) may not run the scenario now ("" if it may)."""
        self._follow_estop()
        if self.estop_engaged:
            return f"cannot {cmd}: the e-stop is engaged (release it first)"
        return ""

    def _robots(self) -> dict[str, Latest[RobotState]]:
        """The state subscription of every robot of the scenario (made once per robot id)."""
        for s in self.plan.satellites:
            if s.robot and s.robot not in self._robot_states:
                self._robot_states[s.robot] = self.bus.latest(self.keys.robot_state(s.robot), RobotState)
        return {s.robot: self._robot_states[s.robot] for s in self.plan.satellites if s.robot}

    def _begin_reconvergence(self, now_ns: int) -> bool:
        """Resume, first phase: run state "resuming" (the scenario clock still stands still); every robot moves at
        its bounded re-convergence speed onto the pose of its paused satellite. False if no robot was ever heard
        from (nothing to wait for: a scenario without controllers, or a test's stand-ins)."""
        if not any(r.count for r in self._robots().values()):
            return False
        self.run_state, self.pause_reason = "resuming", "re-converging the robots"
        self._resume_ns = now_ns
        self.reconvergences += 1
        log.info("re-converging the robots before resuming", extra={"scenario_time_s": round(self.engine.time_s, 4)})
        return True

    def _check_reconvergence(self, now_ns: int) -> None:
        """Resume, second phase: once every robot reports "converged" for a target of this resume, run on."""
        waiting = []
        for robot, latest in self._robots().items():
            rec = latest.get()
            if rec is None or latest.count == 0:
                continue  # never heard from: see `_begin_reconvergence`
            m = rec.msg
            seen_resume = m.target_stamp is not None and m.target_stamp.to_ns() >= self._resume_ns
            fresh = now_ns - rec.recv_ns <= ROBOT_STATE_FRESH_S * 1e9
            if seen_resume and fresh and m.hold_reason == "converged":
                continue
            if seen_resume and m.mode == "holding" and m.hold_reason in RECONVERGE_FAILURES:
                self._pause(f"re-convergence failed: {robot} holds ({m.hold_reason})")
                return
            waiting.append(robot)
        if not waiting:
            self._run_from(now_ns, "resumed")
        elif now_ns - self._resume_ns > RECONVERGE_TIMEOUT_S * 1e9:
            self._pause(f"re-convergence timed out after {RECONVERGE_TIMEOUT_S:g} s: {', '.join(waiting)}")

    def _max_catchup_steps(self) -> int:
        """Steps one tick may integrate to catch up with the clock. With contact computed from the ODS states
        (`[contact] pose_source = "ods"`, two sensed satellites) two ticks' worth: the sensors compute each packet
        from the states the ODS publishes, so a long catch-up (up to 200 steps after a stall of the loop) crossed
        the first touch unopposed and came back as one packet over the whole jump, computed at a deep overlap and
        applied in full — satellites thrown apart at metres per second (measured live: 136 steps, 49 N for 138 ms).
        Beyond it the scenario clock slips (counted in `slipped_steps`) rather than jumps."""
        if self.plan.lockstep_contact:
            return 2 * self.steps_per_tick
        return max(1, round(MAX_CATCHUP_S * self.time_scale / self.plan.step_s))

    def _run_from(self, now_ns: int, verb: str) -> None:
        """Run the scenario clock from the step reached: origin so that origin + steps·step = now. Measured wrenches
        held from the standstill are dropped (sensed while nothing moved: never integrated)."""
        self._origin_ns = now_ns - self._bus_ns(self._steps_done * self.step_ns)
        self.run_state, self.pause_reason = "running", ""
        self._wait_since_ns = None
        self.wrenches.clear()
        log.info("scenario %s", verb, extra={"scenario_time_s": self.engine.time_s})

    def _reset(self) -> None:
        self.engine.reset()
        self.forces.reset()
        self._in_contact = [False] * len(self._in_contact)
        self._steps_done = 0
        self.run_state, self.pause_reason = "loaded", ""
        self._force[:] = 0.0
        self._torque[:] = 0.0

    # ---- the cycle ------------------------------------------------------------------------------------------
    def wake_sources(self) -> Sequence[Inbox[ContactWrench]]:
        """Live: tick as soon as every sensor's reading of this period is in (the slot is the deadline)."""
        return list(self._inboxes.values())

    def ready(self, period_start_ns: int) -> bool:
        """Every sensor has delivered a wrench stamped in this period."""
        return bool(self._inboxes) and all(
            arrived_this_period(inbox.last, period_start_ns, self.rate_hz) for inbox in self._inboxes.values()
        )

    def tick(self, now_ns: int) -> None:
        """Take wrenches, integrate up to `now`, publish states."""
        now_s = now_ns * 1e-9
        self.plans.poll()  # a load read off the loop switches here
        self._follow_estop()
        if self.run_state == "resuming":
            self._check_reconvergence(now_ns)
        if (self.autostart and self.run_state == "loaded" and not self.missing_peers() and not self.estop_engaged
                and not self.recorder_gaps()):
            self.autostart = False
            self.control(OdsControlRequest(command="start"))
        if self.run_state in ("running", "resuming"):
            missing = self.missing_peers()
            if missing and self.plan.pause_on_peer_loss:
                self.lost_peer_events += 1
                self._pause(f"lost {', '.join(missing)}")
            elif self._watched_robots:
                holding = self.robot_holds()
                if holding:
                    self._pause("; ".join(holding))
        for sat_id, inbox in self._inboxes.items():
            i = self._sat_index[sat_id]
            for rec in inbox.drain():
                msg = rec.msg
                w = msg.wrench
                if msg.source_stamp is not None and not msg.faulty:
                    self._wrench_stamp[i] = msg.source_stamp
                if msg.faulty:
                    self._last_fault[i] = (rec.recv_ns, msg.sensor_id, msg.fault or "faulty")
                f, t = w.force, w.torque
                fa, ta = np.array((f.x, f.y, f.z)), np.array((t.x, t.y, t.z))
                # whether a contact is in progress is known from the running scenario only: while it stands
                # still no new contact is computed, and a resume must wait for packets as before the pause
                running = self.run_state == "running"
                if msg.apply_from_s is not None and self.run_state in ("loaded", "stopped"):
                    continue  # a packet of a run that was reset or stopped (in flight, or repeated): never applied
                # a measured wrench is held; an emulated contact impulse is applied exactly once, for its interval
                routed = self.forces.route(i, rec.recv_ns * 1e-9, fa, ta, msg.faulty, msg.apply_from_s,
                                           msg.apply_for_s)
                if routed == "packet":
                    self._in_contact[i] = self._in_contact[i] or running
                elif not msg.faulty:  # a valid measured wrench: this satellite's sensor is not in lockstep
                    self._in_contact[i] = self._in_contact[i] and not running
                # a faulty reading (tagged or not) changes nothing: the interval it was for is waited for, never
                # integrated without its wrench (a sensor without a fresh robot state sends faulty, untagged
                # readings; ending the contact on them let the bodies run into each other unopposed: measured
                # live on an overloaded machine, restitution 0.4–0.5 for 0.2). A fault that lasts pauses.

        self.forces.sample(now_s)
        self._stale = self.wrenches.stale
        if self.forces.held.active():
            self._last_active_ns = now_ns
        if self.run_state == "running" and self._origin_ns is not None:
            target = self._scenario_ns(now_ns - self._origin_ns) // self.step_ns
            todo = int(target - self._steps_done)
            max_catchup = self._max_catchup_steps()
            if todo > max_catchup:
                self.slipped_steps += todo - max_catchup
                self._origin_ns += self._bus_ns((todo - max_catchup) * self.step_ns)
                todo = max_catchup
            step_s = self.plan.step_s
            spt = self.steps_per_tick
            if todo > 0 and any(self._in_contact):
                # emulated contact: one whole tick at a time (scenario time catches up with the clock afterwards)
                todo = spt - self._steps_done % spt
            elif todo > 0 and self.plan.lockstep_contact:
                todo += -(self._steps_done + todo) % spt  # whole ticks: up to the next multiple of the tick
            # Why whole ticks: the sensors compute each contact packet from the states published, so states on the
            # tick grid give packets on it, the same partition of the contact as `simulate`'s. An event-driven tick
            # that came early used to integrate one step of two, and the packets after it were 1 ms long: another
            # partition, 0.2-0.7 % on the outcome (measured live, one process per node). Scenario time may lead
            # the clock by less than a tick.
            for _ in range(max(todo, 0)):
                t0 = self._steps_done * step_s
                if self._must_wait_for_packet(t0, now_ns):
                    break  # the rest of the steps are caught up on a later tick
                # held wrench + scripted pushes + contact packets due over this step (services.ods.forces)
                if self.forces.step(t0, step_s, self._applied_f, self._applied_t):
                    self._last_active_ns = now_ns
                self.engine.step(self._applied_f, self._applied_t)
                self._steps_done += 1
        if self.forces.thrusters is not None:
            self._publish_thrust(now_ns)
        active = now_ns - self._last_active_ns < ACTIVE_WRENCH_HOLD_S * 1e9
        if active or now_ns >= self._next_pub_ns:
            self._publish(now_ns)
            period = round(1e9 / self.plan.publish_hz)
            self._next_pub_ns = (now_ns // period + 1) * period

    def _scenario_ns(self, bus_ns: int) -> int:
        """Scenario time elapsed in `bus_ns` of bus time (`[ods] time_scale` k: k times as much)."""
        return bus_ns if self.time_scale == 1.0 else round(bus_ns * self.time_scale)

    def _bus_ns(self, scenario_ns: int) -> int:
        """Bus time in which `scenario_ns` of scenario time elapse (the inverse of `_scenario_ns`)."""
        return scenario_ns if self.time_scale == 1.0 else round(scenario_ns / self.time_scale)

    def _must_wait_for_packet(self, t0: float, now_ns: int) -> bool:
        """During an emulated contact, hold the integration at t0 until the next packet arrived (bounded).

        Packets of one contact are contiguous, so "in contact and nothing queued" means the next one is on its
        way; a queued packet that starts later is the gap before first touch, not a late packet. While waiting the
        scenario clock stands still (its origin is re-based on every waiting tick), so a late packet never leads to
        a catch-up jump of the satellites; past `PACKET_WAIT_S` the scenario pauses.
        """
        waiting = self.forces.awaited_packets(self._in_contact)  # a docked stack's internal contact is not awaited
        if not waiting:
            if self._wait_since_ns is not None:  # the packet came
                self.contact_wait_s += (now_ns - self._wait_since_ns) * 1e-9
                self._wait_since_ns = None
            return False
        if self._wait_since_ns is None:
            self._wait_since_ns = now_ns
        if now_ns - self._wait_since_ns <= PACKET_WAIT_S * 1e9:
            # the scenario clock stands still: scenario time "now" stays the step reached (no catch-up later)
            self._origin_ns = now_ns - self._bus_ns(self._steps_done * self.step_ns)
            return True
        self.packet_timeouts += 1
        late = [self.engine.ids[i] for i in waiting]
        # a sensor that sent faulty readings while the ODS waited is why: say what it reported
        faults = [f"sensor {f[1]} of {self.engine.ids[i]} reports {f[2]!r}" for i in waiting
                  if (f := self._last_fault[i]) is not None and f[0] >= self._wait_since_ns]
        self._wait_since_ns = None
        self._pause(f"contact packets late for {', '.join(late)} (waited {PACKET_WAIT_S:g} s)"
                    + (f": {'; '.join(faults)}" if faults else ""))
        return True

    def _publish(self, now_ns: int) -> None:
        stamp = Time.from_ns(now_ns)
        time_s = self.engine.time_s
        forces, torques = self._applied_f.tolist(), self._applied_t.tolist()
        rows = self.engine.rows()
        lin_acc, ang_acc = self._accelerations(time_s, rows)
        mirrored = self._mirrored_poses(now_ns) if self._tcp_sats and self.run_state == "loaded" else {}
        k = self.time_scale
        partner = self.forces.docked_with  # docking: the satellite each one is latched to ("" while free)
        for i, (sat_id, (p, v, q, w)) in enumerate(zip(self.engine.ids, rows, strict=True)):
            if sat_id in mirrored:
                p, q = mirrored[sat_id]
            if k != 1.0:  # a time-scaled run: the rates the mockups move at in the lab (per wall second)
                v, w = [x * k for x in v], [x * k for x in w]
            msg = SatelliteState(
                timestamp=stamp,
                sat_id=sat_id,
                scenario_time_s=time_s,
                run_state=self.run_state,
                pose=pose_msg_xyzw(p, q),
                twist=Twist(linear=Vector3(*v), angular=Vector3(*w)),
                applied_wrench=Wrench(force=Vector3(*forces[i]), torque=Vector3(*torques[i])),
                wrench_stale=bool(self._stale[i]),
                wrench_stamp=self._wrench_stamp[i],
                linear_acceleration=Vector3(*lin_acc[i]),
                angular_acceleration=Vector3(*ang_acc[i]),
                time_scale=k,
                docked_with=partner(i),
            )
            self._pubs[sat_id].put(msg)

    def _publish_thrust(self, now_ns: int) -> None:
        """Every guidance period decided over this tick's steps, on `emu/sat/{sat}/thrust` (services.ods.forces)."""
        th = self.forces.thrusters
        assert th is not None
        stamp = Time.from_ns(now_ns)
        for ci, cmd in th.take_commands():
            sat_id = self.engine.ids[ci]
            self.thrust_phase[sat_id] = cmd.phase
            arrival = cmd.arrival_error_m
            self._thrust_pubs[sat_id].put(Thrust(
                timestamp=stamp, sat_id=sat_id, target_id=th.targets[ci], scenario_time_s=cmd.time_s,
                period_s=cmd.period_s, phase=cmd.phase,  # type: ignore[arg-type]  # one of PHASES
                force=Vector3.of(cmd.force_R), force_body=Vector3.of(cmd.force_body),
                commanded_impulse=Vector3.of(cmd.commanded_impulse_body), delta_v_used_mps=cmd.delta_v_used_mps,
                reference_error=Vector3.of(cmd.reference_error_m),
                arrival_error=None if arrival is None else Vector3.of(arrival)))

    def _accelerations(self, time_s: float, rows: list) -> tuple[list[list[float]], list[list[float]]]:
        """Accelerations published with the states (services.ods.acceleration), as plain floats per satellite."""
        if getattr(self, "_acc_for", None) is not self.plan:  # built per loaded plan (masses, Ω)
            from services.ods.acceleration import AccelerationEstimator

            self._acc_for = self.plan
            self._acc_est = AccelerationEstimator(len(rows), self.omega)
            self._acc_inv_m = [1.0 / s.mass_kg for s in self.plan.specs]
        est, inv_m = self._acc_est, self._acc_inv_m
        fm = [[c * k for c in f] for f, k in zip(self._applied_f.tolist(), inv_m, strict=True)]
        return est.update(time_s, [r[0] for r in rows], [r[1] for r in rows], [r[3] for r in rows], fm)

    # ---- robots: their modes and their TCPs as initial poses (issue 16) ------------------------------------------
    def _load_robot_watch(self, plan: OdsPlan) -> None:
        """Follow the robot states of the plan's watched robots (real arms' modes; TCPs of `robot_tcp` satellites)."""
        self._tcp_sats = plan.robot_tcp_satellites
        self._watched_robots = plan.watched_robots
        for robot in self._watched_robots:
            if robot not in self._robot_states:
                self._robot_states[robot] = self.bus.latest(self.keys.robot_state(robot), RobotState)

    def _robot_entry(self, robot: str, now_ns: int) -> tuple[RobotState, float] | None:
        rec = self._robot_states[robot].get()
        return None if rec is None else (rec.msg, (now_ns - rec.recv_ns) * 1e-9)

    def robot_holds(self, starting: bool = False) -> list[str]:
        """Robots that hold for a reason the scenario must not run through: a robot mode other than normal (a
        protective stop, an e-stop, reduced mode, a lost RTDE link), and at start an arm away from its start pose."""
        out = []
        blocking = ("robot_mode", "approach_required", "approaching") if starting else ("robot_mode",)
        now = self.bus.clock.now_ns()
        for robot in self._watched_robots:
            entry = self._robot_entry(robot, now)
            if entry is None or entry[1] > 1.0:
                continue  # no state: the liveliness check speaks for a missing controller
            st = entry[0]
            if st.hold_reason in blocking:
                what = st.robot_mode if st.hold_reason == "robot_mode" else st.hold_reason.replace("_", " ")
                out.append(f"robot {robot}: {what}")
        return out

    def _take_initial_poses(self) -> list[str]:
        """Rebuild the engine with the robots' TCP poses as the initial poses of `robot_tcp` satellites."""
        if not self._tcp_sats:
            return []
        now = self.bus.clock.now_ns()
        poses, problems = take_initial_poses(self.plan, {r: self._robot_entry(r, now) for _, r in self._tcp_sats})
        if problems:
            log.warning("initial pose from the robots refused", extra={"problems": problems})
            return problems
        specs = [dataclasses.replace(sp, position_m=poses[sp.id][0], orientation_xyzw=poses[sp.id][1])
                 if sp.id in poses else sp for sp in self.plan.specs]
        self.engine = OdsEngine(specs, self.omega, self.plan.step_s)
        log.info("initial poses from the robots' TCPs",
                 extra={k: [round(x, 6) for x in (*v[0].tolist(), *v[1].tolist())] for k, v in poses.items()})
        return []

    def _mirrored_poses(self, now_ns: int) -> dict[str, tuple[list[float], list[float]]]:
        """Before the start, a `robot_tcp` satellite is where its robot's TCP is (so nothing pulls the arm away)."""
        out = {}
        for sat_id, robot in self._tcp_sats:
            entry = self._robot_entry(robot, now_ns)
            if entry is not None and entry[1] <= 0.5:
                p, q = tcp_pose_R(entry[0])
                out[sat_id] = (p.tolist(), q.tolist())
        return out

    def status(self) -> tuple[str, str, dict[str, float | int | str | bool]]:
        """Run state, pause reason, scenario time and wrench-input counters."""
        details: dict[str, float | int | str | bool] = {
            "scenario": self.scenario_name,
            "scenario_time_s": round(self.engine.time_s, 6),
            "slipped_steps": self.slipped_steps,
            "pause_reason": self.pause_reason,
        }
        if self.time_scale != 1.0:
            details["time_scale"] = self.time_scale
        details.update({f"wrench_rejected_{k}": v for k, v in self.wrenches.rejected.items() if v})
        details["wrench_accepted"] = self.wrenches.accepted
        details["contact_packets"] = self.packets.applied
        details["contact_packet_timeouts"] = self.packet_timeouts
        details["contact_wait_s"] = round(self.contact_wait_s, 6)
        details["contact_packets_late"] = self.packets.late
        for sh in self.forces.held.shapers:  # measured contacts shaped to the scenario's restitution
            pair = f"{self.engine.ids[sh.i]}_{self.engine.ids[sh.j]}"
            details[f"shaped_contacts_{pair}"] = sh.contacts
            details[f"shaped_cut_{pair}"] = sh.cut
            if sh.shortfalls:
                details[f"shaped_shortfalls_{pair}"] = sh.shortfalls
            if sh.last_restitution is not None:
                details[f"shaped_restitution_{pair}"] = round(sh.last_restitution, 4)
        details["estop"] = self.estop_engaged
        details["estop_freeze_lag_s"] = round(self.estop_freeze_lag_s, 6)
        details["reconvergences"] = self.reconvergences
        for sat_id, phase in self.thrust_phase.items():
            details[f"guidance_{sat_id}"] = phase
        if self.forces.thrusters is not None and self.forces.thrusters.dropped:
            details["thrust_commands_dropped"] = self.forces.thrusters.dropped
        missing = self.missing_peers()
        if missing:
            details["missing"] = ", ".join(missing)
        return self.run_state, self.pause_reason, details
