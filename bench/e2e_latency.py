"""Live end-to-end latency over loopback and controller deadline misses (issue 2 performance).

Starts `orbitemu up collision --headless` (every service its own process), runs the scenario, and measures:
- F/T sample → joint set-point latency: the controller stamps each set-point cycle with `now − wrench_stamp`
  when a new sensor sample reaches it through the ODS state (RobotState.latency_s);
- the 500 Hz controller loop's deadline misses (periods without a completed tick: the set-point was not sent
  within its 2 ms cycle, or the cycle was skipped) and its late starts (> 1 ms after the slot), from its
  ServiceStatus.

Usage: .venv/bin/python bench/e2e_latency.py [--seconds 20] [--scenario collision]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from services.interfaces import codec
from services.interfaces.keys import Keys
from services.interfaces.messages import OdsControlReply, OdsControlRequest, RobotState, ServiceStatus
from services.runtime.zenoh_bus import ZenohOptions, make_config, query

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    """Run and print the numbers."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--scenario", default="collision")
    ap.add_argument("--rt-priority", type=int, default=0, help="pass --rt-priority to orbitemu up (root)")
    ap.add_argument("--time-driven", action="store_true", help="pass --time-driven to orbitemu up (fixed phases)")
    args = ap.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", args.scenario, "--headless", "--no-start",
                           "--quiet", "--zenoh-port", str(port), "--rt-priority", str(args.rt_priority)]
                          + (["--time-driven"] if args.time_driven else []),
                          cwd=ROOT, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(up.stdout), daemon=True).start()  # type: ignore[arg-type]
    keys = Keys()
    lat: dict[str, list[float]] = {}
    last: dict[str, float] = {}
    status: dict[str, ServiceStatus] = {}

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key.endswith("/state") and "/robot/" in key:
            m = codec.decode(sample.payload.to_bytes(), RobotState)
            if m.latency_s and m.latency_s != last.get(m.robot_id) and m.mode == "tracking":
                last[m.robot_id] = m.latency_s
                lat.setdefault(m.robot_id, []).append(m.latency_s)
        elif "/status/controller/" in key:
            st = codec.decode(sample.payload.to_bytes(), ServiceStatus)
            status[st.id] = st

    try:
        deadline = time.monotonic() + 120
        while not any("all services alive" in x for x in lines):
            if time.monotonic() > deadline or up.poll() is not None:
                print("".join(lines[-40:]))
                return 1
            time.sleep(0.05)
        with zenoh.open(make_config(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)))) as z:
            # only what is measured: a subscription to everything would make every service publish every stream
            # (publishers skip the streams nobody subscribes to, e.g. the raw F/T readings when headless)
            z.declare_subscriber(keys.robot_state("*"), on_sample)
            z.declare_subscriber(keys.status("controller", "*"), on_sample)
            time.sleep(0.3)
            reply = query(z, keys.ods_control, OdsControlRequest(command="start"), OdsControlReply, 2.0)[0]
            print(f"scenario {args.scenario}: {reply.state}; measuring {args.seconds} s ...")
            before = {k: (v.cycles, v.overruns, v.deadline_misses) for k, v in status.items()}
            time.sleep(args.seconds)
            after = {k: (v.cycles, v.overruns, v.deadline_misses) for k, v in status.items()}
        print(f"\nF/T sample -> joint set-point latency (loopback, {os.cpu_count()} cores):")
        print(f"{'robot':10} {'n':>6} {'median ms':>10} {'p90 ms':>8} {'p99 ms':>8} {'max ms':>8}")
        for robot, xs in sorted(lat.items()):
            a = np.array(xs) * 1e3
            print(f"{robot:10} {a.size:6d} {np.median(a):10.3f} {np.percentile(a, 90):8.3f} "
                  f"{np.percentile(a, 99):8.3f} {a.max():8.3f}")
        print("\ncontroller loop (500 Hz) during the run:")
        for robot in sorted(after):
            c0, o0, m0 = before.get(robot, (0, 0, 0))
            c1, o1, m1 = after[robot]
            cycles, over, miss = c1 - c0, o1 - o0, m1 - m0
            n = max(cycles, 1)
            print(f"{robot:10} cycles {cycles:7d}  deadline misses {miss:5d} ({100.0 * miss / n:.3f} %)"
                  f"  late starts > 1 ms {over:5d} ({100.0 * over / n:.3f} %)"
                  f"  max lateness {status[robot].max_lateness_s * 1e3:.2f} ms (whole run)")
        load = os.getloadavg()
        print(f"\nload average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
        return 0
    finally:
        os.killpg(up.pid, signal.SIGTERM)
        try:
            up.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(up.pid, signal.SIGKILL)


if __name__ == "__main__":
    sys.exit(main())
