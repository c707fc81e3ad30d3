"""`orbitemu ods`: the Orbital Dynamics Simulator as a Zenoh service (a thin adapter around `OdsNode`)."""

from __future__ import annotations

import argparse

from services.estop_latch import recall_estop
from services.interfaces.keys import Keys
from services.ods.node import OdsNode
from services.plan import SENSOR_BACKENDS, Overrides, load_plan
from services.runtime.service import ServiceConfig, run_node_service
from services.runtime.zenoh_bus import ZenohBus
from services.scenario_loader import ScenarioLoader


def sensor_backend_arg(text: str) -> tuple[str, str]:
    """`--sensor-backend ID=KIND` → (id, kind)."""
    ident, sep, kind = text.partition("=")
    if not sep or not ident or kind not in SENSOR_BACKENDS:
        raise argparse.ArgumentTypeError(f"{text!r}: expected SENSOR_ID=KIND, KIND one of {', '.join(SENSOR_BACKENDS)}")
    return ident, kind


def make_node(bus: ZenohBus, cfg: ServiceConfig, args: argparse.Namespace) -> OdsNode:
    if not cfg.scenario:
        raise ValueError("no scenario: pass --scenario NAME|PATH or set `scenario` in the config file")
    # the sensors' backends decide who applies the scripted pushes: the ODS must run the sensors' plan
    # a recorded run (`up --record`) refuses start/resume without a live recorder: part of how the plan is run
    overrides = Overrides(sensor_backend=dict(args.sensor_backend or ()), require_recorder=bool(args.require_recorder))
    plan = load_plan(cfg.scenario, cfg.lab, overrides)
    # loads and reloads: only the allowed folders (config `[options] scenario_dirs`) and this file, off the loop
    loader = ScenarioLoader.for_service(cfg.scenario, cfg.options, cfg.lab, overrides)
    keys = Keys(cfg.key_prefix)
    node = OdsNode(bus, keys, plan.ods, loader=loader)
    node.recall_estop(recall_estop(bus, keys))  # restarted during an e-stop: no start/resume until the release
    node.autostart = bool(args.start)
    return node


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--start", action="store_true", help="start the scenario as soon as every peer it needs is alive")
    p.add_argument("--sensor-backend", action="append", type=sensor_backend_arg, metavar="ID=KIND",
                   help="a sensor runs another backend than the scenario's (as its `ftsensor --backend`, "
                        "`--can-emulator` = can_emulator): the ODS then knows who feels the scripted pushes")
    p.add_argument("--require-recorder", action="store_true",
                   help="the run is recorded: refuse start/resume while no recorder is alive, pause when it is lost "
                        "(`orbitemu up --record` passes it, unless --allow-unrecorded)")


def main(argv: list[str] | None = None) -> int:
    """Run the ODS service until SIGINT/SIGTERM."""
    return run_node_service(
        "orbitemu ods", "Orbital Dynamics Simulator: CW translation + gravity-gradient attitude for N satellites, "
        "driven by measured contact wrenches; owns the scenario clock (emu/ods/control).",
        "ods", make_node, argv, needs_id=False, extra_args=add_args,
    )
