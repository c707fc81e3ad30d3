"""`orbitemu review RUN.mcap [--out DIR] [--csv] [--recover] [--against TWIN.mcap]`: the paper's figures and a
metrics table.

Figures (PNG, matplotlib Agg), every satellite of the recording:
- `forces.png` — contact force per satellite in R (paper Figs. 6 top and 8);
- `velocity.png` — desired (ODS) vs actual (robot TCP) velocity in R (Fig. 9);
- `position.png` — desired vs actual position in R (Fig. 10);
- `isochronous_error.png` — actual − desired at equal time stamps, per axis and norm (Fig. 11);
- `attitude.png` — rotation isochronous error and angular velocity desired vs actual (attitude, eqs. 4–7);
- `thrust.png` — a rendezvous chaser's thrust per body axis, its Δv used and its error to the hold / stand-off
  point, with the guidance phases shaded (only when the recording has `emu/sat/{sat}/thrust`).
`--against TWIN.mcap` adds the run-vs-twin overlays and difference table (services.recorder.against).
Spans where a robot held position are shaded. The metrics (services.recorder.metrics) are printed and saved as
`metrics.csv` (flat table, with the simulation's own numbers beside them when the recording carries the
`orbitemu.simulate_metrics` metadata) and `metrics.json` (everything). `--csv` writes every channel as a tidy
CSV under `DIR/channels/` for pandas or MATLAB.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from services.interfaces import messages as m
from services.recorder import metrics as mt
from services.recorder.reading import Recording, RecordingTruncatedWarning, load_recording
from services.recorder.recover import is_complete, recover
from services.recorder.writer import SIMULATE_METRICS_METADATA, recording_parts

#: Relative tolerance when comparing review metrics with the simulation's own.
SIMULATE_MATCH_RTOL = 1e-6
AXES = ("x", "y", "z")


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _shade_holds(ax: Any, holds: list[mt.HoldSpan], robot_id: str | None) -> None:
    for h in holds:
        if robot_id is not None and h.robot_id == robot_id:
            ax.axvspan(h.t_start_s, h.t_end_s, color="tab:red", alpha=0.12, lw=0)


def _robot_of(inputs: mt.MetricsInputs, sat: str) -> tuple[str | None, mt.RobotSeries | None]:
    for rid, r in inputs.robots.items():
        if r.sat_id == sat:
            return rid, r
    return None, None


def figures(inputs: mt.MetricsInputs, res: mt.RunMetrics, out: Path) -> list[Path]:
    """Write the four figures; returns their paths."""
    plt = _plt()
    sats = sorted(inputs.satellites)
    written: list[Path] = []
    n = max(1, len(sats))
    colors = ("tab:blue", "tab:orange", "tab:green")

    # Figs. 6 / 8: forces per satellite
    fig, axs = plt.subplots(n, 1, figsize=(9, 2.8 * n), squeeze=False, sharex=True)
    for ax, sat in zip(axs[:, 0], sats, strict=False):
        w = inputs.wrenches.get(sat)
        if w is not None:
            t, f, label = w.t_s, w.force_n, "contact wrench"
        else:
            s = inputs.satellites[sat]
            t = s.t_s
            f = s.applied_force_n if s.applied_force_n is not None else np.zeros((t.size, 3))
            label = "ODS applied"
        for i, a in enumerate(AXES):
            ax.plot(t, f[:, i], color=colors[i], lw=1, label=f"F{a}")
        for imp in res.impacts:
            if imp.sat_id == sat:
                ax.axvspan(imp.t_start_s, imp.t_end_s, color="k", alpha=0.08, lw=0)
        ax.set_ylabel("force [N]")
        ax.set_title(f"{sat}: {label} in R")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axs[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    written.append(out / "forces.png")
    fig.savefig(written[-1], dpi=100)
    plt.close(fig)

    # Figs. 9 and 10: desired vs actual velocity / position
    for name, attr_s, attr_r, unit in (("velocity", "velocity_mps", "velocity_mps", "m/s"),
                                       ("position", "position_m", "position_m", "m")):
        fig, axs = plt.subplots(3, n, figsize=(5.5 * n, 7), squeeze=False, sharex=True)
        for j, sat in enumerate(sats):
            s = inputs.satellites[sat]
            rid, r = _robot_of(inputs, sat)
            for i, a in enumerate(AXES):
                ax = axs[i, j]
                ax.plot(s.t_s, getattr(s, attr_s)[:, i], color="tab:blue", lw=1.2, label="desired (ODS)")
                if r is not None:
                    ax.plot(r.t_s, getattr(r, attr_r)[:, i], color="tab:orange", lw=0.8, ls="--",
                            label=f"actual ({rid})")
                _shade_holds(ax, res.holds, rid)
                ax.set_ylabel(f"{a} [{unit}]")
                ax.grid(alpha=0.3)
                if i == 0:
                    ax.set_title(f"{sat}: {name} in R")
                    ax.legend(loc="upper right", fontsize=8)
            axs[-1, j].set_xlabel("time [s]")
        fig.tight_layout()
        written.append(out / f"{name}.png")
        fig.savefig(written[-1], dpi=100)
        plt.close(fig)

    # Fig. 11: isochronous error
    fig, axs = plt.subplots(n, 1, figsize=(9, 2.8 * n), squeeze=False, sharex=True)
    for ax, sat in zip(axs[:, 0], sats, strict=False):
        rid, r = _robot_of(inputs, sat)
        ax.set_title(f"{sat}: isochronous position error (actual − desired) in R")
        ax.set_ylabel("error [mm]")
        ax.grid(alpha=0.3)
        if r is None:
            ax.text(0.5, 0.5, "no robot tracks this satellite", transform=ax.transAxes, ha="center")
            continue
        err = mt.isochronous_error(inputs.satellites[sat], r)
        for i, a in enumerate(AXES):
            ax.plot(err.t_s, 1e3 * err.position_error_m[:, i], color=colors[i], lw=0.8, label=f"e{a}")
        ax.plot(err.t_s, 1e3 * np.linalg.norm(err.position_error_m, axis=1), color="k", lw=1.2, label="|e|")
        _shade_holds(ax, res.holds, rid)
        ax.legend(loc="upper right", fontsize=8)
    axs[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    written.append(out / "isochronous_error.png")
    fig.savefig(written[-1], dpi=100)
    plt.close(fig)
    return written


def attitude_figure(rec: Recording, out: Path) -> tuple[Path, dict[str, float]]:
    """`attitude.png`: per satellite, the rotation isochronous error (actual TCP orientation against the ODS's,
    per axis and norm) and the angular velocity desired (ODS) vs actual (robot TCP) in R; returns the figure's
    path and the attitude metrics (`services.recorder.attitude_metrics`)."""
    from services.recorder import attitude_metrics as am

    items = [(c.key, msg, int(ln)) for c in rec.channels.values()
             if c.typ in (m.SatelliteState, m.RobotState) for msg, ln in zip(c.messages, c.log_ns, strict=True)]
    sats, robots = am.attitude_series(items, rec.t0_ns)
    plt = _plt()
    names = sorted(sats)
    n = max(1, len(names))
    colors = ("tab:blue", "tab:orange", "tab:green")
    fig, axs = plt.subplots(4, n, figsize=(5.5 * n, 9), squeeze=False, sharex=True)
    for j, sat in enumerate(names):
        rid = next((k for k, r in sorted(robots.items()) if r.sat_id == sat), None)
        axs[0, j].set_title(f"{sat}: rotation isochronous error and angular velocity in R")
        axs[0, j].set_ylabel("error [deg]")
        for ax in axs[:, j]:
            ax.grid(alpha=0.3)
        axs[-1, j].set_xlabel("time [s]")
        if rid is None:
            s = sats[sat]
            for i, a in enumerate(AXES):
                axs[i + 1, j].plot(s.t_s, s.angular_velocity_radps[:, i], color="tab:blue", lw=1.2,
                                   label="desired (ODS)")
                axs[i + 1, j].set_ylabel(f"ω{a} [rad/s]")
            axs[0, j].text(0.5, 0.5, "no robot tracks this satellite", transform=axs[0, j].transAxes, ha="center")
            continue
        err = am.rotation_error(sats[sat], robots[rid])
        for i, a in enumerate(AXES):
            axs[0, j].plot(err.t_s, np.degrees(err.rotation_error_rad[:, i]), color=colors[i], lw=0.8, label=f"e{a}")
            axs[i + 1, j].plot(err.t_s, err.desired_angular_velocity_radps[:, i], color="tab:blue", lw=1.2,
                               label="desired (ODS)")
            axs[i + 1, j].plot(err.t_s, err.actual_angular_velocity_radps[:, i], color="tab:orange", lw=0.8,
                               ls="--", label=f"actual ({rid})")
            axs[i + 1, j].set_ylabel(f"ω{a} [rad/s]")
        axs[0, j].plot(err.t_s, np.degrees(np.linalg.norm(err.rotation_error_rad, axis=1)), color="k", lw=1.2,
                       label="|e|")
        axs[0, j].legend(loc="upper right", fontsize=8)
        axs[1, j].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    path = out / "attitude.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path, am.attitude_metrics(sats, robots)


_PHASE_COLOURS = {"transfer": "tab:blue", "coast": "tab:gray", "hold": "tab:green", "approach": "tab:orange",
                  "standoff": "tab:purple"}


def thrust_figure(rec: Recording, out: Path) -> tuple[Path | None, dict[str, float], dict[str, Any]]:
    """`thrust.png` (per chaser: force per body axis with its limits' reach, Δv used, reference error) and the
    thrust metrics (`services.recorder.thrust_metrics`); (None, {}, {}) without thrust channels."""
    from services.recorder import thrust_metrics as tm

    msgs = [x for c in rec.of_type(m.Thrust).values() for x in c.messages]
    if not msgs:
        return None, {}, {}
    series = tm.thrust_series(sorted(msgs, key=lambda x: (x.sat_id, x.scenario_time_s)))
    metrics = {sat: s.metrics() for sat, s in sorted(series.items())}
    plt = _plt()
    n = len(series)
    fig, axs = plt.subplots(3, n, figsize=(6.5 * n, 8), squeeze=False, sharex=True)
    colors = ("tab:blue", "tab:orange", "tab:green")
    for j, (sat, s) in enumerate(sorted(series.items())):
        t = np.asarray(s.t_s)
        fb = np.asarray(s.force_body).reshape(-1, 3)
        t_step = np.r_[t, t[-1] + (t[1] - t[0] if t.size > 1 else 0.1)] if t.size else t
        for i, a in enumerate(AXES):  # a period's force is held over the period: steps
            axs[0, j].stairs(fb[:, i], t_step, color=colors[i], lw=1, label=f"F{a} (body)")
        axs[0, j].set_ylabel("thrust [N]")
        axs[0, j].set_title(f"{sat}: thrust per body axis (Δv used {metrics[sat]['dv_used_mps']:.4f} m/s)")
        axs[1, j].plot(t, s.dv_used, color="k", lw=1.2)
        axs[1, j].set_ylabel("Δv used [m/s]")
        err = metrics[sat]["hold_point_error_m"]
        axs[2, j].semilogy(t, np.maximum(np.asarray(s.reference_error), 1e-6) * 1e3, color="tab:red", lw=1)
        axs[2, j].set_ylabel("error to reference [mm]")
        axs[2, j].set_title(f"hold-point error at arrival {err * 1e3:.3f} mm" if math.isfinite(err) else "")
        axs[2, j].set_xlabel("scenario time [s]")
        start = 0
        for k in range(1, len(s.phase) + 1):  # shade the phases
            if k == len(s.phase) or s.phase[k] != s.phase[start]:
                end = t_step[k] if k < t_step.size else t_step[-1]
                for ax in axs[:, j]:
                    ax.axvspan(t[start], end, color=_PHASE_COLOURS.get(s.phase[start], "k"), alpha=0.08, lw=0)
                axs[0, j].text(t[start], 1.0, s.phase[start], transform=axs[0, j].get_xaxis_transform(),
                               fontsize=7, va="bottom")
                start = k
        for ax in axs[:, j]:
            ax.grid(alpha=0.3)
        axs[0, j].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    path = out / "thrust.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path, tm.flat(metrics), metrics


def simulate_comparison(rec: Recording, flat: dict[str, float]) -> dict[str, tuple[float, float, bool]]:
    """key → (review value, simulate value, equal within `SIMULATE_MATCH_RTOL`) for the keys both have."""
    sim = rec.metadata.get(SIMULATE_METRICS_METADATA, {})
    out: dict[str, tuple[float, float, bool]] = {}
    for k, v in sim.items():
        if k not in flat:
            continue
        try:
            sv = float(v)
        except ValueError:
            continue
        rv = flat[k]
        same = (math.isnan(sv) and math.isnan(rv)) or math.isclose(rv, sv, rel_tol=SIMULATE_MATCH_RTOL,
                                                                     abs_tol=1e-12)
        out[k] = (rv, sv, same)
    return out


def export_csv(rec: Recording, out: Path) -> list[Path]:
    """Every channel as a tidy CSV (`t_s` since the recording origin, then the flattened fields)."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for key, ch in sorted(rec.channels.items()):
        tab = ch.table()
        cols = ["t_s", *tab]
        t_s = rec.t_s(ch.publish_ns)
        p = out / (key.replace("/", "__") + ".csv")
        with open(p, "w", newline="") as f:
            wr = csv.writer(f)
            wr.writerow(cols)
            arrays = [t_s, *tab.values()]
            for i in range(len(ch)):
                wr.writerow(["" if a[i] is None else (f"{a[i]:.9f}" if a is t_s else a[i]) for a in arrays])
        paths.append(p)
    return paths


def review(path: str | Path, out: str | Path | None = None, export: bool = False,
           impact_threshold_n: float = mt.IMPACT_THRESHOLD_N, quiet: bool = False,
           against: str | Path | None = None) -> dict[str, Any]:
    """Read, compute, plot and save; returns the JSON-ready summary (also written to `metrics.json`).

    `against`: a twin recording (`services.recorder.against`): overlay figures and the difference table too."""
    src = Path(path)
    outdir = Path(out) if out else src.with_name(src.stem + "_review")
    outdir.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingTruncatedWarning)
        rec = load_recording(src)
    for rep in rec.truncated:
        print(f"warning: {rep.path} was cut short: read {rep.messages} messages from {rep.chunks} complete chunks "
              f"({rep.lost_bytes} bytes of tail lost); `orbitemu review --recover` repairs it", file=sys.stderr)
    inputs = rec.metrics_inputs()
    res = mt.compute_metrics(inputs, impact_threshold_n=impact_threshold_n)
    flat = res.flat()
    pngs = figures(inputs, res, outdir)
    att_png, att_flat = attitude_figure(rec, outdir)
    pngs.append(att_png)
    flat.update(att_flat)
    thrust_png, thrust_flat, thrust = thrust_figure(rec, outdir)
    if thrust_png is not None:
        pngs.append(thrust_png)
        flat.update(thrust_flat)
    comparison = simulate_comparison(rec, flat)
    with open(outdir / "metrics.csv", "w", newline="") as f:
        wr = csv.writer(f)
        wr.writerow(["metric", "value", "simulate", "match"])
        for k, v in flat.items():
            c = comparison.get(k)
            wr.writerow([k, repr(v), "" if c is None else repr(c[1]), "" if c is None else str(c[2]).lower()])
    summary = {
        "recording": [str(p) for p in rec.paths],
        "truncated": [str(r.path) for r in rec.truncated],
        "channels": {k: len(c) for k, c in rec.channels.items()},
        "expected_restitution": inputs.expected_restitution,
        "metrics": {**res.to_dict(), **({"thrust": thrust} if thrust else {})},
        "flat": mt._clean(flat),
        "simulate_comparison": {k: {"review": v[0], "simulate": v[1], "match": v[2]} for k, v in comparison.items()},
        "figures": [str(p) for p in pngs],
    }
    if export:
        summary["csv"] = [str(p) for p in export_csv(rec, outdir / "channels")]
    if against is not None:
        summary["against"] = _against(rec, inputs, res, flat, Path(against), outdir, impact_threshold_n, quiet)
    (outdir / "metrics.json").write_text(json.dumps(mt._clean(summary), indent=2))
    if not quiet:
        print_table(flat, comparison, res)
        print(f"\nfigures, metrics.csv and metrics.json in {outdir}")
    return summary


def _against(rec: Recording, inputs: mt.MetricsInputs, res: mt.RunMetrics, flat: dict[str, float], twin_path: Path,
             outdir: Path, impact_threshold_n: float, quiet: bool) -> dict[str, Any]:
    """`--against TWIN`: the run against its twin (services.recorder.against); table and figures in `outdir`."""
    from services.recorder import against as ag

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingTruncatedWarning)
        twin_rec = load_recording(twin_path)
    run = ag.run_view(rec, str(rec.paths[0]), inputs, res, flat)
    twin = ag.run_view(twin_rec, str(twin_path), impact_threshold_n=impact_threshold_n)
    rows = ag.difference_table(run, twin)
    ag.write_csv(rows, outdir / "against.csv")
    pngs = ag.figures(run, twin, outdir)
    if not quiet:
        ag.print_rows(rows, run.name, twin.name)
    return {"twin": str(twin_path), "figures": [str(p) for p in pngs],
            "rows": {r.quantity: {"run": r.run, "twin": r.twin, "difference": r.difference} for r in rows}}


def print_table(flat: dict[str, float], comparison: dict[str, tuple[float, float, bool]], res: mt.RunMetrics) -> None:
    """The metrics table on stdout."""
    width = max([len(k) for k in flat] + [6])
    print(f"{'metric':<{width}}  {'value':>14}  {'simulate':>14}")
    for k, v in flat.items():
        c = comparison.get(k)
        sim = "" if c is None else f"{c[1]:14.6g}{'' if c[2] else '  DIFFERS'}"
        print(f"{k:<{width}}  {v:14.6g}  {sim}")
    for col in res.collisions:
        e = "n/a" if col.restitution is None else f"{col.restitution:.3f}"
        exp = "" if col.expected_restitution is None else f" (scenario {col.expected_restitution:.3f})"
        print(f"collision {col.sat_a}–{col.sat_b} at {col.t_start_s:.3f}–{col.t_end_s:.3f} s: "
              f"peak {col.peak_force_n:.3f} N, "
              f"restitution {e}{exp}")
    for h in res.holds:
        print(f"hold {h.robot_id} {h.t_start_s:.3f}–{h.t_end_s:.3f} s: {h.reason}")


def main(argv: list[str] | None = None) -> int:
    """`orbitemu review RUN.mcap [--out DIR] [--csv] [--recover] [--impact-threshold-n F]`."""
    p = argparse.ArgumentParser(prog="orbitemu review", description="figures and metrics from a recording")
    p.add_argument("recording", help="RUN.mcap (split parts RUN.001.mcap... are read too)")
    p.add_argument("--out", default="", help="output folder (default RUN_review/ beside the recording)")
    p.add_argument("--csv", action="store_true", help="also export every channel as tidy CSV")
    p.add_argument("--recover", action="store_true",
                   help="repair parts cut short (kept as *.truncated), then review; with no other work: repair only")
    p.add_argument("--impact-threshold-n", type=float, default=mt.IMPACT_THRESHOLD_N,
                   help=f"contact force norm that starts an impact [N] (default {mt.IMPACT_THRESHOLD_N})")
    p.add_argument("--against", default="", metavar="TWIN.mcap",
                   help="compare with a twin recording (live vs simulate, or two runs): overlay figures and a "
                        "difference table aligned by scenario time (against.csv)")
    args = p.parse_args(argv)
    if args.against and not recording_parts(args.against):
        print(f"orbitemu review: {args.against}: no such recording", file=sys.stderr)
        return 2
    parts = recording_parts(args.recording)
    if not parts:
        print(f"orbitemu review: {args.recording}: no such recording", file=sys.stderr)
        return 2
    if args.recover:
        for part in parts:
            if not is_complete(part):
                rep = recover(part, in_place=True, overwrite=True)
                print(f"recovered {part}: {rep.messages} messages, {rep.lost_bytes} bytes of tail lost "
                      f"(original kept as {part.name}.truncated)")
    try:
        review(args.recording, args.out or None, export=args.csv, impact_threshold_n=args.impact_threshold_n,
               against=args.against or None)
    except (OSError, ValueError) as err:
        print(f"orbitemu review: {err}", file=sys.stderr)
        return 1
    return 0
