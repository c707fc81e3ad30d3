"""`orbitemu sweep SCENARIO --set KEY=V1,V2,... [--set KEY=start:stop:n] [--with KEY=...] [--seeds N] --jobs J
--out DIR`: a grid of `simulate` runs in parallel processes, one table of every run's metrics, figures.

Each run is its own `orbitemu simulate` process on the point's scenario file (`DIR/points/NAME.toml`, validated
as strictly as a scenario file), so a point is exactly reproducible by hand and deterministic (same file, same
seed → the same messages, bit for bit). `--with` joins a key to the axis of the `--set` before it (e.g. the two
satellites' velocities of one approach speed). Outputs: `DIR/sweep.csv` (one row per run: the swept values,
the headline metrics, status), `DIR/points/NAME.{toml,json,mcap}` (scenario, full summary, recording) and
`DIR/METRIC.png` (the chosen metric over the swept keys).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.interfaces.tomlconfig import ConfigError
from services.sweep_grid import Axis, Point, base_document, build_axes, grid_points, point_scenario

#: Headline metrics of the table, in column order (docs/scenarios.md defines each).
METRICS = ("restitution", "expected_restitution", "approach_speed_mps", "separation_speed_mps", "impulse_ns",
           "peak_force_n", "tracking_pos_rms_m", "tracking_pos_max_m", "hold_time_s", "captured",
           "hold_point_error_m", "dv_used_mps")


@dataclass
class RunResult:
    """One run of the sweep: its point, status, wall time, headline metrics and simulate's summary."""

    point: Point
    ok: bool
    wall_s: float
    metrics: dict[str, Any] = field(default_factory=dict)
    error: str = ""
    summary: dict[str, Any] = field(default_factory=dict)


def headline(summary: dict[str, Any]) -> dict[str, Any]:
    """The table's metrics from one `simulate --json` summary.

    restitution etc.: the first collision's (metrics.Collision); impulse_ns and peak_force_n: the largest over
    the satellites' impacts; tracking_*: the worst satellite's isochronous position error; hold_time_s: the
    robots' total; captured: whether a docking capture happened (`captures` in the metrics); hold_point_error_m
    and dv_used_mps: a rendezvous chaser's arrival error at its hold point and Δv used (the largest over chasers;
    `thrust` in the metrics, docs/rendezvous.md)."""
    m = summary.get("metrics") or {}
    out: dict[str, Any] = dict.fromkeys(METRICS, math.nan)
    cols = m.get("collisions") or []
    if cols:
        c = cols[0]
        for k in ("restitution", "expected_restitution", "approach_speed_mps", "separation_speed_mps"):
            out[k] = _num(c.get(k))
    impacts = m.get("impacts") or []
    if impacts:
        per_sat: dict[str, float] = {}
        for i in impacts:
            per_sat[i["sat_id"]] = per_sat.get(i["sat_id"], 0.0) + float(i["impulse_norm_ns"])
        out["impulse_ns"] = max(per_sat.values())
        out["peak_force_n"] = max(float(i["peak_force_n"]) for i in impacts)
    tr = m.get("tracking") or {}
    if tr:
        out["tracking_pos_rms_m"] = max(_num(t["position_m"]["rms"]) for t in tr.values())
        out["tracking_pos_max_m"] = max(_num(t["position_m"]["max"]) for t in tr.values())
    out["hold_time_s"] = sum(float(h["t_end_s"]) - float(h["t_start_s"]) for h in m.get("holds") or [])
    out["captured"] = "yes" if m.get("captures") else "no"
    thrust = m.get("thrust") or {}
    if thrust:
        out["hold_point_error_m"] = max(_num(t.get("hold_point_error_m")) for t in thrust.values())
        out["dv_used_mps"] = max(_num(t.get("dv_used_mps")) for t in thrust.values())
    return out


def _num(x: Any) -> float:
    return math.nan if x is None else float(x)


# ---------------------------------------------------------------------------------------------------------------
# Running
# ---------------------------------------------------------------------------------------------------------------


def simulate_command(scenario_file: Path, seed: int, out_mcap: Path | None, duration_s: float | None) -> list[str]:
    """The `orbitemu simulate` command line of one run (this interpreter, this checkout)."""
    cmd = [sys.executable, "-m", "services.cli", "simulate", str(scenario_file), "--seed", str(seed),
           "--json", "--no-progress"]
    if out_mcap is not None:
        cmd += ["--out", str(out_mcap), "--overwrite"]
    if duration_s is not None:
        cmd += ["--duration", repr(duration_s)]
    return cmd


def run_points(
    jobs: list[tuple[Point, list[str], Path]],
    n_parallel: int,
    on_done: Callable[[RunResult, int, int], None] | None = None,
    timeout_s: float | None = None,
) -> list[RunResult]:
    """Run (point, command, summary file) jobs, at most `n_parallel` processes at a time; results in point
    order. Each child is its own process group, killed with the sweep (Ctrl-C, SIGTERM, timeout)."""
    pending = list(jobs)
    running: list[tuple[Point, subprocess.Popen[bytes], Path, float]] = []
    done: list[RunResult] = []
    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(repo) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    try:
        while pending or running:
            while pending and len(running) < n_parallel:
                point, cmd, summary_file = pending.pop(0)
                err_file = summary_file.with_suffix(".log")
                with open(summary_file, "wb") as so, open(err_file, "wb") as se:
                    proc = subprocess.Popen(cmd, stdout=so, stderr=se, cwd=repo, env=env, start_new_session=True)
                running.append((point, proc, summary_file, time.perf_counter()))
            time.sleep(0.05)
            still = []
            for point, proc, summary_file, t0 in running:
                rc = proc.poll()
                wall = time.perf_counter() - t0
                if rc is None and timeout_s is not None and wall > timeout_s:
                    _kill(proc)
                    rc = -9
                if rc is None:
                    still.append((point, proc, summary_file, t0))
                    continue
                done.append(_result(point, rc, wall, summary_file))
                if on_done:
                    on_done(done[-1], len(done), len(jobs))
            running = still
    finally:
        for _, proc, _, _ in running:
            _kill(proc)
    return sorted(done, key=lambda r: (r.point.index, r.point.seed))


def _kill(proc: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=5)
    except (ProcessLookupError, PermissionError):
        pass
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def _result(point: Point, rc: int, wall: float, summary_file: Path) -> RunResult:
    log_text = summary_file.with_suffix(".log").read_text(errors="replace").strip()
    if rc != 0:
        last = log_text.splitlines()[-1] if log_text else f"exit status {rc}"
        return RunResult(point, False, wall, dict.fromkeys(METRICS, math.nan), error=last)
    try:
        summary = json.loads(summary_file.read_text())
    except (OSError, ValueError) as err:
        return RunResult(point, False, wall, dict.fromkeys(METRICS, math.nan), error=f"no summary: {err}")
    summary_file.write_text(json.dumps(summary, indent=2))
    return RunResult(point, True, wall, headline(summary), summary=summary)


# ---------------------------------------------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------------------------------------------


def write_table(path: Path, axes: Sequence[Axis], results: Sequence[RunResult]) -> None:
    """`sweep.csv`: point, seed, every swept key, status, wall time, the headline metrics, error."""
    keys = [k for a in axes for k in a.keys]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["point", "seed", *keys, "status", "wall_s", *METRICS, "error"])
        for r in results:
            vals = dict(r.point.settings)
            w.writerow([r.point.index, r.point.seed, *(_cell(vals[k]) for k in keys), "ok" if r.ok else "failed",
                        f"{r.wall_s:.3f}", *(_cell(r.metrics.get(m)) for m in METRICS), r.error])


def _cell(v: Any) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list):
        return json.dumps(v)
    return str(v)


def read_table(path: Path) -> list[dict[str, str]]:
    """`sweep.csv` back as rows of strings."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _metric_value(r: RunResult, metric: str) -> float:
    v = r.metrics.get(metric)
    if v == "yes":
        return 1.0
    if v == "no":
        return 0.0
    return _num(v) if not isinstance(v, str) else math.nan


def figure(path: Path, axes: Sequence[Axis], results: Sequence[RunResult], metric: str) -> Path:
    """The metric (mean over seeds, min–max bars) over the first axis, one line per value of the others;
    with two axes also a heat map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_index: dict[int, list[float]] = {}
    for r in results:
        by_index.setdefault(r.point.index, []).append(_metric_value(r, metric))
    settings = {r.point.index: dict(r.point.settings) for r in results}
    two = len(axes) == 2
    fig, plots = plt.subplots(1, 2 if two else 1, figsize=(11 if two else 6.5, 4.2), squeeze=False)
    ax = plots[0][0]
    if not axes:
        ax.bar([0], [_mean(by_index.get(0, []))])
    else:
        first = axes[0]
        rest_size = len(results) and max(1, len(by_index) // first.size)
        xs = [_label_num(v) for v in first.values[0]]
        for j in range(rest_size):
            idx = [i * rest_size + j for i in range(first.size)]
            ys = [_mean(by_index.get(i, [])) for i in idx]
            lo = [y - min(by_index.get(i, [y]), default=y) for i, y in zip(idx, ys, strict=True)]
            hi = [max(by_index.get(i, [y]), default=y) - y for i, y in zip(idx, ys, strict=True)]
            other = {k: v for k, v in settings.get(idx[0], {}).items() if k not in first.keys}
            label = ", ".join(f"{k}={_short(v)}" for k, v in other.items()) or None
            ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=label)
        ax.set_xlabel(first.keys[0])
        ax.xaxis.set_major_locator(plt.MaxNLocator(6))
        if len(axes) > 1 and rest_size <= 12:
            ax.legend(fontsize=7)
    ax.set_ylabel(metric)
    ax.grid(alpha=0.3)
    if two:
        import numpy as np

        hm = plots[0][1]
        a, b = axes
        grid = np.array([[_mean(by_index.get(i * b.size + j, [])) for j in range(b.size)] for i in range(a.size)])
        im = hm.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
        hm.set_xticks(range(b.size), [_short(v) for v in b.values[0]], fontsize=7)
        hm.set_yticks(range(a.size), [_short(v) for v in a.values[0]], fontsize=7)
        hm.set_xlabel(b.keys[0])
        hm.set_ylabel(a.keys[0])
        for i in range(a.size):
            for j in range(b.size):
                if math.isfinite(grid[i, j]):
                    hm.text(j, i, f"{grid[i, j]:.3g}", ha="center", va="center", fontsize=7, color="k",
                            bbox={"boxstyle": "round", "fc": "w", "alpha": 0.6, "lw": 0})
        fig.colorbar(im, ax=hm, label=metric)
    fig.suptitle(f"sweep: {metric}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _mean(xs: Sequence[float]) -> float:
    good = [x for x in xs if math.isfinite(x)]
    return sum(good) / len(good) if good else math.nan


def _label_num(v: Any) -> Any:
    return v if isinstance(v, int | float) and not isinstance(v, bool) else str(v)


def _short(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


# ---------------------------------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------------------------------


def sweep(
    scenario: str,
    assignments: Sequence[tuple[str, str]],
    out: Path,
    jobs: int = 2,
    seeds: int = 1,
    seed0: int = 0,
    duration_s: float | None = None,
    metric: str = "restitution",
    record: bool = True,
    overwrite: bool = False,
    timeout_s: float | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[Axis], list[RunResult]]:
    """Validate the grid, write every point's scenario, run them `jobs` at a time, write table and figure."""
    if metric not in METRICS:
        raise ValueError(f"--metric {metric!r}: allowed: {', '.join(METRICS)}")
    if jobs < 1:
        raise ValueError("--jobs must be >= 1")
    axes = build_axes(assignments)
    points = grid_points(axes, seeds, seed0)
    base_path, doc = base_document(scenario)
    texts = {p.index: point_scenario(doc, p, str(base_path))[0] for p in points if p.seed == seed0}
    out = Path(out)
    table = out / "sweep.csv"
    if table.exists() and not overwrite:
        raise FileExistsError(f"{table} exists (use --overwrite)")
    pdir = out / "points"
    pdir.mkdir(parents=True, exist_ok=True)
    jobs_list = []
    for p in points:
        sc_file = pdir / f"point_{p.index:04d}.toml"
        if p.seed == seed0:
            sc_file.write_text(f"# orbitemu sweep of {base_path.name}: "
                               + ", ".join(f"{k} = {v!r}" for k, v in p.settings) + "\n" + texts[p.index])
        mcap = pdir / f"{p.name}.mcap" if record else None
        jobs_list.append((p, simulate_command(sc_file, p.seed, mcap, duration_s), pdir / f"{p.name}.json"))
    t0 = time.perf_counter()

    def report(r: RunResult, n: int, total: int) -> None:
        if progress is None:
            return
        el = time.perf_counter() - t0
        eta = el / n * (total - n)
        what = ", ".join(f"{k}={_short(v)}" for k, v in r.point.settings)
        status = f"{metric}={_short(r.metrics.get(metric))}" if r.ok else f"FAILED: {r.error}"
        progress(f"[{n}/{total}] {r.point.name} ({what}) {r.wall_s:.1f} s: {status}  (elapsed {el:.0f} s, "
                 f"eta {eta:.0f} s)")

    results = run_points(jobs_list, jobs, report, timeout_s)
    write_table(table, axes, results)
    figure(out / f"{metric}.png", axes, results, metric)
    return axes, results


class _Assign(argparse.Action):
    def __call__(self, parser: Any, ns: Any, values: Any, option: str | None = None) -> None:
        items = list(getattr(ns, "assign", None) or [])
        items.append(("with" if option == "--with" else "set", values))
        ns.assign = items


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    p = argparse.ArgumentParser(prog="orbitemu sweep", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="example: orbitemu sweep collision --set contact.restitution=0.2,0.5,0.8 "
                                       "--set 'satellite[0].velocity_mps[0]=-0.02,-0.04' "
                                       "--with 'satellite[1].velocity_mps[0]=0.02,0.04' --jobs 2 --out sweep1")
    p.add_argument("scenario", help="scenario name (scenarios/) or path")
    p.add_argument("--set", dest="assign", action=_Assign, metavar="KEY=VALUES",
                   help="a swept key: V1,V2,... or start:stop:n (both ends included); repeat for more axes")
    p.add_argument("--with", dest="assign", action=_Assign, metavar="KEY=VALUES",
                   help="a key that takes its values together with the --set before it (same count)")
    p.add_argument("--seeds", type=int, default=1, help="runs per point with seeds seed0..seed0+N-1")
    p.add_argument("--seed0", type=int, default=0, help="first seed")
    p.add_argument("--jobs", type=int, default=max(1, os.cpu_count() or 1), help="parallel runs (default: cores)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--duration", type=float, default=None, help="scenario seconds per run (default: scenario's)")
    p.add_argument("--metric", default="restitution", help=f"metric of the figure ({', '.join(METRICS)})")
    p.add_argument("--no-record", action="store_true", help="no mcap recording per run")
    p.add_argument("--timeout", type=float, default=None, help="wall seconds after which a run is killed")
    p.add_argument("--overwrite", action="store_true", help="replace an existing sweep.csv in --out")
    args = p.parse_args(argv)
    if args.duration is not None and not args.duration > 0:
        print("orbitemu sweep: --duration must be > 0", file=sys.stderr)
        return 2
    try:
        _, results = sweep(args.scenario, args.assign or [], Path(args.out), args.jobs, args.seeds, args.seed0,
                              args.duration, args.metric, not args.no_record, args.overwrite, args.timeout,
                              progress=lambda s: print(s, file=sys.stderr, flush=True))
    except (ConfigError, FileNotFoundError, FileExistsError, ValueError) as err:
        print(f"orbitemu sweep: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\norbitemu sweep: interrupted (runs stopped; no table written)", file=sys.stderr)
        return 130
    failed = [r for r in results if not r.ok]
    print(f"{len(results)} runs, {len(failed)} failed -> {Path(args.out) / 'sweep.csv'}, "
          f"{Path(args.out) / (args.metric + '.png')}")
    return 1 if failed else 0
