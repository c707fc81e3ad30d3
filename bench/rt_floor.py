"""The machine's own real-time floor: how late a trivial 500 Hz SCHED_FIFO loop wakes, with nothing to compute.

Run it alone (the platform: kernel, VM, interrupts) and while `orbitemu up` runs (at a priority above every
service, so what it sees cannot come from our processes: softirq work of the loopback traffic, the VM). Its
"late by more than a period" rate is the floor under any controller's deadline-miss rate on this machine.

Usage: sudo .venv/bin/python bench/rt_floor.py [--seconds 30] [--priority 60]  (without root: normal scheduling)
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def main() -> int:
    """Measure and print."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--priority", type=int, default=60)
    ap.add_argument("--rate-hz", type=float, default=500.0)
    args = ap.parse_args()
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.priority))
        sched = f"SCHED_FIFO {args.priority}"
    except (PermissionError, OSError):
        sched = "normal scheduling (no permission for SCHED_FIFO)"
    period = round(1e9 / args.rate_hz)
    late: list[int] = []
    nxt = time.monotonic_ns() + period
    end = time.monotonic_ns() + round(args.seconds * 1e9)
    while time.monotonic_ns() < end:
        wait = nxt - time.monotonic_ns()
        if wait > 0:
            time.sleep(wait / 1e9)
        lateness = time.monotonic_ns() - nxt
        late.append(lateness)
        nxt += period
        if lateness > period:  # skip what was missed, like the service loops
            nxt = time.monotonic_ns() + period
    a = np.array(late) / 1e6
    p = period / 1e6
    print(f"{sched}, {args.rate_hz:g} Hz, {a.size} wake-ups on {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"lateness median {np.median(a):.3f} ms, p99 {np.percentile(a, 99):.3f} ms, max {a.max():.2f} ms; "
          f"> 1 ms: {(a > 1).sum()}, > one period ({p:g} ms): {(a > p).sum()} = {100 * (a > p).mean():.3f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
