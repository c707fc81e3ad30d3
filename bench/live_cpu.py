"""Where the live CPU goes, per-service processes vs one process (`up --one-process`), side by side in one run.

For each configuration (mode × ZENOH_RUNTIME), `orbitemu up collision --no-start [--one-process]` (headless, or
with the dashboard and a headless chromium rendering it: `--browser`), the scenario started, `--warmup` seconds
into it, then a `--seconds` window in steady state measured from outside:
- per process, from `/proc/PID/task/TID/schedstat` (CPU time of every thread, ns) and `.../status` (context
  switches): CPU % of a core, threads, context switches per second;
- the main thread of controller robot_1's process (per-service mode: the controller's own process; one-process
  mode: the host's loop thread, which ticks all five nodes): µs of CPU per 2 ms period;
- per 500 Hz loop, from two `ServiceStatus` messages around the window: the deadline-miss fraction (Δmisses /
  (Δcycles + Δskipped)) and the mean tick [µs] (Δ(mean · cycles) / Δcycles);
- F/T sample → set-point latency (`RobotState.latency_s` while tracking, each new value once): median, p99;
and beside them each node's tick in `orbitemu simulate` (the same nodes timed in-process on the simulated clock).

Usage: .venv/bin/python bench/live_cpu.py [--seconds 60] [--warmup 6] [--rounds 1] [--browser] [--up-args='--nice 0']
       [--env ZENOH_RUNTIME='(rx: (handover: app), ...)'] [--env ORBITEMU_SUBSCRIPTIONS=drained]
       [--variant-seconds 30] [--modes per-process,one-process]
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.interfaces import codec
from services.interfaces.keys import Keys
from services.interfaces.messages import OdsControlReply, OdsControlRequest, RobotState, ServiceStatus
from services.runtime.zenoh_bus import ZenohOptions, make_config, query

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
LOOPS = ("ftsensor/ft_1", "ftsensor/ft_2", "ods/ods", "controller/robot_1", "controller/robot_2")
PERIOD_S = 0.002


def free_port() -> int:
    """A free loopback port."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def threads(pid: int) -> dict[int, tuple[str, int, int]]:
    """tid → (name, CPU time [ns], context switches) of every thread of `pid` (threads that ended are absent)."""
    out: dict[int, tuple[str, int, int]] = {}
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return out
    for tid in tids:
        base = f"/proc/{pid}/task/{tid}"
        try:
            run_ns = int(Path(f"{base}/schedstat").read_text().split()[0])
            name = Path(f"{base}/comm").read_text().strip()
            status = Path(f"{base}/status").read_text()
        except OSError:
            continue
        sw = sum(int(m) for m in re.findall(r"(?:non)?voluntary_ctxt_switches:\s+(\d+)", status))
        out[tid] = (name, run_ns, sw)
    return out


def comm(pid: int) -> str:
    """A process's name ("" if gone)."""
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


def descendants(root: int) -> list[int]:
    """Every process below `root` (from /proc's parent links)."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except OSError:
                continue
    out, frontier = [], [root]
    while frontier:
        kids = [p for p, pp in parent.items() if pp in frontier]
        out += kids
        frontier = kids
    return out


@dataclass
class Window:
    """What one configuration measured."""

    label: str
    seconds: float = 0.0
    processes: dict[str, tuple[float, int, float]] = field(default_factory=dict)  # name → (CPU %, threads, cs/s)
    main_us_per_period: float = 0.0
    main_cs_per_s: float = 0.0
    #: node → (miss %, mean tick µs, due, ticks run)
    loops: dict[str, tuple[float, float, int, int]] = field(default_factory=dict)
    latency: dict[str, tuple[float, float, int]] = field(default_factory=dict)  # robot → (median, p99 ms, n)
    load: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ticks_per_s: float = 0.0
    shares: dict[str, str] = field(default_factory=dict)  # process → nice, slice, autogroup nice


def share(pid: int) -> str:
    """How the kernel shares the CPU with a process: its main thread's nice value and slice, its session's
    autogroup nice (what `--nice` / `--slice-us` set)."""
    try:
        nice = os.getpriority(os.PRIO_PROCESS, pid)
        sched = Path(f"/proc/{pid}/sched").read_text()
        sl = next((int(x.split(":")[1]) for x in sched.splitlines() if x.startswith("se.slice")), 0)
        group = Path(f"/proc/{pid}/autogroup").read_text().split("nice")[-1].strip()
    except (OSError, ValueError):
        return "?"
    return f"nice {nice}, slice {sl / 1e3:.0f} µs, autogroup nice {group}"


def measure(mode: str, extra_env: dict[str, str], seconds: float, warmup: float, browser: bool,
            up_args: tuple[str, ...] = ()) -> Window:
    """Run one configuration and measure its steady-state window."""
    port = free_port()
    argv = [sys.executable, "-m", "services.cli", "up", "collision", "--no-start", "--quiet", "--zenoh-port",
            str(port)]
    argv += ["--dashboard-port", str(free_port())] if browser else ["--headless"]
    if mode == "one-process":
        argv.append("--one-process")
    argv += up_args
    env = {**os.environ, **extra_env}
    label = (mode + (" + dashboard + chromium" if browser else "") + "".join(f" {k}={v}" for k, v in extra_env.items())
             + (f" [up {' '.join(up_args)}]" if up_args else ""))
    up = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          start_new_session=True, env=env)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(up.stdout), daemon=True).start()  # type: ignore[arg-type]
    keys = Keys()
    status: dict[str, ServiceStatus] = {}
    lat: dict[str, list[float]] = {}
    last_lat: dict[str, float] = {}
    window = [False]

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if "/robot/" in key:
            m = codec.decode(sample.payload.to_bytes(), RobotState)
            if window[0] and m.mode == "tracking" and m.latency_s and m.latency_s != last_lat.get(m.robot_id):
                last_lat[m.robot_id] = m.latency_s
                lat.setdefault(m.robot_id, []).append(m.latency_s)
        else:
            st = codec.decode(sample.payload.to_bytes(), ServiceStatus)
            status[f"{st.service}/{st.id}"] = st

    pw = page = None
    try:
        deadline = time.monotonic() + 180
        while not any("all services alive" in x for x in lines):
            if time.monotonic() > deadline or up.poll() is not None:
                raise RuntimeError("services did not come up:\n" + "".join(lines[-30:]))
            time.sleep(0.05)
        pids = {m.group(1): int(m.group(2)) for x in lines if (m := re.search(r"child=(\S+) pid=(\d+)", x))}
        if browser:
            url = ""
            while not url and time.monotonic() < deadline:
                url = next((m.group(1) for x in lines if (m := re.search(r"dashboard: (http://\S+)", x))), "")
                time.sleep(0.05)
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            chromium = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = chromium.new_page(viewport={"width": 1200, "height": 800})
            page.goto(url, timeout=120_000)
        with zenoh.open(make_config(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)))) as z:
            # only what is measured (publishers skip streams nobody subscribes to)
            z.declare_subscriber(keys.robot_state("*"), on_sample)
            z.declare_subscriber(keys.status("*", "*"), on_sample)
            time.sleep(0.5)
            reply = query(z, keys.ods_control, OdsControlRequest(command="start"), OdsControlReply, 5.0)[0]
            if not reply.ok:
                raise RuntimeError(f"start refused: {reply.message}")
            time.sleep(warmup)
            procs = {name: pid for name, pid in pids.items()}
            if browser:  # this bench's own chromium (the descendants of this process), nobody else's
                procs.update({f"chromium/{p}": p for p in descendants(os.getpid()) if "chrom" in comm(p)})
            s0 = {k: v for k, v in status.items()}
            t0 = time.monotonic()
            th0 = {n: threads(p) for n, p in procs.items()}
            window[0] = True
            time.sleep(seconds)
            window[0] = False
            th1 = {n: threads(p) for n, p in procs.items()}
            t1 = time.monotonic()
            s1 = {k: v for k, v in status.items()}
        w = Window(label, t1 - t0, load=os.getloadavg())
        w.shares = {name: share(pid) for name, pid in pids.items()}
        dt = t1 - t0
        chrome = [0.0, 0, 0.0]
        for n in procs:
            a, b = th0[n], th1[n]
            cpu = sum(b[t][1] - a.get(t, (b[t][0], 0, 0))[1] for t in b) / 1e9 / dt * 100
            cs = sum(b[t][2] - a.get(t, (b[t][0], 0, 0))[2] for t in b) / dt
            if n.startswith("chromium/"):
                chrome[0] += cpu
                chrome[1] += len(b)
                chrome[2] += cs
            else:
                w.processes[n] = (cpu, len(b), cs)
        if browser:
            w.processes["chromium (all)"] = (chrome[0], int(chrome[1]), chrome[2])
        main = pids["host"] if mode == "one-process" else pids["controller/robot_1"]
        name = "host" if mode == "one-process" else "controller/robot_1"
        a, b = th0[name][main], th1[name][main]
        w.main_us_per_period = (b[1] - a[1]) / 1e3 / (dt / PERIOD_S)
        w.main_cs_per_s = (b[2] - a[2]) / dt
        for node in LOOPS:
            x, y = s0.get(node), s1.get(node)
            if x is None or y is None:
                continue
            sk = int(y.details.get("loop_skipped", 0)) - int(x.details.get("loop_skipped", 0))  # type: ignore
            cyc = y.cycles - x.cycles
            due = cyc + sk
            tick = (float(y.details["loop_mean_tick_ms"]) * y.cycles  # type: ignore[arg-type]
                    - float(x.details["loop_mean_tick_ms"]) * x.cycles) / max(cyc, 1) * 1e3  # type: ignore
            w.loops[node] = (100.0 * (y.deadline_misses - x.deadline_misses) / max(due, 1), tick, due, cyc)
        w.ticks_per_s = w.loops.get("controller/robot_1", (0.0, 0.0, 0, 0))[3] / dt
        for robot, xs in sorted(lat.items()):
            arr = np.array(xs) * 1e3
            w.latency[robot] = (float(np.median(arr)), float(np.percentile(arr, 99)), int(arr.size))
        return w
    finally:
        if page is not None and pw is not None:
            try:
                pw.stop()
            except Exception:  # the browser may already be gone
                pass
        os.killpg(up.pid, signal.SIGTERM)
        try:
            up.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(up.pid, signal.SIGKILL)


def simulate_ticks(seconds: float = 4.0) -> dict[str, float]:
    """Mean CPU µs per tick of each node kind in `orbitemu simulate collision` (the same nodes, in-process), and
    the simulating thread's CPU per period; CPU time, not wall time, so the comparison with the live threads'
    `/proc` counters holds on a loaded machine."""
    from services.sim import Simulation

    sim = Simulation.of("collision")
    cost: dict[str, list[float]] = {}
    for slot in sim._slots:
        node = slot.node
        kind = node.service
        orig = node.tick

        def timed(now_ns: int, _orig=orig, _kind=kind) -> None:  # type: ignore[no-untyped-def]
            t = time.thread_time_ns()  # CPU time, as the live side's /proc counters (no preemption in it)
            _orig(now_ns)
            cost.setdefault(_kind, []).append((time.thread_time_ns() - t) / 1e3)

        node.tick = timed  # type: ignore[method-assign]
    t0 = time.thread_time()
    sim.run(seconds)
    cpu = time.thread_time() - t0
    sim.close()
    out = {k: float(np.mean(v[len(v) // 4:])) for k, v in cost.items()}  # past the warm-up and the first contact
    out["main thread per period"] = cpu / ((seconds + 0.5) / PERIOD_S) * 1e6
    return out


def report(w: Window) -> None:
    """Print one configuration's numbers."""
    print(f"\n== {w.label}  ({w.seconds:.1f} s window, load average {w.load[0]:.1f} {w.load[1]:.1f} {w.load[2]:.1f})")
    total = sum(c for n, (c, _, _) in w.processes.items() if not n.startswith(("chromium", "dashboard")))
    print(f"   the 500 Hz services' CPU {total:.0f} % of a core (the dashboard and the browser listed, not summed)")
    for n, (cpu, nt, cs) in sorted(w.processes.items()):
        print(f"   {n:22} {cpu:6.1f} % CPU  {nt:3d} threads  {cs:7.0f} context switches/s")
    for n, text in sorted(w.shares.items()):
        print(f"   {n:22} {text}")
    per_tick = w.main_us_per_period * 500.0 / w.ticks_per_s if w.ticks_per_s else 0.0
    print(f"   main thread of robot_1's process: {w.main_us_per_period:.0f} µs CPU per 2 ms period "
          f"({per_tick:.0f} µs per controller tick run: {w.ticks_per_s:.0f} ticks/s), "
          f"{w.main_cs_per_s:.0f} context switches/s")
    for node, (miss, tick, due, ran) in w.loops.items():
        print(f"   {node:22} deadline misses {miss:6.3f} % of {due} due ({due - ran} skipped)   "
              f"mean tick {tick:6.0f} µs (wall)")
    for robot, (med, p99, n) in w.latency.items():
        print(f"   latency {robot}: median {med:.2f} ms  p99 {p99:.2f} ms  (n={n})")


def main() -> int:
    """Run every configuration (alternating per round) and print the numbers."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="measured window [s]")
    ap.add_argument("--warmup", type=float, default=6.0, help="scenario seconds before the window (contact ≈ 3 s)")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--modes", default="per-process,one-process")
    ap.add_argument("--browser", action="store_true",
                    help="also run every mode with the dashboard and a headless chromium rendering it")
    ap.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                    help="also run every mode with this environment variable, e.g. ZENOH_RUNTIME='(...)' or "
                         "ORBITEMU_SUBSCRIPTIONS=drained (repeatable: one variant each)")
    ap.add_argument("--up-args", action="append", default=[], metavar="'ARGS'",
                    help="also run every mode (and with --browser, every mode with the browser) with these extra "
                         "`up` flags, e.g. --up-args='--nice 0 --slice-us 0' (repeatable: one variant each)")
    ap.add_argument("--variant-seconds", type=float, default=0.0,
                    help="window of the --env variants [s] (default: --seconds)")
    args = ap.parse_args()
    sims = simulate_ticks()
    print("orbitemu simulate collision, CPU µs per tick: " + ", ".join(f"{k} {v:.0f}" for k, v in sims.items()))
    modes = args.modes.split(",")
    Config = tuple[str, dict[str, str], bool, float, tuple[str, ...]]
    configs: list[Config] = [(m, {}, False, args.seconds, ()) for m in modes]
    if args.browser:
        configs += [(m, {}, True, args.seconds, ()) for m in modes]
    for extra in args.up_args:
        flags = tuple(extra.split())
        configs += [(m, {}, False, args.seconds, flags) for m in modes]
        if args.browser:
            configs += [(m, {}, True, args.seconds, flags) for m in modes]
    for item in args.env:
        key, sep, value = item.partition("=")
        if not sep:
            ap.error(f"--env {item!r}: expected KEY=VALUE")
        configs += [(m, {key: value}, False, args.variant_seconds or args.seconds, ()) for m in modes]
    for k in range(args.rounds):
        for mode, env, browser, seconds, flags in (configs if k % 2 == 0 else configs[::-1]):
            try:
                report(measure(mode, env, seconds, args.warmup, browser, flags))
            except Exception as err:  # one configuration failing (e.g. a Zenoh runtime too small) is a result
                print(f"\n== {mode} {env} {'+ browser' if browser else ''}: FAILED: {err}")
    print(f"\n{os.cpu_count()} cores; a shared machine: compare the configurations of one run, not across runs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
