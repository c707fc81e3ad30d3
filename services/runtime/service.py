"""The shape every orbitemu service shares: flags, TOML config, structured logs, liveliness, status, clean stop.

`orbitemu ods|controller|ftsensor|recorder|dashboard` all go through `run_node_service`: parse flags, load the
service's TOML config strictly, open the Zenoh bus (with the liveliness token), build the node, run it on a
fixed-rate loop (queries served and status published on the same thread), and stop cleanly on SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import ctypes
import faulthandler
import gc
import json
import logging
import os
import signal
import sys
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any

import msgspec

from services.interfaces.keys import Keys
from services.interfaces.messages import ServiceStatus, Time
from services.interfaces.tomlconfig import ConfigError, load
from services.runtime.bus import Bus, Inbox, Latest, Received
from services.runtime.fair_share import SLICE_MAX_US, SLICE_MIN_US, nice_flag, request_slice, set_nice, slice_flag
from services.runtime.loop import FixedRateLoop, LoopStats
from services.runtime.sdnotify import SdNotify
from services.runtime.zenoh_bus import ZenohBus, ZenohOptions, add_zenoh_args, options_from_args
from services.runtime.zenoh_log import init_zenoh_log, log_session

log = logging.getLogger("orbitemu")

STATUS_PERIOD_S = 0.5
#: The time slice a 500 Hz loop thread asks for under normal scheduling [µs] (`--slice-us`); 0 = the kernel's
#: (0.7–3 ms). Not shortened by default: side by side, 100 µs did not lower the misses (one process + browser
#: 6.7–9.0 % with it, 2.8–6.7 % without; headless within the CPU's own spread), a short slice is also taken away
#: sooner (docs/benchmarks.md, issue 19).
DEFAULT_SLICE_US = 0
#: A loop at this rate or faster asks for the short slice (the recorder's and dashboard's do not).
FAST_LOOP_HZ = 100.0


class ZenohSection(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """`[zenoh]` of a service config."""

    #: [] = not given: the Zenoh file's endpoints, or loopback only without a file
    listen: list[str] = msgspec.field(default_factory=list)
    connect: list[str] = msgspec.field(default_factory=list)
    config: str = ""
    lease_ms: Annotated[int, msgspec.Meta(ge=100, le=60_000)] = 1000
    #: this process's TLS identity: certificate (common name = its access-control subject) and private key
    certificate: str = ""
    private_key: str = ""


class ServiceConfig(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """A service's TOML config (every key optional; flags override)."""

    scenario: str = ""
    lab: str = ""
    id: str = ""
    key_prefix: str = "emu"
    log_level: str = "info"
    log_format: str = "logfmt"
    zenoh: ZenohSection = msgspec.field(default_factory=ZenohSection)
    options: dict[str, Any] = msgspec.field(default_factory=dict)


# ---------------------------------------------------------------------------------------------------------------
# Structured logging
# ---------------------------------------------------------------------------------------------------------------

_STD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}


class LogfmtFormatter(logging.Formatter):
    """`ts=… level=… logger=… msg="…" key=value…` — greppable, one event a line."""

    def __init__(self, service: str, ident: str, as_json: bool = False) -> None:
        super().__init__()
        self.service, self.ident, self.as_json = service, ident, as_json

    def format(self, record: logging.LogRecord) -> str:
        """One line per record, with any `extra=` fields."""
        fields: dict[str, Any] = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "service": self.service,
            "id": self.ident,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        fields.update({k: v for k, v in vars(record).items() if k not in _STD})
        if record.exc_info:
            fields["exc"] = self.formatException(record.exc_info)
        if self.as_json:
            return json.dumps(fields, default=str)
        parts = []
        for k, v in fields.items():
            s = str(v)
            parts.append(f"{k}={json.dumps(s)}" if (not s or any(c in s for c in ' "=\n')) else f"{k}={s}")
        return " ".join(parts)


def setup_logging(service: str, ident: str, level: str = "info", fmt: str = "logfmt") -> None:
    """Configure the root logger for a service process (stderr)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(LogfmtFormatter(service, ident, as_json=(fmt == "json")))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    lvl = logging.getLevelName(level.upper())
    if not isinstance(lvl, int):
        raise ValueError(f"--log-level {level!r}: allowed debug, info, warning, error")
    root.setLevel(lvl)


# ---------------------------------------------------------------------------------------------------------------
# Nodes
# ---------------------------------------------------------------------------------------------------------------


class Node(ABC):
    """A service's logic, transport-agnostic: ticked at `rate_hz` by a live loop or by the simulation."""

    service: str = "node"
    ident: str = "node"
    rate_hz: float = 100.0
    #: Offset of this node's ticks on the shared time grid [s] (sensor < ODS < controller; see FixedRateLoop).
    phase_s: float | None = None

    @abstractmethod
    def tick(self, now_ns: int) -> None:
        """One cycle at bus-clock time `now_ns`."""

    def wake_sources(self) -> Sequence[Latest[Any] | Inbox[Any]]:
        """Subscriptions whose deliveries may start this period's tick early (live, event-driven); [] = none."""
        return []

    def ready(self, period_start_ns: int) -> bool:
        """True once the data this period's tick waits for has arrived (message stamps ≥ `period_start_ns`, the
        wall-clock start of the current period). Only asked when `wake_sources` is not empty."""
        return False

    def status(self) -> tuple[str, str, dict[str, float | int | str | bool]]:
        """(state, message, details) for the periodic status message."""
        return "running", "", {}

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release hardware, hold robots; called once on shutdown."""


def arrived_this_period(rec: Received | None, period_start_ns: int, rate_hz: float) -> bool:
    """True if the message in `rec` was stamped in the current period (its `timestamp` ≥ the period's wall-clock
    start, less a quarter period for the clock offset between two synchronised lab machines)."""
    if rec is None:
        return False
    return rec.msg.timestamp.to_ns() >= period_start_ns - round(0.25e9 / rate_hz)


class StatusPublisher:
    """Publishes a node's `ServiceStatus` every `period_s` (called from the node thread)."""

    def __init__(self, bus: Bus, keys: Keys, node: Node, stats: LoopStats | None, period_s: float = STATUS_PERIOD_S):
        self.node, self.stats, self.bus = node, stats, bus
        self.pub = bus.publisher(keys.status(node.service, node.ident))
        self.period_ns = round(period_s * 1e9)
        self._next = 0

    def maybe_publish(self, force: bool = False) -> None:
        """Publish if the period elapsed (or `force`)."""
        now = self.bus.clock.now_ns()
        if not force and now < self._next:
            return
        self._next = now + self.period_ns
        state, message, details = self.node.status()
        rejections = getattr(self.bus, "rejections", None)
        if rejections is not None:  # refused inputs of the whole process: per key, with the last reason
            details = {**details, **rejections.details()}
            rejections.log_counts()
        s = self.stats
        self.pub.put(
            ServiceStatus(
                timestamp=Time.from_ns(now),
                service=self.node.service,
                id=self.node.ident,
                state=state,
                message=message,
                loop_hz=s.rate_hz if s else self.node.rate_hz,
                cycles=s.cycles if s else 0,
                overruns=s.overruns if s else 0,
                max_lateness_s=s.max_lateness_s if s else 0.0,
                deadline_misses=s.deadline_misses if s else 0,
                details=details if not s else {
                    **details, "loop_skipped": s.skipped, "loop_triggered": s.triggered,
                    "loop_max_tick_ms": round(s.max_tick_s * 1e3, 3),
                    "loop_mean_tick_ms": round(s.mean_tick_s * 1e3, 3),
                    "loop_lateness_hist": "/".join(map(str, s.lateness_hist)),
                },
            )
        )


# ---------------------------------------------------------------------------------------------------------------
# The common entry point
# ---------------------------------------------------------------------------------------------------------------


def base_parser(prog: str, description: str, needs_id: bool) -> argparse.ArgumentParser:
    """The flags every service has."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--config", default="", metavar="FILE.toml", help="service config file (TOML; flags override)")
    p.add_argument("--scenario", default="", help="scenario name (scenarios/) or path")
    p.add_argument("--lab", default="", help="lab calibration name (deploy/labs/) or path; default: the scenario's")
    if needs_id:
        p.add_argument("--id", default="", help="which robot/sensor of the scenario this process serves")
    p.add_argument("--key-prefix", default="", help="Zenoh key prefix (default emu)")
    p.add_argument("--log-level", default="", help="debug, info, warning, error (default info)")
    p.add_argument("--log-format", default="", choices=["", "logfmt", "json"], help="log line format")
    p.add_argument("--rt-priority", type=int, default=0, metavar="1-99",
                   help="run every thread with SCHED_FIFO at this priority and lock the memory (needs root or "
                        "CAP_SYS_NICE + CAP_IPC_LOCK; 0 = off)")
    add_share_args(p)
    p.add_argument("--time-driven", action="store_true",
                   help="tick only at the fixed phase of the time grid, never early on arriving data")
    add_zenoh_args(p)
    return p


def add_share_args(p: argparse.ArgumentParser) -> None:
    """`--nice` and `--slice-us`: the process's share of the CPU under normal scheduling (`normal_share`)."""
    p.add_argument("--nice", type=nice_flag, default=0, metavar="-20..19",
                   help="normal scheduling: this process's nice value, for its threads and its session's autogroup "
                        "(below 0 needs root or CAP_SYS_NICE; 0 = leave as started; default %(default)s)")
    p.add_argument("--slice-us", type=slice_flag, default=DEFAULT_SLICE_US, metavar="US",
                   help=f"normal scheduling: the time slice a 500 Hz loop thread asks the kernel for "
                        f"(Linux ≥ 6.12; {SLICE_MIN_US}-{SLICE_MAX_US}; 0 = the kernel's, the default)")


def normal_share(args: argparse.Namespace, fast_loop: bool) -> list[str]:
    """Under normal scheduling, the process's nice value (`--nice`) and, for a fast loop on the calling thread,
    its time slice (`--slice-us`): services/runtime/fair_share.py. Returns what could not be set."""
    problems = []
    if args.nice and (msg := set_nice(args.nice)):
        problems.append(msg)
    if not fast_loop and args.slice_us:
        problems.append(f"--slice-us {args.slice_us} ignored: it is for 500 Hz loops, this one runs slower")
    elif fast_loop and (msg := request_slice(args.slice_us)):
        problems.append(msg)
    return problems


def set_realtime(priority: int) -> str:
    """Real-time scheduling for the fixed-rate loop (SCHED_FIFO): removes most wake-up jitter on a busy machine
    (docs/stack_facts.md: Zenoh p99 from tens of ms to ≈ 0.25 ms). Returns "" or why it could not be set."""
    if priority <= 0:
        return ""
    if not 1 <= priority <= 99:
        return f"--rt-priority {priority}: allowed 1-99"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError, AttributeError) as err:
        return f"SCHED_FIFO {priority} not permitted ({err}); running with normal scheduling"
    # Every thread of the process, as systemd's CPUSchedulingPolicy=fifo gives them: Zenoh's I/O threads carry
    # the loop's input and output, a normal-priority I/O thread would be preempted by other processes' loops.
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = []
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except OSError:  # a thread that just ended
            pass
    return lock_memory()


def lock_memory() -> str:
    """mlockall(MCL_CURRENT | MCL_FUTURE): the loop's pages can no longer be reclaimed and faulted back in the
    middle of a cycle (a real-time loop's classic stall). Returns "" or why it could not be done."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(1 | 2) != 0:  # MCL_CURRENT | MCL_FUTURE
            return f"mlockall failed ({os.strerror(ctypes.get_errno())}); memory stays swappable/reclaimable"
    except (OSError, AttributeError) as err:
        return f"mlockall unavailable ({err})"
    return ""


def resolve_config(args: argparse.Namespace) -> ServiceConfig:
    """The service config: file (strict) with flags on top."""
    cfg = load(Path(args.config), ServiceConfig) if args.config else ServiceConfig()
    return msgspec.structs.replace(
        cfg,
        scenario=args.scenario or cfg.scenario,
        lab=args.lab or cfg.lab,
        id=getattr(args, "id", "") or cfg.id,
        key_prefix=args.key_prefix or cfg.key_prefix,
        log_level=args.log_level or cfg.log_level,
        log_format=args.log_format or cfg.log_format,
    )


def zenoh_options(args: argparse.Namespace, cfg: ServiceConfig) -> ZenohOptions:
    """Zenoh options from the config's [zenoh] with the flags on top."""
    base = ZenohOptions(
        listen=tuple(cfg.zenoh.listen), connect=tuple(cfg.zenoh.connect), config_file=cfg.zenoh.config,
        lease_ms=cfg.zenoh.lease_ms, tls_certificate=cfg.zenoh.certificate, tls_private_key=cfg.zenoh.private_key,
    )
    return options_from_args(args, base)


def install_stop_signals(stop: threading.Event) -> None:
    """SIGINT/SIGTERM set `stop` (the loop ends, the node closes, the session closes); SIGUSR1 writes every
    thread's Python stack to stderr (the journal under systemd) and the service goes on: where a hung service
    hangs (`kill -USR1 PID`, docs/fault_tolerance.md)."""

    def handler(signum: int, _frame: object) -> None:
        log.info("stop requested", extra={"signal": signal.Signals(signum).name})
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    faulthandler.register(signal.SIGUSR1, file=sys.stderr, all_threads=True, chain=False)


def drained_subscriptions() -> bool:
    """`ORBITEMU_SUBSCRIPTIONS=drained`: the node's subscriptions feed Zenoh channels drained by the loop thread
    (`ZenohBus.drain`) instead of a Python callback thread each (measured in docs/benchmarks.md)."""
    value = os.environ.get("ORBITEMU_SUBSCRIPTIONS", "callbacks").strip().lower()
    if value not in ("callbacks", "drained"):
        raise ValueError(f"ORBITEMU_SUBSCRIPTIONS={value!r}: allowed callbacks, drained")
    return value == "drained"


def run_node_service(
    prog: str,
    description: str,
    service: str,
    make_node: Callable[[ZenohBus, ServiceConfig, argparse.Namespace], Node],
    argv: list[str] | None = None,
    needs_id: bool = True,
    extra_args: Callable[[argparse.ArgumentParser], None] | None = None,
) -> int:
    """Parse, configure, run a node on a fixed-rate loop until SIGINT/SIGTERM. Returns the exit code."""
    parser = base_parser(prog, description, needs_id)
    if extra_args:
        extra_args(parser)
    args = parser.parse_args(argv)
    try:
        cfg = resolve_config(args)
    except ConfigError as err:
        print(f"{prog}: config error: {err}", file=sys.stderr)
        return 2
    ident = cfg.id or service
    try:
        setup_logging(service, ident, cfg.log_level, cfg.log_format)
        keys = Keys(cfg.key_prefix)
    except ValueError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    install_stop_signals(stop)
    init_zenoh_log()
    opts = zenoh_options(args, cfg)
    try:
        bus = ZenohBus(opts, keys, service, ident, announce=False, drained=drained_subscriptions())
    except Exception as err:  # zenoh raises its own error type
        log.error("cannot open the Zenoh session", extra={"error": str(err)})
        return 3
    links = log_session(bus.session, opts)  # noqa: F841 - kept alive: logs every link up/down
    notify = SdNotify()
    node: Node | None = None
    try:
        try:
            node = make_node(bus, cfg, args)
        except (ConfigError, FileNotFoundError, KeyError, ValueError) as err:
            log.error("cannot start", extra={"error": str(err).strip('"')})
            return 2
        # Everything built at start-up (models, sessions, imports) is long-lived: freeze it out of the garbage
        # collector, so a collection scans only what the loop allocates and never stalls a 500 Hz loop for tens
        # of milliseconds walking the whole heap.
        gc.collect()
        gc.freeze()
        problem = set_realtime(args.rt_priority)
        if not args.rt_priority and os.sched_getscheduler(0) == os.SCHED_FIFO:
            problem = lock_memory()  # real-time given by systemd (CPUSchedulingPolicy=fifo): lock memory too
        if problem:
            log.warning(problem)
        for problem in normal_share(args, node.rate_hz >= FAST_LOOP_HZ):
            log.warning(problem)
        bus.announce()  # alive = built and about to tick (peers gate their start on it)
        loop = FixedRateLoop(node.rate_hz, phase_s=node.phase_s)
        status = StatusPublisher(bus, keys, node, loop.stats)
        wake: threading.Event | None = None
        sources = [] if args.time_driven else node.wake_sources()
        if sources:
            wake = threading.Event()
            for holder in sources:
                bus.wake_on(holder, wake)
        log.info("started", extra={"rate_hz": node.rate_hz, "key_prefix": keys.prefix,
                                   "scheduling": "event-driven" if wake else "time-driven",
                                   "watchdog_s": notify.watchdog_s, "systemd_notify": notify.enabled})
        notify.ready(f"{service} {ident} ticking at {node.rate_hz:g} Hz")

        def tick(mono_ns: int) -> None:
            bus.drain()
            bus.poll_queries()
            node.tick(bus.clock.now_ns())
            status.maybe_publish()
            notify.ping(mono_ns)  # from the loop itself: a hung loop stops the pings, systemd restarts it

        loop.run(tick, stop, wake, node.ready if wake else None)
        notify.stopping()
        status.maybe_publish(force=True)
        log.info(
            "stopped",
            extra={"cycles": loop.stats.cycles, "overruns": loop.stats.overruns, "skipped": loop.stats.skipped,
                   "deadline_misses": loop.stats.deadline_misses, "triggered": loop.stats.triggered,
                   "max_lateness_ms": round(loop.stats.max_lateness_s * 1e3, 3)},
        )
        return 0
    except Exception:
        log.exception("crashed")
        return 1
    finally:
        if node is not None:
            try:
                node.close()
            except Exception:
                log.exception("close failed")
        bus.close()
