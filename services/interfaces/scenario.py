"""Scenario files (`scenarios/*.toml`): orbit, ODS, satellites, robots, sensors, contact — typed and strict.

A scenario says *what* is emulated (satellites, their initial state in R, scripted pushes, gains of Table 1,
contact physics); the lab file (`services.interfaces.lab`) says *where* things are in the lab. Units are SI and
part of every key name.

A scenario struct carries only what the user wrote: a key the core that uses it has a default for is `None`
when absent, and `services.plan.compile_plan` fills in that core's default (gains and virtual model:
`IKGains`/`VfdmParams`; safety: `ControllerParams`; contact: `ContactParams`). Only `services.plan`, the
interfaces and the command-line entry points read a `Scenario`; every block gets its plan.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

import msgspec

from services.core.push import Push
from services.interfaces.keys import check_id
from services.interfaces.tomlconfig import load

Pos = Annotated[float, msgspec.Meta(gt=0)]
NonNeg = Annotated[float, msgspec.Meta(ge=0)]
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "scenarios"
#: Most ODS integration steps one loop tick may take in a time-scaled run (its catch-up bound is 200).
MAX_SCALED_STEPS_PER_TICK = 100


def _finite(key: str, values: tuple[float, ...]) -> None:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{key}: every number must be finite")


def _unit_quat(key: str, q: Quat) -> None:
    _finite(key, q)
    n = math.sqrt(sum(v * v for v in q))
    if abs(n - 1.0) > 1e-6:
        raise ValueError(f"{key}: must be a unit quaternion x, y, z, w (norm is {n:.6g}, allowed 1 ± 1e-6)")


class Meta(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[scenario]`: name and defaults for runs."""

    name: str = "unnamed"
    description: str = ""
    duration_s: Pos = 30.0


class Orbit(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[orbit]`: circular orbit of the virtual observer (paper §2)."""

    altitude_m: Annotated[float, msgspec.Meta(gt=0, le=1e9)] = 800e3
    #: A compressed orbit: this mean motion Ω [rad/s] instead of √(μ/a³) at `altitude_m` (which it then replaces).
    #: For scenarios whose orbital motion must show within seconds (rendezvous: the CW coupling of a 10 s
    #: transfer); at most 0.2 rad/s (a 31 s orbit). docs/rendezvous.md.
    mean_motion_radps: Annotated[float, msgspec.Meta(ge=0, le=0.2)] | None = None


class Ods(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[ods]`: integration and publishing."""

    step_s: Annotated[float, msgspec.Meta(gt=0, le=0.01)] = 0.001
    loop_hz: Annotated[float, msgspec.Meta(gt=0, le=2000)] = 500.0
    publish_hz: Annotated[float, msgspec.Meta(gt=0, le=1000)] = 100.0
    force_scale: NonNeg = 1.0
    torque_scale: NonNeg = 0.0005
    wrench_timeout_s: Pos = 0.05
    pause_on_peer_loss: bool = True
    #: Scenario seconds per wall (bus) second (docs/scenarios.md): k > 1 shows slow orbital motion (a
    #: gravity-gradient libration, Ω ≈ 1e-3 rad/s) k times faster; contact-free scenarios only (`compile_plan`
    #: refuses it otherwise).
    time_scale: Annotated[float, msgspec.Meta(gt=0, le=1000)] = 1.0

    def __post_init__(self) -> None:
        steps = 1.0 / (self.loop_hz * self.step_s)
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
            raise ValueError(
                f"loop_hz: 1/(loop_hz*step_s) must be a whole number of steps per loop tick (got {steps:.4g})"
            )
        if self.time_scale != 1.0 and steps * self.time_scale > MAX_SCALED_STEPS_PER_TICK:
            raise ValueError(
                f"time_scale: {self.time_scale:g} x {steps:.4g} steps per loop tick = {steps * self.time_scale:.4g} "
                f"steps per tick, at most {MAX_SCALED_STEPS_PER_TICK} (raise step_s or lower time_scale)"
            )


class Docking(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[satellite.docking]`: a docking port on the body and its capture envelope (docs/scenarios.md).

    Two satellites with ports latch into one rigid stack when their ports meet (axial gap ≤ capture_distance_m)
    inside the envelope of both (the stricter limits); outside it they touch as mockups do (the contact model)."""

    port_position_m: Vec3 = (0.0, 0.0, 0.0)  # port point in body axes, from the COM [m]
    port_axis: Vec3 = (1.0, 0.0, 0.0)  # outward unit axis of the port, body axes
    capture_distance_m: Annotated[float, msgspec.Meta(gt=0, le=0.05)] = 0.001
    max_relative_speed_mps: Pos = 0.03
    max_lateral_m: Pos = 0.005
    max_angle_rad: Annotated[float, msgspec.Meta(gt=0, le=math.pi)] = 0.035
    latch: bool = True  # this port latches (a capture needs a latch on at least one of the two ports)

    def __post_init__(self) -> None:
        _finite("port_position_m", self.port_position_m)
        _finite("port_axis", self.port_axis)
        n = math.sqrt(sum(v * v for v in self.port_axis))
        if abs(n - 1.0) > 1e-6:
            raise ValueError(f"port_axis: must be a unit vector (norm is {n:.6g}, allowed 1 ± 1e-6)")


class Thrusters(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[satellite.thrusters]`: a pair of opposed on-off thrusters per body axis (`services.core.thrusters`).

    max_force_n: the force each axis can give [N]; min_impulse_ns: the minimum impulse bit [N·s] (0: continuous
    throttling); deadband_mps: a commanded velocity change per axis at most this large fires nothing [m/s]."""

    max_force_n: tuple[Annotated[float, msgspec.Meta(gt=0, le=100)], Annotated[float, msgspec.Meta(gt=0, le=100)],
                       Annotated[float, msgspec.Meta(gt=0, le=100)]]
    min_impulse_ns: Annotated[float, msgspec.Meta(ge=0, le=10)] = 0.0
    deadband_mps: Annotated[float, msgspec.Meta(ge=0, le=1)] = 0.0

    def __post_init__(self) -> None:
        _finite("max_force_n", self.max_force_n)
        _finite("min_impulse_ns", (self.min_impulse_ns,))
        _finite("deadband_mps", (self.deadband_mps,))


class Guidance(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[satellite.guidance]`: the chaser's rendezvous guidance, run by the ODS at `rate_hz` (services.core.rendezvous,
    docs/rendezvous.md): a two-impulse CW transfer from scenario time 0 to `hold_point_m` (relative to the passive
    `target`, R axes) in `transfer_time_s`, a hold of `hold_s`, then a straight-line `approach` along R-bar (±x) or
    V-bar (±y) with a braking profile to `standoff_m` from the target, held there."""

    target: str
    hold_point_m: Vec3
    transfer_time_s: Annotated[float, msgspec.Meta(gt=0, le=3600)]
    approach: Literal["r_bar", "v_bar"]
    standoff_m: Annotated[float, msgspec.Meta(gt=0, le=10)]
    rate_hz: Annotated[float, msgspec.Meta(gt=0, le=100)] = 10.0
    hold_s: Annotated[float, msgspec.Meta(ge=0, le=3600)] = 5.0
    approach_speed_mps: Annotated[float, msgspec.Meta(gt=0, le=0.25)] = 0.01
    braking_mps2: Annotated[float, msgspec.Meta(gt=0, le=1)] = 0.001
    time_constant_s: Annotated[float, msgspec.Meta(gt=0, le=60)] = 2.0
    tolerance_m: Annotated[float, msgspec.Meta(gt=0, le=0.05)] = 0.002

    def __post_init__(self) -> None:
        _finite("hold_point_m", self.hold_point_m)
        x, y, z = self.hold_point_m
        on_axis, off = (abs(x), (y, z)) if self.approach == "r_bar" else (abs(y), (x, z))
        if on_axis == 0.0 or any(off):
            line = "x (R-bar): [x, 0, 0]" if self.approach == "r_bar" else "y (V-bar): [0, y, 0]"
            raise ValueError(f"hold_point_m: the {self.approach} approach starts from a hold point on the target's "
                             f"{line} with x or y != 0; got {list(self.hold_point_m)}")
        if not self.standoff_m < on_axis:
            raise ValueError(f"standoff_m: {self.standoff_m:g} m must be closer to the target than the hold point "
                             f"({on_axis:g} m): the approach goes towards the target")


class Satellite(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[[satellite]]`: one satellite, its body, initial state in R, and the hardware that emulates it."""

    id: str
    mass_kg: Pos = 1.0
    size_m: Annotated[tuple[Pos, Pos, Pos], msgspec.Meta()] = (0.2, 0.2, 0.1)
    inertia_kgm2: tuple[Pos, Pos, Pos] | None = None
    position_m: Vec3 = (0.0, 0.0, 0.0)
    velocity_mps: Vec3 = (0.0, 0.0, 0.0)
    orientation_xyzw: Quat = (0.0, 0.0, 0.0, 1.0)
    angular_velocity_radps: Vec3 = (0.0, 0.0, 0.0)
    robot: str = ""
    sensor: str = ""
    #: `[[satellite.push]]`: scripted external wrenches at the COM, R axes, scenario time (`services.core.push`)
    push: list[Push] = msgspec.field(default_factory=list)
    #: Where the initial pose comes from: "file" (position_m, orientation_xyzw above) or "robot_tcp" (the robot's
    #: actual TCP mapped through the lab calibration into R, taken by the ODS at start; velocities from the file).
    initial_pose: Literal["file", "robot_tcp"] = "file"
    docking: Docking | None = None
    thrusters: Thrusters | None = None
    guidance: Guidance | None = None

    def __post_init__(self) -> None:
        if self.guidance is not None and self.thrusters is None:
            raise ValueError("guidance: a guidance needs [satellite.thrusters] to fly with")
        if self.thrusters is not None and self.guidance is None:
            raise ValueError("thrusters: thrusters without a [satellite.guidance] would never fire (add one)")
        if self.guidance is not None and self.docking is not None:
            raise ValueError("guidance: a guided chaser with a docking port is not supported (approach to a "
                             "stand-off; docking.toml shows the capture)")
        if self.initial_pose == "robot_tcp" and not self.robot:
            raise ValueError("initial_pose: \"robot_tcp\" needs the robot the satellite rides on (set `robot`)")
        try:
            check_id(self.id, "satellite id")
        except ValueError as e:
            raise ValueError(f"id: {e}") from None
        _finite("position_m", self.position_m)
        _finite("velocity_mps", self.velocity_mps)
        _finite("angular_velocity_radps", self.angular_velocity_radps)
        _unit_quat("orientation_xyzw", self.orientation_xyzw)
        if self.sensor and not self.robot:
            raise ValueError("sensor: a sensor needs a robot to ride on (set `robot` too)")
        for j, p in enumerate(self.push):
            if p.frame != "R":
                raise ValueError(f"push: push[{j}].frame: scripted pushes are given in R axes")


class Gains(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[robot.gains]`: VFDM controller gains (paper eq. 13, Table 1). Absent = `IKGains` / `VfdmParams` default."""

    p_trans: NonNeg | None = None
    p_rot: NonNeg | None = None
    d_trans: NonNeg | None = None
    d_rot: NonNeg | None = None
    error_scale: NonNeg | None = None
    iterations: Annotated[int, msgspec.Meta(ge=1, le=1000)] | None = None
    #: VFDM internal step [s]; None = the variant's default (paper 0.44 s, accumulating 0.02 s; docs/controller.md)
    internal_dt_s: Annotated[float, msgspec.Meta(gt=0, le=1.0)] | None = None
    variant: Literal["paper", "accumulating"] | None = None
    velocity_damping: Annotated[float, msgspec.Meta(ge=0, le=1)] | None = None
    control_frame: Literal["base", "tcp"] = "base"


class VirtualModel(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[robot.virtual_model]`: virtual inertias of the VFDM (Table 1). Absent = `VirtualModelParams` default."""

    end_effector_mass_kg: Pos | None = None
    end_effector_inertia_kgm2: Pos | None = None
    link_mass_kg: Pos | None = None
    link_inertia_scale: Pos | None = None


class Safety(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[robot.safety]`: when the controller holds (the paper's "safety limit stop"). Absent = the default of
    `ControllerParams` (services/controller/core.py)."""

    stale_timeout_s: Pos | None = None
    workspace_min_m: Vec3 | None = None
    workspace_max_m: Vec3 | None = None
    #: latency feed-forward horizon [s]; absent = the controller's default (the sim servo lag)
    feedforward_s: NonNeg | None = None
    #: Resume after a pause or an e-stop: the TCP first re-converges onto the paused satellite's pose along a
    #: straight line at most this fast [m/s] and turning at most this fast [rad/s] (docs/controller.md).
    reconverge_speed_mps: Annotated[float, msgspec.Meta(gt=0, le=0.25)] | None = None
    reconverge_rate_radps: Annotated[float, msgspec.Meta(gt=0, le=1.0)] | None = None
    #: ... and reports "converged" (the scenario then runs) within this distance [m] and angle [rad] of it.
    reconverge_tolerance_m: Annotated[float, msgspec.Meta(gt=0, le=0.05)] | None = None
    reconverge_tolerance_rad: Annotated[float, msgspec.Meta(gt=0, le=0.2)] | None = None

    def __post_init__(self) -> None:
        for key in ("workspace_min_m", "workspace_max_m"):
            v = getattr(self, key)
            if v is not None:
                _finite(key, v)
        lo, hi = self.workspace_min_m, self.workspace_max_m
        if lo is not None and hi is not None and any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise ValueError("workspace_max_m: every component must exceed workspace_min_m")


class Robot(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[[robot]]`: one UR10e, its control loop and backend."""

    id: str
    backend: Literal["sim", "ur_rtde"] = "sim"
    rate_hz: Annotated[float, msgspec.Meta(gt=0, le=2000)] = 500.0
    q_seed_rad: tuple[float, float, float, float, float, float] | None = None
    start_at_target: bool = True
    solver: Literal["vfdm", "pinv", "dls", "transpose"] = "vfdm"
    gains: Gains = msgspec.field(default_factory=Gains)
    virtual_model: VirtualModel = msgspec.field(default_factory=VirtualModel)
    safety: Safety = msgspec.field(default_factory=Safety)
    #: A real arm's approach to the start pose (operator command): this fraction of the joint speed limits.
    approach_speed_fraction: Annotated[float, msgspec.Meta(gt=0, le=1)] = 0.1

    def __post_init__(self) -> None:
        try:
            check_id(self.id, "robot id")
        except ValueError as e:
            raise ValueError(f"id: {e}") from None


class SensorSim(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[sensor.sim]`: the simulated sensor's imperfections."""

    noise_force_n: NonNeg = 0.01
    noise_torque_nm: NonNeg = 0.0005
    bias_force_n: Vec3 = (0.3, -0.2, 0.5)
    bias_torque_nm: Vec3 = (0.01, -0.02, 0.005)
    gravity: bool = True
    seed: int = 0


class SensorProcessing(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[sensor.processing]`: wrench processing (tare, gravity compensation, filter, limits)."""

    tare_samples: Annotated[int, msgspec.Meta(ge=100)] | None = None
    lowpass_hz: NonNeg = 0.0
    overload_force_n: Pos = 200.0
    overload_torque_nm: Pos = 20.0
    deadband_force_n: NonNeg = 0.05
    deadband_torque_nm: NonNeg = 0.005


class Sensor(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[[sensor]]`: one F/T sensor between a robot flange and its mockup."""

    id: str
    backend: Literal["sim", "can", "ur"] = "sim"
    rate_hz: Annotated[float, msgspec.Meta(gt=0, le=2000)] = 500.0
    sim: SensorSim = msgspec.field(default_factory=SensorSim)
    processing: SensorProcessing = msgspec.field(default_factory=SensorProcessing)

    def __post_init__(self) -> None:
        try:
            check_id(self.id, "sensor id")
        except ValueError as e:
            raise ValueError(f"id: {e}") from None


class Contact(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[contact]`: Hunt–Crossley contact between mockups in the sim sensors (docs/physics.md, Contact).
    Absent = the default of `ContactParams` (services/core/contact.py)."""

    stiffness_npm: Pos | None = None
    exponent: Annotated[float, msgspec.Meta(ge=1.0, le=2.0)] | None = None
    restitution: Annotated[float, msgspec.Meta(gt=0.0, lt=1.0)] | None = None
    max_substep_s: Annotated[float, msgspec.Meta(gt=0, le=0.01)] | None = None
    #: Where the simulated sensors place the mockups for contact: the robots' actual TCP poses ("actual", the
    #: physical truth of a HIL lab, delayed by the servo lag) or the satellites' ODS poses at this instant
    #: ("ods", the undelayed emulated poses). See docs/ftsensor.md for the measured effect on restitution.
    pose_source: Literal["actual", "ods"] = "actual"
    #: What the ODS does with a *measured* contact between two sensed satellites (a real F/T sensor, or the sim
    #: sensor with pose_source = "actual"): "restitution" returns at most e² of the energy the contact absorbed
    #: (e = `restitution`; the delay of the robots' poses would add energy, services/core/restitution_shaping.py),
    #: "none" applies the measured wrench as it is (for comparison).
    compensation: Literal["restitution", "none"] = "restitution"
    #: force [N] above which both sensors count as touching for the compensation (above the sensors' noise)
    touch_threshold_n: Annotated[float, msgspec.Meta(gt=0.0, le=100.0)] = 0.2
    #: how long [s] both forces must stay below the threshold for the contact to end (compensation)
    release_s: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)] = 0.05
    #: simulated loop delay [s] added to every sim sensor's reading (studies of the compensation; not for hardware)
    added_delay_s: Annotated[float, msgspec.Meta(ge=0.0, le=0.5)] = 0.0


class Scenario(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """A whole scenario file."""

    scenario: Meta = msgspec.field(default_factory=Meta)
    orbit: Orbit = msgspec.field(default_factory=Orbit)
    ods: Ods = msgspec.field(default_factory=Ods)
    satellite: list[Satellite] = msgspec.field(default_factory=list)
    robot: list[Robot] = msgspec.field(default_factory=list)
    sensor: list[Sensor] = msgspec.field(default_factory=list)
    contact: Contact = msgspec.field(default_factory=Contact)
    lab: str = "default"

    def __post_init__(self) -> None:
        if not self.satellite:
            raise ValueError("satellite: a scenario needs at least one [[satellite]]")
        for kind, items in (("satellite", self.satellite), ("robot", self.robot), ("sensor", self.sensor)):
            ids = [x.id for x in items]
            dup = sorted({i for i in ids if ids.count(i) > 1})
            if dup:
                raise ValueError(f"{kind}: duplicate id(s) {', '.join(dup)}")
        robots = {r.id for r in self.robot}
        sensors = {s.id for s in self.sensor}
        used_r: set[str] = set()
        used_s: set[str] = set()
        for i, sat in enumerate(self.satellite):
            if sat.robot:
                if sat.robot not in robots:
                    raise ValueError(
                        f"satellite: satellite[{i}].robot = {sat.robot!r} is not a [[robot]] id "
                        f"(allowed: {', '.join(sorted(robots)) or 'none defined'})"
                    )
                if sat.robot in used_r:
                    raise ValueError(f"satellite: robot {sat.robot!r} carries more than one satellite")
                used_r.add(sat.robot)
            if sat.sensor:
                if sat.sensor not in sensors:
                    raise ValueError(
                        f"satellite: satellite[{i}].sensor = {sat.sensor!r} is not a [[sensor]] id "
                        f"(allowed: {', '.join(sorted(sensors)) or 'none defined'})"
                    )
                if sat.sensor in used_s:
                    raise ValueError(f"satellite: sensor {sat.sensor!r} is used by more than one satellite")
                used_s.add(sat.sensor)
        self._check_guidance()

    def _check_guidance(self) -> None:
        """A chaser's target is another, passive satellite; its guidance period is a whole number of ODS steps, its
        transfer time a whole number of periods and not singular; its thrusters' bit fits into one period."""
        from services.core.rendezvous import transfer_singular
        from services.core.thrusters import ThrusterModel

        ids = [s.id for s in self.satellite]
        for i, sat in enumerate(self.satellite):
            g, th = sat.guidance, sat.thrusters
            if g is None or th is None:
                continue
            key = f"satellite[{i}].guidance"
            if g.target == sat.id or g.target not in ids:
                others = [x for x in ids if x != sat.id]
                raise ValueError(f"{key}.target: {g.target!r} is not another [[satellite]] id (allowed: "
                                 f"{', '.join(others) or 'none defined'})")
            tgt = self.satellite[ids.index(g.target)]
            if tgt.thrusters is not None:
                raise ValueError(f"{key}.target: the target {g.target!r} must be passive (it has thrusters)")
            steps = 1.0 / (g.rate_hz * self.ods.step_s)
            if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
                raise ValueError(f"{key}.rate_hz: 1/(rate_hz*ods.step_s) must be a whole number of ODS steps per "
                                 f"guidance period (got {steps:.4g})")
            period = round(steps) * self.ods.step_s
            periods = g.transfer_time_s / period
            if abs(periods - round(periods)) > 1e-6 or round(periods) < 3:
                raise ValueError(f"{key}.transfer_time_s: must be a whole number (>= 3) of guidance periods of "
                                 f"{period:g} s (got {periods:.4g})")
            if transfer_singular(self.orbit_rate(), g.transfer_time_s):
                raise ValueError(f"{key}.transfer_time_s: no two-impulse transfer in {g.transfer_time_s:g} s at this "
                                 "orbit (a whole orbit in plane, or half an orbit out of plane): choose another")
            try:
                ThrusterModel(th.max_force_n, th.min_impulse_ns, th.deadband_mps).check_period(period)
            except ValueError as e:
                raise ValueError(f"satellite[{i}].thrusters.{e}") from None
            chaser = _half_extent(sat, g.approach)
            target = _half_extent(tgt, g.approach)
            if not g.standoff_m > chaser + target:
                raise ValueError(f"{key}.standoff_m: {g.standoff_m:g} m would make the mockups touch (their half "
                                 f"extents along the approach axis add up to {chaser + target:.4g} m); a stand-off "
                                 "must keep them apart")

    def orbit_rate(self) -> float:
        """The mean motion Ω [rad/s] the ODS integrates with: `[orbit] mean_motion_radps`, else √(μ/a³)."""
        from services.core.orbit import mean_motion

        o = self.orbit
        return o.mean_motion_radps if o.mean_motion_radps is not None else mean_motion(o.altitude_m)

    # ---- lookups ------------------------------------------------------------------------------------------
    def satellite_of_robot(self, robot_id: str) -> Satellite:
        """The satellite a robot carries (KeyError naming the allowed ids)."""
        for s in self.satellite:
            if s.robot == robot_id:
                return s
        raise KeyError(f"no satellite rides on robot {robot_id!r} (robots: {[r.id for r in self.robot]})")

    def satellite_of_sensor(self, sensor_id: str) -> Satellite:
        """The satellite a sensor measures."""
        for s in self.satellite:
            if s.sensor == sensor_id:
                return s
        raise KeyError(f"no satellite uses sensor {sensor_id!r} (sensors: {[x.id for x in self.sensor]})")

    def robot_by_id(self, robot_id: str) -> Robot:
        """A [[robot]] by id."""
        for r in self.robot:
            if r.id == robot_id:
                return r
        raise KeyError(f"unknown robot {robot_id!r} (allowed: {[r.id for r in self.robot]})")

    def sensor_by_id(self, sensor_id: str) -> Sensor:
        """A [[sensor]] by id."""
        for s in self.sensor:
            if s.id == sensor_id:
                return s
        raise KeyError(f"unknown sensor {sensor_id!r} (allowed: {[s.id for s in self.sensor]})")


def _half_extent(sat: Satellite, axis: str) -> float:
    """Half the extent [m] of a satellite's box along R x (r_bar) or R y (v_bar), at its initial orientation."""
    x, y, z, w = sat.orientation_xyzw
    rows = ([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)])
    row = rows[0] if axis == "r_bar" else rows[1]
    return 0.5 * sum(abs(c) * d for c, d in zip(row, sat.size_m, strict=True))


def resolve_scenario_path(name_or_path: str) -> Path:
    """A scenario given as a path, or as a name under `scenarios/` (with or without `.toml`)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.exists():
        return p
    for cand in (SCENARIO_DIR / name_or_path, SCENARIO_DIR / f"{name_or_path}.toml"):
        if cand.exists():
            return cand
    available = ", ".join(sorted(x.stem for x in SCENARIO_DIR.glob("*.toml")))
    raise FileNotFoundError(f"scenario {name_or_path!r} not found (as a path, or in scenarios/: {available})")


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario strictly (`ConfigError` names the file, key and what is allowed)."""
    return load(resolve_scenario_path(str(name_or_path)), Scenario)


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped under `scenarios/`."""
    return sorted(x.stem for x in SCENARIO_DIR.glob("*.toml"))
