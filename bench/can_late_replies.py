"""ATI Net CAN driver against the board emulator with every reply late: how many polls report a *stale* reading
as good (the answer to an earlier request taken for this one)?

Real CAN frames over python-can's in-process `virtual` bus. The emulated transducer feels a different wrench
before every poll (the wrench of poll i is i·0.5 N along x), so a reading is "current" when it decodes to this
poll's wrench and "stale" when it decodes to an earlier one. Replies are delayed by `--delay-ms` (default 12 ms)
against the driver's `--timeout-ms` (default 10 ms, the driver's default), polls back to back
(as `poll_periodically` does after an overrun).

Usage: .venv/bin/python bench/can_late_replies.py [--polls 30] [--delay-ms 12] [--timeout-ms 10] [--driver FILE]
(`--driver` loads the driver class from another file, e.g. an earlier version from `git show`, for comparison).
Prints: polls, good-and-current, good-but-stale, faulty.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
import uuid
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's services, not an installed copy
from services.ftsensor.ati_emulator import AtiNetCanEmulator
from services.ftsensor.ati_netcan import AtiNetCanDriver


def run(polls: int, delay_s: float, timeout_s: float, period_s: float = 0.0, driver: type = AtiNetCanDriver
        ) -> dict[str, int]:
    """Count current / stale / faulty readings over `polls` polls with every reply `delay_s` late."""
    channel = f"bench-{uuid.uuid4().hex}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    bus = can.Bus(interface="virtual", channel=channel)
    emu = AtiNetCanEmulator(emu_bus).start()
    counts = {"polls": polls, "good_current": 0, "good_stale": 0, "faulty": 0}
    try:
        drv = driver(bus, timeout_s=0.2)
        drv.start(tare_samples=10)
        drv.timeout_s = timeout_s
        emu.set_reply_delay(delay_s)
        for i in range(1, polls + 1):
            emu.set_wrench(np.array([0.5 * i, 0.0, 0.0]), np.zeros(3))
            r = drv.poll()
            if r.faulty:
                counts["faulty"] += 1
            elif abs(r.wrench_sensor[0] - 0.5 * i) < 0.1:
                counts["good_current"] += 1
            else:
                counts["good_stale"] += 1
            if period_s > 0:
                time.sleep(period_s)
    finally:
        emu.stop()
        bus.shutdown()
        emu_bus.shutdown()
    return counts


def main() -> None:
    """Run once and print the counts."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--polls", type=int, default=30)
    p.add_argument("--delay-ms", type=float, default=12.0)
    p.add_argument("--timeout-ms", type=float, default=10.0)
    p.add_argument("--driver", default="", metavar="FILE.py", help="take AtiNetCanDriver from this file")
    a = p.parse_args()
    driver: type = AtiNetCanDriver
    if a.driver:
        spec = importlib.util.spec_from_file_location("driver_under_test", a.driver)
        mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
        sys.modules["driver_under_test"] = mod
        spec.loader.exec_module(mod)  # type: ignore[union-attr]
        driver = mod.AtiNetCanDriver
    c = run(a.polls, a.delay_ms * 1e-3, a.timeout_ms * 1e-3, driver=driver)
    print(f"delay {a.delay_ms:g} ms, timeout {a.timeout_ms:g} ms: {c['polls']} polls, "
          f"{c['good_current']} good and current, {c['good_stale']} good but STALE, {c['faulty']} faulty")


if __name__ == "__main__":
    main()
