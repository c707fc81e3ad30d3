"""The F/T sensor node: raw reading (sim or CAN) → processing → contact wrench at the COM in R (paper Fig. 3).

Transport-agnostic (live `ftsensor` service or `orbitemu simulate`). On any fault — a status bit, a timeout, a
bus-off, a non-finite value, overload or saturation, no robot state to compensate gravity with, or a tare in
progress — the published wrench is marked faulty, so the ODS ignores it: a broken sensor never pushes a
satellite.

Backends:
- `sim`: `SimSensor` (contact between the mockups, pushes, weight, bias, noise). Scripted pushes of the
  scenario are "felt" here, integrated exactly over scenario time (`PushSchedule`), when the run plan says this
  sensor feels them (`SensorPlan.pushes`; the ODS then does not apply them).
- `can`: the ATI Net CAN OEM driver over python-can. With the `can_emulator` backend the ATI device emulator runs
  on an in-process `virtual` bus and "feels" the same sim physics, so the whole pipeline runs over CAN frames.

Parameters come in as a `SensorPlan` (`services.plan`).
"""

from __future__ import annotations

import logging
import math
import sys
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, TypeVar

import numpy as np
import pinocchio as pin

from services.core.frames import (
    Mat3,
    Pose3,
    Vec3,
    cross3,
    mat_t,
    mat_tvec,
    mat_vec,
    pose_mul,
    pose_of_se3,
    quat_rotation,
)
from services.core.push import PushSchedule
from services.core.wrench import WrenchProcessor
from services.ftsensor.emulated_contact import StateContact
from services.ftsensor.sim_backend import SimSensor
from services.interfaces.keys import Keys
from services.interfaces.messages import (
    SENSOR_COMMANDS,
    ContactWrench,
    Pose,
    RawWrench,
    RobotState,
    SatelliteState,
    SensorCommandReply,
    SensorCommandRequest,
    Time,
    Vector3,
    Wrench,
)
from services.plan import RunPlan, ScenarioVersion, SensorPlan
from services.reload import PlanLoader, PlanServer, serve_plan
from services.runtime.bus import Bus, Inbox, Latest
from services.runtime.service import Node
from services.scenario_loader import ScenarioLoader

if TYPE_CHECKING:  # python-can is imported only where a CAN backend is made
    from services.ftsensor.ati_emulator import AtiNetCanEmulator
    from services.ftsensor.ati_netcan import AtiNetCanDriver

log = logging.getLogger("orbitemu.ftsensor")
M = TypeVar("M", RobotState, SatelliteState)

#: A robot state older than this cannot be used for gravity compensation or contact [s]. The mockup's
#: orientation changes slowly (rad/s at most), so half a second of hold costs < 1 % of its weight in
#: compensation error, while a momentary hiccup of a peer does not fault the sensor.
ROBOT_STATE_TIMEOUT_S = 0.5
#: A state-driven contact is dropped when no new satellite states came for this long [s] (the ODS died or hangs).
#: Shorter would be wrong: while the ODS waits for the *other* satellite's packet, this sensor gets no new states,
#: and dropping out then would take its satellite out of lockstep. A paused ODS keeps publishing (paused) states:
#: the contact stays engaged, its last packet repeated (the ODS de-duplicates it), so that the resume goes on in
#: lockstep — dropping it took the ODS out of contact mode, and the resumed ODS then integrated ahead of the
#: packets (the "46 m kick", docs/ods.md).
CONTACT_HOLD_TIMEOUT_S = 0.5
#: `[contact] added_delay_s` at most [s] (the simulated loop delay: a study knob, not a transport model)
MAX_ADDED_DELAY_S = 0.5


@dataclass(frozen=True)
class RawSample:
    """One reading from a backend, sensor axes, torque about the sensor origin (arrays or 3-tuples)."""

    force: np.ndarray | Vec3
    torque: np.ndarray | Vec3
    status_word: int = 0
    status: tuple[str, ...] = ()
    faulty: bool = False
    saturated: bool = False
    error: str = ""


@dataclass(frozen=True)
class SensedWorld:
    """What a simulated sensor needs to know about the world this cycle (lab frame), as plain floats.

    Poses are (row-major rotation 9-tuple, translation); `other` is (COM pose, (linear, angular) velocity,
    box size) of the other mockup (see `SimSensor.read_floats`).
    """

    lab_T_sensor: Pose3
    own_twist_lab: tuple[Vec3, Vec3]
    other: tuple[Pose3, tuple[Vec3, Vec3], tuple[float, ...]] | None
    push_force_lab: Vec3
    push_torque_lab: Vec3


class SimBackend:
    """Simulated sensor: `SimSensor` plus the scenario's scripted pushes at the COM."""

    name = "sim"

    def __init__(self, sensor: SimSensor, sensor_T_com: pin.SE3, lab_T_R: pin.SE3, delay_s: float = 0.0) -> None:
        """`delay_s` [s] ≥ 0: each reading is the one felt `delay_s` earlier (`[contact] added_delay_s`, the loop
        delay of a real cell for studying its effect on a contact), linear between the two bracketing readings."""
        if not (math.isfinite(delay_s) and 0.0 <= delay_s <= MAX_ADDED_DELAY_S):
            raise ValueError(f"delay_s must be in [0, {MAX_ADDED_DELAY_S}] s, got {delay_s!r}")
        self.sensor, self.sensor_T_com, self.lab_T_R = sensor, sensor_T_com, lab_T_R
        self._sensor_T_com = pose_of_se3(sensor_T_com)
        self._lab_R_R: Mat3 = pose_of_se3(lab_T_R)[0]
        self.delay_s = float(delay_s)
        self._felt: deque[tuple[float, RawSample]] = deque()  # (time felt, reading), oldest first

    def wrench_felt(self, now_s: float, world: SensedWorld) -> tuple[Vec3, Vec3]:
        """The sensor-frame reading for this cycle (pushes added as a COM wrench in lab axes)."""
        force, torque, *_ = self.sensor.read_floats(
            now_s, world.lab_T_sensor, self._sensor_T_com, world.own_twist_lab, world.other, self._lab_R_R
        )
        pf, pt = world.push_force_lab, world.push_torque_lab
        if any(pf) or any(pt):
            Rs = world.lab_T_sensor[0]
            f_s = mat_tvec(Rs, pf)
            r = mat_tvec(Rs, pt)
            c = cross3(self._sensor_T_com[1], f_s)
            force = (force[0] + f_s[0], force[1] + f_s[1], force[2] + f_s[2])
            torque = (torque[0] + (r[0] + c[0]), torque[1] + (r[1] + c[1]), torque[2] + (r[2] + c[2]))
        return force, torque

    def read(self, now_s: float, world: SensedWorld | None) -> RawSample:
        """A reading, or a faulty sample when the world is unknown (no robot state); with a delay, the reading
        felt `delay_s` ago (faulty until one that old exists)."""
        if world is None:
            nan = (math.nan, math.nan, math.nan)
            sample = RawSample(nan, nan, faulty=True, error="no robot state")
        else:
            f, t = self.wrench_felt(now_s, world)
            sample = RawSample(f, t)
        return sample if self.delay_s == 0.0 else self._delayed(now_s, sample)

    def _delayed(self, now_s: float, sample: RawSample) -> RawSample:
        """The reading at `now_s − delay_s`, linear between the readings felt just before and after it."""
        felt = self._felt
        if felt and now_s < felt[-1][0]:  # time went back (a new run): the old readings are of another world
            felt.clear()
        felt.append((now_s, sample))
        t_want = now_s - self.delay_s
        while len(felt) > 1 and felt[1][0] <= t_want:
            felt.popleft()
        t0, s0 = felt[0]
        if t0 > t_want + 1e-12:
            nan = (math.nan, math.nan, math.nan)
            return RawSample(nan, nan, faulty=True, error="delay line filling")
        if len(felt) == 1 or t0 >= t_want or s0.faulty or felt[1][1].faulty:
            return s0
        t1, s1 = felt[1]
        a = (t_want - t0) / (t1 - t0)
        f0, f1, q0, q1 = _floats3(s0.force), _floats3(s1.force), _floats3(s0.torque), _floats3(s1.torque)
        return RawSample(tuple(x + a * (y - x) for x, y in zip(f0, f1, strict=True)),  # type: ignore[arg-type]
                         tuple(x + a * (y - x) for x, y in zip(q0, q1, strict=True)))  # type: ignore[arg-type]

    def close(self) -> None:
        """Nothing to release."""


class CanBackend:
    """ATI Net CAN OEM over python-can; optionally against the in-process device emulator fed by sim physics."""

    name = "can"

    def __init__(self, driver: AtiNetCanDriver, emulator: AtiNetCanEmulator | None = None,
                 physics: SimBackend | None = None) -> None:
        self.driver, self.emulator, self.physics = driver, emulator, physics

    def read(self, now_s: float, world: SensedWorld | None) -> RawSample:
        """Feed the emulator (if any) with what the sensor feels, then poll the device over CAN."""
        if self.emulator is not None and self.physics is not None and world is not None:
            f, t = self.physics.wrench_felt(now_s, world)
            self.emulator.set_wrench(f, t)
        r = self.driver.poll()
        w = np.asarray(r.wrench_sensor, float)
        return RawSample(
            w[:3].copy(), w[3:].copy(), int(r.status), tuple(r.status_names), bool(r.faulty), bool(r.saturated),
            "" if r.error is None else str(r.error),
        )

    def close(self) -> None:
        """Stop the emulator and release the bus."""
        if self.emulator is not None:
            self.emulator.stop()
        bus = getattr(self.driver, "bus", None)
        if bus is not None:
            bus.shutdown()


class SensorBackend(Protocol):
    """What the node reads: `SimBackend`, `CanBackend`, or the robot's built-in sensor (`ur_backend.UrFtBackend`)."""

    name: str

    def read(self, now_s: float, world: SensedWorld | None) -> RawSample:
        """One raw reading in sensor axes (faulty if anything is off)."""
        ...

    def close(self) -> None:
        """Release the hardware."""
        ...


class FtSensorNode(Node):
    """One F/T sensor: reading, processing, raw + contact wrench publishing, tare/clear/push commands."""

    service = "ftsensor"

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        plan: SensorPlan,
        backend_factory: Callable[[SimBackend], SensorBackend] | None = None,
        loader: PlanLoader | None = None,
    ) -> None:
        """`backend_factory(sim)`: the backend to read (default: the simulated physics `sim` itself);
        `loader`: where a reload reads another scenario's run plan (`services.reload`; default: the shipped
        scenarios, in their own lab)."""
        sensor_id = plan.sensor_id
        self.bus, self.keys, self.ident = bus, keys, sensor_id
        self._version = plan.scenario
        #: the scenario loaded last does not use this sensor: publish nothing
        self.unassigned = False
        self._configure(plan, backend_factory)
        bus.queryable(keys.ft_command(sensor_id), SensorCommandRequest, self.command, reject=self._refused)
        #: The one load path of a reload: allowed files, read off the loop (`services.reload`).
        self.plans = PlanServer(bus, loader or ScenarioLoader())
        serve_plan(bus, keys, self, self.plans)
        self._t_scn_prev: float | None = None
        self.fault = ""
        self.faults = 0
        self.samples = 0
        self._last_fault_logged = ""
        log.info("sensor ready", extra={"sensor": sensor_id, "backend": self.backend.name, "satellite": self.sat_id,
                                        "contact_pose_source": self.pose_source, "scenario": plan.scenario.label(),
                                        "feels_pushes": bool(plan.pushes)})

    def _configure(self, plan: SensorPlan,
                   backend_factory: Callable[[SimBackend], SensorBackend] | None = None) -> None:
        """Everything that follows from the plan; the backend is made on the first call and keeps its hardware
        afterwards (only the simulated physics it feels is replaced)."""
        bus, keys, sensor_id = self.bus, self.keys, self.ident
        self.plan = plan
        self.phase_s = plan.phase_s
        self.rate_hz = plan.rate_hz
        self.sat_id = plan.sat_id
        self.robot_id = plan.robot_id
        self.lab_T_R = plan.lab_T_R
        self.lab_T_base = plan.lab_T_base
        self.sensor_T_com = plan.sensor_T_com
        self.com_T_sensor = self.sensor_T_com.inverse()
        # plain-float copies of the constant transforms (the hot path never builds an SE3)
        self._lab_T_R = pose_of_se3(self.lab_T_R)
        self._lab_R_R = self._lab_T_R[0]
        self._R_R_lab = mat_t(self._lab_R_R)
        self._lab_T_base = pose_of_se3(self.lab_T_base)
        self._com_T_sensor = pose_of_se3(self.com_T_sensor)
        self.pose_source = plan.contact.pose_source
        sim = SimBackend(SimSensor(plan.sim, rng_seed=plan.rng_seed), self.sensor_T_com, self.lab_T_R,
                         delay_s=plan.added_delay_s)
        old: SensorBackend | None = getattr(self, "backend", None)
        if old is None:
            self.backend: SensorBackend = backend_factory(sim) if backend_factory is not None else sim
        elif isinstance(old, CanBackend):
            if old.physics is not None:
                old.physics = sim
        elif isinstance(old, SimBackend):
            self.backend = sim
        # any other backend is hardware that feels nothing simulated (`ur`): it is kept as it is
        if getattr(self.backend, "payload_compensated", False) and plan.processing.payload_mass_kg != 0.0:
            raise ValueError(f"sensor {sensor_id}: the backend's readings come payload-compensated by the robot, "
                             "but the plan compensates the payload again (plan and backend disagree)")
        self.processor = WrenchProcessor(plan.processing)
        self.processor.start_tare()
        # the scripted pushes this sensor feels (scenario time), if the plan gave them to it (else the ODS's)
        self.pushes = PushSchedule([list(plan.pushes)])
        self._has_pushes = bool(plan.pushes)  # no pushes: their mean wrench is zero, skip it
        self._own_robot = bus.latest(keys.robot_state(self.robot_id), RobotState)
        # pose_source = "ods": the contact is a function of the ODS states (emulated_contact.py), identical in
        # both sensors of a pair; "actual": the SimSensor's own contact at the robots' actual TCP poses.
        self._state_contact: StateContact | None = None
        self._contact_own: Inbox[SatelliteState] | None = None
        self._contact_other: Inbox[SatelliteState] | None = None
        self._contact_updated_ns = 0
        #: the last tick with a new state of our satellite / of the other one (any run state): the ODS is there
        #: while both are recent. Taken per stream: the two states of one ODS tick can land in different ticks.
        self._own_heard_ns = self._other_heard_ns = 0
        if self.pose_source == "ods":
            other_sat = plan.contact.others[0] if plan.contact.others else None
            if other_sat is not None:
                tick_s = plan.contact.ods_tick_s  # the force acts in the ODS one tick later, for one tick
                self._state_contact = StateContact(self.sat_id, np.asarray(plan.size_m, float), other_sat[0],
                                                   np.asarray(other_sat[1], float), plan.contact.params,
                                                   lead_s=tick_s, hold_s=tick_s)
                self._contact_own = bus.inbox(keys.sat_state(self.sat_id), SatelliteState, maxlen=64)
                self._contact_other = bus.inbox(keys.sat_state(other_sat[0]), SatelliteState, maxlen=64)
        # the own satellite's newest state (scenario time): the contact inbox's subscription serves it too
        self._own_sat: Latest[SatelliteState] | Inbox[SatelliteState] = (
            self._contact_own if self._contact_own is not None
            else bus.latest(keys.sat_state(self.sat_id), SatelliteState)
        )
        # the other mockups, at their robots' actual TCP poses (pose_source = "actual" only: subscribed only then)
        self._others: list[tuple[tuple[float, ...], Latest[RobotState], Pose3]] = [
            (tuple(np.asarray(size, float).reshape(3).tolist()), bus.latest(keys.robot_state(robot), RobotState),
             pose_of_se3(lab_T_base))
            for _sat, size, robot, lab_T_base in plan.contact.others
            if self._state_contact is None
        ]
        self._deadband_f, self._deadband_t = plan.deadband_force_n, plan.deadband_torque_nm
        self._pub_raw = bus.publisher(keys.ft_raw(sensor_id))
        self._pub_wrench = bus.publisher(keys.sat_wrench(self.sat_id))

    # ---- the run plan (services.reload) ----------------------------------------------------------------------
    def plan_version(self) -> ScenarioVersion:
        """The scenario version this sensor runs."""
        return self._version

    def check_reload(self, plan: RunPlan) -> str:
        """A sensor only measures: it can always switch (it tares again), if its rate stays."""
        if f"ftsensor/{self.ident}" in plan.problems:
            return plan.problems[f"ftsensor/{self.ident}"]
        sp = plan.sensors.get(self.ident)
        if sp is not None and sp.rate_hz != self.rate_hz:
            return f"sensor {self.ident}: the new scenario's rate {sp.rate_hz:g} Hz needs a restart"
        if sp is not None and sp.backend != self.plan.backend:
            return f"sensor {self.ident}: the new scenario's backend {sp.backend} needs a restart"
        return ""

    def apply_reload(self, plan: RunPlan) -> str:
        """Take the new plan and tare again, or fall silent if the new scenario does not use this sensor."""
        self._version = plan.scenario
        sp = plan.sensors.get(self.ident)
        if sp is None:
            self.unassigned = True
            return f"sensor {self.ident} is not used by {plan.scenario.name}: silent"
        self.unassigned = False
        self._configure(sp)
        self._t_scn_prev = None
        return ""

    # ---- commands ---------------------------------------------------------------------------------------------
    def _refused(self, reason: str) -> SensorCommandReply:
        """The reply to a command the bus could not decode or that breaks the message's bounds."""
        if "$.command" in reason:
            reason += f" (allowed: {', '.join(SENSOR_COMMANDS)})"
        return SensorCommandReply(ok=False, message=reason, faulty=bool(self.fault), fault=self.fault)

    def command(self, req: SensorCommandRequest) -> SensorCommandReply:
        """tare / clear_fault / push / status."""
        if req.command not in SENSOR_COMMANDS:
            return SensorCommandReply(ok=False, message=f"unknown command {req.command!r} "
                                      f"(allowed: {', '.join(SENSOR_COMMANDS)})", fault=self.fault)
        if req.command == "tare":
            self.processor.start_tare()
            return SensorCommandReply(ok=True, message="taring", faulty=True, fault="taring")
        if req.command == "clear_fault":
            self.processor.clear_faults()
            self.fault = ""
            return SensorCommandReply(ok=True, message="faults cleared")
        if req.command == "push":
            sim = self.backend if isinstance(self.backend, SimBackend) else getattr(self.backend, "physics", None)
            if sim is None:
                return SensorCommandReply(ok=False, message="operator pushes need a simulated sensor")
            try:
                sim.sensor.operator_push(
                    np.asarray(req.direction, float) @ self.lab_T_R.rotation.T, req.magnitude_n,
                    self.bus.clock.now_ns() * 1e-9, req.duration_s, frame="lab",
                )
            except ValueError as err:
                return SensorCommandReply(ok=False, message=str(err))
            log.info("operator push", extra={"direction_R": list(req.direction), "magnitude_n": req.magnitude_n,
                                             "duration_s": req.duration_s})
            return SensorCommandReply(ok=True, message="push scheduled")
        return SensorCommandReply(ok=True, message=self.fault or "ok", faulty=bool(self.fault), fault=self.fault)

    # ---- the cycle --------------------------------------------------------------------------------------------
    def _fresh(self, latest: Latest[M] | Inbox[M], now_ns: int) -> M | None:
        rec = latest.get()
        if rec is None or now_ns - rec.recv_ns > ROBOT_STATE_TIMEOUT_S * 1e9:
            return None
        return rec.msg

    def _scenario_time(self, now_ns: int) -> float | None:
        st = self._fresh(self._own_sat, now_ns)
        if st is None:
            return None
        t = st.scenario_time_s
        if st.run_state == "running":
            t += max(0.0, (now_ns - st.timestamp.to_ns()) * 1e-9)
        return t

    def _com_in_lab(self, robot: RobotState | None, lab_T_base: Pose3) -> tuple[Pose3, Vec3, Vec3] | None:
        """Pose and twist (lab axes) of a mockup COM at the robot's actual TCP (None without a robot state)."""
        RR = self._lab_R_R
        if robot is None:
            return None
        tw = robot.tcp_twist_R
        return (pose_mul(lab_T_base, _pose_of_msg(robot.tcp_base)),
                mat_vec(RR, (tw.linear.x, tw.linear.y, tw.linear.z)),
                mat_vec(RR, (tw.angular.x, tw.angular.y, tw.angular.z)))

    def _world(
        self, now_ns: int
    ) -> tuple[SensedWorld | None, Pose3 | None, list[tuple[Vec3, Vec3, tuple[float, float] | None]]]:
        """The world this tick (pushes included) and the readings to take: one per new pair of satellite states
        during an emulated contact, or one for a scripted-push slice; each tagged (start, duration) with the
        scenario-time interval it was computed for, so the ODS applies it exactly once, over that interval."""
        own_robot = self._fresh(self._own_robot, now_ns)
        if own_robot is None:
            return None, None, []
        lab_T_sensor_actual = pose_mul(pose_mul(self._lab_T_base, _pose_of_msg(own_robot.tcp_base)),
                                       self._com_T_sensor)
        own = self._com_in_lab(own_robot, self._lab_T_base)
        assert own is not None
        other = None
        for size, rob, lab_T_base in (self._others if self._state_contact is None else ()):
            o = self._com_in_lab(self._fresh(rob, now_ns), lab_T_base)
            if o is not None:
                other = (o[0], (o[1], o[2]), size)
                break
        t_scn = self._scenario_time(now_ns)
        pf = pt = (0.0, 0.0, 0.0)
        push_tag: tuple[float, float] | None = None
        if t_scn is not None:
            if self._has_pushes and self._t_scn_prev is not None and t_scn > self._t_scn_prev:
                f_R, t_R = self.pushes.mean_wrench(self._t_scn_prev, t_scn)
                if np.count_nonzero(f_R[0]) or np.count_nonzero(t_R[0]):  # this slice of the push, for this interval
                    push_tag = (self._t_scn_prev, t_scn - self._t_scn_prev)
                pf = mat_vec(self._lab_R_R, tuple(f_R[0].tolist()))
                pt = mat_vec(self._lab_R_R, tuple(t_R[0].tolist()))
            if self._t_scn_prev is None or t_scn >= self._t_scn_prev:
                self._t_scn_prev = t_scn
        contacts: list[tuple[Vec3, Vec3, tuple[float, float] | None]] = []
        if self._state_contact is not None and self._contact_own is not None and self._contact_other is not None:
            sc = self._state_contact
            mine = [r.msg for r in self._contact_own.drain()]
            theirs = [r.msg for r in self._contact_other.drain()]
            stepped = sc.offer(mine, theirs, self.lab_T_R)
            if mine:  # the ODS is there (paused or not) while both streams come: an engaged contact is kept
                self._own_heard_ns = now_ns  # for its resume
            if theirs:
                self._other_heard_ns = now_ns
            heard_ns = min(self._own_heard_ns, self._other_heard_ns)
            if stepped:
                self._contact_updated_ns = now_ns
                # every stepped pair's packet is tagged with its interval, engaged or not (lockstep: the ODS waits
                # for each one, so it can never integrate ahead of a sensor that lags and meet the first touch
                # unopposed; measured live before, on an overloaded 2-core machine: restitution 0.3–4.7 for 0.2)
                contacts = [(_floats3(f), _floats3(t), (start, dur) if start is not None else None)
                            for f, t, start, dur, _engaged in stepped]
            elif now_ns - max(self._contact_updated_ns, heard_ns) > CONTACT_HOLD_TIMEOUT_S * 1e9:
                sc.clear()  # no new state pair for long: never hold a contact force on old information
                sc.engaged = False
            elif sc.apply_from_s is not None:  # no new pair: the same packet again (the ODS de-dups)
                contacts = [(_floats3(sc.force_lab), _floats3(sc.torque_lab), (sc.apply_from_s, sc.apply_for_s))]
        if push_tag is not None and not any(tag is not None for _, _, tag in contacts):
            contacts = [((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), push_tag)]
        lab_T_sensor = pose_mul(own[0], self._com_T_sensor)
        return SensedWorld(lab_T_sensor, (own[1], own[2]), other, pf, pt), lab_T_sensor_actual, contacts

    def _deadband(self, force: Vec3, torque: Vec3) -> tuple[Vec3, Vec3]:
        """Zero a force (torque) whose magnitude is below the deadband: sensor noise and the tare residual would
        otherwise push a free-floating satellite for ever (1 mN for 10 s is 1 cm/s on 1 kg)."""
        if math.sqrt(force[0] * force[0] + force[1] * force[1] + force[2] * force[2]) < self._deadband_f:
            force = (0.0, 0.0, 0.0)
        if math.sqrt(torque[0] * torque[0] + torque[1] * torque[1] + torque[2] * torque[2]) < self._deadband_t:
            torque = (0.0, 0.0, 0.0)
        return force, torque

    def tick(self, now_ns: int) -> None:
        """Read, process, publish raw and contact wrenches (one reading per emulated-contact packet)."""
        self.plans.poll()  # a reload read off the loop switches here
        if self.unassigned:  # not part of the scenario loaded last: its satellite is not ours
            return
        world, lab_T_sensor, contacts = self._world(now_ns)
        if not contacts or world is None:
            self._measure(now_ns, world, lab_T_sensor, None)
            return
        for cf, ct, tag in contacts:
            felt = SensedWorld(world.lab_T_sensor, world.own_twist_lab, world.other,
                               (world.push_force_lab[0] + cf[0], world.push_force_lab[1] + cf[1],
                                world.push_force_lab[2] + cf[2]),
                               (world.push_torque_lab[0] + ct[0], world.push_torque_lab[1] + ct[1],
                                world.push_torque_lab[2] + ct[2]))
            self._measure(now_ns, felt, lab_T_sensor, tag)

    def _measure(self, now_ns: int, world: SensedWorld | None, lab_T_sensor: Pose3 | None,
                 tag: tuple[float, float] | None) -> None:
        """One reading → raw message → processing → contact-wrench message (tagged with a packet interval)."""
        now_s = now_ns * 1e-9
        raw = self.backend.read(now_s, world)
        stamp = Time.from_ns(now_ns)
        self.samples += 1
        f, t = _floats3(raw.force), _floats3(raw.torque)
        isfinite = math.isfinite
        finite = (isfinite(f[0]) and isfinite(f[1]) and isfinite(f[2]) and isfinite(t[0]) and isfinite(t[1])
                  and isfinite(t[2]))
        if self._pub_raw.matching:  # the raw stream is for recorders and dashboards only
            self._pub_raw.put(
                RawWrench(
                    timestamp=stamp, sensor_id=self.ident, backend=self.backend.name,
                    wrench=Wrench(force=_vector3(f, finite), torque=_vector3(t, finite)),
                    status_word=raw.status_word, status=list(raw.status), faulty=raw.faulty or not finite,
                    saturated=raw.saturated, frame_id=f"sensor/{self.ident}",
                )
            )
        fault = raw.error or ("status: " + ",".join(raw.status) if raw.faulty and raw.status else "")
        if raw.faulty and not fault:
            fault = "faulty reading"
        if lab_T_sensor is None:
            fault = fault or "no robot state"
            force_R = torque_R = (0.0, 0.0, 0.0)
        else:
            fR, tR, p_faulty, p_overload, p_saturated = self.processor.process_floats(
                f, t, now_s, lab_T_sensor[0], self._R_R_lab, faulty=raw.faulty or not finite,
                saturated=raw.saturated,
            )
            force_R, torque_R = self._deadband(fR, tR)
            if p_overload:
                fault = fault or "overload (latched; clear_fault to release)"
            if p_saturated:
                fault = fault or "saturated (latched; clear_fault to release)"
            if p_faulty:
                fault = fault or "faulty reading"
        if self.processor.taring:
            fault = fault or "taring"
        if fault and fault != self._last_fault_logged and fault != "taring":
            # before the controller's first state arrived this is start-up, not a fault worth a warning
            (log.warning if self._own_robot.count else log.info)(
                "wrench marked faulty", extra={"sensor": self.ident, "fault": fault})
        if not fault and self._last_fault_logged and self._last_fault_logged != "taring":
            log.info("sensor healthy again", extra={"sensor": self.ident})
        self._last_fault_logged = fault
        self.fault = fault
        self.faults += int(bool(fault))
        self._pub_wrench.put(
            ContactWrench(
                timestamp=stamp, sat_id=self.sat_id, sensor_id=self.ident,
                wrench=Wrench(force=_ZERO3, torque=_ZERO3) if fault else Wrench(
                    force=Vector3(force_R[0], force_R[1], force_R[2]),
                    torque=Vector3(torque_R[0], torque_R[1], torque_R[2])),
                faulty=bool(fault), fault=fault, source_stamp=stamp,
                apply_from_s=None if tag is None or fault else tag[0],
                apply_for_s=0.0 if tag is None or fault else tag[1],
            )
        )

    def status(self) -> tuple[str, str, dict[str, float | int | str | bool]]:
        """ok / faulty, with counters."""
        return ("faulty" if self.fault else "ok"), self.fault, {
            "backend": self.backend.name, "samples": self.samples, "faulty_samples": self.faults,
            "filter_delay_ms": round(self.processor.delay_s * 1e3, 3), "satellite": self.sat_id,
        }

    def close(self) -> None:
        """Release the backend (and the scenario loader's thread)."""
        try:
            self.backend.close()
        finally:
            self.plans.close()


_ZERO3 = Vector3(0.0, 0.0, 0.0)
_BIG = sys.float_info.max


def _pose_of_msg(pose: Pose) -> Pose3:
    """Pose message → plain-float pose (quaternion normalised, as `convert.pose_se3`)."""
    o, p = pose.orientation, pose.position
    return quat_rotation(o.x, o.y, o.z, o.w), (p.x, p.y, p.z)


def _floats3(x: object) -> Vec3:
    if type(x) is tuple:
        return x
    return tuple(np.asarray(x, dtype=float).reshape(3).tolist())


def _vector3(v: Vec3, finite: bool) -> Vector3:
    """Vector3 of a 3-tuple, non-finite values replaced as np.nan_to_num does (nan → 0, ±inf → ±max)."""
    if finite or all(math.isfinite(x) for x in v):
        return Vector3(v[0], v[1], v[2])
    a, b, c = (0.0 if math.isnan(x) else (math.copysign(_BIG, x) if math.isinf(x) else x) for x in v)
    return Vector3(a, b, c)
