"""Delay-compensated contact (issue 17 item 3): the collision with the contact on the robots' *actual* poses, as
a real cell measures it, at added loop delays, with and without the restitution shaping — side by side.

    .venv/bin/python bench/contact_delay.py                 # the table (24 runs of `simulate`, ≈ 4 min of CPU)
    .venv/bin/python bench/contact_delay.py --figure docs/figures/contact_delay.png --jobs 2
    .venv/bin/python bench/contact_delay.py --timing        # also: the held-wrench step cost, shaping off vs on

Each run is `orbitemu simulate collision` with `contact.pose_source = "actual"` (the sim sensors compute the contact
between the mockups at the simulated UR10e's actual TCPs: servoJ lag ≈ 0.1 s), `contact.added_delay_s` (the sim
sensor's readings delayed, linear between samples), `contact.restitution` e and `contact.compensation`. Reported
per run: the restitution the recording shows (`orbitemu review`'s metric: separation / approach speed along the
contact normal), and the momentum imbalance across the impact |Δ(m₁v₁ + m₂v₂)| / |Δ(m₁v₁)| (0: the pair exchanged
equal and opposite impulses).
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RESTITUTIONS = (0.2, 0.5, 0.8)
DELAYS_S = (0.0, 0.005, 0.010, 0.020)
COMPENSATIONS = ("none", "restitution")
DURATION_S = 6.0
#: states this long before the contact's start and after its end give the momentum before and after [s]
MARGIN_S = 0.05


def run_one(e: float, delay_s: float, compensation: str) -> dict[str, float | str | int | None]:
    """One `simulate` run of the collision with this point's settings; its restitution and momentum balance."""
    from services.interfaces.lab import load_lab
    from services.plan import Overrides, compile_plan
    from services.recorder.metrics import compute_metrics
    from services.sim import Simulation
    from services.sweep_grid import Point, base_document, point_scenario

    settings = (("contact.restitution", e), ("contact.pose_source", "actual"),
                ("contact.compensation", compensation), ("contact.added_delay_s", delay_s))
    _, doc = base_document("collision")
    _, sc = point_scenario(doc, Point(0, settings, 0), "collision")
    plan = compile_plan(sc, load_lab(sc.lab), Overrides(simulate=True), name="collision")
    sim = Simulation(plan, keep_messages=True)
    t0 = time.perf_counter()
    sim.run(DURATION_S)
    wall = time.perf_counter() - t0
    shapers = sim.ods.forces.held.shapers
    sim.close()
    m = compute_metrics(sim.messages)
    row: dict[str, float | str | int | None] = {"e": e, "delay_ms": delay_s * 1e3, "compensation": compensation,
                                                "collisions": len(m.collisions), "wall_s": wall}
    if not m.collisions:
        return {**row, "restitution": None, "imbalance": None}
    c = m.collisions[0]
    masses = {s.id: s.spec.mass_kg for s in plan.ods.satellites}
    # the metrics' time base: seconds since the first satellite state's stamp (services.recorder.metrics)
    sat_states = [m for k, m, _ in sim.messages if k.startswith("emu/sat/") and k.endswith("/state")]
    t0_ns = min(m.timestamp.to_ns() for m in sat_states)  # type: ignore[attr-defined]
    states: dict[str, list[tuple[float, np.ndarray]]] = {}
    for msg in sat_states:
        v = msg.twist.linear  # type: ignore[attr-defined]
        states.setdefault(msg.sat_id, []).append(  # type: ignore[attr-defined]
            ((msg.timestamp.to_ns() - t0_ns) * 1e-9, np.array([v.x, v.y, v.z])))  # type: ignore[attr-defined]

    def velocity(sat: str, t: float) -> np.ndarray:
        ts = np.array([x for x, _ in states[sat]])
        return states[sat][int(np.argmin(np.abs(ts - t)))][1]

    before, after = c.t_start_s - MARGIN_S, c.t_end_s + MARGIN_S
    dp = {s: masses[s] * (velocity(s, after) - velocity(s, before)) for s in (c.sat_a, c.sat_b)}
    imbalance = float(np.linalg.norm(dp[c.sat_a] + dp[c.sat_b]) / np.linalg.norm(dp[c.sat_a]))
    return {**row, "restitution": c.restitution, "imbalance": imbalance,
            "peak_force_n": c.peak_force_n, "cut": sum(s.cut for s in shapers),
            "shortfalls": sum(s.shortfalls for s in shapers)}


def table(rows: list[dict]) -> str:
    """Markdown: restitution per (e, delay), uncompensated vs compensated, and the momentum imbalance."""
    out = ["| e asked | added delay | e uncompensated | e compensated | error compensated | momentum imbalance "
           "(uncomp. / comp.) |", "| --- | --- | --- | --- | --- | --- |"]
    by = {(r["e"], r["delay_ms"], r["compensation"]): r for r in rows}
    for e in RESTITUTIONS:
        for d in DELAYS_S:
            u, c = by[(e, d * 1e3, "none")], by[(e, d * 1e3, "restitution")]
            eu, ec = u["restitution"], c["restitution"]
            out.append(f"| {e:.1f} | {d * 1e3:.0f} ms | {_f(eu)} | {_f(ec)} | "
                       f"{'—' if ec is None else f'{ec - e:+.3f}'} | {_pct(u['imbalance'])} / {_pct(c['imbalance'])} |")
    return "\n".join(out)


def _f(x: object) -> str:
    return "no collision" if x is None else f"{x:.3f}"


def _pct(x: object) -> str:
    return "—" if x is None else f"{100 * float(x):.2f} %"  # type: ignore[arg-type]


def figure(rows: list[dict], path: Path) -> None:
    """Restitution vs added delay, one line per (e, compensation)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for k, e in enumerate(RESTITUTIONS):
        colour = f"C{k}"
        for comp, style in (("none", "--"), ("restitution", "-")):
            pts = [(r["delay_ms"], r["restitution"]) for r in rows if r["e"] == e and r["compensation"] == comp
                   and r["restitution"] is not None]
            pts.sort()
            ax.plot([p[0] for p in pts], [p[1] for p in pts], style, marker="o", color=colour,
                    label=f"e = {e:.1f}, {'compensated' if comp == 'restitution' else 'uncompensated'}")
        ax.axhspan(e - 0.05, e + 0.05, color=colour, alpha=0.12)
    ax.set_yscale("log")
    ax.set_xlabel("added loop delay [ms] (on top of the servo lag ≈ 100 ms)")
    ax.set_ylabel("restitution in the recording")
    ax.set_title("Collision, contact on the robots' actual poses (bands: asked ± 0.05)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def timing(n: int = 20000) -> str:
    """Median cost of `HeldContactWrench.add` per ODS step: no shaper, a shaper idle (no contact), in contact."""
    from services.core.restitution_shaping import PairShaper, ShapingParams
    from services.ods.forces import HeldContactWrench
    from services.ods.wrench_input import WrenchInput

    rows = [([0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0]),
            ([0.3, 0.0, 0.0], [-0.01, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0])]

    def cost(shaped: bool, touching: bool) -> float:
        held = HeldContactWrench(WrenchInput(2, 1.0, 1.0, 1.0),
                                 [PairShaper(0, 1, 1.0, 1.0, ShapingParams(0.5))] if shaped else [])
        held.state = lambda: rows
        if touching:
            held.force[:] = [[-2.0, 0.0, 0.0], [2.0, 0.0, 0.0]]
        f, t = np.zeros((2, 3)), np.zeros((2, 3))
        samples = np.empty(n)
        for k in range(n):
            a = time.perf_counter_ns()
            held.add(k * 0.002, 0.002, f, t)
            samples[k] = time.perf_counter_ns() - a
        return float(np.median(samples)) / 1e3

    base, idle, contact = cost(False, True), cost(True, False), cost(True, True)
    return ("| held wrench per ODS step | median |\n| --- | --- |\n"
            f"| no shaping | {base:.2f} µs |\n| shaping, pair not touching | {idle:.2f} µs |\n"
            f"| shaping, pair in contact | {contact:.2f} µs |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=int, default=1, help="parallel simulate runs")
    ap.add_argument("--figure", type=Path, help="write the figure here (PNG)")
    ap.add_argument("--timing", action="store_true", help="also time the held-wrench step, shaping off vs on")
    args = ap.parse_args()
    points = [(e, d, c) for e in RESTITUTIONS for d in DELAYS_S for c in COMPENSATIONS]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        rows = list(pool.map(run_one, *zip(*points, strict=True)))
    print(table(rows))
    worst = max(abs(float(r["restitution"]) - float(r["e"])) for r in rows  # type: ignore[arg-type]
                if r["compensation"] == "restitution" and r["restitution"] is not None)
    imb = max(float(r["imbalance"]) for r in rows if r["compensation"] == "restitution")  # type: ignore[arg-type]
    print(f"\ncompensated: worst |e - asked| = {worst:.3f}, worst momentum imbalance = {100 * imb:.2f} %; "
          f"{len(rows)} runs in {time.perf_counter() - t0:.0f} s")
    if args.figure:
        figure(rows, args.figure)
        print(f"figure: {args.figure}")
    if args.timing:
        print()
        print(timing())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
