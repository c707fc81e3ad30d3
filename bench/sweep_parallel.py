"""`orbitemu sweep` on 2 jobs vs the same 9 collision points one after another, side by side in one run.

The grid: each satellite's speed towards the other 0.03, 0.04, 0.05 m/s × contact restitution 0.2, 0.5, 0.8
(the issue's acceptance grid), the scenario's full 12 s each, recorded (as a user would run it). The sequential
run is the same sweep with `--jobs 1` (the same processes, one at a time). Target: parallel ≤ 0.6× sequential.

Usage: .venv/bin/python bench/sweep_parallel.py [--duration 12] [--jobs 2] [--no-record]
Prints both wall times and their ratio. The machine may be shared: say so when quoting the numbers.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.sweep import sweep  # noqa: E402

GRID = [("set", "satellite[sat1].velocity_mps[0]=-0.03,-0.04,-0.05"),
        ("with", "satellite[sat2].velocity_mps[0]=0.03,0.04,0.05"),
        ("set", "contact.restitution=0.2,0.5,0.8")]


def timed(out: Path, jobs: int, duration: float, record: bool) -> tuple[float, float]:
    """Wall time of the sweep and the sum of its runs' wall times."""
    t0 = time.perf_counter()
    _, results = sweep("collision", GRID, out, jobs=jobs, duration_s=duration, record=record)
    wall = time.perf_counter() - t0
    bad = [r for r in results if not r.ok]
    if bad:
        raise SystemExit(f"{len(bad)} runs failed: {bad[0].error}")
    return wall, sum(r.wall_s for r in results)


def main() -> None:
    """Run both and print the table."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=12.0)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--no-record", action="store_true")
    a = p.parse_args()
    print(f"cores: {os.cpu_count()}, load average before: {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory(prefix="orbitemu_sweep_bench_") as d:
        par, par_sum = timed(Path(d) / "parallel", a.jobs, a.duration, not a.no_record)
        seq, seq_sum = timed(Path(d) / "sequential", 1, a.duration, not a.no_record)
    print(f"{'':<22}{'wall s':>10}{'sum of runs s':>16}")
    print(f"{f'sweep --jobs {a.jobs}':<22}{par:>10.1f}{par_sum:>16.1f}")
    print(f"{'sweep --jobs 1':<22}{seq:>10.1f}{seq_sum:>16.1f}")
    print(f"ratio parallel / sequential: {par / seq:.2f} (target <= 0.6); load average after: "
          f"{os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
