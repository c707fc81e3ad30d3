"""`orbitemu ods`: the Orbital Dynamics Simulator as a Zenoh service (a thin adapter around `OdsNode`)."""

from __future__ import annotations

import argparse

from services.interfaces.keys import Keys
from services.interfaces.scenario import load_scenario
from services.ods.node import OdsNode
from services.ods.scenario_loader import ScenarioLoader
from services.runtime.service import ServiceConfig, run_node_service
from services.runtime.zenoh_bus import ZenohBus


def _make(bus: ZenohBus, cfg: ServiceConfig, args: argparse.Namespace) -> OdsNode:
    if not cfg.scenario:
        raise ValueError("no scenario: pass --scenario NAME|PATH or set `scenario` in the config file")
    scenario = load_scenario(cfg.scenario)
    node = OdsNode(bus, Keys(cfg.key_prefix), scenario, cfg.scenario)
    node.autostart = bool(args.start)
    dirs = cfg.options.get("scenario_dirs", [])
    if not (isinstance(dirs, list) and all(isinstance(d, str) for d in dirs)):
        raise ValueError("[options] scenario_dirs: a list of folder paths live loads may read scenarios from")
    node.loader = ScenarioLoader(dirs, node.loader.files)
    return node


def _extra(p: argparse.ArgumentParser) -> None:
    p.add_argument("--start", action="store_true", help="start the scenario as soon as every peer it needs is alive")


def main(argv: list[str] | None = None) -> int:
    """Run the ODS service until SIGINT/SIGTERM."""
    return run_node_service(
        "orbitemu ods", "Orbital Dynamics Simulator: CW translation + gravity-gradient attitude for N satellites, "
        "driven by measured contact wrenches; owns the scenario clock (emu/ods/control).",
        "ods", _make, argv, needs_id=False, extra_args=_extra,
    )
