"""`orbitemu host`: several nodes of a scenario (all of them, or a machine's set) in ONE live process.

The same node classes, built by the same functions as their own services (`make_node` of `orbitemu ods`,
`controller`, `ftsensor`), share one Zenoh session (`HostBus`: they hand each other their messages in-process, as
in `orbitemu simulate`, and publish them to the other processes over Zenoh) and tick on one real-time loop, each on
its own phase (`PhasedLoop`: sensors, then the ODS, then the controllers, event-driven within the period). Every
node keeps its own liveliness token, status, queryables and e-stop latch, so the dashboard, the recorder,
`orbitemu ctl`, the supervisor and the other machine see exactly the services they see from separate processes.

What it saves (docs/benchmarks.md): per message, the encoding, the Zenoh hand-over and the Python callback thread
between nodes of one machine; per machine, four sets of Zenoh threads and interpreter start-ups. What it gives up:
process isolation — a crash of one node stops all of them (the supervisor or systemd then restarts the whole set;
the controllers hold on the way down). `orbitemu up --one-process` runs a scenario this way; the per-service
processes stay the default.
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import msgspec

from services.interfaces.keys import Keys
from services.interfaces.tomlconfig import ConfigError, load
from services.plan import Overrides, RunPlan, load_plan
from services.runtime.host_bus import HostBus
from services.runtime.phased_loop import PhasedEntry, PhasedLoop
from services.runtime.sdnotify import SdNotify
from services.runtime.service import (
    Node,
    ServiceConfig,
    StatusPublisher,
    add_share_args,
    add_zenoh_args,
    drained_subscriptions,
    install_stop_signals,
    lock_memory,
    normal_share,
    set_realtime,
    setup_logging,
    zenoh_options,
)
from services.runtime.zenoh_log import init_zenoh_log, log_session

log = logging.getLogger("orbitemu.host")

#: The node services a host can run, in the order of their phase on the grid (a period's data flow).
HOSTED = ("ftsensor", "ods", "controller")


@dataclass(frozen=True)
class Selection:
    """Which nodes of the run plan this host runs: `--only SERVICE` or `--only SERVICE/ID` (repeatable); none =
    every node of the scenario."""

    only: tuple[str, ...] = ()

    def pick(self, children: list[tuple[str, str]]) -> list[tuple[str, str]]:
        """The selected (service, id) pairs, in phase order (sensors, ODS, controllers); unknown names raise."""
        for item in self.only:
            service, _, ident = item.partition("/")
            if service not in HOSTED:
                raise ValueError(f"--only {item}: service must be one of {', '.join(HOSTED)}")
            if ident and (service, ident) not in children:
                raise ValueError(f"--only {item}: the scenario has no {service} {ident!r} "
                                 f"(it has {', '.join(f'{s}/{i}' for s, i in children)})")
        chosen = [(s, i) for s, i in children
                  if not self.only or s in self.only or f"{s}/{i}" in self.only]
        return sorted(chosen, key=lambda c: HOSTED.index(c[0]))


def node_args(service: str, ident: str, plan: RunPlan, can_emulator: bool, require_recorder: bool,
              seed: int) -> argparse.Namespace:
    """The service flags `make_node` of `service` reads, as `orbitemu up` would pass them to its own process."""
    emulated = [s for s, sp in plan.sensors.items() if sp.backend == "can"] if can_emulator else []
    if service == "ods":
        return argparse.Namespace(sensor_backend=[(s, "can_emulator") for s in emulated] or None,
                                  require_recorder=require_recorder, start=False)
    if service == "controller":
        return argparse.Namespace(backend="")
    return argparse.Namespace(backend="can" if ident in emulated else "", can_emulator=ident in emulated, seed=seed)


def make_hosted_node(bus: HostBus, service: str, cfg: ServiceConfig, args: argparse.Namespace) -> Node:
    """Build one node with its own service's `make_node` (imported here: a host loads only what it runs)."""
    if service == "ods":
        from services.ods.service import make_node as make_ods
        return make_ods(bus, cfg, args)
    if service == "controller":
        from services.controller.service import make_node as make_controller
        return make_controller(bus, cfg, args)
    from services.ftsensor.service import make_node as make_sensor
    return make_sensor(bus, cfg, args)


def parser() -> argparse.ArgumentParser:
    """The flags of `orbitemu host`."""
    p = argparse.ArgumentParser(prog="orbitemu host", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="", metavar="FILE.toml",
                   help="host config file (a service config: scenario, lab, key_prefix, [zenoh], [options])")
    p.add_argument("--scenario", default="", help="scenario name (scenarios/) or path")
    p.add_argument("--lab", default="", help="lab calibration name (deploy/labs/) or path; default: the scenario's")
    p.add_argument("--only", action="append", default=[], metavar="SERVICE[/ID]",
                   help="run only these nodes (repeatable): ods, controller, ftsensor, or one of them by id, e.g. "
                        "--only controller --only ftsensor for a control computer; default every node")
    p.add_argument("--key-prefix", default="", help="Zenoh key prefix (default emu)")
    p.add_argument("--log-level", default="", help="debug, info, warning, error (default info)")
    p.add_argument("--log-format", default="", choices=["", "logfmt", "json"], help="log line format")
    p.add_argument("--rt-priority", type=int, default=0, metavar="1-99",
                   help="run every thread with SCHED_FIFO at this priority and lock the memory (0 = off)")
    add_share_args(p)
    p.add_argument("--time-driven", action="store_true",
                   help="tick every node only at its fixed phase, never early on arriving data")
    p.add_argument("--can-emulator", action="store_true",
                   help="every `can` sensor talks CAN to an in-process ATI device emulator (as `orbitemu up`)")
    p.add_argument("--require-recorder", action="store_true",
                   help="the ODS refuses start/resume without a live recorder (`up --record` passes it)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated sensor noise")
    add_zenoh_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the selected nodes in this process until SIGINT/SIGTERM. Returns the exit code."""
    args = parser().parse_args(argv)
    try:
        cfg = load(Path(args.config), ServiceConfig) if args.config else ServiceConfig()
        cfg = msgspec.structs.replace(
            cfg, scenario=args.scenario or cfg.scenario, lab=args.lab or cfg.lab,
            key_prefix=args.key_prefix or cfg.key_prefix, log_level=args.log_level or cfg.log_level,
            log_format=args.log_format or cfg.log_format)
    except ConfigError as err:
        print(f"orbitemu host: config error: {err}", file=sys.stderr)
        return 2
    try:
        setup_logging("host", os.uname().nodename, cfg.log_level, cfg.log_format)
        keys = Keys(cfg.key_prefix)
        if not cfg.scenario:
            raise ValueError("no scenario: pass --scenario NAME|PATH or set `scenario` in the config file")
        overrides = Overrides(require_recorder=bool(args.require_recorder))
        plan = load_plan(cfg.scenario, cfg.lab, overrides)
        chosen = Selection(tuple(args.only)).pick(plan.children())
    except (ConfigError, FileNotFoundError, KeyError, ValueError) as err:
        print(f"orbitemu host: {str(err).strip(chr(34))}", file=sys.stderr)
        return 2
    if not chosen:
        print("orbitemu host: nothing to run (the scenario has none of the --only nodes)", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_signals(stop)
    init_zenoh_log()
    opts = zenoh_options(args, cfg)
    try:
        bus = HostBus(opts, keys, drained=drained_subscriptions())
    except Exception as err:  # zenoh raises its own error type
        log.error("cannot open the Zenoh session", extra={"error": str(err)})
        return 3
    links = log_session(bus.session, opts)  # noqa: F841 - kept alive: logs every link up/down
    notify = SdNotify()
    nodes: list[tuple[str, str, Node]] = []
    try:
        try:
            for service, ident in chosen:
                ncfg = msgspec.structs.replace(cfg, id=ident if service != "ods" else "")
                nargs = node_args(service, ident, plan, args.can_emulator, args.require_recorder, args.seed)
                nodes.append((service, ident, make_hosted_node(bus, service, ncfg, nargs)))
        except (ConfigError, FileNotFoundError, KeyError, ValueError) as err:
            log.error("cannot start", extra={"error": str(err).strip('"')})
            return 2
        gc.collect()
        gc.freeze()  # everything built so far is long-lived (see run_node_service)
        problem = set_realtime(args.rt_priority)
        if not args.rt_priority and os.sched_getscheduler(0) == os.SCHED_FIFO:
            problem = lock_memory()  # real-time given by systemd (CPUSchedulingPolicy=fifo): lock memory too
        if problem:
            log.warning(problem)
        for problem in normal_share(args, True):  # the loop runs on this thread
            log.warning(problem)
        loop = PhasedLoop([PhasedEntry(f"{s}/{i}", n.tick, round(1e9 / n.rate_hz), round((n.phase_s or 0.0) * 1e9))
                           for s, i, n in nodes])
        statuses = []
        for (_service, _ident, node), entry in zip(nodes, loop.entries, strict=True):
            status = StatusPublisher(bus, keys, node, entry.stats)
            statuses.append(status)
            sources = [] if args.time_driven else list(node.wake_sources())
            for holder in sources:
                bus.wake_on(holder, loop.wake)
            if sources:
                entry.ready = node.ready
            entry.tick = _ticker(bus, node, status)
        last_poll = [0]

        def before_tick(mono_ns: int) -> None:
            bus.drain()
            if mono_ns - last_poll[0] >= 500_000:  # queries of every node, at most every 0.5 ms
                last_poll[0] = mono_ns
                bus.poll_queries()
            notify.ping(mono_ns)

        loop.before_tick = before_tick
        for service, ident, _node in nodes:
            bus.announce_node(service, ident)  # alive = built and about to tick
        log.info("started", extra={"nodes": ",".join(f"{s}/{i}" for s, i, _ in nodes), "key_prefix": keys.prefix,
                                   "scheduling": "time-driven" if args.time_driven else "event-driven",
                                   "watchdog_s": notify.watchdog_s, "systemd_notify": notify.enabled})
        notify.ready(f"host: {len(nodes)} nodes ticking")
        loop.run(stop)
        notify.stopping()
        for status in statuses:
            status.maybe_publish(force=True)
        for e in loop.entries:
            s = e.stats
            log.info("stopped", extra={"node": e.name, "cycles": s.cycles, "overruns": s.overruns,
                                       "skipped": s.skipped, "deadline_misses": s.deadline_misses,
                                       "triggered": s.triggered, "max_lateness_ms": round(s.max_lateness_s * 1e3, 3)})
        return 0
    except Exception:
        log.exception("crashed")
        return 1
    finally:
        for _service, _ident, node in reversed(nodes):  # controllers first: they hold their robots
            try:
                node.close()
            except Exception:
                log.exception("close failed")
        bus.close()


def _ticker(bus: HostBus, node: Node, status: StatusPublisher) -> Callable[[int], None]:
    """One node's tick on the shared loop: the node at bus time, then its status when due."""
    clock = bus.clock

    def tick(_mono_ns: int) -> None:
        node.tick(clock.now_ns())
        status.maybe_publish()

    return tick
