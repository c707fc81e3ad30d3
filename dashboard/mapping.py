"""Pure mapping from orbitemu messages to what the dashboard shows: scene poses, plot series, health rows.

No viser, no zenoh, no clock: every function takes its inputs (messages, times) and returns numbers, so the
whole dashboard logic is unit-tested without a browser (`tests/dashboard/test_dashboard_mapping.py`). The viser app
(`dashboard.app`) only copies these numbers into scene handles and GUI widgets.

Conventions (docs/conventions.md): transforms are `pin.SE3` named by frame pair (`lab_T_R` = pose of R in the
lab), quaternions are x, y, z, w everywhere here *except* the arrays this module hands to viser, which are
w, x, y, z and are named `*_wxyz` — the one conversion happens in `viser_pose` / `xyzw_to_wxyz`.
Times are seconds; plot x values are seconds since a reference `t0_s` (the dashboard start).
"""

from __future__ import annotations

import html
import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from services.controller.ur10e import Ur10eModel, build_ur10e
from services.interfaces.convert import pose_se3, vec
from services.interfaces.messages import (
    ContactWrench,
    RawWrench,
    RobotState,
    SatelliteState,
    ServiceStatus,
    Thrust,
)
from services.plan import DashboardPlan

# ---------------------------------------------------------------------------------------------------------------
# The viser boundary: quaternion order
# ---------------------------------------------------------------------------------------------------------------


def xyzw_to_wxyz(q_xyzw: Sequence[float] | np.ndarray) -> np.ndarray:
    """Scalar-last (messages, pinocchio) → scalar-first (viser) quaternion."""
    q = np.asarray(q_xyzw, dtype=float)
    return np.array([q[3], q[0], q[1], q[2]])


def wxyz_to_xyzw(q_wxyz: Sequence[float] | np.ndarray) -> np.ndarray:
    """Scalar-first (viser) → scalar-last quaternion (inverse of `xyzw_to_wxyz`)."""
    q = np.asarray(q_wxyz, dtype=float)
    return np.array([q[1], q[2], q[3], q[0]])


def viser_pose(T: pin.SE3) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,) [m], orientation w, x, y, z (4,)) of an SE3, for a viser scene node."""
    q_xyzw = pin.Quaternion(T.rotation).coeffs()
    return T.translation.copy(), xyzw_to_wxyz(q_xyzw)


# ---------------------------------------------------------------------------------------------------------------
# Primitive meshes (unit shapes, scaled per instance)
# ---------------------------------------------------------------------------------------------------------------


def unit_cylinder_mesh(segments: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder of radius 1 and height 1 along z, centred at the origin: (vertices (V,3), faces (F,3))."""
    if segments < 3:
        raise ValueError(f"segments={segments}: a cylinder needs at least 3")
    ang = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    bottom = np.column_stack([ring, np.full(segments, -0.5)])
    top = np.column_stack([ring, np.full(segments, 0.5)])
    verts = np.vstack([bottom, top, [[0.0, 0.0, -0.5]], [[0.0, 0.0, 0.5]]])
    cb, ct = 2 * segments, 2 * segments + 1
    faces = []
    for i in range(segments):
        j = (i + 1) % segments
        faces += [(i, j, segments + j), (i, segments + j, segments + i)]  # side (outward normals)
        faces += [(cb, j, i), (ct, segments + i, segments + j)]  # caps
    return verts, np.asarray(faces, dtype=np.uint32)


def unit_box_mesh() -> tuple[np.ndarray, np.ndarray]:
    """A box of edge 1 centred at the origin: (vertices (8,3), faces (12,3)), outward winding."""
    v = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    f = np.array(
        [
            (0, 1, 3), (0, 3, 2),  # -x
            (4, 6, 7), (4, 7, 5),  # +x
            (0, 4, 5), (0, 5, 1),  # -y
            (2, 3, 7), (2, 7, 6),  # +y
            (0, 2, 6), (0, 6, 4),  # -z
            (1, 5, 7), (1, 7, 3),  # +z
        ],
        dtype=np.uint32,
    )
    return v, f


_Z = np.array([0.0, 0.0, 1.0])


def segment_instance(p0: np.ndarray, p1: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose and scale of a unit cylinder (`unit_cylinder_mesh`) spanning p0 → p1 with radius `radius_m`.

    Returns (position (3,), orientation w, x, y, z (4,), scale (3,)). A zero-length segment keeps the identity
    orientation and a zero height.
    """
    d = np.asarray(p1, dtype=float) - np.asarray(p0, dtype=float)
    length = float(np.linalg.norm(d))
    mid = 0.5 * (np.asarray(p0, dtype=float) + np.asarray(p1, dtype=float))
    if length < 1e-9:
        return mid, np.array([1.0, 0.0, 0.0, 0.0]), np.array([radius_m, radius_m, 0.0])
    q = pin.Quaternion.FromTwoVectors(_Z, d / length).coeffs()
    return mid, xyzw_to_wxyz(q), np.array([radius_m, radius_m, length])


# ---------------------------------------------------------------------------------------------------------------
# Arms: UR10e link geometry from joint states
# ---------------------------------------------------------------------------------------------------------------

#: Radius [m] of the cylinder drawn for each UR10e link (base→shoulder, upper arm, forearm, wrist 1→2, 2→3,
#: wrist 3→flange) and of the tool (flange→TCP). Display only.
LINK_RADII_M = (0.075, 0.06, 0.05, 0.045, 0.045, 0.04)
TOOL_RADIUS_M = 0.03
#: Joint housings: a short cylinder along each joint axis (radius [m], length [m]). Display only.
JOINT_HOUSING_M = (0.08, 0.16)
#: Instances one arm contributes to the batched cylinder mesh: 6 links + tool + 6 joint housings.
ARM_INSTANCES = 6 + 1 + 6
LINK_COLOUR = (200, 204, 210)
TOOL_COLOUR = (90, 90, 96)
JOINT_COLOUR = (40, 110, 190)


@dataclass(frozen=True)
class ArmInstances:
    """Batched-cylinder instances of one arm, in the lab frame (positions (N,3), wxyz (N,4), scales (N,3))."""

    positions: np.ndarray
    wxyzs: np.ndarray
    scales: np.ndarray

    @staticmethod
    def colours() -> np.ndarray:
        """Per-instance colours (N,3) uint8, in the order `arm_instances` emits them."""
        return np.array([LINK_COLOUR] * 6 + [TOOL_COLOUR] + [JOINT_COLOUR] * 6, dtype=np.uint8)


class ArmKinematics:
    """One UR10e in the lab: joint angles → lab poses of its joint frames, flange and TCP (pinocchio FK)."""

    def __init__(self, lab_T_base: pin.SE3, flange_T_tcp: pin.SE3, model: Ur10eModel | None = None) -> None:
        self.lab_T_base = pin.SE3(lab_T_base)
        self.model = model or build_ur10e(flange_T_tcp)
        self._data = self.model.model.createData()

    def frames_lab(self, q: Sequence[float] | np.ndarray) -> list[pin.SE3]:
        """Lab poses of joint 1…6 frames, then the flange, then the TCP (8 SE3s)."""
        qa = np.asarray(q, dtype=float)
        if qa.shape != (self.model.nq,) or not np.all(np.isfinite(qa)):
            raise ValueError(f"q must be {self.model.nq} finite joint angles [rad], got {list(np.ravel(qa))}")
        m, d = self.model.model, self._data
        pin.framesForwardKinematics(m, d, qa)
        out = [self.lab_T_base * d.oMi[j] for j in range(1, m.njoints)]
        out.append(self.lab_T_base * d.oMf[self.model.flange_frame_id])
        out.append(self.lab_T_base * d.oMf[self.model.tcp_frame_id])
        return out

    def instances(self, q: Sequence[float] | np.ndarray) -> ArmInstances:
        """Cylinder instances for the links, tool and joint housings at joints `q` (lab frame)."""
        frames = self.frames_lab(q)
        # Chain of points: base (= joint 1 origin), joints 2..6, flange; then flange → TCP for the tool.
        pts = [f.translation for f in frames[:6]] + [frames[6].translation]
        pos, rot, scl = [], [], []
        for i in range(6):
            p, r, s = segment_instance(pts[i], pts[i + 1], LINK_RADII_M[i])
            pos.append(p)
            rot.append(r)
            scl.append(s)
        p, r, s = segment_instance(frames[6].translation, frames[7].translation, TOOL_RADIUS_M)
        pos.append(p)
        rot.append(r)
        scl.append(s)
        radius, length = JOINT_HOUSING_M
        for j in range(6):
            _, wxyz = viser_pose(frames[j])  # cylinder axis = joint z axis
            pos.append(frames[j].translation.copy())
            rot.append(wxyz)
            scl.append(np.array([radius, radius, length]))
        return ArmInstances(np.array(pos), np.array(rot), np.array(scl))


# ---------------------------------------------------------------------------------------------------------------
# Scene layout: what the scenario + lab say is where
# ---------------------------------------------------------------------------------------------------------------

#: Display colours per satellite (cycled).
SAT_COLOURS = ((230, 170, 40), (40, 180, 170), (170, 90, 200), (90, 160, 60))


@dataclass(frozen=True)
class SatelliteLayout:
    """A satellite as drawn: id, box size [m], the robot and sensor that emulate it (may be empty), colour."""

    sat_id: str
    size_m: tuple[float, float, float]
    robot: str
    sensor: str
    colour: tuple[int, int, int]


@dataclass
class SceneLayout:
    """The fixed part of the scene: R in the lab, robot bases, arm models, satellites."""

    lab_T_R: pin.SE3
    satellites: list[SatelliteLayout]
    arms: dict[str, ArmKinematics]
    robot_of_sat: dict[str, str] = field(default_factory=dict)

    @classmethod
    def from_plan(cls, plan: DashboardPlan) -> SceneLayout:
        """Layout from a scenario's dashboard plan (scenario + lab calibration, `services.plan`)."""
        sats = [
            SatelliteLayout(s.sat_id, s.size_m, s.robot, s.sensor, SAT_COLOURS[i % len(SAT_COLOURS)])
            for i, s in enumerate(plan.satellites)
        ]
        arms = {r.robot_id: ArmKinematics(r.lab_T_base, r.flange_T_com) for r in plan.robots}
        return cls(plan.lab_T_R, sats, arms, {s.sat_id: s.robot for s in sats if s.robot})

    def sat_index(self, sat_id: str) -> int | None:
        """Index of a satellite in `satellites`, or None."""
        for i, s in enumerate(self.satellites):
            if s.sat_id == sat_id:
                return i
        return None

    def lab_pose_of_R_pose(self, pose_R: object) -> pin.SE3:
        """A `Pose` message given in R → its SE3 in the lab (`lab_T_R * R_T_x`)."""
        return self.lab_T_R * pose_se3(pose_R)  # type: ignore[arg-type]

    def lab_vector_of_R(self, v_R: np.ndarray) -> np.ndarray:
        """A free vector in R axes → lab axes."""
        return self.lab_T_R.rotation @ np.asarray(v_R, dtype=float)


# ---------------------------------------------------------------------------------------------------------------
# Force arrows
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArrowStyle:
    """How a contact force becomes an arrow: length per newton [m/N], capped; colour ramps to `full_scale_n`."""

    m_per_n: float = 0.1
    max_length_m: float = 0.5
    full_scale_n: float = 5.0
    min_force_n: float = 0.02


def force_colour(magnitude_n: float, full_scale_n: float) -> tuple[int, int, int]:
    """Green (0 N) → yellow (half scale) → red (≥ full scale), as 0–255 RGB."""
    s = min(max(magnitude_n / full_scale_n, 0.0), 1.0) if full_scale_n > 0 else 1.0
    if s < 0.5:
        return (round(510 * s), 200, 40)
    return (255, round(200 * (1.0 - s) * 2), 40)


def force_arrow(
    com_lab: np.ndarray, force_lab: np.ndarray, style: ArrowStyle
) -> tuple[np.ndarray, tuple[int, int, int], float]:
    """(segment (2,3) start=COM → end, colour, magnitude [N]) of a contact force drawn at the COM.

    Forces below `style.min_force_n` (noise) give a zero-length segment.
    """
    f = np.asarray(force_lab, dtype=float)
    mag = float(np.linalg.norm(f)) if np.all(np.isfinite(f)) else 0.0
    start = np.asarray(com_lab, dtype=float)
    if mag < style.min_force_n:
        return np.stack([start, start]), force_colour(0.0, style.full_scale_n), mag
    length = min(mag * style.m_per_n, style.max_length_m)
    return np.stack([start, start + f / mag * length]), force_colour(mag, style.full_scale_n), mag


#: A chaser's thrust (0.001–0.1 N, `emu/sat/{sat}/thrust`) drawn at its mockup: 1 m per newton (0.1 N = 10 cm),
#: full colour at 0.1 N, anything non-zero shown (a minimum impulse bit spread over a period is 0.01 N).
THRUST_ARROW = ArrowStyle(m_per_n=1.0, max_length_m=0.3, full_scale_n=0.1, min_force_n=1e-6)


def thrust_summary(msg: Thrust | None) -> str:
    """One markdown line per chaser: guidance phase, thrust (R axes), Δv used, error to the phase's reference
    and the hold-point error at arrival."""
    if msg is None:
        return "no thrust yet"
    f = msg.force
    err = float(np.linalg.norm(msg.reference_error.to_list()))
    text = (f"**{msg.phase}** · t = {msg.scenario_time_s:.1f} s · F = ({f.x:+.3f}, {f.y:+.3f}, {f.z:+.3f}) N · "
            f"Δv used {msg.delta_v_used_mps:.4f} m/s · error {err * 1e3:.1f} mm")
    if msg.arrival_error is not None:
        text += f" · hold-point error {float(np.linalg.norm(msg.arrival_error.to_list())) * 1e3:.2f} mm"
    return text


# ---------------------------------------------------------------------------------------------------------------
# Histories and rolling series
# ---------------------------------------------------------------------------------------------------------------


def slerp_xyzw(q0: np.ndarray, q1: np.ndarray, s: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (x, y, z, w), shortest arc, s ∈ [0, 1]."""
    a = pin.Quaternion(np.asarray(q0, dtype=float))
    b = pin.Quaternion(np.asarray(q1, dtype=float))
    return np.asarray(a.slerp(float(s), b).coeffs()).copy()


class PoseHistory:
    """The recent poses of one satellite (stamp [s], position [m], quaternion xyzw), for isochronous lookup."""

    def __init__(self, maxlen: int = 2048) -> None:
        self._t: deque[float] = deque(maxlen=maxlen)
        self._p: deque[np.ndarray] = deque(maxlen=maxlen)
        self._q: deque[np.ndarray] = deque(maxlen=maxlen)
        self._v: deque[np.ndarray] = deque(maxlen=maxlen)

    def __len__(self) -> int:
        return len(self._t)

    def clear(self) -> None:
        """Forget everything (scenario reset or reload)."""
        self._t.clear()
        self._p.clear()
        self._q.clear()
        self._v.clear()

    @property
    def last_t(self) -> float:
        """Stamp of the newest sample [s] (−inf when empty)."""
        return self._t[-1] if self._t else -math.inf

    @property
    def first_t(self) -> float:
        """Stamp of the oldest sample [s] (+inf when empty)."""
        return self._t[0] if self._t else math.inf

    def add(self, t_s: float, position: np.ndarray, q_xyzw: np.ndarray, velocity: np.ndarray) -> None:
        """Append a sample; a sample not newer than the last one replaces nothing and is ignored."""
        if self._t and t_s <= self._t[-1]:
            return
        self._t.append(float(t_s))
        self._p.append(np.asarray(position, dtype=float))
        self._q.append(np.asarray(q_xyzw, dtype=float))
        self._v.append(np.asarray(velocity, dtype=float))

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(position, quaternion xyzw, velocity) interpolated at `t_s`; None outside the stored span.

        Linear in position and velocity, slerp in orientation, between the two samples bracketing `t_s`.
        """
        n = len(self._t)
        if n == 0 or t_s < self._t[0] or t_s > self._t[-1]:
            return None
        # Binary search over the deque (O(log n) index lookups; deque indexing is O(n) near the middle but
        # histories are short and lookups happen at plot rate only).
        lo, hi = 0, n - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if self._t[mid] <= t_s:
                lo = mid
            else:
                hi = mid
        t0, t1 = self._t[lo], self._t[hi]
        if t1 <= t0:
            return self._p[lo].copy(), self._q[lo].copy(), self._v[lo].copy()
        s = (t_s - t0) / (t1 - t0)
        p = (1 - s) * self._p[lo] + s * self._p[hi]
        v = (1 - s) * self._v[lo] + s * self._v[hi]
        return p, slerp_xyzw(self._q[lo], self._q[hi], s), v


#: A sample is "due" at 99.9 % of the decimation period, so stamps on an exact grid are never skipped by rounding.
_DECIMATION_TOLERANCE = 0.999


class RollingSeries:
    """A fixed-capacity table of rows (t, y1..yk) over a rolling time window, with rate decimation.

    `add` keeps a row only if it is at least `1/max_hz` newer than the last kept one; `arrays` returns the
    rows of the last `window_s` as uPlot data (x first), oldest first.
    """

    def __init__(self, columns: Sequence[str], window_s: float = 20.0, max_hz: float = 50.0) -> None:
        if window_s <= 0 or max_hz <= 0:
            raise ValueError(f"window_s ({window_s}) and max_hz ({max_hz}) must be > 0")
        self.columns = tuple(columns)
        self.window_s = float(window_s)
        self.min_dt_s = 1.0 / max_hz
        self.capacity = math.ceil(window_s * max_hz * 1.25) + 2
        self._buf = np.zeros((self.capacity, 1 + len(self.columns)))
        self._n = 0  # rows stored
        self._head = 0  # next write index
        self.version = 0  # bumps on every kept row

    def __len__(self) -> int:
        return self._n

    def clear(self) -> None:
        """Drop every row."""
        self._n = self._head = 0
        self.version += 1

    @property
    def last_t(self) -> float:
        """x of the newest row (−inf when empty)."""
        return float(self._buf[(self._head - 1) % self.capacity, 0]) if self._n else -math.inf

    def add(self, t: float, values: Sequence[float] | np.ndarray) -> bool:
        """Append a row if it is due (decimation) and newer than the last; returns True if kept."""
        vals = np.asarray(values, dtype=float)
        if vals.shape != (len(self.columns),):
            raise ValueError(f"expected {len(self.columns)} values {self.columns}, got {vals.shape}")
        if self._n and t < self.last_t + self.min_dt_s * _DECIMATION_TOLERANCE:
            return False
        self._buf[self._head, 0] = t
        self._buf[self._head, 1:] = vals
        self._head = (self._head + 1) % self.capacity
        self._n = min(self._n + 1, self.capacity)
        self.version += 1
        return True

    def rows(self) -> np.ndarray:
        """Every stored row inside the window, oldest first, shape (n, 1 + k)."""
        if not self._n:
            return np.zeros((0, 1 + len(self.columns)))
        idx = (np.arange(self._head - self._n, self._head)) % self.capacity
        data = self._buf[idx]
        return data[data[:, 0] >= data[-1, 0] - self.window_s]

    def arrays(self) -> tuple[np.ndarray, ...]:
        """uPlot data: (x, y1, …, yk) 1-D float arrays of equal length; non-finite values become 0."""
        data = np.nan_to_num(self.rows(), nan=0.0, posinf=0.0, neginf=0.0)
        return tuple(np.ascontiguousarray(data[:, i]) for i in range(data.shape[1]))


class Trail:
    """Recent lab positions of a point as a fixed-size polyline (segments (N,2,3), unused ones degenerate)."""

    def __init__(self, segments: int = 200, min_step_m: float = 0.002) -> None:
        self.n = int(segments)
        self.min_step_m = float(min_step_m)
        self._pts: deque[np.ndarray] = deque(maxlen=self.n + 1)
        self.version = 0

    def clear(self) -> None:
        """Forget the trail."""
        self._pts.clear()
        self.version += 1

    def add(self, p_lab: np.ndarray) -> None:
        """Add a point if it moved at least `min_step_m` since the last kept one."""
        p = np.asarray(p_lab, dtype=float)
        if not np.all(np.isfinite(p)):
            return
        if self._pts and float(np.linalg.norm(p - self._pts[-1])) < self.min_step_m:
            return
        self._pts.append(p.copy())
        self.version += 1

    def segments(self) -> np.ndarray:
        """(N, 2, 3) segments, oldest first; padding segments collapse onto the oldest point (or the origin)."""
        out = np.zeros((self.n, 2, 3))
        pts = list(self._pts)
        if pts:
            out[:] = pts[0]
            for i in range(len(pts) - 1):
                out[self.n - (len(pts) - 1) + i] = (pts[i], pts[i + 1])
        return out


# ---------------------------------------------------------------------------------------------------------------
# Per-satellite plots (paper Figs. 6/8, 9, 10, 11)
# ---------------------------------------------------------------------------------------------------------------

AXES = ("x", "y", "z")
FORCE_COLUMNS = ("Fx", "Fy", "Fz", "|F|")
VELOCITY_COLUMNS = tuple(f"v{a} {w}" for w in ("des", "act") for a in AXES)
POSITION_COLUMNS = tuple(f"{a} {w}" for w in ("des", "act") for a in AXES)
ERROR_COLUMNS = ("position error [mm]", "rotation error [mrad]")


@dataclass(frozen=True)
class PlotSettings:
    """Rolling-window plots: window [s], sampling rates [Hz] of the force and tracking tables."""

    window_s: float = 20.0
    force_hz: float = 50.0
    tracking_hz: float = 25.0
    max_pending: int = 512
    max_wait_s: float = 0.5


class SatellitePlots:
    """The four live plots of one satellite, all in R axes, x = stamp − t0 [s].

    * forces: the contact force at the COM (`ContactWrench`, Figs. 6/8);
    * velocity / position: desired (the ODS state, interpolated at the robot's stamp) vs actual (the robot's
      TCP in R) (Figs. 9/10);
    * error: the isochronous tracking error — the robot TCP at its stamp vs the satellite pose interpolated at
      that same stamp: position [mm] and rotation angle [mrad] (Fig. 11).

    Robot samples wait (bounded) until the satellite history covers their stamp; a satellite without a robot
    plots its desired state only (actual = desired, error 0).
    """

    def __init__(self, sat_id: str, has_robot: bool, t0_s: float, settings: PlotSettings | None = None) -> None:
        self.sat_id = sat_id
        self.has_robot = has_robot
        self.t0_s = t0_s
        st = settings or PlotSettings()
        self.settings = st
        self.forces = RollingSeries(FORCE_COLUMNS, st.window_s, st.force_hz)
        self.velocity = RollingSeries(VELOCITY_COLUMNS, st.window_s, st.tracking_hz)
        self.position = RollingSeries(POSITION_COLUMNS, st.window_s, st.tracking_hz)
        self.error = RollingSeries(ERROR_COLUMNS, st.window_s, st.tracking_hz)
        self.history = PoseHistory()
        self._pending: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=st.max_pending)
        self._last_robot_t = -math.inf
        self.dropped = 0
        self.last_position_error_m = math.nan
        self.last_rotation_error_rad = math.nan

    def clear(self) -> None:
        """Forget every series and the history (scenario reset or reload)."""
        for s in (self.forces, self.velocity, self.position, self.error):
            s.clear()
        self.history.clear()
        self._pending.clear()
        self._last_robot_t = -math.inf

    def on_wrench(self, msg: ContactWrench) -> None:
        """Add a contact wrench sample (faulty ones are plotted too: the sensor said what it measured)."""
        f = vec(msg.wrench.force)
        self.forces.add(msg.timestamp.to_s() - self.t0_s, [*f, float(np.linalg.norm(f))])

    def on_sat_state(self, msg: SatelliteState) -> None:
        """Add an ODS state; without a robot it is plotted directly."""
        t = msg.timestamp.to_s()
        o = msg.pose.orientation
        p, v = vec(msg.pose.position), vec(msg.twist.linear)
        self.history.add(t, p, np.array([o.x, o.y, o.z, o.w]), v)
        if not self.has_robot:
            x = t - self.t0_s
            self.velocity.add(x, [*v, *v])
            self.position.add(x, [*p, *p])
            self.error.add(x, [0.0, 0.0])
        self._drain()

    def on_robot_state(self, msg: RobotState) -> None:
        """Queue a robot sample (decimated to the tracking rate) for isochronous comparison."""
        t = msg.timestamp.to_s()
        if t < self._last_robot_t + _DECIMATION_TOLERANCE / self.settings.tracking_hz:
            return
        self._last_robot_t = t
        o = msg.tcp_R.orientation
        if len(self._pending) == self._pending.maxlen:
            self.dropped += 1
        self._pending.append(
            (t, vec(msg.tcp_R.position), np.array([o.x, o.y, o.z, o.w]), vec(msg.tcp_twist_R.linear))
        )
        self._drain()

    def _drain(self) -> None:
        newest = self._pending[-1][0] if self._pending else -math.inf
        while self._pending:
            t, p, q, v = self._pending[0]
            if t > self.history.last_t:
                if newest - t > self.settings.max_wait_s:  # the ODS stopped publishing: give up on it
                    self._pending.popleft()
                    self.dropped += 1
                    continue
                return
            self._pending.popleft()
            des = self.history.at(t)
            if des is None:  # older than the stored history
                self.dropped += 1
                continue
            p_des, q_des, v_des = des
            x = t - self.t0_s
            e_p = float(np.linalg.norm(p - p_des))
            e_r = rotation_error_rad(q_des, q)
            self.last_position_error_m, self.last_rotation_error_rad = e_p, e_r
            self.velocity.add(x, [*v_des, *v])
            self.position.add(x, [*p_des, *p])
            self.error.add(x, [e_p * 1e3, e_r * 1e3])


def rotation_error_rad(q_a_xyzw: np.ndarray, q_b_xyzw: np.ndarray) -> float:
    """Angle [rad] of the rotation between two orientations (‖log3(Ra⁻¹ Rb)‖)."""
    Ra = pin.Quaternion(np.asarray(q_a_xyzw, dtype=float)).normalized().matrix()
    Rb = pin.Quaternion(np.asarray(q_b_xyzw, dtype=float)).normalized().matrix()
    return float(np.linalg.norm(pin.log3(Ra.T @ Rb)))


# ---------------------------------------------------------------------------------------------------------------
# Health
# ---------------------------------------------------------------------------------------------------------------

ALIVE, STALE, GONE, MISSING = "alive", "stale", "gone", "missing"
HEALTH_COLOURS = {ALIVE: "#2b8a3e", STALE: "#e8590c", GONE: "#c92a2a", MISSING: "#868e96"}


@dataclass(frozen=True)
class HealthRow:
    """One service's row in the health panel."""

    service: str
    ident: str
    state: str
    summary: str
    expected: bool

    @property
    def name(self) -> str:
        """`service/id`, as in the liveliness key."""
        return f"{self.service}/{self.ident}"

    @property
    def colour(self) -> str:
        """CSS colour of the state."""
        return HEALTH_COLOURS[self.state]


#: Window of the deadline-miss fraction the health panel shows [s]: the present, not the count since start.
MISS_WINDOW_S = 10.0


@dataclass(frozen=True)
class LoopSample:
    """A loop's counters at one instant, from one `ServiceStatus`: its own time stamp [s], cycles run, slots
    skipped and deadline misses (skipped slots included, as `FixedRateLoop` counts them)."""

    t_s: float
    cycles: int
    skipped: int
    misses: int

    @classmethod
    def of(cls, msg: ServiceStatus) -> LoopSample:
        """The counters of a status message (`loop_skipped` from its details; a bad value counts as 0)."""
        skipped = msg.details.get("loop_skipped", 0)
        return cls(msg.timestamp.to_s(), msg.cycles, skipped if isinstance(skipped, int) else 0, msg.deadline_misses)


def windowed_miss_fraction(history: Sequence[LoopSample],
                           window_s: float = MISS_WINDOW_S) -> tuple[float, float] | None:
    """(fraction of due cycles that missed their deadline, span [s]) between the newest sample and the newest one
    at least `window_s` older (the oldest one while the history is shorter); None without two samples or
    without a due cycle in between. Due cycles = cycles run + slots skipped; misses include the skipped slots."""
    if len(history) < 2:
        return None
    last = history[-1]
    base = history[0]
    for s in reversed(history[:-1]):
        if last.t_s - s.t_s >= window_s:
            base = s
            break
    due = (last.cycles - base.cycles) + (last.skipped - base.skipped)
    if due <= 0:
        return None
    misses = max(0, last.misses - base.misses)
    return min(1.0, misses / due), last.t_s - base.t_s


class MissWindow:
    """The recent history of one loop's counters (`LoopSample`s) for `windowed_miss_fraction`: samples older than
    the window (but the newest such one, the baseline) are dropped; a counter going backwards (the service
    restarted) or a clock going backwards starts the history afresh."""

    def __init__(self, window_s: float = MISS_WINDOW_S, max_samples: int = 256) -> None:
        self.window_s = window_s
        self._h: deque[LoopSample] = deque(maxlen=max_samples)

    def add(self, msg: ServiceStatus) -> None:
        """Take the counters of a status message."""
        s = LoopSample.of(msg)
        if self._h:
            last = self._h[-1]
            if s.t_s <= last.t_s or s.cycles < last.cycles or s.misses < last.misses or s.skipped < last.skipped:
                if s.t_s == last.t_s and s == last:
                    return  # the same message twice
                self._h.clear()
        self._h.append(s)
        while len(self._h) > 2 and s.t_s - self._h[1].t_s >= self.window_s:
            self._h.popleft()

    def clear(self) -> None:
        """Forget the history (the service went away)."""
        self._h.clear()

    def fraction(self) -> tuple[float, float] | None:
        """(miss fraction, span [s]) over the last `window_s` (see `windowed_miss_fraction`)."""
        return windowed_miss_fraction(list(self._h), self.window_s)


@dataclass
class _Peer:
    alive: bool = False
    ever_alive: bool = False
    since_s: float = 0.0
    last_activity_s: float = -math.inf
    status: ServiceStatus | None = None
    robot: RobotState | None = None
    raw: RawWrench | None = None
    contact: ContactWrench | None = None
    misses: MissWindow = field(default_factory=MissWindow)


def expected_services(plan: DashboardPlan | None, with_recorder: bool = True) -> list[tuple[str, str]]:
    """The (service, id) pairs a scenario runs (liveliness names of `orbitemu up`), dashboard included."""
    if plan is not None:
        return plan.expected_services(with_recorder)
    return [("ods", "ods"), *([("recorder", "recorder")] if with_recorder else []), ("dashboard", "dashboard")]


class HealthTracker:
    """Service health from liveliness tokens, `ServiceStatus` and each service's own messages.

    State per service:
    * missing — never seen alive;
    * alive — token present (and activity, if it ever sent any, within `stale_after_s`);
    * stale — token present but its status/messages stopped for more than `stale_after_s` (hung loop);
    * gone — its token disappeared (the process died or was cut off).
    """

    def __init__(self, expected: Iterable[tuple[str, str]], stale_after_s: float = 2.0) -> None:
        self.expected = list(dict.fromkeys(expected))
        self.stale_after_s = stale_after_s
        self._peers: dict[tuple[str, str], _Peer] = {k: _Peer() for k in self.expected}

    def _peer(self, service: str, ident: str) -> _Peer:
        return self._peers.setdefault((service, ident), _Peer())

    def set_expected(self, expected: Iterable[tuple[str, str]]) -> None:
        """Change the expected set (scenario reload); unexpected peers that are not alive are forgotten."""
        self.expected = list(dict.fromkeys(expected))
        for k in self.expected:
            self._peer(*k)
        for k in [k for k, p in self._peers.items() if k not in self.expected and not p.ever_alive]:
            del self._peers[k]

    def is_alive(self, service: str, ident: str) -> bool:
        """Whether the service's liveliness token is present."""
        p = self._peers.get((service, ident))
        return bool(p and p.alive)

    def on_alive(self, service: str, ident: str, up: bool, now_s: float) -> None:
        """A liveliness change: token appeared (`up`) or disappeared."""
        p = self._peer(service, ident)
        if up:
            if not p.alive:
                p.since_s, p.last_activity_s, p.status = now_s, -math.inf, None
                p.misses.clear()
            p.alive = True
        else:
            if p.alive or not p.ever_alive:
                p.since_s = now_s
            p.alive = False
        p.ever_alive = True  # a DELETE also means it was alive once

    def on_status(self, msg: ServiceStatus, now_s: float) -> None:
        """A `ServiceStatus` arrived."""
        p = self._peer(msg.service, msg.id)
        p.status, p.last_activity_s = msg, now_s
        if msg.loop_hz and msg.cycles:
            p.misses.add(msg)

    def on_robot_state(self, msg: RobotState, now_s: float) -> None:
        """A controller's robot state arrived (mode, hold reason, overruns, latency)."""
        p = self._peer("controller", msg.robot_id)
        p.robot, p.last_activity_s = msg, now_s

    def on_raw_wrench(self, msg: RawWrench, now_s: float) -> None:
        """A sensor's raw wrench arrived (faults, saturation)."""
        p = self._peer("ftsensor", msg.sensor_id)
        p.raw, p.last_activity_s = msg, now_s

    def on_contact_wrench(self, msg: ContactWrench, now_s: float) -> None:
        """A processed contact wrench arrived (processing faults)."""
        p = self._peer("ftsensor", msg.sensor_id)
        p.contact, p.last_activity_s = msg, now_s

    def on_sat_state(self, now_s: float) -> None:
        """An ODS satellite state arrived (ODS activity)."""
        self._peer("ods", "ods").last_activity_s = now_s

    def state_of(self, service: str, ident: str, now_s: float) -> str:
        """alive / stale / gone / missing."""
        p = self._peers.get((service, ident))
        if p is None or not p.ever_alive:
            return MISSING
        if not p.alive:
            return GONE
        if p.last_activity_s > -math.inf and now_s - p.last_activity_s > self.stale_after_s:
            return STALE
        return ALIVE

    def rows(self, now_s: float) -> list[HealthRow]:
        """Rows: expected services first (in order), then any other peer seen."""
        keys = self.expected + sorted(k for k in self._peers if k not in self.expected)
        return [
            HealthRow(s, i, self.state_of(s, i, now_s), self._summary(s, i, now_s), (s, i) in self.expected)
            for s, i in keys
        ]

    def _summary(self, service: str, ident: str, now_s: float) -> str:
        p = self._peers[(service, ident)]
        state = self.state_of(service, ident, now_s)
        if state == MISSING:
            return "never seen"
        if state == GONE:
            return f"token lost {max(0.0, now_s - p.since_s):.1f} s ago"
        parts: list[str] = []
        if state == STALE:
            parts.append(f"silent for {now_s - p.last_activity_s:.1f} s")
        if service == "controller" and p.robot is not None:
            parts.append(controller_summary(p.robot))
        elif service == "ftsensor" and (p.raw is not None or p.contact is not None):
            parts.append(sensor_summary(p.raw, p.contact))
        elif p.status is not None:
            parts.append(p.status.state + (f": {p.status.message}" if p.status.message else ""))
        if p.status is not None:
            s = p.status
            if s.loop_hz:
                parts.append(f"{s.loop_hz:.0f} Hz")
            if s.overruns and not (service == "controller" and p.robot is not None):  # the robot state has them
                parts.append(f"overruns {s.overruns}")
            parts.extend(miss_summary(p.misses.fraction(), s.deadline_misses, s.cycles, p.misses.window_s))
            if s.max_lateness_s:
                parts.append(f"max late {s.max_lateness_s * 1e3:.1f} ms")
            for k in ("cpu_percent", "render_hz"):
                if k in s.details:
                    parts.append(f"{k.replace('_', ' ')} {s.details[k]}")
        return " · ".join(parts) if parts else "alive (no status yet)"


def miss_summary(recent: tuple[float, float] | None, misses: int, cycles: int,
                 window_s: float = MISS_WINDOW_S) -> list[str]:
    """The deadline misses as the health row shows them: the fraction over the last `window_s` first (what the
    loop does now), then the count since start (if any)."""
    out = []
    if recent is not None:
        frac, span = recent
        out.append(f"deadline misses {frac * 100:.1f} % of the last {min(span, window_s):.0f} s")
    if misses:
        out.append(f"{misses} of {cycles} since start")
    return out


def freeze_summary(estop_engaged: bool | None, run_state: str, pause_reason: str,
                   robots: Sequence[RobotState]) -> str:
    """The e-stop freeze as the operator must see it (docs/dashboard.md): latched, released and awaiting the resume,
    or re-converging (with how many robots are there); "" when nothing is frozen."""
    if estop_engaged:
        return "Freeze: **e-stop latched** — the robots hold and the scenario stands still"
    if run_state == "resuming":
        there = sum(1 for r in robots if r.mode == "converging" and r.hold_reason == "converged")
        return (f"Freeze: **re-converging** — the robots move slowly onto the paused satellites ({there}/{len(robots)}"
                " there); the scenario runs on when all are")
    if run_state == "paused" and pause_reason.startswith("e-stop released"):
        return "Freeze: **released — awaiting resume** — the robots hold; Resume (Run tab) re-converges them slowly"
    if run_state == "paused" and pause_reason == "e-stop":
        return "Freeze: **e-stop** — the scenario stands still until an operator resumes it"
    return ""


def controller_summary(msg: RobotState) -> str:
    """`tracking` / `holding: <reason>` / `converging: <state>` with error, overruns and latency of a robot state."""
    mode = msg.mode if msg.mode == "tracking" else f"{msg.mode}: {msg.hold_reason or '?'}"
    return (
        f"{mode} · err {msg.position_error_m * 1e3:.1f} mm / {msg.rotation_error_rad * 1e3:.1f} mrad"
        f" · overruns {msg.overruns} · latency {msg.latency_s * 1e3:.1f} ms"
    )


def sensor_summary(raw: RawWrench | None, contact: ContactWrench | None) -> str:
    """Fault / saturation summary of a sensor from its raw and processed wrenches."""
    faults = []
    if raw is not None:
        if raw.faulty:
            faults.append("raw fault" + (f" ({', '.join(raw.status)})" if raw.status else ""))
        if raw.saturated:
            faults.append("saturated")
    if contact is not None and contact.faulty:
        faults.append(f"fault: {contact.fault or 'unspecified'}")
    backend = f"{raw.backend} · " if raw is not None else ""
    return backend + ("; ".join(faults) if faults else "ok")


def health_html(rows: Sequence[HealthRow]) -> str:
    """The health panel as an HTML table; every row carries `data-service` and `data-health` attributes."""
    cells = []
    for r in rows:
        cells.append(
            f'<tr data-service="{html.escape(r.name)}" data-health="{r.state}">'
            f'<td style="padding:2px 6px"><span style="display:inline-block;width:0.8em;height:0.8em;'
            f'border-radius:50%;background:{r.colour}"></span></td>'
            f'<td style="padding:2px 6px;font-weight:600">{html.escape(r.name)}</td>'
            f'<td style="padding:2px 6px;color:{r.colour};font-weight:600">{r.state}</td>'
            f'<td style="padding:2px 6px;font-size:0.85em">{html.escape(r.summary)}</td></tr>'
        )
    return (
        '<table class="orbitemu-health" style="width:100%;border-collapse:collapse;font-size:0.8em">'
        + "".join(cells)
        + "</table>"
    )
