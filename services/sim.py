"""`orbitemu simulate`: every node of a scenario in one process on a simulated clock — deterministic, faster
than real time, recording the same topics and schemas as a live recording.

The same node classes as the live services (OdsNode, ControllerNode, FtSensorNode) tick at their live rates and
phases (sensor, then ODS, then controller, on a shared grid) over the in-process `LocalBus`; the simulated
robots (`SimRobot`) advance by exactly one control period per cycle. Same scenario, lab, seed → the same
message stream, bit for bit.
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
from services.interfaces.keys import Keys
from services.interfaces.lab import Lab, load_lab, resolve_lab_path
from services.interfaces.messages import OdsControlRequest
from services.interfaces.scenario import Scenario, load_scenario, resolve_scenario_path
from services.interfaces.tomlconfig import ConfigError
from services.ods.node import OdsNode
from services.recorder.writer import RecordingWriter
from services.recorder.writer_process import WriterProcess
from services.runtime.bus import LocalBus
from services.runtime.clock import SimClock
from services.runtime.service import Node, StatusPublisher

log = logging.getLogger("orbitemu.sim")

#: Time the nodes run before the scenario starts (sensors tare, controllers settle) [s].
WARMUP_S = 0.5
#: Phases of the node families on the shared grid [s] (the live services use the same ones).
PHASE_SENSOR_S = 0.0
PHASE_ODS_S = 0.0008
PHASE_CONTROLLER_S = 0.0016


@dataclass
class _Slot:
    node: Node
    period_ns: int
    next_ns: int
    status: StatusPublisher


@dataclass
class Simulation:
    """A scenario wired in one process. `run()` advances it; `messages` keeps every message if asked."""

    scenario: Scenario
    lab: Lab
    seed: int = 0
    key_prefix: str = "emu"
    scenario_name: str = ""
    keep_messages: bool = False
    messages: list[tuple[str, msgspec.Struct, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.clock = SimClock(0)
        self.bus = LocalBus(self.clock)
        self.keys = Keys(self.key_prefix)
        if self.keep_messages:
            self.bus.taps.append(lambda k, m, t: self.messages.append((k, m, t)))
        self.sensors = {
            s.id: FtSensorNode(self.bus, self.keys, self.scenario, self.lab, s.id, seed=self.seed,
                               phase_s=PHASE_SENSOR_S)
            for s in self.scenario.sensor
            if any(sat.sensor == s.id for sat in self.scenario.satellite)
        }
        for sid, node in self.sensors.items():
            if self.scenario.sensor_by_id(sid).backend != "sim":
                log.info("simulate uses the sim backend for sensor %s (scenario says %s)", sid,
                         self.scenario.sensor_by_id(sid).backend)
            del node
        self.ods = OdsNode(self.bus, self.keys, self.scenario, self.scenario_name, phase_s=PHASE_ODS_S)
        self.controllers = {
            r.id: ControllerNode(self.bus, self.keys, self.scenario, self.lab, r.id,
                                 backend_factory=lambda model, q0: SimRobot(model, q0),
                                 phase_s=PHASE_CONTROLLER_S)
            for r in self.scenario.robot
            if any(sat.robot == r.id for sat in self.scenario.satellite)
        }
        nodes: list[Node] = [*self.sensors.values(), self.ods, *self.controllers.values()]
        self._slots = []
        for n in nodes:
            period = round(1e9 / n.rate_hz)
            phase = round((n.phase_s or 0.0) * 1e9) % period
            self._slots.append(_Slot(n, period, phase, StatusPublisher(self.bus, self.keys, n, None)))
        self.started_at_ns: int | None = None

    @property
    def now_s(self) -> float:
        """Simulated time [s]."""
        return self.clock.now_ns() * 1e-9

    def control(self, command: str, **kw: str) -> object:
        """Send an ODS control command directly (what the queryable would do)."""
        return self.ods.control(OdsControlRequest(command=command, **kw))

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

    def run(self, duration_s: float, warmup_s: float = WARMUP_S,
            progress: Callable[[float, float], None] | None = None) -> None:
        """Warm up, start the scenario, run `duration_s` of scenario time."""
        self.advance(round(warmup_s * 1e9))
        reply = self.control("start")
        if not reply.ok:  # type: ignore[attr-defined]
            raise RuntimeError(f"the ODS refused to start: {reply.message}")  # type: ignore[attr-defined]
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
    scenario = load_scenario(scenario_name)
    lab = load_lab(lab_name or scenario.lab)
    duration = duration_s if duration_s is not None else scenario.scenario.duration_s
    writer: RecordingWriter | WriterProcess | None = None
    if out is not None:
        sc_path = resolve_scenario_path(scenario_name)
        lab_path = resolve_lab_path(lab_name or scenario.lab)
        make_writer = WriterProcess if writer_process else RecordingWriter
        writer = make_writer(
            out, overwrite=overwrite, key_prefix=key_prefix, environment=False,  # same inputs -> same bytes
            attachments={
                f"scenario/{sc_path.name}": ("application/toml", sc_path.read_bytes()),
                f"lab/{lab_path.name}": ("application/toml", lab_path.read_bytes()),
            },
            metadata={"orbitemu.run": {"mode": "simulate", "scenario": scenario.scenario.name, "seed": str(seed),
                                       "duration_s": repr(duration)}},
        )
    from services.recorder.metrics import MetricsCollector, compute_metrics

    collected = MetricsCollector()  # the numbers the metrics use, not the messages: memory stays flat
    try:
        sim = Simulation(scenario, lab, seed=seed, key_prefix=key_prefix, scenario_name=scenario_name)
        sim.bus.taps.append(collected.add)
        from services.recorder.docking_metrics import CaptureLog

        captures = CaptureLog()  # docking: the pairs latched into a stack (the sweep's `captured`)
        sim.bus.taps.append(captures.add)
        if writer is not None:
            sim.bus.taps.append(writer.write_msg)
        t0 = time.perf_counter()
        try:
            # duration is scenario time; a time-scaled scenario ([ods] time_scale k) runs it in 1/k of the clock
            sim.run(duration / scenario.ods.time_scale, progress=ProgressBar(progress))
        finally:
            sim.close()
        e_expected = scenario.contact.restitution if len(scenario.satellite) > 1 else None
        metrics = compute_metrics(collected.inputs(), expected_restitution=e_expected)
        if writer is not None:
            writer.add_metadata("orbitemu.simulate_metrics", {k: repr(v) for k, v in metrics.flat().items()})
            writer.close()
    except BaseException:
        if isinstance(writer, WriterProcess):  # a failed run keeps what reached the file, as a complete file
            writer.abort()
        elif writer is not None:
            writer.close()
        raise
    wall = time.perf_counter() - t0  # the run, its metrics and the finished file: what the user waits for
    summary: dict[str, object] = {
        "scenario": scenario.scenario.name,
        "duration_s": duration,
        "wall_s": round(wall, 3),
        "speed_x": round((duration + WARMUP_S) / wall, 2) if wall > 0 else float("inf"),
        "messages": collected.count,
        "metrics": {**metrics.to_dict(), "captures": captures.captures()},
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
