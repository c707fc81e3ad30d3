"""Benchmark: speed of `orbitemu simulate` (`Simulation(...).run()`) as a multiple of real time, per scenario,
and the cost of each node family in µs per tick.

Three measurements per scenario:
- `orbitemu simulate SCENARIO --out RUN.mcap` as a user runs it (`simulate()`: the run, its metrics and the
  finished recording — the writer in its child process; warm-up included, as the command reports it);
- the simulation alone (`Simulation.run` keeping every message, so every message is built as in a recording);
- an instrumented run of the latter whose node ticks are timed (the breakdown; a tick includes the publishing it
  does over the LocalBus; mean and median µs per tick). "loop + status" is the rest: the simulation loop, the
  status publishers and keeping the messages.

The machine is shared, so the speed is given twice: against wall time (what a user sees) and against the
process's CPU time (what the code costs, insensitive to other loads); the breakdown uses thread CPU time.

Usage: python bench/simulate_speed.py [--scenarios collision free_floating] [--duration 4] [--repeats 1]
(collision: contact starts at ≈ 2.4 s of scenario time, so keep --duration ≥ 3 to include it.)
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable

from services.interfaces.scenario import load_scenario
from services.sim import WARMUP_S, Simulation, simulate


def _family(node: object) -> str:
    return str(getattr(node, "service", type(node).__name__))


def _speed_cli(name: str, duration_s: float, out_dir: str) -> tuple[float, float]:
    """(speed against wall time as `orbitemu simulate --out` reports it, speed against this process's CPU time)."""
    c0 = time.process_time()
    summary = simulate(name, duration_s, f"{out_dir}/{name}.mcap", overwrite=True)
    cpu = time.process_time() - c0
    return float(summary["speed_x"]), (duration_s + WARMUP_S) / cpu  # type: ignore[arg-type]


def _speed(name: str, duration_s: float) -> tuple[float, float]:
    """(speed against wall time, speed against CPU time) of the simulation alone (every message kept)."""
    load_scenario(name)
    sim = Simulation.of(name, keep_messages=True)
    t0, c0 = time.perf_counter(), time.process_time()
    sim.run(duration_s)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    sim.close()
    return (duration_s + WARMUP_S) / wall, (duration_s + WARMUP_S) / cpu


def _breakdown(name: str, duration_s: float) -> tuple[float, dict[str, tuple[int, int, int, float]]]:
    """(CPU time [s], {family: (total CPU ns, ticks, nodes, median ns per tick)}) of an instrumented run."""
    load_scenario(name)
    sim = Simulation.of(name, keep_messages=True)
    cost: dict[str, list[int]] = defaultdict(list)
    nodes: dict[str, int] = defaultdict(int)

    def timed(tick: Callable[[int], None], acc: list[int]) -> Callable[[int], None]:
        clock = time.thread_time_ns

        def wrapper(now_ns: int) -> None:
            t = clock()
            tick(now_ns)
            acc.append(clock() - t)

        return wrapper

    for slot in sim._slots:  # a benchmark may look inside
        fam = _family(slot.node)
        nodes[fam] += 1
        slot.node.tick = timed(slot.node.tick, cost[fam])  # type: ignore[method-assign]
    t0 = time.thread_time()
    sim.run(duration_s)
    cpu = time.thread_time() - t0
    sim.close()
    return cpu, {f: (sum(c), len(c), nodes[f], statistics.median(c)) for f, c in cost.items()}


def main() -> None:
    """Print speed × and the per-family breakdown for each scenario."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenarios", nargs="+", default=["collision", "free_floating"])
    p.add_argument("--duration", type=float, default=4.0, help="scenario seconds per run (plus the warm-up)")
    p.add_argument("--repeats", type=int, default=1, help="plain runs per scenario (the best is reported)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="orbitemu-bench-") as out_dir:
        for name in args.scenarios:
            _report(name, args.duration, args.repeats, out_dir)


def _report(name: str, duration_s: float, repeats: int, out_dir: str) -> None:
    """Measure one scenario and print the numbers."""
    sim_s = duration_s + WARMUP_S
    cli = [_speed_cli(name, duration_s, out_dir) for _ in range(max(1, repeats))]
    print(f"{name}: orbitemu simulate --out: {max(r[0] for r in cli):.2f}x real time (wall), "
          f"{max(r[1] for r in cli):.2f}x per CPU second of the main process ({sim_s:.1f} s simulated, "
          f"best of {len(cli)})")
    runs = [_speed(name, duration_s) for _ in range(max(1, repeats))]
    wall_x, cpu_x = max(r[0] for r in runs), max(r[1] for r in runs)
    cpu, cost = _breakdown(name, duration_s)
    print(f"  simulation alone: {wall_x:.2f}x real time (wall), {cpu_x:.2f}x per CPU second")
    print(f"  {'node family':<14}{'nodes':>6}{'ticks':>8}{'µs/tick':>10}{'median':>8}{'ms per sim s':>14}"
          f"{'share':>8}")
    busy = 0
    for fam, (ns, ticks, n, med) in cost.items():
        busy += ns
        print(f"  {fam:<14}{n:>6}{ticks:>8}{ns / 1e3 / max(ticks, 1):>10.1f}{med / 1e3:>8.1f}"
              f"{ns / 1e6 / sim_s:>14.1f}{ns / 1e9 / cpu:>8.0%}")
    rest = cpu * 1e9 - busy
    print(f"  {'loop + status':<14}{'':>6}{'':>8}{'':>10}{'':>8}{rest / 1e6 / sim_s:>14.1f}"
          f"{rest / 1e9 / cpu:>8.0%}")
    print(f"  instrumented run: {cpu:.2f} CPU s ({sim_s / cpu:.2f}x)")


if __name__ == "__main__":
    main()
