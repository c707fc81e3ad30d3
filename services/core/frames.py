"""Frame and transform helpers on pinocchio's SE3, with the project's quaternion order (x, y, z, w).

Naming: `a_T_b` is the pose of frame b in frame a (maps b coordinates to a coordinates), as pinocchio's `oMi`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pinocchio as pin


def se3(position: object = (0.0, 0.0, 0.0), orientation_xyzw: object = (0.0, 0.0, 0.0, 1.0)) -> pin.SE3:
    """SE3 from a position [m] and a unit quaternion x, y, z, w (normalised here)."""
    q = np.asarray(orientation_xyzw, dtype=float)
    if q.shape == (4,):
        q = q / math.sqrt(q.dot(q))  # = np.linalg.norm(q), bit for bit, without its overhead
    else:
        q = q / np.linalg.norm(q)
    return pin.SE3(pin.Quaternion(q), np.array(position, dtype=float))


def quat_xyzw(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion x, y, z, w of a rotation matrix, with w ≥ 0 (a canonical sign)."""
    q = pin.Quaternion(np.asarray(rotation, dtype=float)).coeffs().copy()
    return q if q[3] >= 0 else -q


def pose_arrays(T: pin.SE3) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), quaternion xyzw (4,)) of an SE3."""
    return T.translation.copy(), quat_xyzw(T.rotation)


def rotate_twist(a_R_b: np.ndarray, linear_b: np.ndarray, angular_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Re-express a point velocity and an angular velocity from b axes in a axes (pure rotation)."""
    return a_R_b @ linear_b, a_R_b @ angular_b


def rotation_angle(a_R_b: np.ndarray) -> float:
    """Angle [rad] of a rotation (the norm of its SO(3) log)."""
    return float(np.linalg.norm(pin.log3(np.asarray(a_R_b, dtype=float))))


# ------------------------------------------------------------------------------------------------------------
# Plain-float kernels for hot paths (a numpy/pinocchio call on a 3-vector costs 1–10 µs; these cost ~0.3 µs).
# Rotations are row-major 9-tuples, vectors 3-tuples. The products use pinocchio's own summation order, so
# `mat_mul`/`pose_mul`/`act_force`/`act_inv_force` give pinocchio's results bit for bit.
# ------------------------------------------------------------------------------------------------------------
Vec3 = tuple[float, float, float]
Mat3 = tuple[float, float, float, float, float, float, float, float, float]
Pose3 = tuple[Mat3, Vec3]
"""(rotation, translation) of a frame, as plain floats."""

IDENTITY3: Mat3 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


def pose_of_se3(T: pin.SE3) -> Pose3:
    """SE3 → plain-float pose."""
    return tuple(T.rotation.reshape(9).tolist()), tuple(T.translation.tolist())


def se3_of_pose(P: Pose3) -> pin.SE3:
    """Plain-float pose → SE3."""
    return pin.SE3(np.array(P[0]).reshape(3, 3), np.array(P[1]))


def mat_mul(a: Mat3, b: Mat3) -> Mat3:
    """a·b, summed as pinocchio does (rows 0, 1 left to right; row 2 right first)."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = b
    return (
        (a0 * b0 + a1 * b3) + a2 * b6, (a0 * b1 + a1 * b4) + a2 * b7, (a0 * b2 + a1 * b5) + a2 * b8,
        (a3 * b0 + a4 * b3) + a5 * b6, (a3 * b1 + a4 * b4) + a5 * b7, (a3 * b2 + a4 * b5) + a5 * b8,
        a6 * b0 + (a7 * b3 + a8 * b6), a6 * b1 + (a7 * b4 + a8 * b7), a6 * b2 + (a7 * b5 + a8 * b8),
    )


def mat_vec(a: Mat3, v: Vec3) -> Vec3:
    """a·v (pinocchio's summation order)."""
    x, y, z = v
    return (
        (a[0] * x + a[1] * y) + a[2] * z,
        (a[3] * x + a[4] * y) + a[5] * z,
        a[6] * x + (a[7] * y + a[8] * z),
    )


def mat_tvec(a: Mat3, v: Vec3) -> Vec3:
    """aᵀ·v (pinocchio's summation order for a transposed product)."""
    x, y, z = v
    return (
        (a[0] * x + a[3] * y) + a[6] * z,
        (a[1] * x + a[4] * y) + a[7] * z,
        (a[2] * x + a[5] * y) + a[8] * z,
    )


def mat_t(a: Mat3) -> Mat3:
    """aᵀ."""
    return (a[0], a[3], a[6], a[1], a[4], a[7], a[2], a[5], a[8])


def cross3(a: Sequence[float], b: Sequence[float]) -> Vec3:
    """a × b (the same arithmetic as np.cross) of two 3-sequences (tuples or plain lists)."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def pose_mul(A: Pose3, B: Pose3) -> Pose3:
    """A·B (pinocchio's `SE3.__mul__`, bit for bit)."""
    Ra, pa = A
    q = mat_vec(Ra, B[1])
    return mat_mul(Ra, B[0]), (pa[0] + q[0], pa[1] + q[1], pa[2] + q[2])


def pose_inv(A: Pose3) -> Pose3:
    """A⁻¹."""
    R, p = A
    q = mat_tvec(R, p)
    return mat_t(R), (-q[0], -q[1], -q[2])


def act_force(A: Pose3, f: Vec3, t: Vec3) -> tuple[Vec3, Vec3]:
    """A.act(Force(f, t)): (R f, R t + p × R f), bit for bit."""
    R, p = A
    fa = mat_vec(R, f)
    ta = mat_vec(R, t)
    c = cross3(p, fa)
    return fa, (ta[0] + c[0], ta[1] + c[1], ta[2] + c[2])


def act_inv_force(A: Pose3, f: Vec3, t: Vec3) -> tuple[Vec3, Vec3]:
    """A.actInv(Force(f, t)): (Rᵀ f, Rᵀ (t − p × f)), bit for bit."""
    R, p = A
    c = cross3(p, f)
    return mat_tvec(R, f), mat_tvec(R, (t[0] - c[0], t[1] - c[1], t[2] - c[2]))


def quat_rotation(x: float, y: float, z: float, w: float) -> Mat3:
    """Rotation of the quaternion (x, y, z, w), normalised first: `se3(...).rotation`, bit for bit (the norm is
    numpy's, as in `se3`; the matrix is Eigen's formula)."""
    q = np.array((x, y, z, w))
    n = math.sqrt(q.dot(q))  # = np.linalg.norm(q)
    if n == 0.0:  # numpy's 0/0: NaN, as `se3` gives (never a ZeroDivisionError on a malformed message)
        return (math.nan,) * 9
    x, y, z, w = x / n, y / n, z / n, w / n
    tx, ty, tz = 2.0 * x, 2.0 * y, 2.0 * z
    twx, twy, twz = tx * w, ty * w, tz * w
    txx, txy, txz = tx * x, ty * x, tz * x
    tyy, tyz, tzz = ty * y, tz * y, tz * z
    return (
        1.0 - (tyy + tzz), txy - twz, txz + twy,
        txy + twz, 1.0 - (txx + tzz), tyz - twx,
        txz - twy, tyz + twx, 1.0 - (txx + tyy),
    )


def quat_of_rotation(m: Mat3) -> tuple[float, float, float, float]:
    """`quat_xyzw` of a row-major rotation 9-tuple, bit for bit (Eigen's matrix-to-quaternion; w ≥ 0)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    t = m00 + (m11 + m22)
    if t > 0.0:
        t = math.sqrt(t + 1.0)
        w = 0.5 * t
        t = 0.5 / t
        x, y, z = (m21 - m12) * t, (m02 - m20) * t, (m10 - m01) * t
    else:
        M = ((m00, m01, m02), (m10, m11, m12), (m20, m21, m22))
        i = 1 if m11 > m00 else 0
        if m22 > M[i][i]:
            i = 2
        j = (i + 1) % 3
        k = (j + 1) % 3
        t = math.sqrt(M[i][i] - M[j][j] - M[k][k] + 1.0)
        q = [0.0, 0.0, 0.0]
        q[i] = 0.5 * t
        t = 0.5 / t
        w = (M[k][j] - M[j][k]) * t
        q[j] = (M[j][i] + M[i][j]) * t
        q[k] = (M[k][i] + M[i][k]) * t
        x, y, z = q
    return (x, y, z, w) if w >= 0 else (-x, -y, -z, -w)
