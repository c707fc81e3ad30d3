"""`orbitemu controller --id ROBOT`: the VFDM Cartesian controller of one robot as a Zenoh service."""

from __future__ import annotations

import argparse

import numpy as np

from services.controller.backends.base import RobotBackend
from services.controller.backends.sim import SimRobot
from services.controller.node import ControllerNode
from services.controller.ur10e import Ur10eModel
from services.interfaces.keys import Keys
from services.interfaces.lab import Lab, load_lab
from services.interfaces.scenario import load_scenario
from services.runtime.service import ServiceConfig, run_node_service
from services.runtime.zenoh_bus import ZenohBus


def backend_factory(kind: str, lab: Lab, robot_id: str):
    """A factory `(model, q0) -> RobotBackend` for the chosen backend."""
    if kind == "sim":
        return lambda model, q0: SimRobot(model, q0)
    if kind == "ur_rtde":
        from services.controller.backends.ur_rtde import UrRtdeParams, UrRtdeRobot

        cfg = lab.robot_by_id(robot_id).ur_rtde

        def make(_model: Ur10eModel, _q0: np.ndarray) -> RobotBackend:
            return UrRtdeRobot(UrRtdeParams(host=cfg.host, frequency_hz=cfg.frequency_hz,
                                            lookahead_time_s=cfg.servo_lookahead_s, gain=cfg.servo_gain,
                                            watchdog_min_frequency_hz=cfg.watchdog_hz,
                                            stale_after_s=cfg.stale_after_s))

        return make
    raise ValueError(f"unknown robot backend {kind!r} (allowed: sim, ur_rtde)")


def _make(bus: ZenohBus, cfg: ServiceConfig, args: argparse.Namespace) -> ControllerNode:
    if not cfg.scenario:
        raise ValueError("no scenario: pass --scenario NAME|PATH or set `scenario` in the config file")
    if not cfg.id:
        raise ValueError("no robot: pass --id ROBOT_ID or set `id` in the config file")
    scenario = load_scenario(cfg.scenario)
    lab = load_lab(cfg.lab or scenario.lab)
    robot = scenario.robot_by_id(cfg.id)
    kind = args.backend or robot.backend
    factory = backend_factory(kind, lab, cfg.id)
    if kind != "sim" and robot.start_at_target:
        # a real robot is never teleported: it starts where it is and the controller takes it to the target
        import msgspec

        robot = msgspec.structs.replace(robot, start_at_target=False)
        scenario = msgspec.structs.replace(
            scenario, robot=[robot if r.id == robot.id else r for r in scenario.robot]
        )
    return ControllerNode(bus, Keys(cfg.key_prefix), scenario, lab, cfg.id, factory)


def _extra(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", default="", choices=["", "sim", "ur_rtde"],
                   help="robot backend (default: the scenario's)")


def main(argv: list[str] | None = None) -> int:
    """Run one robot's controller until SIGINT/SIGTERM."""
    return run_node_service(
        "orbitemu controller", "VFDM Cartesian controller (paper §3) for one UR10e: tracks its satellite's ODS "
        "state at 500 Hz, holds on stale targets, workspace/joint limits and e-stop.",
        "controller", _make, argv, needs_id=True, extra_args=_extra,
    )
