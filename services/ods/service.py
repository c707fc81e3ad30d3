"""`orbitemu ods`: the Orbital Dynamics Simulator as a Zenoh service (a thin adapter around `OdsNode`)."""

from __future__ import annotations

import argparse

from services.interfaces.keys import Keys
from services.interfaces.scenario import load_scenario
from services.ods.node import OdsNode
from services.runtime.service import ServiceConfig, run_node_service
from services.runtime.zenoh_bus import ZenohBus


def _make(bus: ZenohBus, cfg: ServiceConfig, args: argparse.Namespace) -> OdsNode:
    if not cfg.scenario:
        raise ValueError("no scenario: pass --scenario NAME|PATH or set `scenario` in the config file")
    scenario = load_scenario(cfg.scenario)
    node = OdsNode(bus, Keys(cfg.key_prefix), scenario, cfg.scenario)
    node.autostart = bool(args.start)
    if args.require_recorder:
        node.require_recorder()
    return node


def _extra(p: argparse.ArgumentParser) -> None:
    p.add_argument("--start", action="store_true", help="start the scenario as soon as every peer it needs is alive")
    p.add_argument("--require-recorder", action="store_true",
                   help="the run is recorded: refuse start/resume while no recorder is alive, pause when it is lost "
                        "(`orbitemu up --record` passes it, unless --allow-unrecorded)")


def main(argv: list[str] | None = None) -> int:
    """Run the ODS service until SIGINT/SIGTERM."""
    return run_node_service(
        "orbitemu ods", "Orbital Dynamics Simulator: CW translation + gravity-gradient attitude for N satellites, "
        "driven by measured contact wrenches; owns the scenario clock (emu/ods/control).",
        "ods", _make, argv, needs_id=False, extra_args=_extra,
    )
