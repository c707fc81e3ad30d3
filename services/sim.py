"""`orbitemu simulate`: every node of a scenario in one process on a simulated clock — deterministic, faster
than real time, recording the same topics and schemas as a live recording.

The same node classes as the live services (OdsNode, ControllerNode, FtSensorNode) tick at their live rates and
phases (sensor, then ODS, then controller, on a shared grid: `services.plan`) over the in-process `LocalBus`; the
simulated robots (`SimRobot`) advance by exactly one control period per cycle. Same scenario, lab, seed → the
same message stream, bit for bit. The run plan is compiled with `Overrides(simulate=True)` (every robot and
sensor simulated) unless a caller passes its own overrides (e.g. a sensor on the CAN device emulator).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgspec

from services.controller.backends.sim import SimRobot
from services.controller.node import ControllerNode
from services.ftsensor.node import FtSensorNode
from services.ftsensor.service import backend_factory as sensor_backend_factory
from services.interfaces.keys import Keys
from services.interfaces.messages import EStop, OdsCommand, OdsControlReply, OdsControlRequest, Time
from services.interfaces.tomlconfig import ConfigError
from services.ods.node import OdsNode
from services.plan import PHASE_CONTROLLER_S, PHASE_ODS_S, PHASE_SENSOR_S, Overrides, RunPlan, load_plan
from services.recorder.writer import RecordingWriter
from services.recorder.writer_process import WriterProcess
from services.runtime.bus import LocalBus, Publisher
from services.runtime.clock import SimClock
from services.runtime.service import Node, StatusPublisher
from services.scenario_loader import ScenarioLoader

log = logging.getLogger("orbitemu.sim")

#: Time the nodes run before the scenario starts (sensors tare, controllers settle) [s].
WARMUP_S = 0.5
__all__ = ["PHASE_CONTROLLER_S", "PHASE_ODS_S", "PHASE_SENSOR_S", "WARMUP_S", "Simulation", "simulate"]


@dataclass
class _Slot:
    node: Node
    period_ns: int
    next_ns: int
    status: StatusPublisher


@dataclass
class Simulation:
    """A run plan wired in one process. `run()` advances it; `messages` keeps every message if asked.

    The plan should be compiled with `Overrides(simulate=True)` (`Simulation.of`); a sensor the plan puts on the
    CAN device emulator talks real CAN frames to it (wall-clock timing: not bit-reproducible). A robot always is
    the simulated one."""

    plan: RunPlan
    key_prefix: str = "emu"
    keep_messages: bool = False
    messages: list[tuple[str, msgspec.Struct, int]] = field(default_factory=list)

    @classmethod
    def of(cls, scenario: str, lab: str = "", seed: int = 0, key_prefix: str = "emu",
           keep_messages: bool = False) -> Simulation:
        """The simulation of a scenario (name or path) in its lab (or `lab`), every block simulated."""
        return cls(load_plan(scenario, lab, Overrides(simulate=True, seed=seed)), key_prefix=key_prefix,
                   keep_messages=keep_messages)

    def __post_init__(self) -> None:
        self.clock = SimClock(0)
        self.bus = LocalBus(self.clock)
        self.keys = Keys(self.key_prefix)
        if self.keep_messages:
            self.bus.taps.append(lambda k, m, t: self.messages.append((k, m, t)))
        plan = self.plan.require_complete()
        # reloads: the allowed scenarios (shipped ones and the file simulated), in this lab, simulated
        src = plan.recorder.scenario_path
        loader = ScenarioLoader(files=[src] if src is not None else [], lab=plan.lab_name, overrides=plan.overrides)
        self.sensors = {
            sid: FtSensorNode(self.bus, self.keys, sp, sensor_backend_factory(sp), loader=loader)
            for sid, sp in plan.sensors.items()
        }
        self.ods = OdsNode(self.bus, self.keys, plan.ods, loader=loader)
        self.controllers = {
            rid: ControllerNode(self.bus, self.keys, cp, backend_factory=lambda model, q0: SimRobot(model, q0),
                                loader=loader)
            for rid, cp in plan.controllers.items()
        }
        nodes: list[Node] = [*self.sensors.values(), self.ods, *self.controllers.values()]
        self._slots = []
        for n in nodes:
            period = round(1e9 / n.rate_hz)
            phase = round((n.phase_s or 0.0) * 1e9) % period
            self._slots.append(_Slot(n, period, phase, StatusPublisher(self.bus, self.keys, n, None)))
        self.started_at_ns: int | None = None
        self._estop_pub: Publisher | None = None

    @property
    def now_s(self) -> float:
        """Simulated time [s]."""
        return self.clock.now_ns() * 1e-9

    def control(self, command: OdsCommand, **kw: str) -> OdsControlReply:
        """Send an ODS control command directly (what the queryable would do; in-process it answers at once)."""
        reply = self.ods.control(OdsControlRequest(command=command, **kw))
        assert isinstance(reply, OdsControlReply), "in-process the ODS never defers a reply"
        return reply

    def advance(self, until_ns: int) -> None:
        """Tick every node whose slot falls at or before `until_ns`, in time order (ties: registration order)."""
        slots = self._slots
        while True:
            t = min(s.next_ns for s in slots)
            if t > until_ns:
                break
            self.clock.advance_to(t)
            for s in slots:
                if s.next_ns == t:
                    s.node.tick(t)
                    s.status.maybe_publish()
                    s.next_ns += s.period_ns
        self.clock.advance_to(until_ns)

    def advance_to_scenario_time(self, t_s: float, limit_s: float = 120.0) -> None:
        """Tick on until the ODS's scenario time reaches `t_s` [s] (ends right after that ODS tick): the way to act
        at a scenario instant, e.g. an e-stop in the middle of a contact. Raises RuntimeError if the scenario time
        does not get there within `limit_s` of simulated time (paused, stopped)."""
        end = self.clock.now_ns() + round(limit_s * 1e9)
        ods_slot = next(s for s in self._slots if s.node is self.ods)
        while self.ods.engine.time_s < t_s - 1e-12:
            if ods_slot.next_ns > end:
                raise RuntimeError(f"scenario time {self.ods.engine.time_s:.3f} s did not reach {t_s} s "
                                   f"(run state {self.ods.run_state})")
            self.advance(ods_slot.next_ns)

    def estop(self, engaged: bool, reason: str = "") -> None:
        """Publish an e-stop (engaged) or its release on the bus now, as the dashboard or `orbitemu ctl` would."""
        if self._estop_pub is None:
            self._estop_pub = self.bus.publisher(self.keys.estop)
        self._estop_pub.put(EStop(timestamp=Time.from_ns(self.clock.now_ns()), engaged=engaged, source="simulate",
                                  reason=reason))

    def run(self, duration_s: float, warmup_s: float = WARMUP_S,
            progress: Callable[[float, float], None] | None = None) -> None:
        """Warm up, start the scenario, run `duration_s` of scenario time."""
        self.advance(round(warmup_s * 1e9))
        reply = self.control("start")
        if not reply.ok:
            raise RuntimeError(f"the ODS refused to start: {reply.message}")
        self.started_at_ns = self.clock.now_ns()
        end = self.started_at_ns + round(duration_s * 1e9)
        chunk = round(0.1e9)
        t = self.started_at_ns
        while t < end:
            t = min(t + chunk, end)
            self.advance(t)
            if progress:
                progress((t - self.started_at_ns) * 1e-9, duration_s)

    def close(self) -> None:
        """Release every node."""
        for s in self._slots:
            s.node.close()


class ProgressBar:
    """A one-line progress bar on stderr (only when stderr is a terminal, or when forced)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled, self.t0 = enabled, time.perf_counter()

    def __call__(self, done_s: float, total_s: float) -> None:
        """Redraw."""
        if not self.enabled:
            return
        frac = done_s / total_s if total_s else 1.0
        wall = time.perf_counter() - self.t0
        speed = done_s / wall if wall > 0 else 0.0
        bar = "#" * int(30 * frac)
        sys.stderr.write(f"\r  [{bar:<30}] {done_s:6.2f}/{total_s:.2f} s  {speed:5.1f}x real time")
        if frac >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()


def simulate(
    scenario_name: str,
    duration_s: float | None,
    out: str | Path | None,
    seed: int = 0,
    overwrite: bool = False,
    lab_name: str = "",
    progress: bool = False,
    key_prefix: str = "emu",
    writer_process: bool = True,
) -> dict[str, object]:
    """Run a scenario headless and record it; returns a summary (speed, metrics).

    `writer_process`: write the mcap file in a child process (`WriterProcess`: the second core frames and
    compresses while this one simulates; the same bytes as the in-process `RecordingWriter`)."""
    plan = load_plan(scenario_name, lab_name, Overrides(simulate=True, seed=seed))
    duration = duration_s if duration_s is not None else plan.duration_s
    writer: RecordingWriter | WriterProcess | None = None
    if out is not None:
        sc_path, lab_path = plan.recorder.scenario_path, plan.recorder.lab_path
        assert sc_path is not None and lab_path is not None  # load_plan read them
        make_writer = WriterProcess if writer_process else RecordingWriter
        writer = make_writer(
            out, overwrite=overwrite, key_prefix=key_prefix, environment=False,  # same inputs -> same bytes
            attachments={
                f"scenario/{sc_path.name}": ("application/toml", sc_path.read_bytes()),
                f"lab/{lab_path.name}": ("application/toml", lab_path.read_bytes()),
            },
            metadata={"orbitemu.run": {"mode": "simulate", "scenario": plan.title, "seed": str(seed),
                                       "duration_s": repr(duration)}},
        )
    from services.recorder.metrics import MetricsCollector, compute_metrics

    collected = MetricsCollector()  # the numbers the metrics use, not the messages: memory stays flat
    try:
        sim = Simulation(plan, key_prefix=key_prefix)
        sim.bus.taps.append(collected.add)
        from services.recorder.docking_metrics import CaptureLog

        captures = CaptureLog()  # docking: the pairs latched into a stack (the sweep's `captured`)
        sim.bus.taps.append(captures.add)
        from services.recorder.thrust_metrics import ThrustLog
        from services.recorder.thrust_metrics import flat as thrust_flat

        thrust = ThrustLog()  # rendezvous: each chaser's thrust, Δv used, hold-point error
        sim.bus.taps.append(thrust.add)
        if writer is not None:
            sim.bus.taps.append(writer.write_msg)
        t0 = time.perf_counter()
        try:
            # duration is scenario time; a time-scaled scenario ([ods] time_scale k) runs it in 1/k of the clock
            sim.run(duration / plan.ods.time_scale, progress=ProgressBar(progress))
        finally:
            sim.close()
        metrics = compute_metrics(collected.inputs(), expected_restitution=plan.expected_restitution)
        if writer is not None:
            writer.add_metadata("orbitemu.simulate_metrics",
                                {k: repr(v) for k, v in {**metrics.flat(), **thrust_flat(thrust.metrics())}.items()})
            writer.close()
    except BaseException:
        if isinstance(writer, WriterProcess):  # a failed run keeps what reached the file, as a complete file
            writer.abort()
        elif writer is not None:
            writer.close()
        raise
    wall = time.perf_counter() - t0  # the run, its metrics and the finished file: what the user waits for
    summary: dict[str, object] = {
        "scenario": plan.title,
        "duration_s": duration,
        "wall_s": round(wall, 3),
        "speed_x": round((duration + WARMUP_S) / wall, 2) if wall > 0 else float("inf"),
        "messages": collected.count,
        "metrics": {**metrics.to_dict(), "captures": captures.captures(),
                    **({"thrust": thrust.metrics()} if thrust.series else {})},
    }
    return summary


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    p = argparse.ArgumentParser(prog="orbitemu simulate", description=__doc__.split("\n\n")[0])
    p.add_argument("scenario", nargs="?", default="collision", help="scenario name (scenarios/) or path")
    p.add_argument("--duration", type=float, default=None, help="scenario seconds to run (default: the scenario's)")
    p.add_argument("--out", default=None, help="mcap file to write (default: none)")
    p.add_argument("--seed", type=int, default=0, help="seed for sensor noise (same seed → same messages)")
    p.add_argument("--lab", default="", help="lab calibration (default: the scenario's)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument("--key-prefix", default="emu", help="key prefix of the recorded channels")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.duration is not None and not args.duration > 0:
        print("orbitemu simulate: --duration must be > 0", file=sys.stderr)
        return 2
    try:
        summary = simulate(args.scenario, args.duration, args.out, args.seed, args.overwrite, args.lab,
                           progress=not args.no_progress and sys.stderr.isatty(), key_prefix=args.key_prefix)
    except (ConfigError, FileNotFoundError, FileExistsError, ValueError, KeyError) as err:
        print(f"orbitemu simulate: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        saved = f"; {args.out} holds what was simulated (a complete file)" if args.out else ""
        print(f"\norbitemu simulate: interrupted{saved}", file=sys.stderr)
        return 130
    import json

    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        print(f"{summary['scenario']}: {summary['duration_s']} s simulated in {summary['wall_s']} s "
              f"({summary['speed_x']}x real time), {summary['messages']} messages"
              + (f" -> {args.out}" if args.out else ""))
        metrics = summary["metrics"]
        if isinstance(metrics, dict):
            for k, v in metrics.items():
                print(f"  {k}: {v}")
    return 0
