"""Every message type of orbitemu, written once.

Typed `msgspec.Struct`s, JSON on the wire. Field names follow Foxglove's well-known schemas where one exists
(`position {x,y,z}`, `orientation {x,y,z,w}`, `timestamp {sec,nsec}`, `foxglove.FrameTransform`), so Foxglove
shows poses from a recording without conversion. JSON Schemas for mcap channels are exported from these same
definitions (`services.interfaces.codec.json_schema`).

Conventions (docs/conventions.md): SI units, quaternions scalar-last x, y, z, w, frames named in `frame_id`.
"""

from __future__ import annotations

from typing import Annotated, ClassVar, Literal, get_args

import msgspec

# ---------------------------------------------------------------------------------------------------------------
# Value bounds, checked when a message is decoded (one definition: a payload outside them is refused by the bus
# and counted, it never reaches a node). Construction in code does not check them.
# ---------------------------------------------------------------------------------------------------------------

#: Largest whole seconds of a stamp: every stamp is a valid mcap time, [0, 2^64) ns.
MAX_STAMP_SEC = (2**64 - 1) // 1_000_000_000 - 1
#: Bound of any vector component (positions [m], velocities, forces [N], torques [N·m]): rejects Inf, NaN and
#: absurd values; the lab's numbers are below 1e3, orbits' below 1e8.
MAX_COMPONENT = 1e9
Component = Annotated[float, msgspec.Meta(ge=-MAX_COMPONENT, le=MAX_COMPONENT)]
#: A quaternion component (a unit quaternion's are in [-1, 1]; slack for rounding, normalised by receivers).
QuatComponent = Annotated[float, msgspec.Meta(ge=-1.5, le=1.5)]
#: Bounds of a live gain change (`GainsRequest`): non-negative like the scenario files; above 1e4 the VFDM
#: (paper eq. 13) only saturates its set-point limiter, and a gain of 1e308 overflowed it.
MAX_GAIN = 1e4
GainValue = Annotated[float, msgspec.Meta(ge=0.0, le=MAX_GAIN)]
#: VFDM iterations per cycle: the scenario files' bound (scenario `Gains.iterations`); 100,000 dropped a
#: 500 Hz controller to 5.5 Hz.
Iterations = Annotated[int, msgspec.Meta(ge=1, le=1000)]
#: An operator push (`SensorCommandRequest`): at most the default overload threshold of the sensor processing
#: (200 N) for at most 10 s; its direction is a 3-vector of bounded components.
MAX_PUSH_FORCE_N = 200.0
MAX_PUSH_DURATION_S = 10.0
#: Longest interval one contact packet covers [s] (real ones cover one sensor tick, 2 ms).
MAX_PACKET_S = 1.0
#: Short words (commands, ops) and free text (reasons, scenario names) in requests.
Word = Annotated[str, msgspec.Meta(max_length=32)]
Text = Annotated[str, msgspec.Meta(max_length=256)]

# ---------------------------------------------------------------------------------------------------------------
# Building blocks (Foxglove field names)
# ---------------------------------------------------------------------------------------------------------------


class Time(msgspec.Struct, frozen=True, gc=False):
    """A time stamp: whole seconds and nanoseconds (Foxglove `Time`)."""

    sec: Annotated[int, msgspec.Meta(ge=0, le=MAX_STAMP_SEC)]
    nsec: Annotated[int, msgspec.Meta(ge=0, le=999_999_999)]

    @classmethod
    def from_ns(cls, t_ns: int) -> Time:
        """Split integer nanoseconds into (sec, nsec)."""
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        return cls(sec=sec, nsec=nsec)

    @classmethod
    def from_s(cls, t_s: float) -> Time:
        """From float seconds, rounded to the nearest nanosecond."""
        return cls.from_ns(round(t_s * 1e9))

    def to_ns(self) -> int:
        """Integer nanoseconds."""
        return self.sec * 1_000_000_000 + self.nsec

    def to_s(self) -> float:
        """Float seconds."""
        return self.sec + self.nsec * 1e-9


class Vector3(msgspec.Struct, frozen=True):
    """A 3-vector (Foxglove `Vector3`)."""

    x: Component
    y: Component
    z: Component

    def to_list(self) -> list[float]:
        """As [x, y, z]."""
        return [self.x, self.y, self.z]

    @classmethod
    def of(cls, v: object) -> Vector3:
        """From any length-3 sequence or array."""
        a, b, c = (float(t) for t in v)  # type: ignore[attr-defined]
        return cls(x=a, y=b, z=c)


class Quaternion(msgspec.Struct, frozen=True, gc=False):
    """A unit quaternion, scalar last (Foxglove `Quaternion`)."""

    x: QuatComponent
    y: QuatComponent
    z: QuatComponent
    w: QuatComponent

    def to_list(self) -> list[float]:
        """As [x, y, z, w]."""
        return [self.x, self.y, self.z, self.w]

    @classmethod
    def of(cls, q: object) -> Quaternion:
        """From any length-4 x, y, z, w sequence or array."""
        a, b, c, d = (float(t) for t in q)  # type: ignore[attr-defined]
        return cls(x=a, y=b, z=c, w=d)


class Pose(msgspec.Struct, frozen=True, gc=False):
    """A rigid pose (Foxglove `Pose`): position [m] and orientation of a child frame in a parent frame."""

    position: Vector3
    orientation: Quaternion


class Twist(msgspec.Struct, frozen=True, gc=False):
    """Linear [m/s] and angular [rad/s] velocity, both expressed in the message's frame."""

    linear: Vector3
    angular: Vector3


class Wrench(msgspec.Struct, frozen=True, gc=False):
    """Force [N] and torque [N·m] expressed in the message's frame."""

    force: Vector3
    torque: Vector3


ZERO3 = Vector3(0.0, 0.0, 0.0)
IDENTITY_Q = Quaternion(0.0, 0.0, 0.0, 1.0)


# ---------------------------------------------------------------------------------------------------------------
# Published state
# ---------------------------------------------------------------------------------------------------------------


class SatelliteState(msgspec.Struct, frozen=True, gc=False):
    """`emu/sat/{sat}/state`: one satellite's state in the CW frame R, from the ODS (paper eqs. 1–7).

    `pose` is the satellite body (its COM) in R; `twist.linear` is the velocity in R; `twist.angular` is the
    body rate *relative to R* expressed in R axes ("at rest in the lab" = zero). `applied_wrench` is the
    wrench the ODS applied over its last step (after scaling), at the COM in R axes. `wrench_stamp` is the raw
    sensor time stamp of the newest wrench taken in (for end-to-end latency).
    """

    SCHEMA: ClassVar[str] = "orbitemu.SatelliteState"

    timestamp: Time
    sat_id: str
    scenario_time_s: float
    run_state: str
    pose: Pose
    twist: Twist
    applied_wrench: Wrench
    wrench_stale: bool = False
    wrench_stamp: Time | None = None
    frame_id: str = "R"
    #: Acceleration of the COM in R [m/s²] and of the body rate relative to R (R axes) [rad/s²] under the wrench
    #: being held (services.ods.acceleration): what the controllers predict with (None: not published).
    linear_acceleration: Vector3 | None = None
    angular_acceleration: Vector3 | None = None
    #: `[ods] time_scale`: scenario seconds per wall second. With k ≠ 1 `twist` is the lab rate (scenario rate
    #: × k: what the mockup must move at), `scenario_time_s` stays scenario time.
    time_scale: float = 1.0
    #: Docking: the id of the satellite this one is latched to in a rigid stack ("" while free).
    docked_with: str = ""


#: The rendezvous guidance's phases (services.core.rendezvous.PHASES), in the order it runs them.
ThrustPhase = Literal["transfer", "coast", "hold", "approach", "standoff"]
#: An id chunk as it appears in a key (services.interfaces.keys.ID_PATTERN: at most 64 characters).
Ident = Annotated[str, msgspec.Meta(max_length=64)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0, le=MAX_COMPONENT)]


class Thrust(msgspec.Struct, frozen=True, gc=False):
    """`emu/sat/{sat}/thrust`: the thrust a chaser's guidance applies over one guidance period, from the ODS
    (docs/rendezvous.md). One message per period, published when the ODS has integrated into it.

    `force` (R axes) is held constant over [scenario_time_s, scenario_time_s + period_s) and is part of the
    satellite's `applied_wrench`; `force_body` is the same force in body axes, where the per-axis limits apply;
    `commanded_impulse` is what the guidance asked of the thrusters (body axes, before deadband, saturation and
    the minimum impulse bit). `delta_v_used_mps` is the running Σ|impulse|/m over axes and periods;
    `reference_error` the chaser's position relative to its phase's reference (hold or stand-off point) at the
    period's start; `arrival_error` its position relative to the hold point at the planned arrival (None before).
    """

    SCHEMA: ClassVar[str] = "orbitemu.Thrust"

    timestamp: Time
    sat_id: Ident
    target_id: Ident
    scenario_time_s: NonNegative
    period_s: Annotated[float, msgspec.Meta(gt=0.0, le=MAX_PACKET_S)]
    phase: ThrustPhase
    force: Vector3
    force_body: Vector3
    commanded_impulse: Vector3
    delta_v_used_mps: NonNegative
    reference_error: Vector3
    arrival_error: Vector3 | None = None
    frame_id: Annotated[str, msgspec.Meta(max_length=8)] = "R"


class ContactWrench(msgspec.Struct, frozen=True, gc=False):
    """`emu/sat/{sat}/wrench`: the external contact wrench on a satellite at its COM, in R axes (ftsensor).

    `faulty` marks a wrench that must not move the satellite (sensor fault, timeout, saturation...); the ODS
    ignores it. `source_stamp` is the raw reading's time stamp (for end-to-end latency).

    `apply_from_s` / `apply_for_s`: set by a simulated sensor whose contact is computed from the ODS states
    (`pose_source = "ods"`): the scenario-time interval this wrench was computed for. The ODS applies it over
    exactly that interval, so the two bodies of a contact receive their equal and opposite wrenches at the same
    scenario time whatever the transport timing. A measured wrench has none and is held until the next one.
    """

    SCHEMA: ClassVar[str] = "orbitemu.ContactWrench"

    timestamp: Time
    sat_id: str
    sensor_id: str
    wrench: Wrench
    faulty: bool = False
    fault: str = ""
    source_stamp: Time | None = None
    apply_from_s: Annotated[float, msgspec.Meta(ge=0.0, le=MAX_COMPONENT)] | None = None
    apply_for_s: Annotated[float, msgspec.Meta(ge=0.0, le=MAX_PACKET_S)] = 0.0
    frame_id: str = "R"


class RawWrench(msgspec.Struct, frozen=True, gc=False):
    """`emu/ft/{sensor}/raw`: force/torque as measured, sensor axes, torque about the sensor origin."""

    SCHEMA: ClassVar[str] = "orbitemu.RawWrench"

    timestamp: Time
    sensor_id: str
    backend: str
    wrench: Wrench
    status_word: int = 0
    status: list[str] = msgspec.field(default_factory=list)
    faulty: bool = False
    saturated: bool = False
    frame_id: str = ""


class RobotState(msgspec.Struct, frozen=True, gc=False):
    """`emu/robot/{robot}/state`: measured joints and the actual TCP (= mockup COM) pose, from a controller.

    The TCP is given in the robot base frame and in R, so it compares directly with its satellite's state.
    `mode` is "tracking", "holding" or "converging" (a resume moving the TCP onto its paused satellite at the
    bounded re-convergence speed); `hold_reason` says why it holds ("" when tracking; "reconverging" / "converged"
    while converging).
    """

    SCHEMA: ClassVar[str] = "orbitemu.RobotState"

    timestamp: Time
    robot_id: str
    sat_id: str
    q: list[float]
    dq: list[float]
    q_cmd: list[float]
    tcp_base: Pose
    tcp_R: Pose
    tcp_twist_R: Twist
    mode: str
    hold_reason: str
    position_error_m: float
    rotation_error_rad: float
    cycle: int
    overruns: int
    target_stamp: Time | None = None
    latency_s: float = 0.0
    backend: str = "sim"
    #: the robot's own mode by name ("normal"; "protective_stop", "robot_emergency_stop", "reduced",
    #: "connection_lost", ... for a real arm): anything else holds the controller (hold_reason "robot_mode")
    robot_mode: str = "normal"
    #: progress of an operator-commanded approach to the start pose, 0–1 (-1: none running)
    approach_progress: float = -1.0


class RobotTarget(msgspec.Struct, frozen=True, gc=False):
    """`emu/robot/{robot}/target`: the TCP target being tracked (after latency feed-forward), base frame."""

    SCHEMA: ClassVar[str] = "orbitemu.RobotTarget"

    timestamp: Time
    robot_id: str
    pose: Pose
    twist: Twist
    source_stamp: Time | None = None
    frame_id: str = ""


class EStop(msgspec.Struct, frozen=True, gc=False):
    """`emu/estop`: latched emergency stop (`engaged=True`) or its release."""

    SCHEMA: ClassVar[str] = "orbitemu.EStop"

    timestamp: Time
    engaged: bool
    source: str = ""
    reason: str = ""


class EStopLatchRequest(msgspec.Struct, frozen=True, gc=False):
    """Query on `emu/estop/latched`: what is the newest e-stop message you have seen? (no fields)"""


class EStopLatchReply(msgspec.Struct, frozen=True):
    """Reply on `emu/estop/latched`: the newest `EStop` the answering node received (None: none yet)."""

    service: str
    id: str
    last: EStop | None = None


class ServiceStatus(msgspec.Struct, frozen=True, gc=False):
    """`emu/status/{service}/{id}`: a service's health, published at ~2 Hz.

    `state` is the service's own state word (e.g. ODS run state, controller mode); `loop_*` are the fixed-rate
    loop's statistics; `details` carries service-specific numbers and flags.
    """

    SCHEMA: ClassVar[str] = "orbitemu.ServiceStatus"

    timestamp: Time
    service: str
    id: str
    state: str
    message: str = ""
    loop_hz: float = 0.0
    cycles: int = 0
    overruns: int = 0
    max_lateness_s: float = 0.0
    details: dict[str, float | int | str | bool] = msgspec.field(default_factory=dict)
    #: Cycles not completed within one period of their slot (the next was due first), skipped slots included.
    deadline_misses: int = 0


class FrameTransform(msgspec.Struct, frozen=True, gc=False):
    """Foxglove `FrameTransform`: pose of `child_frame_id` in `parent_frame_id` (recordings, 3D panel)."""

    SCHEMA: ClassVar[str] = "foxglove.FrameTransform"

    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


# ---------------------------------------------------------------------------------------------------------------
# Requests and replies (queryables)
# ---------------------------------------------------------------------------------------------------------------

OdsCommand = Literal["status", "load", "start", "pause", "resume", "reset", "stop"]
ODS_COMMANDS: tuple[str, ...] = get_args(OdsCommand)


class OdsControlRequest(msgspec.Struct, frozen=True, gc=False, forbid_unknown_fields=True):
    """`emu/ods/control` request. `scenario` (a path or a name under scenarios/) goes with "load"."""

    SCHEMA: ClassVar[str] = "orbitemu.OdsControlRequest"

    command: OdsCommand
    scenario: Text = ""
    reason: Text = ""


class OdsControlReply(msgspec.Struct, frozen=True, gc=False):
    """`emu/ods/control` reply: whether the command was applied, and the ODS state after it."""

    SCHEMA: ClassVar[str] = "orbitemu.OdsControlReply"

    ok: bool
    state: str
    message: str = ""
    scenario: str = ""
    scenario_time_s: float = 0.0
    pause_reason: str = ""


class Gains(msgspec.Struct, frozen=True, gc=False):
    """VFDM gains (paper eq. 13, Table 1) that can change live."""

    p_trans: float
    p_rot: float
    d_trans: float
    d_rot: float
    error_scale: float
    iterations: int


class GainsRequest(msgspec.Struct, frozen=True, gc=False, forbid_unknown_fields=True):
    """`emu/robot/{robot}/gains` request: "get", or "set" with the fields to change (others kept)."""

    SCHEMA: ClassVar[str] = "orbitemu.GainsRequest"

    op: Literal["get", "set"] = "get"
    p_trans: GainValue | None = None
    p_rot: GainValue | None = None
    d_trans: GainValue | None = None
    d_rot: GainValue | None = None
    error_scale: GainValue | None = None
    iterations: Iterations | None = None


class GainsReply(msgspec.Struct, frozen=True, gc=False):
    """`emu/robot/{robot}/gains` reply: the gains in force after the request."""

    SCHEMA: ClassVar[str] = "orbitemu.GainsReply"

    ok: bool
    gains: Gains | None = None
    message: str = ""


SensorCommand = Literal["status", "tare", "clear_fault", "push"]
SENSOR_COMMANDS: tuple[str, ...] = get_args(SensorCommand)


class SensorCommandRequest(msgspec.Struct, frozen=True, gc=False, forbid_unknown_fields=True):
    """`emu/ft/{sensor}/command` request: tare, clear a latched fault, or an operator push (sim backend).

    A push is a force of `magnitude_n` along `direction` (R axes, normalised by the sensor) at the mockup COM,
    lasting `duration_s`.
    """

    SCHEMA: ClassVar[str] = "orbitemu.SensorCommandRequest"

    command: SensorCommand
    direction: Annotated[list[Component], msgspec.Meta(min_length=3, max_length=3)] = msgspec.field(
        default_factory=lambda: [1.0, 0.0, 0.0]
    )
    magnitude_n: Annotated[float, msgspec.Meta(ge=0.0, le=MAX_PUSH_FORCE_N)] = 0.0
    duration_s: Annotated[float, msgspec.Meta(ge=0.0, le=MAX_PUSH_DURATION_S)] = 0.0


class SensorCommandReply(msgspec.Struct, frozen=True, gc=False):
    """`emu/ft/{sensor}/command` reply."""

    SCHEMA: ClassVar[str] = "orbitemu.SensorCommandReply"

    ok: bool
    message: str = ""
    faulty: bool = False
    fault: str = ""


PlanOp = Literal["status", "check", "load"]
PLAN_OPS: tuple[str, ...] = get_args(PlanOp)


class PlanRequest(msgspec.Struct, frozen=True, gc=False, forbid_unknown_fields=True):
    """`emu/plan/{service}/{id}` request: which scenario version do you run (`status`), could you load
    `scenario` now (`check`: compiles its plan, refuses while a robot moves), load it (`load`)."""

    SCHEMA: ClassVar[str] = "orbitemu.PlanRequest"

    op: PlanOp = "status"
    scenario: Text = ""


class PlanReply(msgspec.Struct, frozen=True, gc=False):
    """`emu/plan/{service}/{id}` reply: the scenario (name and content hash) the service runs after the request;
    `ok` False with the reason in `message` when it refused."""

    SCHEMA: ClassVar[str] = "orbitemu.PlanReply"

    ok: bool
    service: str
    id: str
    scenario: str
    scenario_hash: str
    message: str = ""


APPROACH_OPS = ("status", "start", "abort")


class ApproachRequest(msgspec.Struct, frozen=True, gc=False):
    """`emu/robot/{robot}/approach` request: start the approach to the start pose (operator command), abort it, or
    status. `speed_fraction` (0 < f ≤ 1) overrides the configured fraction of the joint speed limits."""

    SCHEMA: ClassVar[str] = "orbitemu.ApproachRequest"

    op: str = "status"
    speed_fraction: float | None = None


class ApproachReply(msgspec.Struct, frozen=True, gc=False):
    """`emu/robot/{robot}/approach` reply: state "idle" | "required" | "approaching" | "done" | "aborted"."""

    SCHEMA: ClassVar[str] = "orbitemu.ApproachReply"

    ok: bool
    state: str
    message: str = ""
    progress: float = 0.0
    duration_s: float = 0.0
    distance_m: float = 0.0


#: Every published or exchanged message type, for schema export and tests that walk them all.
ALL_MESSAGES: tuple[type[msgspec.Struct], ...] = (
    SatelliteState,
    Thrust,
    ContactWrench,
    RawWrench,
    RobotState,
    RobotTarget,
    EStop,
    ServiceStatus,
    FrameTransform,
    OdsControlRequest,
    OdsControlReply,
    GainsRequest,
    GainsReply,
    SensorCommandRequest,
    SensorCommandReply,
    PlanRequest,
    PlanReply,
    ApproachRequest,
    ApproachReply,
)
