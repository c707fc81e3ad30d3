"""`orbitemu controller --id ROBOT`: the VFDM Cartesian controller of one robot as a Zenoh service."""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np

from services.controller.backends.base import RobotBackend
from services.controller.backends.sim import SimRobot
from services.controller.node import ControllerNode
from services.controller.ur10e import Ur10eModel
from services.estop_latch import recall_estop
from services.interfaces.keys import Keys
from services.plan import ControllerPlan, Overrides, load_plan
from services.runtime.service import ServiceConfig, run_node_service
from services.runtime.zenoh_bus import ZenohBus
from services.scenario_loader import ScenarioLoader

BackendFactory = Callable[[Ur10eModel, np.ndarray], RobotBackend]


def backend_factory(plan: ControllerPlan) -> BackendFactory:
    """A factory `(model, q0) -> RobotBackend` for the backend the plan chose."""
    if plan.backend == "sim":
        return lambda model, q0: SimRobot(model, q0)
    if plan.backend == "ur_rtde":
        from services.controller.backends.ur_rtde import UrRtdeParams, UrRtdeRobot

        cfg = plan.ur_rtde

        def make(_model: Ur10eModel, _q0: np.ndarray) -> RobotBackend:
            return UrRtdeRobot(UrRtdeParams(host=cfg.host, frequency_hz=cfg.frequency_hz,
                                            lookahead_time_s=cfg.servo_lookahead_s, gain=cfg.servo_gain,
                                            watchdog_min_frequency_hz=cfg.watchdog_hz,
                                            stale_after_s=cfg.stale_after_s))

        return make
    raise ValueError(f"unknown robot backend {plan.backend!r} (allowed: sim, ur_rtde)")


def make_node(bus: ZenohBus, cfg: ServiceConfig, args: argparse.Namespace) -> ControllerNode:
    if not cfg.scenario:
        raise ValueError("no scenario: pass --scenario NAME|PATH or set `scenario` in the config file")
    if not cfg.id:
        raise ValueError("no robot: pass --id ROBOT_ID or set `id` in the config file")
    overrides = Overrides(robot_backend={cfg.id: args.backend} if args.backend else {})
    plan = load_plan(cfg.scenario, cfg.lab, overrides).controller(cfg.id)
    # reloads: only the allowed folders (config `[options] scenario_dirs`) and this file, off the loop
    loader = ScenarioLoader.for_service(cfg.scenario, cfg.options, cfg.lab, overrides)
    keys = Keys(cfg.key_prefix)
    node = ControllerNode(bus, keys, plan, backend_factory(plan), loader=loader)
    node.recall_estop(recall_estop(bus, keys))  # (re)started during an e-stop: come up latched, never track
    return node


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", default="", choices=["", "sim", "ur_rtde"],
                   help="robot backend (default: the scenario's)")


def main(argv: list[str] | None = None) -> int:
    """Run one robot's controller until SIGINT/SIGTERM."""
    return run_node_service(
        "orbitemu controller", "VFDM Cartesian controller (paper §3) for one UR10e: tracks its satellite's ODS "
        "state at 500 Hz, holds on stale targets, workspace/joint limits and e-stop.",
        "controller", make_node, argv, needs_id=True, extra_args=add_args,
    )
