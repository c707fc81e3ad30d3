"""Run metrics — pure: arrays in, numbers out (no I/O). `orbitemu review` and `orbitemu simulate` both use it,
so a live run and its simulation report the same definitions.

Definitions (docs/recording.md):
- **Isochronous tracking error** of a satellite: for each robot sample, the robot's actual TCP position in R
  (`RobotState.tcp_R.position`) at its `timestamp`, minus the satellite's desired position
  (`SatelliteState.pose.position`) linearly interpolated at that same time — aligned by time stamp, not by
  message order; robot samples outside the satellite's time span, or while the scenario is not running
  (`run_state`), are not used. RMS, max and p95 of the error
  norm [m]; likewise velocity (`tcp_twist_R.linear` vs `twist.linear`) [m/s].
- **Impact**: a span where the contact force norm exceeds `threshold_n`, extended on both sides to where it
  falls below `release_fraction × threshold_n`; peak force [N] and impulse ∫F dt [N·s].
- **Collision**: impacts of two satellites that overlap in time. **Measured coefficient of restitution**
  e = −(v_rel,after · n)/(v_rel,before · n), v_rel = v_a − v_b, n = the unit impulse direction on a, velocities
  interpolated `margin_s` before the impact's start and after its end.
- **Holds**: spans where a robot's `mode` is not "tracking", split where `hold_reason` changes.
- **Loop overruns**: per service (ServiceStatus) the last cycle and overrun counters and the worst lateness.
- **Latency**: per robot `RobotState.latency_s` (mean, p95, max); per channel, log time − publish time
  (receive time − the message's own stamp: transport + processing to the recorder).
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import msgspec
import numpy as np

from services.interfaces import messages as m

#: Default impact detection threshold on the contact force norm [N] (sensor noise is ~0.01 N).
IMPACT_THRESHOLD_N = 0.2
#: An impact span extends to where the force falls below this fraction of the threshold.
RELEASE_FRACTION = 0.25
#: Impacts closer than this are merged into one [s].
MERGE_GAP_S = 0.05
#: Velocities for the restitution are taken this long before/after the impact span [s].
RESTITUTION_MARGIN_S = 0.05
#: Below this approach speed along the normal the restitution is undefined (None) [m/s].
MIN_APPROACH_SPEED_MPS = 1e-3
#: Name of the tracking mode in `RobotState.mode` (anything else is a hold).
TRACKING_MODE = "tracking"


# ---------------------------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SatSeries:
    """One satellite's desired trajectory from the ODS: time stamps [s], position [m] and velocity [m/s] in R;
    `running` marks samples where the scenario was running (None: all)."""

    t_s: np.ndarray
    position_m: np.ndarray
    velocity_mps: np.ndarray
    applied_force_n: np.ndarray | None = None
    running: np.ndarray | None = None


@dataclass(frozen=True)
class RobotSeries:
    """One robot's measured TCP in R and its status, per `RobotState` sample."""

    sat_id: str
    t_s: np.ndarray
    position_m: np.ndarray
    velocity_mps: np.ndarray
    mode: np.ndarray
    hold_reason: np.ndarray
    latency_s: np.ndarray
    overruns: np.ndarray
    cycle: np.ndarray


@dataclass(frozen=True)
class WrenchSeries:
    """A satellite's contact wrench samples: time stamps [s], force in R [N], faulty flags."""

    t_s: np.ndarray
    force_n: np.ndarray
    faulty: np.ndarray


@dataclass(frozen=True)
class StatusSeries:
    """A service's ServiceStatus samples."""

    t_s: np.ndarray
    cycles: np.ndarray
    overruns: np.ndarray
    max_lateness_s: np.ndarray
    deadline_misses: np.ndarray | None = None  # None: a recording made before they were published


@dataclass
class MetricsInputs:
    """Everything the metrics need, as arrays (built by `services.recorder.reading` from a recording or from
    in-memory messages). Time stamps are seconds on one common origin."""

    satellites: dict[str, SatSeries] = field(default_factory=dict)
    robots: dict[str, RobotSeries] = field(default_factory=dict)
    wrenches: dict[str, WrenchSeries] = field(default_factory=dict)
    statuses: dict[str, StatusSeries] = field(default_factory=dict)
    stamp_delays_s: dict[str, np.ndarray] = field(default_factory=dict)
    expected_restitution: float | None = None


# ---------------------------------------------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ErrorStats:
    """Statistics of a non-negative error sample (norms): RMS, max, p95, mean, count."""

    rms: float
    max: float
    p95: float
    mean: float
    n: int

    @classmethod
    def of(cls, e: np.ndarray) -> ErrorStats:
        """From an array of error norms (NaN if empty)."""
        e = np.asarray(e, dtype=float)
        e = e[np.isfinite(e)]
        if e.size == 0:
            return cls(math.nan, math.nan, math.nan, math.nan, 0)
        return cls(float(np.sqrt(np.mean(e * e))), float(e.max()), float(np.percentile(e, 95)), float(e.mean()),
                   int(e.size))


@dataclass(frozen=True)
class IsochronousError:
    """Per robot sample: time [s], position error [m] and velocity error [m/s] (actual − desired, R axes), the
    desired values interpolated at the robot time, and whether the robot was tracking."""

    t_s: np.ndarray
    position_error_m: np.ndarray
    velocity_error_mps: np.ndarray
    desired_position_m: np.ndarray
    desired_velocity_mps: np.ndarray
    tracking: np.ndarray


@dataclass(frozen=True)
class TrackingMetrics:
    """Isochronous tracking error of one satellite's robot: all samples, and tracking-only samples."""

    sat_id: str
    robot_id: str
    position_m: ErrorStats
    velocity_mps: ErrorStats
    position_tracking_m: ErrorStats
    velocity_tracking_mps: ErrorStats


@dataclass(frozen=True)
class Impact:
    """A contact-force event on one satellite."""

    sat_id: str
    t_start_s: float
    t_end_s: float
    t_peak_s: float
    peak_force_n: float
    impulse_ns: tuple[float, float, float]
    impulse_norm_ns: float


@dataclass(frozen=True)
class Collision:
    """Two satellites' overlapping impacts, with the measured coefficient of restitution."""

    sat_a: str
    sat_b: str
    t_start_s: float
    t_end_s: float
    peak_force_n: float
    normal: tuple[float, float, float]
    approach_speed_mps: float
    separation_speed_mps: float
    restitution: float | None
    expected_restitution: float | None


@dataclass(frozen=True)
class HoldSpan:
    """A span where a robot held position instead of tracking."""

    robot_id: str
    t_start_s: float
    t_end_s: float
    reason: str


@dataclass(frozen=True)
class LoopMetrics:
    """A service's fixed-rate loop: last cycle, overrun (late start) and deadline-miss counts, worst lateness [s]."""

    key: str
    cycles: int
    overruns: int
    overrun_fraction: float
    max_lateness_s: float
    deadline_misses: int = 0
    deadline_miss_fraction: float = 0.0


@dataclass(frozen=True)
class LatencyStats:
    """Latency sample statistics [s]."""

    mean_s: float
    p95_s: float
    max_s: float
    n: int

    @classmethod
    def of(cls, x: np.ndarray) -> LatencyStats:
        """From an array of latencies [s] (NaN if empty)."""
        x = np.asarray(x, dtype=float)
        x = x[np.isfinite(x)]
        if x.size == 0:
            return cls(math.nan, math.nan, math.nan, 0)
        return cls(float(x.mean()), float(np.percentile(x, 95)), float(x.max()), int(x.size))


@dataclass
class RunMetrics:
    """All metrics of a run."""

    tracking: dict[str, TrackingMetrics] = field(default_factory=dict)
    impacts: list[Impact] = field(default_factory=list)
    collisions: list[Collision] = field(default_factory=list)
    holds: list[HoldSpan] = field(default_factory=list)
    loops: list[LoopMetrics] = field(default_factory=list)
    robot_latency: dict[str, LatencyStats] = field(default_factory=dict)
    stamp_delay: dict[str, LatencyStats] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """Nested plain data (JSON-ready; NaN becomes None)."""
        return _clean(asdict(self))

    def flat(self) -> dict[str, float]:
        """The headline numbers under flat keys, e.g. `sat1.pos_rms_m`, `collision0.restitution`.

        These are the keys of the `orbitemu.simulate_metrics` metadata record and of the review's CSV table.
        """
        out: dict[str, float] = {}
        for sat, tm in self.tracking.items():
            for short, st, unit in (("pos", tm.position_m, "m"), ("vel", tm.velocity_mps, "mps"),
                                    ("pos_tracking", tm.position_tracking_m, "m"),
                                    ("vel_tracking", tm.velocity_tracking_mps, "mps")):
                out[f"{sat}.{short}_rms_{unit}"] = st.rms
                out[f"{sat}.{short}_max_{unit}"] = st.max
                out[f"{sat}.{short}_p95_{unit}"] = st.p95
            out[f"{sat}.n_samples"] = float(tm.position_m.n)
        for sat in sorted({i.sat_id for i in self.impacts}):
            mine = [i for i in self.impacts if i.sat_id == sat]
            out[f"{sat}.impacts"] = float(len(mine))
            out[f"{sat}.peak_force_n"] = max(i.peak_force_n for i in mine)
            out[f"{sat}.impulse_ns"] = sum(i.impulse_norm_ns for i in mine)
        for k, c in enumerate(self.collisions):
            out[f"collision{k}.t_start_s"] = c.t_start_s
            out[f"collision{k}.peak_force_n"] = c.peak_force_n
            out[f"collision{k}.restitution"] = math.nan if c.restitution is None else c.restitution
        for robot in sorted({h.robot_id for h in self.holds}):
            robot_holds = [h for h in self.holds if h.robot_id == robot]
            out[f"{robot}.holds"] = float(len(robot_holds))
            out[f"{robot}.hold_time_s"] = sum(h.t_end_s - h.t_start_s for h in robot_holds)
        for lm in self.loops:
            out[f"{lm.key}.overruns"] = float(lm.overruns)
        for robot, lat in self.robot_latency.items():
            out[f"{robot}.latency_mean_s"] = lat.mean_s
            out[f"{robot}.latency_p95_s"] = lat.p95_s
        return out


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


# ---------------------------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------------------------


def _sorted_unique(t: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    """Sort samples by time and keep the last of equal time stamps (np.interp needs increasing x)."""
    t = np.asarray(t, dtype=float)
    order = np.argsort(t, kind="stable")
    t = t[order]
    keep = np.ones(t.size, dtype=bool)
    if t.size > 1:
        keep[:-1] = t[1:] != t[:-1]
    return (t[keep], *(np.asarray(a)[order][keep] for a in arrays))


def interp_vec(t_query: np.ndarray, t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Linear interpolation of (N,3) samples `v` at times `t` onto `t_query` (t sorted increasing)."""
    return np.column_stack([np.interp(t_query, t, v[:, i]) for i in range(v.shape[1])])


def isochronous_error(sat: SatSeries, robot: RobotSeries) -> IsochronousError:
    """Actual − desired at each robot time stamp, desired interpolated by time. Robot samples outside the
    satellite's time span, or between satellite samples not both `running`, are dropped (before the start
    and while paused the ODS state is not a trajectory to follow)."""
    run_in = np.ones(np.asarray(sat.t_s).size, dtype=bool) if sat.running is None else np.asarray(sat.running, bool)
    ts, ps, vs, run = _sorted_unique(sat.t_s, sat.position_m, sat.velocity_mps, run_in)
    tr = np.asarray(robot.t_s, dtype=float)
    if ts.size < 2 or tr.size == 0:
        empty = np.zeros((0, 3))
        return IsochronousError(np.zeros(0), empty, empty, empty, empty, np.zeros(0, dtype=bool))
    lo = np.clip(np.searchsorted(ts, tr, side="right") - 1, 0, ts.size - 1)
    hi = np.minimum(lo + 1, ts.size - 1)
    inside = (tr >= ts[0]) & (tr <= ts[-1]) & run[lo] & (run[hi] | (tr == ts[lo]))
    t = tr[inside]
    p_des = interp_vec(t, ts, ps)
    v_des = interp_vec(t, ts, vs)
    return IsochronousError(
        t_s=t,
        position_error_m=np.asarray(robot.position_m, dtype=float)[inside] - p_des,
        velocity_error_mps=np.asarray(robot.velocity_mps, dtype=float)[inside] - v_des,
        desired_position_m=p_des,
        desired_velocity_mps=v_des,
        tracking=np.asarray(robot.mode)[inside] == TRACKING_MODE,
    )


def tracking_metrics(sat_id: str, robot_id: str, sat: SatSeries, robot: RobotSeries) -> TrackingMetrics:
    """RMS / max / p95 of the isochronous position and velocity error norms."""
    err = isochronous_error(sat, robot)
    pe = np.linalg.norm(err.position_error_m, axis=1)
    ve = np.linalg.norm(err.velocity_error_mps, axis=1)
    tr = err.tracking
    return TrackingMetrics(sat_id, robot_id, ErrorStats.of(pe), ErrorStats.of(ve), ErrorStats.of(pe[tr]),
                           ErrorStats.of(ve[tr]))


def detect_impacts(
    sat_id: str,
    w: WrenchSeries,
    threshold_n: float = IMPACT_THRESHOLD_N,
    release_fraction: float = RELEASE_FRACTION,
    merge_gap_s: float = MERGE_GAP_S,
) -> list[Impact]:
    """Impacts on one satellite from its contact force samples (faulty samples ignored)."""
    ok = ~np.asarray(w.faulty, dtype=bool)
    t, f = _sorted_unique(np.asarray(w.t_s)[ok], np.asarray(w.force_n, dtype=float)[ok])
    if t.size < 2:
        return []
    mag = np.linalg.norm(f, axis=1)
    above = mag > threshold_n
    if not above.any():
        return []
    # spans of consecutive samples above the threshold
    edges = np.flatnonzero(np.diff(np.concatenate(([0], above.astype(np.int8), [0]))))
    spans = [[int(a), int(b) - 1] for a, b in zip(edges[::2], edges[1::2], strict=True)]
    release = release_fraction * threshold_n
    for s in spans:  # extend to where the force is released
        while s[0] > 0 and mag[s[0] - 1] > release:
            s[0] -= 1
        while s[1] < t.size - 1 and mag[s[1] + 1] > release:
            s[1] += 1
    merged: list[list[int]] = []
    for s in spans:
        if merged and t[s[0]] - t[merged[-1][1]] <= merge_gap_s:
            merged[-1][1] = max(merged[-1][1], s[1])
        else:
            merged.append(s)
    out = []
    for a, b in merged:
        sl = slice(a, b + 1)
        J = np.trapezoid(f[sl], t[sl], axis=0) if b > a else f[a] * 0.0
        k = a + int(np.argmax(mag[sl]))
        out.append(Impact(sat_id, float(t[a]), float(t[b]), float(t[k]), float(mag[k]),
                          (float(J[0]), float(J[1]), float(J[2])), float(np.linalg.norm(J))))
    return out


def restitution(
    sat_a: SatSeries, sat_b: SatSeries | None, normal: np.ndarray, t_start_s: float, t_end_s: float,
    margin_s: float = RESTITUTION_MARGIN_S,
) -> tuple[float | None, float, float]:
    """(e, approach speed, separation speed) along `normal` (unit, pointing from b to a; impulse on a).

    With `sat_b` None the other body is fixed (v_b = 0). e is None when the approach speed is below
    `MIN_APPROACH_SPEED_MPS`, the velocities do not cover the instants `margin_s` around the impact, or the
    scenario was not running throughout (paused mid-contact).
    """
    n = np.asarray(normal, dtype=float)
    t_before, t_after = t_start_s - margin_s, t_end_s + margin_s

    def vel(s: SatSeries | None, tq: float) -> np.ndarray | None:
        if s is None:
            return np.zeros(3)
        t, v = _sorted_unique(s.t_s, s.velocity_mps)
        if t.size < 2 or tq < t[0] or tq > t[-1]:
            return None
        return interp_vec(np.array([tq]), t, v)[0]

    def ran(s: SatSeries | None) -> bool:  # velocities of a paused / stopped scenario are not a collision outcome
        if s is None or s.running is None:
            return True
        t = np.asarray(s.t_s, dtype=float)
        window = (t >= t_before) & (t <= t_after)
        return bool(np.all(np.asarray(s.running, dtype=bool)[window]))

    va0, vb0, va1, vb1 = vel(sat_a, t_before), vel(sat_b, t_before), vel(sat_a, t_after), vel(sat_b, t_after)
    if va0 is None or vb0 is None or va1 is None or vb1 is None:
        return None, math.nan, math.nan
    if not (ran(sat_a) and ran(sat_b)):
        return None, -float((va0 - vb0) @ n), float((va1 - vb1) @ n)
    approach = -float((va0 - vb0) @ n)
    separation = float((va1 - vb1) @ n)
    if approach < MIN_APPROACH_SPEED_MPS:
        return None, approach, separation
    return separation / approach, approach, separation


def pair_collisions(
    impacts: list[Impact], satellites: dict[str, SatSeries], expected: float | None = None,
    margin_s: float = RESTITUTION_MARGIN_S,
) -> list[Collision]:
    """Pair overlapping impacts of different satellites into collisions and measure each restitution."""
    out: list[Collision] = []
    used: set[int] = set()
    for i, a in enumerate(impacts):
        if i in used:
            continue
        for j in range(i + 1, len(impacts)):
            b = impacts[j]
            if j in used or b.sat_id == a.sat_id or b.t_start_s > a.t_end_s or a.t_start_s > b.t_end_s:
                continue
            used |= {i, j}
            # impulse on a and (minus) impulse on b both point from b to a: average them against noise
            Jn = np.subtract(a.impulse_ns, b.impulse_ns)
            nrm = float(np.linalg.norm(Jn))
            normal = Jn / nrm if nrm > 0 else np.array([1.0, 0.0, 0.0])
            t0, t1 = min(a.t_start_s, b.t_start_s), max(a.t_end_s, b.t_end_s)
            e, app, sep = (None, math.nan, math.nan)
            if a.sat_id in satellites and b.sat_id in satellites:
                e, app, sep = restitution(satellites[a.sat_id], satellites[b.sat_id], normal, t0, t1, margin_s)
            out.append(Collision(a.sat_id, b.sat_id, t0, t1, max(a.peak_force_n, b.peak_force_n),
                                 (float(normal[0]), float(normal[1]), float(normal[2])), app, sep, e, expected))
            break
    return out


def hold_spans(robot_id: str, r: RobotSeries) -> list[HoldSpan]:
    """Spans where `mode` is not tracking, split where the reason changes; a span ends at the next sample."""
    t, mode, reason = _sorted_unique(r.t_s, np.asarray(r.mode), np.asarray(r.hold_reason))
    out: list[HoldSpan] = []
    start: int | None = None
    for k in range(t.size + 1):
        holding = k < t.size and mode[k] != TRACKING_MODE
        if start is not None and (not holding or reason[k] != reason[start]):
            end = t[k] if k < t.size else t[-1]
            out.append(HoldSpan(robot_id, float(t[start]), float(end), str(reason[start]) or str(mode[start])))
            start = None
        if holding and start is None:
            start = k
    return out


def loop_metrics(key: str, s: StatusSeries) -> LoopMetrics:
    """Last counters and worst lateness of a service's loop."""
    if np.asarray(s.t_s).size == 0:
        return LoopMetrics(key, 0, 0, 0.0, 0.0)
    order = np.argsort(np.asarray(s.t_s, dtype=float), kind="stable")
    cycles = int(np.asarray(s.cycles)[order][-1])
    overruns = int(np.asarray(s.overruns)[order][-1])
    misses = int(np.asarray(s.deadline_misses)[order][-1]) if s.deadline_misses is not None else 0
    return LoopMetrics(key, cycles, overruns, overruns / cycles if cycles else 0.0,
                       float(np.max(np.asarray(s.max_lateness_s, dtype=float))), misses,
                       misses / cycles if cycles else 0.0)


# ---------------------------------------------------------------------------------------------------------------
# Typed messages → arrays (pure: no I/O; used for recordings and for the simulation's in-memory messages)
# ---------------------------------------------------------------------------------------------------------------


def _origin(groups: Iterable[tuple[Any, list[Any]]]) -> int:
    """Time origin [ns]: the earliest SatelliteState stamp, else the earliest stamp of any typed message."""
    best_sat: int | None = None
    best_any: int | None = None
    for typ, msgs in groups:
        stamps = [x.timestamp.to_ns() for x in msgs if isinstance(getattr(x, "timestamp", None), m.Time)]
        if not stamps:
            continue
        lo = min(stamps)
        if typ is m.SatelliteState:
            best_sat = lo if best_sat is None else min(best_sat, lo)
        if typ is not m.FrameTransform:
            best_any = lo if best_any is None else min(best_any, lo)
    return best_sat if best_sat is not None else (best_any or 0)


class MetricsCollector:
    """Builds `MetricsInputs` one message at a time, keeping only the numbers the metrics use, in flat arrays
    (≈ 100 bytes per message instead of the message): a long simulation need not keep its messages.

    Satellites, robots and wrenches are grouped by the ids in the messages; statuses by `service/id`.
    """

    _SAT, _ROBOT, _WRENCH = 10, 7, 4  # floats per sample: [p, v, applied force, running], [p, v, latency], [f, faulty]

    def __init__(self) -> None:
        self._stamps: dict[tuple[int, str], array[int]] = {}  # (kind, id) → stamps [ns]
        self._floats: dict[tuple[int, str], array[float]] = {}
        self._sat_ids: dict[str, str] = {}  # robot id → its satellite (the newest sample's)
        self._modes: dict[str, list[str]] = {}
        self._reasons: dict[str, list[str]] = {}
        self._counters: dict[tuple[int, str], array[int]] = {}  # robot: (overruns, cycle); status: (cycles, ...)
        self._delays: dict[str, array[int]] = {}
        self._first_sat: int | None = None
        self._first_robot: int | None = None
        self.count = 0

    def _series(self, kind: int, ident: str) -> tuple[array[int], array[float], array[int]]:
        key = (kind, ident)
        st = self._stamps.get(key)
        if st is None:
            st = self._stamps[key] = array("q")
            self._floats[key] = array("d")
            self._counters[key] = array("q")
        return st, self._floats[key], self._counters[key]

    def add(self, key: str, msg: msgspec.Struct, log_ns: int) -> None:
        """Take one (key, typed message, log time [ns]); other message types are ignored."""
        self.count += 1
        typ = type(msg)
        if typ is m.SatelliteState:
            x: Any = msg
            stamp, kind, ident = x.timestamp.to_ns(), 0, x.sat_id
            p, v, f = x.pose.position, x.twist.linear, x.applied_wrench.force
            st, fl, _ = self._series(kind, ident)
            fl.extend((p.x, p.y, p.z, v.x, v.y, v.z, f.x, f.y, f.z, 1.0 if x.run_state == "running" else 0.0))
            if self._first_sat is None or stamp < self._first_sat:
                self._first_sat = stamp
        elif typ is m.RobotState:
            x = msg
            stamp, kind, ident = x.timestamp.to_ns(), 1, x.robot_id
            p, v = x.tcp_R.position, x.tcp_twist_R.linear
            st, fl, cnt = self._series(kind, ident)
            fl.extend((p.x, p.y, p.z, v.x, v.y, v.z, x.latency_s))
            cnt.extend((x.overruns, x.cycle))
            self._modes.setdefault(ident, []).append(x.mode)
            self._reasons.setdefault(ident, []).append(x.hold_reason)
            self._sat_ids[ident] = x.sat_id
            if self._first_robot is None or stamp < self._first_robot:
                self._first_robot = stamp
        elif typ is m.ContactWrench:
            x = msg
            stamp, kind, ident = x.timestamp.to_ns(), 2, x.sat_id
            f = x.wrench.force
            st, fl, _ = self._series(kind, ident)
            fl.extend((f.x, f.y, f.z, 1.0 if x.faulty else 0.0))
        elif typ is m.ServiceStatus:
            x = msg
            st, fl, cnt = self._series(3, f"{x.service}/{x.id}")
            st.append(x.timestamp.to_ns())
            fl.append(x.max_lateness_s)
            cnt.extend((x.cycles, x.overruns, x.deadline_misses))
            return
        else:
            return
        st.append(stamp)
        d = self._delays.get(key)
        if d is None:
            d = self._delays[key] = array("q")
        d.append(log_ns - stamp)

    def inputs(self, t0_ns: int | None = None, expected_restitution: float | None = None) -> MetricsInputs:
        """The arrays so far. Time stamps become seconds since `t0_ns` (default: the earliest SatelliteState
        stamp, else the earliest RobotState stamp)."""
        if t0_ns is None:
            t0_ns = self._first_sat if self._first_sat is not None else (self._first_robot or 0)
        out = MetricsInputs(expected_restitution=expected_restitution)
        for (kind, ident), st in self._stamps.items():
            t = (np.array(st, dtype=np.int64) - t0_ns) * 1e-9
            fl = np.array(self._floats[(kind, ident)], dtype=float)
            cnt = np.array(self._counters[(kind, ident)], dtype=np.int64)
            if kind == 0:
                fl = fl.reshape(-1, self._SAT)
                out.satellites[ident] = SatSeries(t_s=t, position_m=fl[:, 0:3], velocity_mps=fl[:, 3:6],
                                                  applied_force_n=fl[:, 6:9], running=fl[:, 9] != 0.0)
            elif kind == 1:
                fl, cnt = fl.reshape(-1, self._ROBOT), cnt.reshape(-1, 2)
                out.robots[ident] = RobotSeries(
                    sat_id=self._sat_ids[ident], t_s=t, position_m=fl[:, 0:3], velocity_mps=fl[:, 3:6],
                    mode=np.array(self._modes[ident], dtype=object),
                    hold_reason=np.array(self._reasons[ident], dtype=object),
                    latency_s=fl[:, 6], overruns=cnt[:, 0], cycle=cnt[:, 1],
                )
            elif kind == 2:
                fl = fl.reshape(-1, self._WRENCH)
                out.wrenches[ident] = WrenchSeries(t_s=t, force_n=fl[:, 0:3], faulty=fl[:, 3] != 0.0)
            else:
                cnt = cnt.reshape(-1, 3)
                out.statuses[ident] = StatusSeries(t_s=t, cycles=cnt[:, 0], overruns=cnt[:, 1], max_lateness_s=fl,
                                                   deadline_misses=cnt[:, 2])
        out.stamp_delays_s = {k: np.array(v, dtype=float) * 1e-9 for k, v in self._delays.items()}
        return out


def inputs_from_messages(
    items: Iterable[tuple[str, msgspec.Struct, int]],
    t0_ns: int | None = None,
    expected_restitution: float | None = None,
) -> MetricsInputs:
    """`MetricsInputs` from (key, typed message, log time [ns]) triples — a recording's or a simulation's
    (`MetricsCollector` over them)."""
    c = MetricsCollector()
    for key, msg, log_ns in items:
        c.add(key, msg, log_ns)
    return c.inputs(t0_ns, expected_restitution)


# ---------------------------------------------------------------------------------------------------------------
# Everything
# ---------------------------------------------------------------------------------------------------------------


def compute_metrics(
    inputs: MetricsInputs | Iterable[tuple[str, msgspec.Struct, int]],
    impact_threshold_n: float = IMPACT_THRESHOLD_N,
    margin_s: float = RESTITUTION_MARGIN_S,
    *,
    key_prefix: str = "emu",
    expected_restitution: float | None = None,
) -> RunMetrics:
    """All run metrics (see the module docstring for the definitions).

    `inputs` is a `MetricsInputs`, or (key, typed message, log time [ns]) triples — e.g. the simulation's
    in-memory messages — converted with `inputs_from_messages` (`key_prefix` is accepted for symmetry; messages
    are grouped by the ids they carry). `expected_restitution` overrides the one in `inputs`.
    Impacts use the contact wrench of a satellite when recorded, else the force the ODS applied.
    """
    del key_prefix
    if not isinstance(inputs, MetricsInputs):
        inputs = inputs_from_messages(inputs)
    if expected_restitution is not None:
        inputs.expected_restitution = expected_restitution
    out = RunMetrics()
    for robot_id, r in sorted(inputs.robots.items()):
        if r.sat_id in inputs.satellites:
            out.tracking[r.sat_id] = tracking_metrics(r.sat_id, robot_id, inputs.satellites[r.sat_id], r)
        out.holds += hold_spans(robot_id, r)
        out.robot_latency[robot_id] = LatencyStats.of(r.latency_s)
        if np.asarray(r.overruns).size:
            order = np.argsort(np.asarray(r.t_s, dtype=float), kind="stable")
            n_over, n_cyc = int(np.asarray(r.overruns)[order][-1]), int(np.asarray(r.cycle)[order][-1])
            out.loops.append(LoopMetrics(f"{robot_id}.controller", n_cyc, n_over, n_over / n_cyc if n_cyc else 0.0,
                                         math.nan))
    for sat_id in sorted(set(inputs.wrenches) | set(inputs.satellites)):
        if sat_id in inputs.wrenches:
            w = inputs.wrenches[sat_id]
        else:
            s = inputs.satellites[sat_id]
            if s.applied_force_n is None:
                continue
            w = WrenchSeries(s.t_s, s.applied_force_n, np.zeros(np.asarray(s.t_s).size, dtype=bool))
        out.impacts += detect_impacts(sat_id, w, threshold_n=impact_threshold_n)
    out.impacts.sort(key=lambda i: (i.t_start_s, i.sat_id))
    out.collisions = pair_collisions(out.impacts, inputs.satellites, inputs.expected_restitution, margin_s)
    for key, status in sorted(inputs.statuses.items()):
        lm = loop_metrics(key, status)
        if lm.cycles:  # a status without a live loop behind it (a simulated run's services) has nothing to say
            out.loops.append(lm)
    for key, d in sorted(inputs.stamp_delays_s.items()):
        out.stamp_delay[key] = LatencyStats.of(d)
    return out
