"""The plain-float frame helpers (services.core.frames) and the message conversions against pinocchio: the
hot paths use them on the claim that they give pinocchio's numbers bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from services.core.frames import pose_mul, pose_of_se3, quat_of_rotation, quat_rotation, quat_xyzw, se3
from services.interfaces.convert import pose_se3
from services.interfaces.messages import Pose, Quaternion, Vector3


def _quats(n: int) -> np.ndarray:
    rng = np.random.default_rng(11)
    return rng.normal(size=(n, 4)) * 10.0 ** rng.uniform(-3, 3, size=(n, 1))  # not unit: normalised inside


def test_quat_rotation_is_se3s_rotation_bit_for_bit() -> None:
    for q in _quats(5000):
        a = se3((0.0, 0.0, 0.0), q).rotation
        b = np.array(quat_rotation(*q.tolist())).reshape(3, 3)
        assert a.tobytes() == b.tobytes()


def test_pose_se3_is_se3_bit_for_bit_and_nan_on_a_zero_quaternion() -> None:
    rng = np.random.default_rng(5)
    for q in _quats(2000):
        p = rng.normal(size=3)
        msg = Pose(position=Vector3(*p.tolist()), orientation=Quaternion(*q.tolist()))
        assert pose_se3(msg).homogeneous.tobytes() == se3(p, q).homogeneous.tobytes()
    zero = Pose(position=Vector3(1.0, 2.0, 3.0), orientation=Quaternion(0.0, 0.0, 0.0, 0.0))
    with np.errstate(invalid="ignore"):
        ref = se3((1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 0.0))
    assert np.all(np.isnan(pose_se3(zero).rotation)) and np.all(np.isnan(ref.rotation))  # a hold, not a crash
    assert all(math.isnan(x) for x in quat_rotation(0.0, 0.0, 0.0, 0.0))


def test_pose_mul_and_quat_of_rotation_are_pinocchios() -> None:
    rng = np.random.default_rng(8)
    qs = _quats(4000)
    for qa, qb in zip(qs[::2], qs[1::2], strict=True):
        A, B = se3(rng.normal(size=3), qa), se3(rng.normal(size=3), qb)
        R, t = pose_mul(pose_of_se3(A), pose_of_se3(B))
        AB = A * B
        assert np.array(R).tobytes() == AB.rotation.reshape(9).tobytes()
        assert np.array(t).tobytes() == AB.translation.tobytes()
        assert np.array(quat_of_rotation(R)).tobytes() == quat_xyzw(AB.rotation).tobytes()
    assert isinstance(AB, pin.SE3)
