"""Lab calibration files (`deploy/labs/*.toml`): every fixed transform of the facility, typed and strict.

R in lab, each robot base in lab (a robot may be ceiling-mounted), the tool chain flange → sensor → mockup COM
(= the TCP, as in the paper §5), payload mass and COM for gravity compensation, and hardware addresses.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import pinocchio as pin

from services.core.frames import se3
from services.interfaces.keys import check_id
from services.interfaces.tomlconfig import load

LAB_DIR = Path(__file__).resolve().parents[2] / "deploy" / "labs"
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class Transform(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """A fixed rigid transform: position [m] and unit quaternion x, y, z, w."""

    position_m: Vec3 = (0.0, 0.0, 0.0)
    orientation_xyzw: Quat = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (*self.position_m, *self.orientation_xyzw)):
            raise ValueError("position_m: every number must be finite")
        n = math.sqrt(sum(v * v for v in self.orientation_xyzw))
        if abs(n - 1.0) > 1e-6:
            raise ValueError(f"orientation_xyzw: must be a unit quaternion x, y, z, w (norm is {n:.6g})")

    def se3(self) -> pin.SE3:
        """As a pinocchio SE3."""
        return se3(self.position_m, self.orientation_xyzw)


class LabMeta(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[lab]`: name and the Zenoh endpoints of the lab's machines."""

    name: str = "lab"
    gravity_mps2: Annotated[float, msgspec.Meta(ge=0)] = 9.80665


class Frames(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[frames]`: global frames."""

    lab_T_R: Transform = msgspec.field(default_factory=Transform)


class UrRtde(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[robot.ur_rtde]`: the real UR10e over RTDE."""

    host: str = "192.168.1.10"
    frequency_hz: Annotated[float, msgspec.Meta(gt=0, le=500)] = 500.0
    servo_lookahead_s: Annotated[float, msgspec.Meta(ge=0.03, le=0.2)] = 0.1
    servo_gain: Annotated[float, msgspec.Meta(ge=100, le=2000)] = 300.0
    watchdog_hz: Annotated[float, msgspec.Meta(ge=0)] = 10.0
    #: the robot's data package not advancing for this long holds the controller ("stale_data") [s]
    stale_after_s: Annotated[float, msgspec.Meta(gt=0, le=1)] = 0.02


class ServoLag(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[robot.servo]`: the robot's identified servo lag model q_set = q + lag_s·q̇ + lag2_s2·q̈ (written by
    `orbitemu identify`, used by the controller's predicted feed-forward; services.core.feedforward)."""

    lag_s: Annotated[float, msgspec.Meta(ge=0, le=0.5)]
    lag2_s2: Annotated[float, msgspec.Meta(ge=-0.1, le=0.1)] = 0.0
    backend: str = ""
    identified_utc: str = ""
    fit_rms_rad: Annotated[float, msgspec.Meta(ge=0)] = 0.0


class LabRobot(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[[robot]]`: where a robot stands and what it carries."""

    id: str
    base_in_lab: Transform = msgspec.field(default_factory=Transform)
    flange_T_sensor: Transform = msgspec.field(default_factory=Transform)
    sensor_T_com: Transform = msgspec.field(default_factory=Transform)
    payload_mass_kg: Annotated[float, msgspec.Meta(ge=0)] = 1.0
    payload_com_m: Vec3 = (0.0, 0.0, 0.0)
    q_seed_rad: tuple[float, float, float, float, float, float] = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
    ur_rtde: UrRtde = msgspec.field(default_factory=UrRtde)
    servo: ServoLag | None = None

    def __post_init__(self) -> None:
        try:
            check_id(self.id, "robot id")
        except ValueError as e:
            raise ValueError(f"id: {e}") from None


class LabSensor(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[[sensor]]`: an F/T sensor and its CAN address."""

    id: str
    robot: str
    can_interface: str = "socketcan"
    can_channel: str = "can0"
    can_bitrate: Annotated[int, msgspec.Meta(gt=0)] = 1_000_000
    can_base_id: Annotated[int, msgspec.Meta(ge=0, le=0x7F)] = 0x20
    can_timeout_s: Annotated[float, msgspec.Meta(gt=0, le=1)] = 0.01
    calibration_index: Annotated[int, msgspec.Meta(ge=0, le=15)] = 0
    #: sensor backend `ur` (the robot's built-in sensor over RTDE): "tcp" = getActualTCPForce (base axes, about
    #: the TCP, payload compensated by the robot), "raw" = getFtRawWrench (flange axes, uncompensated)
    ur_source: Literal["tcp", "raw"] = "tcp"
    ur_force_range_n: Annotated[float, msgspec.Meta(gt=0)] = 100.0
    ur_torque_range_nm: Annotated[float, msgspec.Meta(gt=0)] = 10.0
    ur_stale_after_s: Annotated[float, msgspec.Meta(gt=0, le=1)] = 0.005

    def __post_init__(self) -> None:
        try:
            check_id(self.id, "sensor id")
        except ValueError as e:
            raise ValueError(f"id: {e}") from None


class Lab(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """A whole lab calibration file."""

    lab: LabMeta = msgspec.field(default_factory=LabMeta)
    frames: Frames = msgspec.field(default_factory=Frames)
    robot: list[LabRobot] = msgspec.field(default_factory=list)
    sensor: list[LabSensor] = msgspec.field(default_factory=list)
    transport: Literal["loopback", "lab"] = "loopback"

    def __post_init__(self) -> None:
        ids = [r.id for r in self.robot]
        if len(set(ids)) != len(ids):
            raise ValueError("robot: duplicate robot ids")
        for i, s in enumerate(self.sensor):
            if s.robot not in ids:
                raise ValueError(f"sensor: sensor[{i}].robot = {s.robot!r} is not a [[robot]] id (allowed: {ids})")

    def robot_by_id(self, robot_id: str) -> LabRobot:
        """A robot's calibration by id (KeyError naming the allowed ids)."""
        for r in self.robot:
            if r.id == robot_id:
                return r
        raise KeyError(f"robot {robot_id!r} is not in the lab file (allowed: {[r.id for r in self.robot]})")

    def sensor_by_id(self, sensor_id: str) -> LabSensor:
        """A sensor's calibration by id."""
        for s in self.sensor:
            if s.id == sensor_id:
                return s
        raise KeyError(f"sensor {sensor_id!r} is not in the lab file (allowed: {[s.id for s in self.sensor]})")

    # ---- transforms -----------------------------------------------------------------------------------------
    def lab_T_R(self) -> pin.SE3:
        """Pose of the CW frame R in the lab."""
        return self.frames.lab_T_R.se3()

    def lab_T_base(self, robot_id: str) -> pin.SE3:
        """Pose of a robot base in the lab."""
        return self.robot_by_id(robot_id).base_in_lab.se3()

    def base_T_R(self, robot_id: str) -> pin.SE3:
        """Pose of R in a robot's base frame: maps satellite poses from R into the base."""
        return self.lab_T_base(robot_id).actInv(self.lab_T_R())

    def flange_T_com(self, robot_id: str) -> pin.SE3:
        """The tool chain flange → sensor → mockup COM (the TCP)."""
        r = self.robot_by_id(robot_id)
        return r.flange_T_sensor.se3() * r.sensor_T_com.se3()


def resolve_lab_path(name_or_path: str) -> Path:
    """A lab file given as a path, or as a name under `deploy/labs/`."""
    p = Path(name_or_path)
    if p.suffix == ".toml" and p.exists():
        return p
    for cand in (LAB_DIR / name_or_path, LAB_DIR / f"{name_or_path}.toml"):
        if cand.exists():
            return cand
    available = ", ".join(sorted(x.stem for x in LAB_DIR.glob("*.toml")))
    raise FileNotFoundError(f"lab file {name_or_path!r} not found (as a path, or in deploy/labs/: {available})")


def load_lab(name_or_path: str | Path) -> Lab:
    """Load and validate a lab calibration file strictly."""
    return load(resolve_lab_path(str(name_or_path)), Lab)
