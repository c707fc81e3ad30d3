"""What the dashboard's subscriptions cost the 500 Hz loop that publishes them (`up --one-process`, headless).

A publisher skips a stream nobody subscribes to, so every 500 Hz stream the dashboard takes is work the loop does
only for it. `orbitemu up collision --one-process --headless` runs with the scenario started; this script's own
loopback session then subscribes, in alternating rounds, to nothing, to every stream the dashboard takes (robot
states, satellite states, contact wrenches, raw wrenches: `dashboard/app.py`, `Dashboard._subscribe`) and to each
subset given, each in a `--window` of steady state, and reads from `/proc` the host process's CPU (all threads, % of a
core) and its loop thread's CPU per 2 ms period. Medians over the rounds: this virtual machine's CPU speed drifts
by tens of percent over minutes, so only configurations of the same rounds compare.

`--micro` first times the Zenoh put itself between two loopback sessions: the caller's CPU per put for bursts of
1–8 puts spaced 2 ms apart (the loop's pattern: a few puts per tick), the sleep's own CPU subtracted.

Usage: .venv/bin/python bench/dashboard_streams.py [--rounds 8] [--window 3] [--micro]
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.live_cpu import descendants, free_port
from services.interfaces.keys import Keys
from services.interfaces.messages import OdsControlReply, OdsControlRequest
from services.plan import load_plan
from services.runtime.zenoh_bus import ZenohOptions, make_config, query

ROOT = Path(__file__).resolve().parents[1]
PERIOD_S = 0.002


def micro(n: int = 1000) -> None:
    """CPU of the calling thread per burst of Zenoh puts to a subscriber in another session (loopback)."""
    port = free_port()
    with zenoh.open(make_config(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)))) as a, \
            zenoh.open(make_config(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)))) as b:
        pubs = [a.declare_publisher(f"bench/k{i}", congestion_control=zenoh.CongestionControl.DROP,
                                    priority=zenoh.Priority.REAL_TIME) for i in range(8)]
        sub = b.declare_subscriber("bench/*", zenoh.handlers.RingChannel(64))
        deadline = time.monotonic() + 10.0
        while not all(p.matching_status.matching for p in pubs):  # type: ignore[attr-defined]
            if time.monotonic() > deadline:
                raise RuntimeError("the subscriber never matched")
            time.sleep(0.01)
        payload = b"x" * 600  # a RobotState is ≈ 600 bytes of JSON
        t0 = time.thread_time()
        for _ in range(n):
            time.sleep(PERIOD_S)
        sleep_us = (time.thread_time() - t0) / n * 1e6
        print(f"put micro-benchmark (600-byte payloads, a burst every 2 ms; the sleep's {sleep_us:.1f} µs subtracted):")
        for burst in (1, 2, 4, 8):
            t0 = time.thread_time()
            for _ in range(n):
                for p in pubs[:burst]:
                    p.put(payload)
                time.sleep(PERIOD_S)
            us = (time.thread_time() - t0) / n * 1e6 - sleep_us
            print(f"   burst of {burst}: {us:5.1f} µs of the caller's CPU ({us / burst:5.1f} µs per put)")
        sub.undeclare()


def cpu_ns(pid: int, tid: int | None = None) -> int:
    """CPU time [ns] of one thread, or of every thread of `pid`."""
    tids = [tid] if tid is not None else [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    total = 0
    for t in tids:
        try:
            total += int(Path(f"/proc/{pid}/task/{t}/schedstat").read_text().split()[0])
        except OSError:  # a thread that ended
            pass
    return total


def main() -> int:
    """Start the one-process host, then measure each subscription set in alternating rounds."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--window", type=float, default=3.0, help="measured seconds per set and round")
    ap.add_argument("--micro", action="store_true", help="also time the put itself (two loopback sessions)")
    args = ap.parse_args()
    if args.micro:
        micro()
    plan = load_plan("collision")
    k = Keys()
    robots = [r.robot_id for r in plan.dashboard.robots]
    sats = [s.id for s in plan.ods.satellites]
    sensors = list(plan.sensors)
    streams = {"robot states": [k.robot_state(r) for r in robots], "satellite states": [k.sat_state(s) for s in sats],
               "contact wrenches": [k.sat_wrench(s) for s in sats], "raw wrenches": [k.ft_raw(s) for s in sensors]}
    sets = {"none": [], "all the dashboard's": [key for keys in streams.values() for key in keys],
            "wrenches + satellite states": streams["contact wrenches"] + streams["satellite states"],
            "robot states + raw wrenches": streams["robot states"] + streams["raw wrenches"]}
    port = free_port()
    up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "collision", "--no-start", "--quiet",
                           "--zenoh-port", str(port), "--one-process", "--headless"], cwd=ROOT,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(up.stdout or ()), daemon=True).start()
    results: dict[str, list[tuple[float, float]]] = {name: [] for name in sets}
    try:
        deadline = time.monotonic() + 120.0
        while not any("all services alive" in x for x in lines):
            if up.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("up did not come up:\n" + "".join(lines[-30:]))
            time.sleep(0.05)
        host = next(p for p in descendants(up.pid) if " host " in Path(f"/proc/{p}/cmdline").read_text()
                    .replace("\0", " "))
        with zenoh.open(make_config(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)))) as z:
            time.sleep(0.5)
            if not query(z, k.ods_control, OdsControlRequest(command="start"), OdsControlReply, 5.0)[0].ok:
                raise RuntimeError("start refused")
            time.sleep(4.0)  # past the approach into steady state
            for rnd in range(args.rounds):
                for name, keys in sets.items():
                    subs = [z.declare_subscriber(x, zenoh.handlers.RingChannel(1)) for x in keys]
                    time.sleep(0.7)  # the declarations reach the publishers
                    a, m = cpu_ns(host), cpu_ns(host, host)
                    t0 = time.monotonic()
                    time.sleep(args.window)
                    dt = time.monotonic() - t0
                    b, m2 = cpu_ns(host), cpu_ns(host, host)
                    results[name].append((100.0 * (b - a) / dt / 1e9, (m2 - m) / 1e3 / (dt / PERIOD_S)))
                    for s in subs:
                        s.undeclare()
                print(f"   round {rnd + 1}/{args.rounds} done", flush=True)
    finally:
        os.killpg(up.pid, signal.SIGTERM)
        up.wait(30)
    print(f"\none process, headless, the scenario running; {args.rounds} alternating rounds of {args.window:.0f} s; "
          f"load {os.getloadavg()[0]:.1f}")
    print(f"   {'subscribed by this session':30} {'host CPU % (median, min)':>26} "
          f"{'loop µs / period (median, min)':>32}")
    for name, xs in results.items():
        host_pct = [x[0] for x in xs]
        loop_us = [x[1] for x in xs]
        print(f"   {name:30} {statistics.median(host_pct):13.1f} ({min(host_pct):5.1f}) "
              f"{statistics.median(loop_us):19.0f} ({min(loop_us):5.0f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
