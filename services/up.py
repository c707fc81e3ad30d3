"""`orbitemu up [SCENARIO]`: every service of a scenario as its own process on this machine, supervised.

Topology (docs/architecture.md, docs/stack_facts.md): the supervisor's Zenoh session listens on the well-known endpoint
`tcp/127.0.0.1:PORT`; every child connects to it and also listens on its own loopback port, so gossip builds a
full mesh that survives any one process dying. Multicast scouting is off everywhere.

Supervision: the scenario starts only once every service it needs shows its liveliness token (unless
`--no-start`). If a child exits, the supervisor reports it, pauses the scenario through the ODS queryable (the
ODS also pauses by itself on the lost token, and the controllers hold on a stale target if the ODS is the one
that died), and keeps the others running: nothing runs half-blind. When every child has exited it exits too,
unless services started by hand (a replacement, a second `orbitemu ods`) are still connected through its
endpoint: it never pulls the well-known endpoint from under them. Ctrl-C / SIGTERM: stop the scenario, then
SIGTERM every child, SIGKILL what is left after a grace period.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import ctypes.util
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from services.interfaces.keys import Keys
from services.interfaces.messages import OdsCommand, OdsControlReply, OdsControlRequest, ServiceStatus, Time
from services.interfaces.tomlconfig import ConfigError
from services.plan import Overrides, RunPlan, load_plan
from services.runtime.fair_share import DASHBOARD_NICE, nice_flag, nice_permitted, slice_flag
from services.runtime.service import DEFAULT_SLICE_US, setup_logging
from services.runtime.zenoh_bus import QueryError, ZenohBus, ZenohOptions

log = logging.getLogger("orbitemu.up")

DEFAULT_SCENARIO = "collision"
STARTUP_TIMEOUT_S = 90.0
GRACE_S = 5.0


#: SCHED_FIFO priority of each 500 Hz service relative to `--rt-priority`: against the data flow, so the hop that
#: finishes a period's chain (the controller, whose set-point has a deadline) is never waiting for an earlier one.
RT_PRIORITY_OFFSET = {"controller": 0, "ods": -1, "ftsensor": -2, "host": 0}


#: `--rt-priority auto`: the priority used where SCHED_FIFO is permitted (the systemd units' value).
RT_AUTO_PRIORITY = 50
RT_AUTO = -1


def rt_priority_arg(text: str) -> int:
    """`--rt-priority`: "auto" (→ `RT_AUTO`), 0 (off) or a SCHED_FIFO priority 1–99."""
    if text.strip().lower() == "auto":
        return RT_AUTO
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected auto, 0 or a priority 1-99") from None
    if not 0 <= value <= 99:
        raise argparse.ArgumentTypeError(f"{value}: expected auto, 0 or a priority 1-99")
    return value


def rt_permitted(priority: int) -> bool:
    """True if this process may run a thread under SCHED_FIFO at `priority`: tried on the calling thread and
    undone at once (root, CAP_SYS_NICE, or an RLIMIT_RTPRIO ≥ priority)."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError:
        return False
    os.sched_setscheduler(0, policy, param)  # back to what it was (lowering is always allowed)
    return True


#: `--nice auto`: the one-process host's nice value where permitted. Its session then weighs ≈ 9× a nice-0 one
#: (a browser's), so the one loop that needs 1.3 ms of every 2 ms gets it first; per process (five sessions at
#: -10) the browser was left 16 % of a core, so auto leaves that mode at 0 (docs/benchmarks.md, issue 19).
NICE_ONE_PROCESS = -10
NICE_AUTO = 100


def up_nice_arg(text: str) -> int:
    """`--nice`: "auto" (→ `NICE_AUTO`) or a nice value -20..19."""
    if text.strip().lower() == "auto":
        return NICE_AUTO
    return nice_flag(text)


def resolve_nice(requested: int, one_process: bool, realtime: bool) -> int:
    """The nice value `up` passes to the 500 Hz process(es): auto → `NICE_ONE_PROCESS` for `--one-process` where
    permitted (logged either way), else 0; an explicit value as given (a child that may not set it says so)."""
    if realtime:
        if requested != NICE_AUTO:
            log.warning("--nice ignored: with --rt-priority the loops run under SCHED_FIFO, where nice values do "
                        "not apply")
        return 0
    if requested != NICE_AUTO:
        return requested
    if not one_process:
        return 0
    if nice_permitted(NICE_ONE_PROCESS):
        log.info("normal scheduling with priority", extra={"host_nice": NICE_ONE_PROCESS})
        return NICE_ONE_PROCESS
    log.info(f"normal scheduling at nice 0: nice {NICE_ONE_PROCESS} for the one-process loop needs root or "
             "CAP_SYS_NICE (with a browser on the same 2-core machine it then misses fewer deadlines, "
             "docs/benchmarks.md)")
    return 0


def resolve_rt_priority(requested: int) -> int:
    """The priority `up` passes on: `auto` becomes `RT_AUTO_PRIORITY` where permitted, else 0 with a warning —
    on a busy 2-core machine normal scheduling misses ≈ 10 % of the controllers' deadlines, SCHED_FIFO ≈ 0.1 %.
    Not the default: real-time services leave a browser on the same 2-core machine (the demo's dashboard) too
    little CPU — the dashboard's browser test took 80–133 s instead of 27–49 s."""
    if requested == 0:
        log.info("normal scheduling: the 500 Hz loops share the CPU with everything else on this machine (on a busy "
                 "2-core one they miss ~10 % of their deadlines); --rt-priority auto for SCHED_FIFO where permitted, "
                 "--one-process for one process instead of one per node (docs/benchmarks.md)")
    if requested != RT_AUTO:
        return requested
    if rt_permitted(RT_AUTO_PRIORITY):
        log.info("real-time scheduling", extra={"controllers": RT_AUTO_PRIORITY, "ods": RT_AUTO_PRIORITY - 1,
                                                "ftsensors": RT_AUTO_PRIORITY - 2})
        return RT_AUTO_PRIORITY
    log.warning("SCHED_FIFO not permitted for this user: the 500 Hz loops run with normal scheduling and will miss "
                "deadlines on a busy machine (run as root, give CAP_SYS_NICE, or set an rtprio limit; see README)")
    return 0


def free_port() -> int:
    """A free TCP port on loopback (bound and released; a race is possible but harmless: zenoh then fails loudly)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


#: prctl(2) option: the signal the kernel sends a process when its parent (the thread that forked it) dies.
PR_SET_PDEATHSIG = 1
_LIBC: ctypes.CDLL | None = None


def die_with_parent(parent_pid: int, sig: int = signal.SIGTERM) -> Callable[[], None]:
    """A `preexec_fn` making the child get `sig` when the supervisor dies, however it dies (SIGKILL included): a
    service never runs on unsupervised. SIGTERM, so that it stops cleanly — a controller holds its robot, the
    recorder finishes its file. The parent may die between the fork and the prctl: then the child exits at once.
    libc is loaded here, before the fork (nothing is loaded in the child)."""
    global _LIBC
    if _LIBC is None:
        _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    libc = _LIBC

    def preexec() -> None:
        if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0 or os.getppid() != parent_pid:
            os._exit(70)

    return preexec


@dataclass
class Child:
    """One supervised service process."""

    name: str
    service: str
    ident: str
    argv: list[str]
    proc: subprocess.Popen[str] | None = None
    exit_code: int | None = None
    reported: bool = False
    lines: list[str] = field(default_factory=list)
    #: (service, id) of every liveliness token this process declares (one node each; `orbitemu host` several)
    provides: list[tuple[str, str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.provides:
            self.provides = [(self.service, self.ident)]


def _pump(child: Child, stream: IO[str], sink: IO[str] | None, echo: bool) -> None:
    """Forward a child's output line by line with its name in front (a thread per child)."""
    for line in stream:
        child.lines.append(line)
        del child.lines[:-200]
        if echo:
            sys.stderr.write(f"[{child.name}] {line}")
        if sink is not None:
            sink.write(line)
            sink.flush()


class Supervisor:
    """Starts, watches and stops the services of one scenario."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.scenario_name = args.scenario
        self.run_plan: RunPlan = load_plan(args.scenario, args.lab, self.overrides(args)).require_complete()
        self.keys = Keys(args.key_prefix)
        self.port = args.zenoh_port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.children: list[Child] = []
        self.stop = threading.Event()
        self.log_dir = Path(args.log_dir) if args.log_dir else None
        self.dashboard_url = ""

    @staticmethod
    def overrides(args: argparse.Namespace) -> Overrides:
        """`--can-emulator`: every `can` sensor of the scenario talks CAN to the in-process device emulator;
        `--record` (unless `--allow-unrecorded`): the run needs a live recorder (`Overrides.require_recorder`)."""
        recorded = bool(getattr(args, "record", "")) and not getattr(args, "allow_unrecorded", False)
        if not getattr(args, "can_emulator", False):
            return Overrides(require_recorder=recorded)
        plan = load_plan(args.scenario, args.lab)
        return Overrides(sensor_backend={s: "can_emulator" for s, sp in plan.sensors.items() if sp.backend == "can"},
                         require_recorder=recorded)

    # ---- children -----------------------------------------------------------------------------------------
    def _argv(self, command: str, *extra: str) -> list[str]:
        assert self.run_plan.recorder.scenario_path is not None  # load_plan read the file
        base = [sys.executable, "-m", "services.cli", command, "--scenario", str(
            self.run_plan.recorder.scenario_path), "--connect", self.endpoint, "--listen", "tcp/127.0.0.1:0",
            "--key-prefix", self.keys.prefix, "--log-level", self.args.log_level]
        if self.args.lab:
            base += ["--lab", self.args.lab]
        if self.args.rt_priority and command in RT_PRIORITY_OFFSET:
            prio = max(1, self.args.rt_priority + RT_PRIORITY_OFFSET[command])
            base += ["--rt-priority", str(prio)]
        if self.args.nice and command in RT_PRIORITY_OFFSET and not self.args.rt_priority:
            base += ["--nice", str(self.args.nice)]
        if command in RT_PRIORITY_OFFSET and self.args.slice_us != DEFAULT_SLICE_US:
            base += ["--slice-us", str(self.args.slice_us)]
        if self.args.time_driven and command in ("ods", "controller", "host"):
            base += ["--time-driven"]
        return base + list(extra)

    def plan(self) -> list[Child]:
        """The processes of this scenario (the run plan's blocks; the overrides passed on to each)."""
        kids = []
        emulated = [s for s, kind in self.run_plan.overrides.sensor_backend.items() if kind == "can_emulator"]
        if getattr(self.args, "one_process", False):  # every node in one `orbitemu host` process
            extra = (["--can-emulator"] if emulated else []) + (
                ["--require-recorder"] if self.run_plan.ods.require_recorder else [])
            kids.append(Child("host", "host", "host", self._argv("host", *extra),
                              provides=list(self.run_plan.children())))
        for service, ident in ([] if kids else self.run_plan.children()):
            if service == "ods":
                extra = [a for s in emulated for a in ("--sensor-backend", f"{s}=can_emulator")]
                if self.run_plan.ods.require_recorder:
                    extra.append("--require-recorder")
                kids.append(Child("ods", "ods", "ods", self._argv("ods", *extra)))
            elif service == "controller":
                kids.append(Child(f"controller/{ident}", "controller", ident, self._argv("controller", "--id", ident)))
            else:
                extra = ["--backend", "can", "--can-emulator"] if ident in emulated else []
                kids.append(Child(f"ftsensor/{ident}", "ftsensor", ident, self._argv("ftsensor", "--id", ident,
                                                                                     *extra)))
        if self.args.record:
            extra = ["--out", self.args.record] + (["--overwrite"] if self.args.overwrite else [])
            kids.append(Child("recorder", "recorder", "recorder", self._argv("recorder", *extra)))
        if not self.args.headless:
            extra = ["--port", str(self.args.dashboard_port), "--nice", str(self.args.dashboard_nice)] + (
                ["--expect-recorder"] if self.args.record else [])
            kids.append(Child("dashboard", "dashboard", "dashboard", self._argv("dashboard", *extra)))
        return kids

    def spawn(self, child: Child) -> None:
        """Start a child in its own process group (we decide the shutdown order, not the terminal)."""
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        child.proc = subprocess.Popen(
            child.argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
            start_new_session=True, cwd=str(Path(__file__).resolve().parents[1]),
            preexec_fn=die_with_parent(os.getpid()),
        )
        sink = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            sink = open(self.log_dir / f"{child.name.replace('/', '_')}.log", "w")
        assert child.proc.stdout is not None
        threading.Thread(target=_pump, args=(child, child.proc.stdout, sink, not self.args.quiet), daemon=True,
                         name=f"pump-{child.name}").start()
        log.info("started", extra={"child": child.name, "pid": child.proc.pid})

    # ---- control ------------------------------------------------------------------------------------------
    def ods(self, command: OdsCommand, reason: str = "", timeout_s: float = 2.0) -> OdsControlReply | None:
        """Send an ODS command; None if nobody answered."""
        try:
            return self.bus.query(self.keys.ods_control, OdsControlRequest(command=command, reason=reason),
                                  OdsControlReply, timeout_s)[0]
        except QueryError as err:
            log.warning("ods %s: %s", command, err)
            return None

    def wait_alive(self, timeout_s: float) -> bool:
        """Wait until every non-dashboard child shows its liveliness token (or one of them dies)."""
        want = {p for c in self.children for p in c.provides}
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self.stop.is_set():
            missing = want - self.bus.alive_peers()
            if not missing:
                return True
            if self.check_children():
                return False
            self.stop.wait(0.05)
        log.error("services did not come up in time", extra={"missing": sorted(f"{s}/{i}" for s, i in
                                                                               want - self.bus.alive_peers())})
        return False

    def check_children(self) -> list[Child]:
        """Children that exited since the last check (each reported once)."""
        dead = []
        for c in self.children:
            if c.proc is not None and c.exit_code is None and c.proc.poll() is not None:
                c.exit_code = c.proc.returncode
                dead.append(c)
        return dead

    def on_child_exit(self, c: Child) -> None:
        """Report, and pause the scenario safely."""
        tail = "".join(c.lines[-5:]).strip()
        log.error("service exited", extra={"child": c.name, "code": c.exit_code, "last_output": tail[-600:]})
        if ("ods", "ods") not in c.provides:
            reply = self.ods("pause", reason=f"supervisor: {c.name} exited with code {c.exit_code}", timeout_s=1.0)
            if reply is not None and reply.ok and reply.state == "paused":
                log.warning("scenario paused", extra={"state": reply.state, "reason": reply.pause_reason})
            elif reply is not None:  # not running (loaded, stopped) or refused: say so, never "paused"
                log.warning("scenario not paused", extra={"state": reply.state, "reply": reply.message})
            else:
                log.error("scenario not paused: the ODS did not answer")
        else:
            log.warning("the ODS is gone: the controllers hold on the stale target; restart the scenario")
        self._publish_status(f"{c.name} exited ({c.exit_code})")

    def _publish_status(self, message: str = "") -> None:
        alive = sum(1 for c in self.children if c.exit_code is None)
        self.status_pub.put(ServiceStatus(
            timestamp=Time.from_ns(time.time_ns()), service="supervisor", id="up",
            state="degraded" if alive < len(self.children) else "running", message=message,
            details={"children": len(self.children), "alive": alive, "scenario": self.scenario_name,
                     "zenoh": self.endpoint, "dashboard": self.dashboard_url},
        ))

    def wait_dashboard_url(self, timeout_s: float = 60.0) -> str:
        """The URL the dashboard printed (it may have moved to another port)."""
        dash = next((c for c in self.children if c.service == "dashboard"), None)
        if dash is None:
            return ""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and dash.exit_code is None:
            for line in list(dash.lines):
                if "dashboard: http" in line:
                    return line.split("dashboard: ", 1)[1].split()[0].strip().strip('"')
            self.stop.wait(0.05)
            self.check_children()
        return ""

    # ---- main ---------------------------------------------------------------------------------------------
    def run(self) -> int:
        """Start everything, supervise until stopped, stop everything."""
        opts = ZenohOptions(listen=(self.endpoint,), connect=())
        self.bus = ZenohBus(opts, self.keys, "supervisor", "up")
        self.status_pub = self.bus.publisher(self.keys.status("supervisor", "up"))
        print(f"zenoh: {self.endpoint}", flush=True)
        try:
            self.children = self.plan()
            for c in self.children:
                self.spawn(c)
            if not self.wait_alive(STARTUP_TIMEOUT_S):
                for c in self.check_children():
                    self.on_child_exit(c)
                return 1
            print(f"all services alive: {', '.join(c.name for c in self.children)}", flush=True)
            if not self.args.headless:
                self.dashboard_url = self.wait_dashboard_url()
                print(f"dashboard: {self.dashboard_url or '(did not report a URL)'}", flush=True)
            if not self.args.no_start:
                reply = None
                deadline = time.monotonic() + 20.0
                while time.monotonic() < deadline and not self.stop.is_set():
                    reply = self.ods("start")
                    if reply is not None and reply.ok:
                        break
                    self.stop.wait(0.2)
                print(f"scenario {self.scenario_name}: {reply.state if reply else 'no reply'}"
                      + (f" ({reply.message})" if reply and reply.message else ""), flush=True)
            else:
                print(f"scenario {self.scenario_name}: loaded (start it from the dashboard or "
                      f"`orbitemu ctl start --connect {self.endpoint}`)", flush=True)
            next_status = 0.0
            staying: set[tuple[str, str]] = set()
            while not self.stop.is_set():
                for c in self.check_children():
                    self.on_child_exit(c)
                if time.monotonic() >= next_status:
                    self._publish_status()
                    next_status = time.monotonic() + 0.5
                if all(c.exit_code is not None for c in self.children):
                    # services started by hand connect through this endpoint too: never pull it from under them
                    others = self.bus.alive_peers() - {("supervisor", "up")}
                    if not others:
                        log.error("every service has exited")
                        return 1
                    if others != staying:
                        staying = others
                        log.warning("every service this supervisor started has exited; its endpoint stays up for "
                                    "the services still connected through it",
                                    extra={"alive": ",".join(sorted(f"{s}/{i}" for s, i in others))})
                self.stop.wait(0.05)
            return 0
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        """Stop the scenario, then the children (SIGTERM, then SIGKILL after the grace period)."""
        if any(("ods", "ods") in c.provides and c.exit_code is None for c in self.children):
            self.ods("stop", timeout_s=1.0)
        for c in self.children:
            if c.proc is not None and c.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + GRACE_S
        for c in self.children:
            if c.proc is None:
                continue
            try:
                c.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("killing", extra={"child": c.name})
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(c.proc.pid, signal.SIGKILL)
                c.proc.wait(timeout=5)
        self.bus.close()
        print("stopped", flush=True)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    p = argparse.ArgumentParser(prog="orbitemu up", description=__doc__.split("\n\n")[0])
    p.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help=f"scenario (default {DEFAULT_SCENARIO})")
    p.add_argument("--headless", action="store_true", help="no dashboard")
    p.add_argument("--no-start", action="store_true", help="load the scenario but do not start it")
    p.add_argument("--zenoh-port", type=int, default=0, help="the well-known loopback port (default: a free one)")
    p.add_argument("--dashboard-port", type=int, default=8080, help="dashboard port on 127.0.0.1 (default 8080)")
    p.add_argument("--record", default="", metavar="FILE.mcap", help="also run the recorder into this file")
    p.add_argument("--overwrite", action="store_true", help="let --record replace an existing file")
    p.add_argument("--allow-unrecorded", action="store_true",
                   help="with --record: the scenario may start, run and resume without a live recorder (by "
                        "default the ODS refuses and pauses when the recorder is gone)")
    p.add_argument("--lab", default="", help="lab calibration (default: the scenario's)")
    p.add_argument("--key-prefix", default="emu", help="Zenoh key prefix")
    p.add_argument("--log-level", default="info", help="log level of every service")
    p.add_argument("--log-dir", default="", help="also write each service's log to DIR/NAME.log")
    p.add_argument("--quiet", action="store_true", help="do not echo the services' logs")
    p.add_argument("--rt-priority", type=rt_priority_arg, default=0, metavar="auto|0|1-99",
                   help="SCHED_FIFO priority of the 500 Hz loops (controllers N, ODS N-1, sensors N-2) with locked "
                        f"memory; auto: {RT_AUTO_PRIORITY} where this user may (root, CAP_SYS_NICE or an "
                        "RLIMIT_RTPRIO), else normal scheduling; 0 (default) = normal scheduling")
    p.add_argument("--nice", type=up_nice_arg, default=NICE_AUTO, metavar="auto|-20..19",
                   help="normal scheduling: nice value of the 500 Hz process(es) (their threads and sessions); auto "
                        f"(default): {NICE_ONE_PROCESS} for the one process of --one-process where this user may "
                        "(root, CAP_SYS_NICE), else 0")
    p.add_argument("--dashboard-nice", type=nice_flag, default=DASHBOARD_NICE, metavar="-20..19",
                   help=f"the dashboard's nice value (default {DASHBOARD_NICE}: it yields the CPU to the loops)")
    p.add_argument("--slice-us", type=slice_flag, default=DEFAULT_SLICE_US, metavar="US",
                   help="normal scheduling: the time slice the 500 Hz loop threads ask for (100-100000; 0 = the "
                        "kernel's, the default)")
    p.add_argument("--time-driven", action="store_true",
                   help="the ODS and controllers tick only at their fixed phase, never early on arriving data")
    p.add_argument("--can-emulator", action="store_true",
                   help="every `can` sensor of the scenario talks CAN to an in-process ATI device emulator that feels "
                        "the simulated physics (the ODS is told, so scripted pushes are applied once)")
    p.add_argument("--one-process", action="store_true",
                   help="run the ODS, the controllers and the sensors in ONE process (`orbitemu host`: one Zenoh "
                        "session, one real-time loop, each node on its phase, as `simulate` wires them) instead of "
                        "one process each; the dashboard and the recorder stay separate. Cheaper on a small machine, "
                        "but without process isolation: one node's crash stops them all")
    args = p.parse_args(argv)
    setup_logging("supervisor", "up", "info")
    args.rt_priority = resolve_rt_priority(args.rt_priority)
    args.nice = resolve_nice(args.nice, args.one_process, bool(args.rt_priority))
    try:
        sup = Supervisor(args)
    except (ConfigError, FileNotFoundError, ValueError, KeyError) as err:
        print(f"orbitemu up: {err}", file=sys.stderr)
        return 2

    def handler(signum: int, _frame: object) -> None:
        log.info("stop requested", extra={"signal": signal.Signals(signum).name})
        sup.stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return sup.run()
