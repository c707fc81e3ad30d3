"""Time one 500 Hz VFDM cycle (all internal iterations, limiter, checks): target ≤ 200 µs (10 % of 2 ms).

Usage: ``python bench/vfdm_cycle.py [--cycles 5000] [--iterations 10] [--variant paper|accumulating]
[--pinocchio]``. Prints median / p90 / p99 / mean of ``VfdmSolver.solve`` on a slowly moving target, and the
per-iteration cost; the paper variant runs through the compiled kernel (services.core.vfdm_kernel) unless
``--pinocchio`` asks for the iterations through pinocchio's Python bindings.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from services.controller.ur10e import build_ur10e  # noqa: E402
from services.core.ik import IKGains  # noqa: E402
from services.core.vfdm import VfdmParams, VfdmSolver  # noqa: E402


def time_cycles(solver: VfdmSolver, n: int) -> np.ndarray:
    """Wall time [s] of n consecutive solve() calls on a target moving at 0.1 m/s (ideal robot)."""
    robot = build_ur10e(pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.1])))
    q = np.array([0.3, -1.2, 1.5, -1.8, -1.5, 0.2])
    T0 = robot.tcp_pose(q)
    solver.reset(q)
    out = np.empty(n)
    for k in range(n):
        target = pin.SE3(T0.rotation, T0.translation + np.array([1e-4 * k % 0.1, 0.0, 0.0]))
        t0 = time.perf_counter()
        r = solver.solve(q, target, 0.002)
        out[k] = time.perf_counter() - t0
        q = r.q_cmd
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the timing and print the result."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cycles", type=int, default=5000)
    p.add_argument("--iterations", type=int, default=10)
    p.add_argument("--variant", choices=("paper", "accumulating"), default="paper")
    p.add_argument("--pinocchio", action="store_true", help="iterate through pinocchio's bindings, not the kernel")
    args = p.parse_args(argv)
    robot = build_ur10e(pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.1])))
    results = {}
    for iters in sorted({1, args.iterations}):
        solver = VfdmSolver(robot.model, robot.tcp_frame_id, robot.limits, IKGains(iterations=iters),
                            VfdmParams(variant=args.variant, compiled=not args.pinocchio))
        time_cycles(solver, 200)  # warm-up
        results[iters] = time_cycles(solver, args.cycles)
    t = results[args.iterations]
    med, p90, p99 = np.percentile(t, [50, 90, 99]) * 1e6
    p10 = float(np.percentile(t, 10)) * 1e6
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"machine load average {load:.1f} on {os.cpu_count()} cores; p10 {p10:.0f} µs (least-disturbed cycles)")
    per_iter = (np.median(results[args.iterations]) - np.median(results[1])) / max(args.iterations - 1, 1) * 1e6
    path = "compiled kernel" if solver.kernel is not None and args.variant == "paper" else "pinocchio bindings"
    print(f"VFDM ({args.variant}, {path}) cycle with {args.iterations} iterations over {args.cycles} cycles: "
          f"median {med:.0f} µs, p90 {p90:.0f} µs, p99 {p99:.0f} µs, mean {t.mean() * 1e6:.0f} µs; "
          f"≈ {per_iter:.1f} µs per internal iteration; fixed cost ≈ {np.median(results[1]) * 1e6 - per_iter:.0f} µs")
    print(f"budget 200 µs (10 % of 2 ms): median {'within' if med <= 200 else 'OVER'} budget, "
          f"p10 {'within' if p10 <= 200 else 'OVER'} budget")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
