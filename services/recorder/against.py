"""`orbitemu review RUN.mcap --against TWIN.mcap`: a run against its twin (live vs `simulate`, or two live runs).

Both recordings are put on one time axis, the **scenario time** (`SatelliteState.scenario_time_s`): a live run
starts at a wall-clock stamp and may pause, its twin starts at 0 and never pauses, but the same scenario second
is the same point of the scenario. A robot sample gets the scenario time of its satellite at its stamp (linear
between satellite states; samples outside running spans are not compared).

The difference table (printed, `against.csv`, `metrics.json` → `against`), per satellite present in both:
- trajectories: desired (ODS) position, velocity, orientation and angular velocity of the run minus the twin's
  at the same scenario time (twin interpolated; orientation on the geodesic): RMS and max of the norms;
- actual TCP (the mockup) position and orientation of the run's robot minus the twin's robot: RMS and max;
- every metric both reviews report (tracking error, attitude error, impulse, peak force, restitution...): run,
  twin and run − twin.
Figures overlay the run (solid) and the twin (dashed) in the paper's form: `against_forces.png`,
`against_position.png`, `against_velocity.png`, `against_isochronous_error.png`, `against_attitude.png`.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.interfaces import messages as m
from services.recorder import attitude_metrics as am
from services.recorder import metrics as mt
from services.recorder.reading import Recording

AXES = ("x", "y", "z")


@dataclass
class RunView:
    """One recording reduced to what the comparison needs (times in seconds since the recording's origin)."""

    name: str
    inputs: mt.MetricsInputs
    metrics: mt.RunMetrics
    flat: dict[str, float]
    sat_att: dict[str, am.AttitudeSeries]
    robot_att: dict[str, am.AttitudeSeries]
    #: per satellite: (stamp times [s], scenario times [s], running) of its states, sorted by stamp
    clock: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)

    def scenario_time(self, sat: str, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(scenario time, usable) of stamps `t_s` on satellite `sat`'s clock; usable = inside a running span."""
        ts, tau, run = self.clock[sat]
        t = np.asarray(t_s, dtype=float)
        if ts.size < 2:
            return np.full(t.size, math.nan), np.zeros(t.size, dtype=bool)
        lo = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, ts.size - 1)
        hi = np.minimum(lo + 1, ts.size - 1)
        ok = (t >= ts[0]) & (t <= ts[-1]) & run[lo] & (run[hi] | (t == ts[lo]))
        return np.interp(t, ts, tau), ok

    def robot_of(self, sat: str) -> str | None:
        """The robot that tracks `sat` (None: none)."""
        for rid, r in sorted(self.inputs.robots.items()):
            if r.sat_id == sat:
                return rid
        return None


def run_view(rec: Recording, name: str, inputs: mt.MetricsInputs | None = None, res: mt.RunMetrics | None = None,
             flat: dict[str, float] | None = None, impact_threshold_n: float = mt.IMPACT_THRESHOLD_N) -> RunView:
    """Reduce a loaded recording (metrics computed unless given)."""
    inputs = inputs if inputs is not None else rec.metrics_inputs()
    res = res if res is not None else mt.compute_metrics(inputs, impact_threshold_n=impact_threshold_n)
    items = [(c.key, msg, int(ln)) for c in rec.channels.values() if c.typ in (m.SatelliteState, m.RobotState)
             for msg, ln in zip(c.messages, c.log_ns, strict=True)]
    sat_att, robot_att = am.attitude_series(items, rec.t0_ns)
    if flat is None:
        flat = {**res.flat(), **am.attitude_metrics(sat_att, robot_att)}
    clock: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for ch in rec.of_type(m.SatelliteState).values():
        rows: dict[str, list[tuple[float, float, bool]]] = {}
        for x in ch.messages:
            rows.setdefault(x.sat_id, []).append(((x.timestamp.to_ns() - rec.t0_ns) * 1e-9, x.scenario_time_s,
                                                  x.run_state == "running"))
        for sid, r in rows.items():
            a = np.array([v[0] for v in r]), np.array([v[1] for v in r]), np.array([v[2] for v in r], dtype=bool)
            clock[sid] = mt._sorted_unique(*a)  # type: ignore[assignment]
    return RunView(name, inputs, res, flat, sat_att, robot_att, clock)


# ---------------------------------------------------------------------------------------------------------------
# The difference table
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Row:
    """One line of the difference table: quantity, run value, twin value, run − twin (NaN where not defined)."""

    quantity: str
    run: float
    twin: float
    difference: float


def _stats(name: str, diff_norm: np.ndarray, rows: list[Row]) -> None:
    st = mt.ErrorStats.of(diff_norm)
    rows.append(Row(f"{name}_rms", math.nan, math.nan, st.rms))
    rows.append(Row(f"{name}_max", math.nan, math.nan, st.max))


def _sat_on_scenario_time(v: RunView, sat: str) -> tuple[np.ndarray, mt.SatSeries, am.AttitudeSeries, np.ndarray]:
    """A satellite's samples as (scenario time, series, attitude, running) sorted by scenario time (running
    samples only: a paused state repeats one scenario time)."""
    s, a = v.inputs.satellites[sat], v.sat_att[sat]
    tau, ok = v.scenario_time(sat, s.t_s)
    keep = ok & (np.asarray(s.running, bool) if s.running is not None else True)
    order = np.argsort(tau[keep], kind="stable")
    return tau[keep][order], s, a, np.flatnonzero(keep)[order]


def difference_table(run: RunView, twin: RunView) -> list[Row]:
    """Every row of the comparison (see module docstring)."""
    rows: list[Row] = []
    for sat in sorted(set(run.inputs.satellites) & set(twin.inputs.satellites)):
        if sat not in run.clock or sat not in twin.clock:
            continue
        tau_r, s_r, a_r, idx_r = _sat_on_scenario_time(run, sat)
        tau_t, s_t, a_t, idx_t = _sat_on_scenario_time(twin, sat)
        tau_t, u = np.unique(tau_t, return_index=True)
        idx_t = idx_t[u]
        common = (tau_r >= (tau_t[0] if tau_t.size else math.inf)) & (tau_r <= (tau_t[-1] if tau_t.size else -1))
        if tau_t.size >= 2 and common.any():
            q = tau_r[common]
            ir = idx_r[common]
            dp = s_r.position_m[ir] - mt.interp_vec(q, tau_t, s_t.position_m[idx_t])
            dv = s_r.velocity_mps[ir] - mt.interp_vec(q, tau_t, s_t.velocity_mps[idx_t])
            dq = am.rotation_angle_between(a_r.quat_xyzw[ir], am.slerp(q, tau_t, a_t.quat_xyzw[idx_t]))
            dw = a_r.angular_velocity_radps[ir] - mt.interp_vec(q, tau_t, a_t.angular_velocity_radps[idx_t])
            _stats(f"{sat}.desired_position_diff_m", np.linalg.norm(dp, axis=1), rows)
            _stats(f"{sat}.desired_velocity_diff_mps", np.linalg.norm(dv, axis=1), rows)
            _stats(f"{sat}.desired_rotation_diff_rad", dq, rows)
            _stats(f"{sat}.desired_angvel_diff_radps", np.linalg.norm(dw, axis=1), rows)
        rid_r, rid_t = run.robot_of(sat), twin.robot_of(sat)
        if rid_r is None or rid_t is None:
            continue
        rr, rt = run.inputs.robots[rid_r], twin.inputs.robots[rid_t]
        ar, at = run.robot_att[rid_r], twin.robot_att[rid_t]
        tr, ok_r = run.scenario_time(sat, rr.t_s)
        tt, ok_t = twin.scenario_time(sat, rt.t_s)
        tt_s, pt, qt = mt._sorted_unique(tt[ok_t], rt.position_m[ok_t], at.quat_xyzw[ok_t])
        sel = ok_r & (tr >= (tt_s[0] if tt_s.size else math.inf)) & (tr <= (tt_s[-1] if tt_s.size else -1))
        if tt_s.size >= 2 and sel.any():
            dp = rr.position_m[sel] - mt.interp_vec(tr[sel], tt_s, pt)
            dq = am.rotation_angle_between(ar.quat_xyzw[sel], am.slerp(tr[sel], tt_s, qt))
            _stats(f"{sat}.actual_tcp_position_diff_m", np.linalg.norm(dp, axis=1), rows)
            _stats(f"{sat}.actual_tcp_rotation_diff_rad", dq, rows)
    for k in [k for k in run.flat if k in twin.flat]:
        a, b = run.flat[k], twin.flat[k]
        rows.append(Row(k, a, b, a - b))
    return rows


def write_csv(rows: list[Row], path: Path) -> None:
    """`quantity, run, twin, difference` (repr floats; empty where not defined)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["quantity", "run", "twin", "difference"])
        for r in rows:
            w.writerow([r.quantity, *("" if math.isnan(x) else repr(x) for x in (r.run, r.twin, r.difference))])


def print_rows(rows: list[Row], run_name: str, twin_name: str) -> None:
    """The table on stdout."""
    width = max([len(r.quantity) for r in rows] + [8])
    print(f"\n{run_name} against {twin_name} (aligned by scenario time)")
    print(f"{'quantity':<{width}}  {'run':>14}  {'twin':>14}  {'run - twin':>14}")

    def fmt(x: float) -> str:
        return f"{'':>14}" if math.isnan(x) else f"{x:14.6g}"

    for r in rows:
        print(f"{r.quantity:<{width}}  {fmt(r.run)}  {fmt(r.twin)}  {fmt(r.difference)}")


# ---------------------------------------------------------------------------------------------------------------
# Overlay figures
# ---------------------------------------------------------------------------------------------------------------


def figures(run: RunView, twin: RunView, out: Path) -> list[Path]:
    """The paper's figures with the run (solid) and its twin (dashed) on scenario time."""
    from services.recorder.review import _plt

    plt = _plt()
    sats = sorted(set(run.inputs.satellites) & set(twin.inputs.satellites) & set(run.clock) & set(twin.clock))
    n = max(1, len(sats))
    colors = ("tab:blue", "tab:orange", "tab:green")
    written: list[Path] = []
    views = ((run, "-", 1.0, "run"), (twin, "--", 0.9, "twin"))

    def save(fig: Any, name: str) -> None:
        fig.tight_layout()
        written.append(out / name)
        fig.savefig(written[-1], dpi=100)
        plt.close(fig)

    fig, axs = plt.subplots(n, 1, figsize=(9, 2.8 * n), squeeze=False, sharex=True)
    for ax, sat in zip(axs[:, 0], sats, strict=False):
        for v, ls, lw, label in views:
            w = v.inputs.wrenches.get(sat)
            s = v.inputs.satellites[sat]
            t, f = (w.t_s, w.force_n) if w is not None else (s.t_s, s.applied_force_n)
            if f is None:
                continue
            tau, ok = v.scenario_time(sat, t)
            for i, a in enumerate(AXES):
                ax.plot(tau[ok], f[ok, i], color=colors[i], ls=ls, lw=lw, label=f"F{a} {label}")
        ax.set_title(f"{sat}: contact force in R, run vs twin")
        ax.set_ylabel("force [N]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=2)
    axs[-1, 0].set_xlabel("scenario time [s]")
    save(fig, "against_forces.png")

    for name, attr, unit, scale in (("position", "position_m", "m", 1.0), ("velocity", "velocity_mps", "m/s", 1.0)):
        fig, axs = plt.subplots(3, n, figsize=(5.5 * n, 7), squeeze=False, sharex=True)
        for j, sat in enumerate(sats):
            for v, ls, lw, label in views:
                s = v.inputs.satellites[sat]
                tau, ok = v.scenario_time(sat, s.t_s)
                rid = v.robot_of(sat)
                r = v.inputs.robots.get(rid) if rid else None
                for i, a in enumerate(AXES):
                    ax = axs[i, j]
                    ax.plot(tau[ok], scale * getattr(s, attr)[ok, i], color="tab:blue", ls=ls, lw=lw,
                            label=f"desired ({label})")
                    if r is not None:
                        tr, okr = v.scenario_time(sat, r.t_s)
                        ax.plot(tr[okr], scale * getattr(r, attr)[okr, i], color="tab:orange", ls=ls, lw=0.8 * lw,
                                label=f"actual ({label})")
                    ax.set_ylabel(f"{a} [{unit}]")
                    ax.grid(alpha=0.3)
            axs[0, j].set_title(f"{sat}: {name} in R, run vs twin")
            axs[0, j].legend(loc="upper right", fontsize=7)
            axs[-1, j].set_xlabel("scenario time [s]")
        save(fig, f"against_{name}.png")

    fig, axs = plt.subplots(n, 1, figsize=(9, 2.8 * n), squeeze=False, sharex=True)
    for ax, sat in zip(axs[:, 0], sats, strict=False):
        for v, ls, lw, label in views:
            rid = v.robot_of(sat)
            if rid is None:
                continue
            err = mt.isochronous_error(v.inputs.satellites[sat], v.inputs.robots[rid])
            tau, ok = v.scenario_time(sat, err.t_s)
            ax.plot(tau[ok], 1e3 * np.linalg.norm(err.position_error_m[ok], axis=1), color="k", ls=ls, lw=lw,
                    label=f"|e| {label}")
        ax.set_title(f"{sat}: isochronous position error, run vs twin")
        ax.set_ylabel("error [mm]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axs[-1, 0].set_xlabel("scenario time [s]")
    save(fig, "against_isochronous_error.png")

    fig, axs = plt.subplots(4, n, figsize=(5.5 * n, 9), squeeze=False, sharex=True)
    for j, sat in enumerate(sats):
        for v, ls, lw, label in views:
            rid = v.robot_of(sat)
            if rid is None:
                continue
            rot = am.rotation_error(v.sat_att[sat], v.robot_att[rid])
            tau, ok = v.scenario_time(sat, rot.t_s)
            axs[0, j].plot(tau[ok], np.degrees(np.linalg.norm(rot.rotation_error_rad[ok], axis=1)), color="k",
                           ls=ls, lw=lw, label=f"rotation error {label}")
            for i, a in enumerate(AXES):
                axs[i + 1, j].plot(tau[ok], rot.desired_angular_velocity_radps[ok, i], color="tab:blue", ls=ls,
                                   lw=lw, label=f"desired ({label})")
                axs[i + 1, j].plot(tau[ok], rot.actual_angular_velocity_radps[ok, i], color="tab:orange", ls=ls,
                                   lw=0.8 * lw, label=f"actual ({label})")
                axs[i + 1, j].set_ylabel(f"ω{a} [rad/s]")
        axs[0, j].set_title(f"{sat}: rotation isochronous error and angular velocity, run vs twin")
        axs[0, j].set_ylabel("error [deg]")
        axs[0, j].legend(loc="upper right", fontsize=7)
        axs[1, j].legend(loc="upper right", fontsize=7)
        for ax in axs[:, j]:
            ax.grid(alpha=0.3)
        axs[-1, j].set_xlabel("scenario time [s]")
    save(fig, "against_attitude.png")
    return written
