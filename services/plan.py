"""The run plan: the one place that turns a scenario + a lab calibration (+ how it is run) into what each block needs.

`compile_plan(scenario, lab, overrides)` returns a frozen `RunPlan` with one plan per block — the ODS, each
controller, each sensor, the recorder, the dashboard — built from the cores' own parameter types
(`SatelliteSpec`, `IKGains`, `VfdmParams`, `ControllerParams`, `ContactParams`, `SimSensorParams`,
`ProcessorConfig`). Every decision that spans blocks is taken here, once:

* which backend each robot and each sensor uses (`Overrides`: `simulate` makes every one simulated; a service's
  `--backend` / `--can-emulator`);
* who applies each scripted push: a sensor that *feels* pushes (the simulated one, or the CAN device emulator fed
  by the simulated physics) measures it and the ODS takes it from the measured wrench; otherwise (no sensor, or
  real CAN hardware) the ODS applies it itself. Never both (that was a double count);
* where each contact comes from (`pose_source`: the sensors' contact from the ODS states, or from the robots'
  actual TCP poses);
* `[ods] time_scale`: only for a scenario without forces (no sensor, push or docking port: a measured force
  cannot be time-scaled honestly), refused here naming `ods.time_scale`;
* a chaser's thrusters and guidance (`[satellite.thrusters]`, `[satellite.guidance]`): the thruster model and the
  guidance parameters on its `SatellitePlan`, the guidance period on the ODS step grid, Ω from `[orbit]`
  (`mean_motion_radps` for a compressed orbit); the ODS flies it (`services.ods.forces.ThrusterSource`);
* the ODS's engine: with two or more docking ports the docking engine (capture into a rigid stack), else the
  free bodies;
* the loop phases of the node families on the shared time grid, and every default (the scenario struct
  carries only what the user wrote; an absent value takes the default of the core that uses it).

Nodes take `(bus, keys, plan.<block>)`; the service adapters, `Simulation`, `Supervisor`, `replay --resimulate`
and the dashboard's Load all go through `compile_plan` (or `load_plan`, which reads the files first).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar, cast

import msgspec
import numpy as np
import pinocchio as pin

from services.controller.core import ControllerParams
from services.core.attitude import box_inertia
from services.core.contact import ContactParams
from services.core.docking import Envelope, Port
from services.core.feedforward import ServoModel
from services.core.ik import IKGains
from services.core.ik_baselines import BaselineParams
from services.core.push import Push
from services.core.rendezvous import GuidanceParams
from services.core.restitution_shaping import ShapingParams
from services.core.thrusters import ThrusterModel
from services.core.vfdm import VfdmParams, VirtualModelParams
from services.core.wrench import ProcessorConfig
from services.ftsensor.sim_backend import SimSensorParams
from services.interfaces.lab import Lab, LabSensor, ServoLag, UrRtde, load_lab, resolve_lab_path
from services.interfaces.scenario import SCENARIO_DIR, Scenario, load_scenario, resolve_scenario_path
from services.interfaces.tomlconfig import ConfigError
from services.ods.docking_engine import DockingPort, DockPair, dock_pairs
from services.ods.engine import SatelliteSpec

T = TypeVar("T")
RobotBackendKind = Literal["sim", "ur_rtde"]
SensorBackendKind = Literal["sim", "can", "can_emulator", "ur"]
InitialPose = Literal["file", "robot_tcp"]
SolverName = Literal["vfdm", "pinv", "dls", "transpose"]
PushApplier = Literal["ods", "sensor", "none"]

ROBOT_BACKENDS: tuple[str, ...] = ("sim", "ur_rtde")
SENSOR_BACKENDS: tuple[str, ...] = ("sim", "can", "can_emulator", "ur")
#: Sensor backends that feel the simulated world (contact between the mockups, scripted pushes); a real sensor
#: (`can` hardware, the UR10e's built-in `ur`) does not, so the ODS applies the scripted pushes itself.
FEELING_BACKENDS: tuple[str, ...] = ("sim", "can_emulator")

#: Phases of the node families on the shared time grid [s]: sensor, then ODS, then controller within each
#: 2 ms period, so each hop of a period's chain finds its input of the same period (live and in `simulate`).
PHASE_SENSOR_S = 0.0
PHASE_ODS_S = 0.0008
PHASE_CONTROLLER_S = 0.0016


@dataclass(frozen=True)
class Overrides:
    """How the scenario is run, beyond what its files say.

    Attributes:
        simulate: in-process simulation: every robot and sensor is simulated (a `can` or `ur` sensor becomes `sim`).
        robot_backend: robot id → backend ("sim" | "ur_rtde"), instead of the scenario's.
        sensor_backend: sensor id → backend ("sim" | "can" | "can_emulator" | "ur"), instead of the scenario's.
        seed: seed of the simulated sensors' noise.
        require_recorder: the run is recorded (`orbitemu up --record`, unless `--allow-unrecorded`): the ODS
            refuses start/resume while no recorder is alive and pauses when it is lost.
    """

    simulate: bool = False
    robot_backend: Mapping[str, str] = field(default_factory=dict)
    sensor_backend: Mapping[str, str] = field(default_factory=dict)
    seed: int = 0
    require_recorder: bool = False

    def __post_init__(self) -> None:
        for rid, kind in self.robot_backend.items():
            if kind not in ROBOT_BACKENDS:
                raise ValueError(f"robot {rid}: unknown backend {kind!r} (allowed: {', '.join(ROBOT_BACKENDS)})")
        for sid, kind in self.sensor_backend.items():
            if kind not in SENSOR_BACKENDS:
                raise ValueError(f"sensor {sid}: unknown backend {kind!r} (allowed: {', '.join(SENSOR_BACKENDS)})")


@dataclass(frozen=True)
class ScenarioVersion:
    """Which scenario a block runs: its name and a hash of its content (what every service reports)."""

    name: str
    content_hash: str

    def label(self) -> str:
        """`name@hash` as shown on the dashboard."""
        return f"{self.name}@{self.content_hash}"


@dataclass(frozen=True)
class SatellitePlan:
    """One satellite as the blocks see it: engine spec, box, the robot and sensor emulating it, its pushes."""

    spec: SatelliteSpec
    size_m: tuple[float, float, float]
    robot: str
    sensor: str
    pushes: tuple[Push, ...]
    #: who applies the scripted pushes: "sensor" (felt and measured), "ods" (added by the ODS), "none"
    push_applier: PushApplier
    #: where the initial pose comes from: "file" (`spec`) or "robot_tcp" (the robot's actual TCP, taken at start)
    initial_pose: InitialPose = "file"
    #: the backend of the robot carrying it ("" = no robot); the ODS follows the modes of real arms
    robot_backend: str = ""
    #: that robot's workspace box in its base frame (min, max) [m]: a TCP outside it gives no initial pose
    workspace_m: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    #: `[satellite.docking]`: its docking port and capture envelope (None: no port)
    docking: DockingPort | None = None
    #: `[satellite.thrusters]` and `[satellite.guidance]`: a chaser's thrusters, its guidance and its passive
    #: target's id (None / "": a passive satellite)
    thrusters: ThrusterModel | None = None
    guidance: GuidanceParams | None = None
    guidance_target: str = ""

    @property
    def id(self) -> str:
        """The satellite id."""
        return self.spec.id


@dataclass(frozen=True)
class OdsPlan:
    """Everything the ODS needs (paper §2, eqs. 1–7)."""

    scenario: ScenarioVersion
    satellites: tuple[SatellitePlan, ...]
    omega_radps: float
    step_s: float
    loop_hz: float
    publish_hz: float
    force_scale: float
    torque_scale: float
    wrench_timeout_s: float
    pause_on_peer_loss: bool
    phase_s: float
    #: (service, id) of every peer whose liveliness gates the start
    peers: tuple[tuple[str, str], ...]
    #: contact from the ODS states between two sensed satellites: the sensors compute each packet from the states
    #: the ODS publishes, so one tick catches up at most two ticks' worth of steps (`OdsNode._max_catchup_steps`)
    lockstep_contact: bool
    #: a recorded run: start/resume need a live recorder, losing it pauses (`Overrides.require_recorder`)
    require_recorder: bool
    #: `[ods] time_scale`: scenario seconds per bus second (≠ 1 only without forces: `compile_plan` checks)
    time_scale: float = 1.0
    #: the satellite pairs whose docking ports can capture (empty: the free-body engine)
    dock_pairs: tuple[DockPair, ...] = ()
    #: `[contact] compensation = "restitution"`: the pairs of sensed satellites (indices) whose measured contact
    #: returns at most e² of the energy it absorbed, and how (services/core/restitution_shaping.py)
    shaped_pairs: tuple[tuple[int, int], ...] = ()
    shaping: ShapingParams | None = None

    @property
    def engine(self) -> Literal["free", "docking"]:
        """Which engine the ODS integrates with (`services.ods.docking_engine.make_engine`)."""
        return "docking" if self.dock_pairs else "free"

    @property
    def specs(self) -> list[SatelliteSpec]:
        """The engine's satellite specs, in scenario order."""
        return [s.spec for s in self.satellites]

    @property
    def direct_pushes(self) -> list[list[Push]]:
        """Per satellite, the pushes the ODS applies itself (those no sensor feels)."""
        return [list(s.pushes) if s.push_applier == "ods" else [] for s in self.satellites]

    @property
    def chasers(self) -> list[tuple[int, int]]:
        """(chaser index, target index) of every satellite flown by its guidance (`ThrusterSource`)."""
        index = {s.id: i for i, s in enumerate(self.satellites)}
        return [(i, index[s.guidance_target]) for i, s in enumerate(self.satellites) if s.guidance is not None]

    @property
    def robot_tcp_satellites(self) -> list[tuple[str, str]]:
        """(satellite id, robot id) of every satellite initialised from its robot's TCP."""
        return [(s.id, s.robot) for s in self.satellites if s.initial_pose == "robot_tcp"]

    @property
    def watched_robots(self) -> list[str]:
        """Robots whose states the ODS follows: real arms (their modes) and those giving an initial pose (a
        simulated robot never leaves normal mode, so a sim run decodes no robot states it does not need)."""
        tcp = {r for _, r in self.robot_tcp_satellites}
        return [s.robot for s in self.satellites if s.robot and (s.robot in tcp or s.robot_backend != "sim")]

    @property
    def measured(self) -> list[str]:
        """Satellites whose contact wrench comes from a sensor (`emu/sat/{sat}/wrench`)."""
        return [s.id for s in self.satellites if s.sensor]


@dataclass(frozen=True)
class SolverPlan:
    """The IK solver of a controller: its name, gains (eq. 13, Table 1) and VFDM parameters."""

    name: SolverName
    gains: IKGains
    vfdm: VfdmParams
    #: the classical solvers on a robot: with the VFDM's set-point limiter (never raw set-points)
    baseline: BaselineParams = field(default_factory=lambda: BaselineParams(limit_setpoints=True))


@dataclass(frozen=True)
class ControllerPlan:
    """Everything one robot's controller needs (paper §3, Fig. 3)."""

    scenario: ScenarioVersion
    robot_id: str
    sat_id: str
    backend: RobotBackendKind
    ur_rtde: UrRtde
    rate_hz: float
    phase_s: float
    base_T_R: pin.SE3
    flange_T_com: pin.SE3
    q_seed_rad: tuple[float, ...]
    #: place a simulated robot at its satellite's initial pose (never a real one: it is driven there)
    start_at_target: bool
    initial_position_m: tuple[float, float, float]
    initial_orientation_xyzw: tuple[float, float, float, float]
    solver: SolverPlan
    control: ControllerParams
    #: a real arm's operator-commanded approach to the start pose: this fraction of the joint speed limits
    approach_speed_fraction: float = 0.1


@dataclass(frozen=True)
class ContactPlan:
    """Where a sensor's contact comes from: "ods" (the contact from both satellites' ODS states), "actual"
    (its SimSensor's own contact at the robots' actual TCP poses), with the partner mockups."""

    pose_source: Literal["actual", "ods"]
    params: ContactParams
    #: the other satellites with a robot: (sat id, box size, robot id, lab_T_base of that robot)
    others: tuple[tuple[str, tuple[float, float, float], str, pin.SE3], ...]
    #: the ODS tick [s]: a state-driven contact force acts in the ODS one tick later, for one tick
    ods_tick_s: float


@dataclass(frozen=True)
class SensorPlan:
    """Everything one F/T sensor needs."""

    scenario: ScenarioVersion
    sensor_id: str
    sat_id: str
    robot_id: str
    size_m: tuple[float, float, float]
    backend: SensorBackendKind
    can: LabSensor | None
    rate_hz: float
    phase_s: float
    lab_T_R: pin.SE3
    lab_T_base: pin.SE3
    sensor_T_com: pin.SE3
    gravity_lab: tuple[float, float, float]
    sim: SimSensorParams
    rng_seed: int
    processing: ProcessorConfig
    deadband_force_n: float
    deadband_torque_nm: float
    #: the scripted pushes this sensor feels (empty unless it feels them: see `SatellitePlan.push_applier`)
    pushes: tuple[Push, ...]
    contact: ContactPlan
    #: backend `ur`: the robot's RTDE link the built-in sensor is read through, and the lab's tool chain
    ur_rtde: UrRtde | None = None
    flange_T_sensor: pin.SE3 = field(default_factory=pin.SE3.Identity)
    #: the lab's identified payload [kg] (backend `ur`: the robot's own payload setting must match it)
    payload_mass_kg: float = 0.0
    #: `[contact] added_delay_s`: the simulated loop delay of the sim backend's readings [s]
    added_delay_s: float = 0.0


@dataclass(frozen=True)
class RecorderPlan:
    """What the recorder attaches: the scenario and lab files as run."""

    scenario: ScenarioVersion
    scenario_path: Path | None
    lab_path: Path | None


@dataclass(frozen=True)
class DashboardSatellite:
    """A satellite as the dashboard draws it."""

    sat_id: str
    size_m: tuple[float, float, float]
    robot: str
    sensor: str
    initial_position_m: tuple[float, float, float]
    initial_orientation_xyzw: tuple[float, float, float, float]


@dataclass(frozen=True)
class DashboardRobot:
    """A robot as the dashboard draws and tunes it."""

    robot_id: str
    lab_T_base: pin.SE3
    flange_T_com: pin.SE3
    q_seed_rad: tuple[float, ...]
    gains: IKGains
    backend: RobotBackendKind = "sim"
    approach_speed_fraction: float = 0.1


@dataclass(frozen=True)
class DashboardPlan:
    """What the dashboard shows for a scenario."""

    scenario: ScenarioVersion
    lab_T_R: pin.SE3
    satellites: tuple[DashboardSatellite, ...]
    robots: tuple[DashboardRobot, ...]
    sensors: tuple[str, ...]
    #: the chasers whose thrust is shown (`emu/sat/{sat}/thrust`)
    thrusters: tuple[str, ...] = ()

    def expected_services(self, with_recorder: bool = True) -> list[tuple[str, str]]:
        """The (service, id) pairs this scenario runs (liveliness names of `orbitemu up`), dashboard included."""
        out = [("ods", "ods")]
        out += [("controller", r.robot_id) for r in self.robots]
        out += [("ftsensor", s) for s in self.sensors]
        if with_recorder:
            out.append(("recorder", "recorder"))
        out.append(("dashboard", "dashboard"))
        return out


@dataclass(frozen=True)
class RunPlan:
    """The whole run: one plan per block, plus what the entry points need."""

    scenario: ScenarioVersion
    #: the scenario's `[scenario] name` (its version's name is how it was called: a name or a path)
    title: str
    description: str
    duration_s: float
    #: the lab as the entry point named it ("" = the one the scenario names): reloads use the same
    lab_name: str
    #: the restitution the collision metrics compare with (None: fewer than two satellites)
    expected_restitution: float | None
    ods: OdsPlan
    controllers: Mapping[str, ControllerPlan]
    sensors: Mapping[str, SensorPlan]
    recorder: RecorderPlan
    dashboard: DashboardPlan
    overrides: Overrides
    #: blocks that cannot run in this lab ("controller/ID" → why); the ODS runs regardless
    problems: Mapping[str, str] = field(default_factory=dict)

    def controller(self, robot_id: str) -> ControllerPlan:
        """A controller's plan (KeyError naming the robots that carry a satellite, or what the lab lacks)."""
        if f"controller/{robot_id}" in self.problems:
            raise KeyError(self.problems[f"controller/{robot_id}"])
        try:
            return self.controllers[robot_id]
        except KeyError:
            raise KeyError(f"unknown robot {robot_id!r} (robots carrying a satellite: "
                           f"{sorted(self.controllers)})") from None

    def sensor(self, sensor_id: str) -> SensorPlan:
        """A sensor's plan (KeyError naming the sensors that measure a satellite, or what the lab lacks)."""
        if f"ftsensor/{sensor_id}" in self.problems:
            raise KeyError(self.problems[f"ftsensor/{sensor_id}"])
        try:
            return self.sensors[sensor_id]
        except KeyError:
            raise KeyError(f"unknown sensor {sensor_id!r} (sensors measuring a satellite: "
                           f"{sorted(self.sensors)})") from None

    def require_complete(self) -> RunPlan:
        """This plan, if every block can run in its lab (ValueError naming what cannot, else)."""
        if self.problems:
            raise ValueError("; ".join(f"{k}: {v}" for k, v in sorted(self.problems.items())))
        return self

    def children(self) -> list[tuple[str, str]]:
        """(service, id) of the per-block processes of this run: the ODS, then per satellite its controller and
        sensor (the order `orbitemu up` starts them in)."""
        out = [("ods", "ods")]
        for s in self.ods.satellites:
            if s.robot:
                out.append(("controller", s.robot))
            if s.sensor:
                out.append(("ftsensor", s.sensor))
        return out


# ---------------------------------------------------------------------------------------------------------------
# Compilation
# ---------------------------------------------------------------------------------------------------------------


def scenario_version(scenario: Scenario, name: str = "") -> ScenarioVersion:
    """Name and content hash (first 12 hex digits of SHA-256 over the canonical JSON of what the file says)."""
    digest = hashlib.sha256(msgspec.json.encode(scenario, order="deterministic")).hexdigest()[:12]
    return ScenarioVersion(name or scenario.scenario.name, digest)


def _stable_hash(text: str) -> int:
    """A process-independent small hash (Python's hash() is salted per process)."""
    h = 0
    for ch in text.encode():
        h = (h * 131 + ch) % 1_000_000_007
    return h


def _robot_backend(scenario: Scenario, robot_id: str, ov: Overrides) -> RobotBackendKind:
    if ov.simulate:
        return "sim"
    kind = ov.robot_backend.get(robot_id) or scenario.robot_by_id(robot_id).backend
    return cast(RobotBackendKind, kind)  # validated by Overrides / the scenario schema


def _sensor_backend(scenario: Scenario, sensor_id: str, ov: Overrides) -> SensorBackendKind:
    if ov.simulate:
        return "sim"
    kind = ov.sensor_backend.get(sensor_id) or scenario.sensor_by_id(sensor_id).backend
    return cast(SensorBackendKind, kind)  # validated by Overrides / the scenario schema


def _or(value: T | None, default: T) -> T:
    """What the file says, or the core's default when it says nothing."""
    return default if value is None else value


def _v3(v: Sequence[float]) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _q4(v: Sequence[float]) -> tuple[float, float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]))


def _contact_params(scenario: Scenario) -> ContactParams:
    c, d = scenario.contact, ContactParams()
    return ContactParams(
        stiffness=float(_or(c.stiffness_npm, d.stiffness)),
        exponent=float(_or(c.exponent, d.exponent)),
        restitution=float(_or(c.restitution, d.restitution)),
        max_substep_s=float(_or(c.max_substep_s, d.max_substep_s)),
    )


def _shaping(scenario: Scenario, sats: Sequence[SatellitePlan]) -> dict[str, Any]:
    """`OdsPlan.shaped_pairs`, `shaping`: every pair of sensed satellites, unless `[contact] compensation` is
    "none" (a measured contact between them returns at most e² of what it absorbed)."""
    c = scenario.contact
    sensed = [i for i, s in enumerate(sats) if s.sensor]
    if c.compensation == "none" or len(sensed) < 2:
        return {}
    pairs = tuple((a, b) for k, a in enumerate(sensed) for b in sensed[k + 1:])
    e = float(_or(c.restitution, ContactParams().restitution))
    return {"shaped_pairs": pairs,
            "shaping": ShapingParams(restitution=e, threshold_n=c.touch_threshold_n, release_s=c.release_s)}


def _solver_plan(scenario: Scenario, robot_id: str) -> SolverPlan:
    r = scenario.robot_by_id(robot_id)
    g, vm = r.gains, r.virtual_model
    dg, dv, dvm = IKGains(), VfdmParams(), VirtualModelParams()
    gains = IKGains(
        p_translation=_or(g.p_trans, dg.p_translation),
        p_rotation=_or(g.p_rot, dg.p_rotation),
        d_translation=_or(g.d_trans, dg.d_translation),
        d_rotation=_or(g.d_rot, dg.d_rotation),
        error_scale=_or(g.error_scale, dg.error_scale),
        iterations=_or(g.iterations, dg.iterations),
    )
    vfdm = VfdmParams(
        variant=_or(g.variant, dv.variant),
        internal_dt_s=g.internal_dt_s,
        velocity_damping=_or(g.velocity_damping, dv.velocity_damping),
        end_effector_frame=(g.control_frame == "tcp"),
        virtual=VirtualModelParams(
            end_effector_mass_kg=_or(vm.end_effector_mass_kg, dvm.end_effector_mass_kg),
            end_effector_inertia_kgm2=_or(vm.end_effector_inertia_kgm2,
                                          dvm.end_effector_inertia_kgm2),
            link_mass_kg=_or(vm.link_mass_kg, dvm.link_mass_kg),
            link_inertia_ratio=_or(vm.link_inertia_scale, dvm.link_inertia_ratio),
        ),
    )
    return SolverPlan(r.solver, gains, vfdm)


def _servo_model(servo: ServoLag | None, backend: str) -> ServoModel | None:
    """The lab's identified servo lag model for the predicted feed-forward (`orbitemu identify`), used only when it
    was identified on this kind of backend (a model of the simulator says nothing of the arm); else None, today's
    extrapolation (docs/controller.md)."""
    if servo is None or (servo.backend and servo.backend != backend):
        return None
    return ServoModel(servo.lag_s, servo.lag2_s2)


def _control_params(scenario: Scenario, robot_id: str, servo: ServoModel | None = None) -> ControllerParams:
    r = scenario.robot_by_id(robot_id)
    sf, d = r.safety, ControllerParams()
    lo = _v3(_or(sf.workspace_min_m, d.workspace_min_m))
    hi = _v3(_or(sf.workspace_max_m, d.workspace_max_m))
    if any(a >= b for a, b in zip(lo, hi, strict=True)):
        raise ValueError(f"robot {robot_id}: safety.workspace_max_m {hi} must exceed workspace_min_m {lo} in every "
                         "component (one of them is the controller's default)")
    return ControllerParams(
        cycle_s=1.0 / r.rate_hz,
        stale_timeout_s=float(_or(sf.stale_timeout_s, d.stale_timeout_s)),
        workspace_min_m=lo,
        workspace_max_m=hi,
        feedforward_s=float(_or(sf.feedforward_s, d.feedforward_s)),
        servo_model=servo,
        reconverge_speed_mps=float(_or(sf.reconverge_speed_mps, d.reconverge_speed_mps)),
        reconverge_rate_radps=float(_or(sf.reconverge_rate_radps, d.reconverge_rate_radps)),
        reconverge_tolerance_m=float(_or(sf.reconverge_tolerance_m, d.reconverge_tolerance_m)),
        reconverge_tolerance_rad=float(_or(sf.reconverge_tolerance_rad, d.reconverge_tolerance_rad)),
    )


def _satellite_plans(scenario: Scenario, ov: Overrides) -> tuple[SatellitePlan, ...]:
    out = []
    omega = scenario.orbit_rate()
    for s in scenario.satellite:
        inertia = (np.asarray(s.inertia_kgm2, float) if s.inertia_kgm2
                   else box_inertia(s.mass_kg, np.asarray(s.size_m, float)))
        spec = SatelliteSpec(
            id=s.id, mass_kg=s.mass_kg, inertia_kgm2=np.asarray(inertia, float),
            position_m=np.asarray(s.position_m, float), velocity_mps=np.asarray(s.velocity_mps, float),
            orientation_xyzw=np.asarray(s.orientation_xyzw, float),
            angular_velocity_radps=np.asarray(s.angular_velocity_radps, float),
        )
        applier: PushApplier = "none"
        if s.push:
            felt = bool(s.sensor) and _sensor_backend(scenario, s.sensor, ov) in FEELING_BACKENDS
            applier = "sensor" if felt else "ods"
        box = None
        if s.robot:
            ctl = _control_params(scenario, s.robot)
            box = (ctl.workspace_min_m, ctl.workspace_max_m)
        port = None
        if s.docking is not None:
            d = s.docking
            port = DockingPort(Port(np.asarray(d.port_position_m, float), np.asarray(d.port_axis, float)),
                               Envelope(d.capture_distance_m, d.max_relative_speed_mps, d.max_lateral_m,
                                        d.max_angle_rad), d.latch)
        thrusters = guidance = None
        if s.thrusters is not None and s.guidance is not None:  # the scenario checked them (`_check_guidance`)
            th, g = s.thrusters, s.guidance
            thrusters = ThrusterModel(_v3(th.max_force_n), th.min_impulse_ns, th.deadband_mps)
            guidance = GuidanceParams(
                omega_radps=omega, period_s=round(1.0 / (g.rate_hz * scenario.ods.step_s)) * scenario.ods.step_s,
                hold_point_m=_v3(g.hold_point_m), transfer_time_s=g.transfer_time_s, hold_s=g.hold_s,
                axis=g.approach, standoff_m=g.standoff_m, approach_speed_mps=g.approach_speed_mps,
                braking_mps2=g.braking_mps2, time_constant_s=g.time_constant_s, tolerance_m=g.tolerance_m)
        out.append(SatellitePlan(spec, _v3(s.size_m), s.robot, s.sensor, tuple(s.push), applier,
                                 initial_pose=s.initial_pose,
                                 robot_backend=_robot_backend(scenario, s.robot, ov) if s.robot else "",
                                 workspace_m=box, docking=port, thrusters=thrusters, guidance=guidance,
                                 guidance_target=s.guidance.target if s.guidance is not None else ""))
    return tuple(out)


def _time_scale(scenario: Scenario, file: str) -> float:
    """`[ods] time_scale`, if the scenario has no forces: a measured force cannot be time-scaled honestly (a
    mockup's contact lasts its real milliseconds, the robots cannot move k times faster into it). ConfigError
    naming `ods.time_scale` and what has forces, else."""
    k = float(scenario.ods.time_scale)
    if k == 1.0:
        return k
    sats = scenario.satellite
    why = [f"satellite[{i}].sensor = {s.sensor!r} (contact and pushes are measured forces)"
           for i, s in enumerate(sats) if s.sensor]
    why += [f"satellite[{i}].push (scripted pushes are forces)" for i, s in enumerate(sats) if s.push]
    why += [f"satellite[{i}].docking (a docking port makes contact)" for i, s in enumerate(sats)
            if s.docking is not None]
    why += [f"satellite[{i}].thrusters (thrust is a force; the guidance runs in scenario time)"
            for i, s in enumerate(sats) if s.thrusters is not None]
    if scenario.sensor and not why:
        why.append(f"sensor[0] = {scenario.sensor[0].id!r} (an F/T sensor measures forces)")
    if why:
        raise ConfigError(file, "ods.time_scale",
                          f"{k:g} is only for contact-free scenarios (no sensors, contact or pushes); this one has "
                          f"{'; '.join(why)}. Remove them or set ods.time_scale = 1")
    return k


def compile_plan(scenario: Scenario, lab: Lab, overrides: Overrides | None = None, name: str = "",
                 scenario_path: Path | None = None, lab_path: Path | None = None, lab_name: str = "") -> RunPlan:
    """The run plan of `scenario` in `lab`, run as `overrides` say (default: as the files say, live).

    `name`: how the scenario is called (a name under scenarios/ or a path; default its `[scenario] name`).
    Raises KeyError/ValueError naming what is inconsistent (e.g. a robot missing from the lab file)."""
    ov = overrides or Overrides()
    version = scenario_version(scenario, name)
    ods = scenario.ods
    sats = _satellite_plans(scenario, ov)
    time_scale = _time_scale(scenario, str(scenario_path or name or scenario.scenario.name))
    ods_plan = OdsPlan(
        scenario=version, satellites=sats, omega_radps=scenario.orbit_rate(), step_s=ods.step_s,
        loop_hz=ods.loop_hz, publish_hz=ods.publish_hz, force_scale=ods.force_scale, torque_scale=ods.torque_scale,
        wrench_timeout_s=ods.wrench_timeout_s, pause_on_peer_loss=ods.pause_on_peer_loss, phase_s=PHASE_ODS_S,
        peers=tuple([("controller", s.robot) for s in sats if s.robot] + [("ftsensor", s.sensor) for s in sats
                                                                          if s.sensor]),
        lockstep_contact=scenario.contact.pose_source == "ods" and sum(1 for s in sats if s.sensor) > 1,
        require_recorder=ov.require_recorder,
        time_scale=time_scale, dock_pairs=dock_pairs([s.docking for s in sats]),
        **_shaping(scenario, sats),
    )
    contact = _contact_params(scenario)
    gravity = (0.0, 0.0, -lab.lab.gravity_mps2)
    controllers: dict[str, ControllerPlan] = {}
    sensors: dict[str, SensorPlan] = {}
    problems: dict[str, str] = {}
    for sat, s in zip(sats, scenario.satellite, strict=True):
        if sat.robot and sat.robot not in {r.id for r in lab.robot}:
            # the ODS runs without the lab; the blocks on this robot cannot (RunPlan.controller/sensor say why)
            why = f"robot {sat.robot!r} is not in the lab file {lab.lab.name!r} (allowed: {[r.id for r in lab.robot]})"
            problems[f"controller/{sat.robot}"] = why
            if sat.sensor:
                problems[f"ftsensor/{sat.sensor}"] = why
            continue
        if sat.robot:
            r = scenario.robot_by_id(sat.robot)
            lab_robot = lab.robot_by_id(sat.robot)
            backend = _robot_backend(scenario, sat.robot, ov)
            controllers[sat.robot] = ControllerPlan(
                scenario=version, robot_id=sat.robot, sat_id=sat.id, backend=backend, ur_rtde=lab_robot.ur_rtde,
                rate_hz=r.rate_hz, phase_s=PHASE_CONTROLLER_S, base_T_R=lab.base_T_R(sat.robot),
                flange_T_com=lab.flange_T_com(sat.robot),
                q_seed_rad=tuple(r.q_seed_rad or lab_robot.q_seed_rad),
                # a real robot is never teleported: it starts where it is and the controller takes it there
                start_at_target=r.start_at_target and backend == "sim",
                initial_position_m=_v3(s.position_m), initial_orientation_xyzw=_q4(s.orientation_xyzw),
                solver=_solver_plan(scenario, sat.robot),
                control=_control_params(scenario, sat.robot, _servo_model(lab_robot.servo, backend)),
                approach_speed_fraction=r.approach_speed_fraction,
            )
        if sat.sensor:
            cfg = scenario.sensor_by_id(sat.sensor)
            lab_robot = lab.robot_by_id(sat.robot)
            backend_s = _sensor_backend(scenario, sat.sensor, ov)
            sim, pr, dp = cfg.sim, cfg.processing, ProcessorConfig()
            sensor_T_com = lab_robot.sensor_T_com.se3()
            cal = lab.sensor_by_id(sat.sensor) if backend_s != "sim" else None
            ur_compensated = backend_s == "ur" and cal is not None and cal.ur_source == "tcp"
            others = tuple((o.id, o.size_m, o.robot, lab.lab_T_base(o.robot))
                           for o in sats if o.id != sat.id and o.robot)
            sensors[sat.sensor] = SensorPlan(
                scenario=version, sensor_id=sat.sensor, sat_id=sat.id, robot_id=sat.robot, size_m=sat.size_m,
                backend=backend_s, can=cal,
                rate_hz=cfg.rate_hz, phase_s=PHASE_SENSOR_S, lab_T_R=lab.lab_T_R(),
                lab_T_base=lab.lab_T_base(sat.robot), sensor_T_com=sensor_T_com, gravity_lab=gravity,
                sim=SimSensorParams(
                    box_size_m=np.asarray(sat.size_m, float),
                    mass_kg=lab_robot.payload_mass_kg if sim.gravity else 0.0,
                    gravity_lab=np.array(gravity),
                    contact=contact,
                    force_bias_n=np.asarray(sim.bias_force_n, float),
                    torque_bias_nm=np.asarray(sim.bias_torque_nm, float),
                    force_noise_std_n=sim.noise_force_n,
                    torque_noise_std_nm=sim.noise_torque_nm,
                ),
                rng_seed=int(sim.seed) * 1_000_003 + ov.seed + _stable_hash(sat.sensor),
                processing=ProcessorConfig(
                    sensor_T_com=sensor_T_com,
                    # the robot's built-in sensor read as the TCP wrench (`ur`, source tcp) comes with the payload's
                    # weight removed by the robot: the processing removes it no second time
                    payload_mass_kg=0.0 if ur_compensated else lab_robot.payload_mass_kg,
                    payload_com_sensor_m=np.asarray(lab_robot.payload_com_m, float),
                    gravity_lab=np.array(gravity),
                    cutoff_hz=pr.lowpass_hz or None,
                    force_limit_n=pr.overload_force_n,
                    torque_limit_nm=pr.overload_torque_nm,
                    tare_samples=int(_or(pr.tare_samples, dp.tare_samples)),
                ),
                deadband_force_n=pr.deadband_force_n, deadband_torque_nm=pr.deadband_torque_nm,
                pushes=sat.pushes if sat.push_applier == "sensor" else (),
                contact=ContactPlan(scenario.contact.pose_source, contact, others, 1.0 / ods.loop_hz),
                ur_rtde=lab_robot.ur_rtde if backend_s == "ur" else None,
                flange_T_sensor=lab_robot.flange_T_sensor.se3(),
                payload_mass_kg=lab_robot.payload_mass_kg,
                added_delay_s=scenario.contact.added_delay_s,
            )
    dash = DashboardPlan(
        scenario=version, lab_T_R=lab.lab_T_R(),
        satellites=tuple(DashboardSatellite(s.id, _v3(s.size_m), s.robot, s.sensor, _v3(s.position_m),
                                            _q4(s.orientation_xyzw)) for s in scenario.satellite),
        robots=tuple(DashboardRobot(r.id, lab.lab_T_base(r.id), lab.flange_T_com(r.id),
                                    tuple(lab.robot_by_id(r.id).q_seed_rad), _solver_plan(scenario, r.id).gains,
                                    _robot_backend(scenario, r.id, ov), r.approach_speed_fraction)
                     for r in scenario.robot if r.id in {x.id for x in lab.robot}),
        sensors=tuple(x.id for x in scenario.sensor),
        thrusters=tuple(s.id for s in scenario.satellite if s.thrusters is not None),
    )
    restitution = contact.restitution if len(scenario.satellite) > 1 else None
    return RunPlan(
        scenario=version, title=scenario.scenario.name, description=scenario.scenario.description,
        duration_s=scenario.scenario.duration_s, lab_name=lab_name, expected_restitution=restitution, ods=ods_plan,
        controllers=controllers, sensors=sensors, recorder=RecorderPlan(version, scenario_path, lab_path),
        dashboard=dash, overrides=ov, problems=problems,
    )


def load_plan(scenario: str | Path, lab: str | Path = "", overrides: Overrides | None = None) -> RunPlan:
    """Read a scenario (name under scenarios/ or path) and its lab (default: the one the scenario names), and
    compile them. ConfigError/FileNotFoundError/KeyError/ValueError say what is wrong."""
    sc_path = resolve_scenario_path(str(scenario))
    return plan_from_scenario(load_scenario(sc_path), sc_path, str(scenario), lab, overrides)


def plan_from_scenario(sc: Scenario, sc_path: Path, named: str, lab: str | Path = "",
                       overrides: Overrides | None = None) -> RunPlan:
    """Compile a scenario already read from `sc_path` (asked for as `named`) in its lab (default: the one the
    scenario names). The lab file is read here (the service's own configuration, not a request's)."""
    lab_path = resolve_lab_path(str(lab or sc.lab))
    # a shipped scenario goes by its name wherever it was named from (`up` passes paths to its children)
    name = sc_path.stem if sc_path.resolve().parent == SCENARIO_DIR.resolve() else named
    return compile_plan(sc, load_lab(lab_path), overrides, name=name, scenario_path=sc_path,
                        lab_path=lab_path, lab_name=str(lab))


def plan_from_texts(scenario_toml: str, lab_toml: str | None, file: str = "<attachment>",
                    lab: str | Path = "") -> RunPlan:
    """Compile a plan from a scenario's TOML text (a recording's attachment) and a lab's TOML text (None: read
    the lab file the scenario names, or `lab`)."""
    from services.interfaces.lab import Lab as LabType
    from services.interfaces.tomlconfig import loads

    sc = loads(scenario_toml, Scenario, file=file)
    lab_obj = loads(lab_toml, LabType, file=f"{file} (lab)") if lab_toml is not None else load_lab(lab or sc.lab)
    return compile_plan(sc, lab_obj, name=sc.scenario.name)
