"""Conversions between message building blocks and numpy / pinocchio SE3 (the only place that does it)."""

from __future__ import annotations

from collections.abc import Sequence

import msgspec
import numpy as np
import pinocchio as pin

from services.core.frames import quat_of_rotation, quat_rotation
from services.core.ik import IKGains
from services.interfaces.messages import Gains, GainsRequest, Pose, Quaternion, Twist, Vector3, Wrench


def vec(v: Vector3) -> np.ndarray:
    """Vector3 → (3,) array."""
    return np.array([v.x, v.y, v.z])


def pose_msg(T: pin.SE3) -> Pose:
    """SE3 → Pose (quaternion xyzw, w ≥ 0)."""
    x, y, z = T.translation.tolist()
    qx, qy, qz, qw = quat_of_rotation(tuple(T.rotation.reshape(9).tolist()))
    return Pose(position=Vector3(x, y, z), orientation=Quaternion(qx, qy, qz, qw))


def pose_msg_xyzw(position: np.ndarray | Sequence[float], orientation_xyzw: np.ndarray | Sequence[float]) -> Pose:
    """`pose_msg(se3(position, orientation_xyzw))` without building the SE3 (same numbers, bit for bit)."""
    x, y, z = _floats(position)
    qx, qy, qz, qw = quat_of_rotation(quat_rotation(*_floats(orientation_xyzw)))
    return Pose(position=Vector3(x, y, z), orientation=Quaternion(qx, qy, qz, qw))


def pose_se3(pose: Pose) -> pin.SE3:
    """Pose → SE3 (quaternion normalised): `se3(position, orientation)` bit for bit (`quat_rotation` is its
    rotation), without the quaternion object (a controller builds one per cycle)."""
    o, p = pose.orientation, pose.position
    return pin.SE3(np.array(quat_rotation(o.x, o.y, o.z, o.w)).reshape(3, 3), np.array((p.x, p.y, p.z)))


def _floats(v: object) -> list[float]:
    if type(v) is np.ndarray and v.dtype == np.float64:
        return v.tolist()
    return [float(x) for x in v]  # type: ignore[attr-defined]


def _vector3(v: object) -> Vector3:
    if type(v) is np.ndarray and v.dtype == np.float64 and v.shape == (3,):
        a, b, c = v.tolist()
        return Vector3(a, b, c)
    return Vector3.of(v)


def twist_msg(linear: np.ndarray, angular: np.ndarray) -> Twist:
    """Arrays → Twist."""
    return Twist(linear=_vector3(linear), angular=_vector3(angular))


def wrench_msg(force: np.ndarray, torque: np.ndarray) -> Wrench:
    """Arrays → Wrench."""
    return Wrench(force=_vector3(force), torque=_vector3(torque))


def all_finite(*arrays: np.ndarray) -> bool:
    """True if every number in every array is finite."""
    return all(bool(np.all(np.isfinite(a))) for a in arrays)


# ---- gains: the core's `IKGains` ↔ the wire's `Gains` (the one boundary where they are converted) -----------------

#: Wire / file name of each gain (messages.Gains, GainsRequest, `[robot.gains]`) → the core's `IKGains` field.
GAIN_FIELDS: dict[str, str] = {
    "p_trans": "p_translation", "p_rot": "p_rotation", "d_trans": "d_translation", "d_rot": "d_rotation",
    "error_scale": "error_scale", "iterations": "iterations",
}


def gains_msg(g: IKGains) -> Gains:
    """Solver gains (core) → the `Gains` message."""
    return Gains(
        p_trans=g.p_translation, p_rot=g.p_rotation, d_trans=g.d_translation, d_rot=g.d_rotation,
        error_scale=g.error_scale, iterations=int(g.iterations),
    )


def gains_changes(req: GainsRequest) -> dict[str, float]:
    """The gains a `set` request changes, by the core's field names (`IKGains`)."""
    return {core: getattr(req, wire) for wire, core in GAIN_FIELDS.items() if getattr(req, wire) is not None}


def gains_request(field: str, value: float) -> GainsRequest:
    """A `set` request changing one gain (wire name, see `GAIN_FIELDS`)."""
    if field not in GAIN_FIELDS:
        raise ValueError(f"unknown gain {field!r} (allowed: {', '.join(GAIN_FIELDS)})")
    return msgspec.convert({"op": "set", field: value}, GainsRequest)
