"""Attitude metrics of a run — pure: arrays in, numbers out (no I/O).

The paper's Fig. 11 shows the isochronous *position* error; a satellite also turns (eqs. 4–7), and its mockup
must turn with it. Definitions (docs/recording.md, "Attitude"):

- **Rotation isochronous error** of a satellite: for each robot sample, the axis-angle vector (R axes) of
  R_act · R_desᵀ, with R_act the robot's actual TCP (= mockup COM) orientation in R (`RobotState.tcp_R`) at its
  `timestamp` and R_des the satellite's orientation (`SatelliteState.pose.orientation`) interpolated on the
  geodesic (slerp) at that same time. Its norm is the angle [rad] by which the mockup is turned away from the
  satellite. Samples outside the satellite's time span or while the scenario is not running are not used, as
  for the position error (`services.recorder.metrics.isochronous_error`).
- **Angular velocity error**: the robot's `tcp_twist_R.angular` minus the satellite's `twist.angular`
  (relative to R, R axes), the latter linearly interpolated at the robot's time.

Quaternions are x, y, z, w (scalar last) throughout, as in the messages.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from services.interfaces import messages as m
from services.recorder.metrics import TRACKING_MODE, ErrorStats, _sorted_unique, interp_vec


@dataclass(frozen=True)
class AttitudeSeries:
    """Orientations (N,4 xyzw) and angular velocities (N,3, rad/s, R axes) at times t_s [s]; `running` marks
    samples where the scenario ran (None: all); `mode` the robot's mode per sample (None: a satellite)."""

    t_s: np.ndarray
    quat_xyzw: np.ndarray
    angular_velocity_radps: np.ndarray
    running: np.ndarray | None = None
    mode: np.ndarray | None = None
    sat_id: str = ""


@dataclass(frozen=True)
class RotationError:
    """Per robot sample: time [s], rotation error vector [rad] (axis-angle of R_act R_desᵀ, R axes), angular
    velocity error [rad/s], desired and actual angular velocity [rad/s], tracking flag."""

    t_s: np.ndarray
    rotation_error_rad: np.ndarray
    angular_velocity_error_radps: np.ndarray
    desired_angular_velocity_radps: np.ndarray
    actual_angular_velocity_radps: np.ndarray
    tracking: np.ndarray


# ---------------------------------------------------------------------------------------------------------------
# Quaternion arithmetic (vectorised, xyzw)
# ---------------------------------------------------------------------------------------------------------------


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of (N,4) xyzw quaternions (rotation a after b)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=float), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion)."""
    q = np.asarray(q, dtype=float)
    return np.concatenate([-q[..., :3], q[..., 3:]], axis=-1)


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector (axis·angle, angle in [0, π]) of unit quaternions (N,4); the shorter way round."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., 3:] < 0.0, -q, q)  # w ≥ 0: angle ≤ π
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 3])
    # angle / s → 2 as s → 0 (series of 2·atan2(s, w)/s with w → 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return v * k[..., None]


def quat_exp(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (N,4 xyzw) of rotation vectors r (N,3)."""
    r = np.asarray(r, dtype=float)
    angle = np.linalg.norm(r, axis=-1)
    half = 0.5 * angle
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5)
    return np.concatenate([r * k[..., None], np.cos(half)[..., None]], axis=-1)


def slerp(t_query: np.ndarray, t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Orientations (N,4) at times t (sorted increasing) interpolated on the geodesic at `t_query` (clamped)."""
    t = np.asarray(t, dtype=float)
    tq = np.asarray(t_query, dtype=float)
    q = np.asarray(q, dtype=float)
    if t.size == 1:
        return np.repeat(q[:1], tq.size, axis=0)
    lo = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, t.size - 2)
    hi = lo + 1
    s = np.clip((tq - t[lo]) / (t[hi] - t[lo]), 0.0, 1.0)
    q0, q1 = q[lo], q[hi]
    rel = quat_log(quat_mul(quat_conj(q0), q1))  # body-frame step from q0 to q1 (shorter way)
    return quat_mul(q0, quat_exp(rel * s[:, None]))


def rotation_angle_between(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Angle [rad] of the rotation turning qb onto qa (norm of log(qa ⊗ qb⁻¹)), per row."""
    return np.linalg.norm(quat_log(quat_mul(qa, quat_conj(qb))), axis=-1)


# ---------------------------------------------------------------------------------------------------------------
# Messages → series
# ---------------------------------------------------------------------------------------------------------------


def attitude_series(
    items: Iterable[tuple[str, object, int]], t0_ns: int
) -> tuple[dict[str, AttitudeSeries], dict[str, AttitudeSeries]]:
    """(satellites, robots) attitude series from (key, typed message, log time [ns]) triples; times are seconds
    since `t0_ns` (the recording's origin, so they line up with `metrics.MetricsInputs`)."""
    sats: dict[str, list[tuple[int, tuple[float, ...], tuple[float, float, float], bool]]] = {}
    robots: dict[str, list[tuple[int, tuple[float, ...], tuple[float, float, float], str]]] = {}
    robot_sat: dict[str, str] = {}
    for _key, msg, _log in items:
        if type(msg) is m.SatelliteState:
            o, w = msg.pose.orientation, msg.twist.angular
            sats.setdefault(msg.sat_id, []).append(
                (msg.timestamp.to_ns(), (o.x, o.y, o.z, o.w), (w.x, w.y, w.z), msg.run_state == "running"))
        elif type(msg) is m.RobotState:
            o, w = msg.tcp_R.orientation, msg.tcp_twist_R.angular
            robots.setdefault(msg.robot_id, []).append(
                (msg.timestamp.to_ns(), (o.x, o.y, o.z, o.w), (w.x, w.y, w.z), msg.mode))
            robot_sat[msg.robot_id] = msg.sat_id
    out_s = {sid: AttitudeSeries(
        t_s=(np.array([r[0] for r in rows], dtype=np.int64) - t0_ns) * 1e-9,
        quat_xyzw=np.array([r[1] for r in rows], dtype=float).reshape(-1, 4),
        angular_velocity_radps=np.array([r[2] for r in rows], dtype=float).reshape(-1, 3),
        running=np.array([r[3] for r in rows], dtype=bool), sat_id=sid) for sid, rows in sats.items()}
    out_r = {rid: AttitudeSeries(
        t_s=(np.array([r[0] for r in rows], dtype=np.int64) - t0_ns) * 1e-9,
        quat_xyzw=np.array([r[1] for r in rows], dtype=float).reshape(-1, 4),
        angular_velocity_radps=np.array([r[2] for r in rows], dtype=float).reshape(-1, 3),
        mode=np.array([r[3] for r in rows], dtype=object), sat_id=robot_sat[rid]) for rid, rows in robots.items()}
    return out_s, out_r


# ---------------------------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------------------------


def rotation_error(sat: AttitudeSeries, robot: AttitudeSeries) -> RotationError:
    """Rotation and angular-velocity isochronous error of `robot` against `sat` (see module docstring)."""
    run_in = np.ones(sat.t_s.size, dtype=bool) if sat.running is None else np.asarray(sat.running, bool)
    ts, qs, ws, run = _sorted_unique(sat.t_s, sat.quat_xyzw, sat.angular_velocity_radps, run_in)
    tr = np.asarray(robot.t_s, dtype=float)
    if ts.size < 2 or tr.size == 0:
        e3 = np.zeros((0, 3))
        return RotationError(np.zeros(0), e3, e3, e3, e3, np.zeros(0, dtype=bool))
    lo = np.clip(np.searchsorted(ts, tr, side="right") - 1, 0, ts.size - 1)
    hi = np.minimum(lo + 1, ts.size - 1)
    inside = (tr >= ts[0]) & (tr <= ts[-1]) & run[lo] & (run[hi] | (tr == ts[lo]))
    t = tr[inside]
    q_des = slerp(t, ts, qs)
    w_des = interp_vec(t, ts, ws) if t.size else np.zeros((0, 3))
    q_act = np.asarray(robot.quat_xyzw, dtype=float)[inside]
    w_act = np.asarray(robot.angular_velocity_radps, dtype=float)[inside]
    mode = np.asarray(robot.mode)[inside] if robot.mode is not None else np.full(t.size, TRACKING_MODE)
    return RotationError(t, quat_log(quat_mul(q_act, quat_conj(q_des))) if t.size else np.zeros((0, 3)),
                         w_act - w_des, w_des, w_act, mode == TRACKING_MODE)


def attitude_metrics(sats: dict[str, AttitudeSeries], robots: dict[str, AttitudeSeries]) -> dict[str, float]:
    """Flat attitude metrics per satellite tracked by a robot: `sat1.rot_rms_rad`, `sat1.rot_max_rad`,
    `sat1.rot_p95_rad`, `sat1.angvel_rms_radps`, `sat1.angvel_max_radps`, `sat1.angvel_p95_radps` (all samples
    in the running scenario, holds included, as `sat1.pos_*`)."""
    out: dict[str, float] = {}
    for _rid, r in sorted(robots.items()):
        s = sats.get(r.sat_id)
        if s is None:
            continue
        err = rotation_error(s, r)
        for short, e, unit in (("rot", err.rotation_error_rad, "rad"),
                               ("angvel", err.angular_velocity_error_radps, "radps")):
            st = ErrorStats.of(np.linalg.norm(e, axis=1) if e.size else np.zeros(0))
            out[f"{r.sat_id}.{short}_rms_{unit}"] = st.rms
            out[f"{r.sat_id}.{short}_max_{unit}"] = st.max
            out[f"{r.sat_id}.{short}_p95_{unit}"] = st.p95
    return out

