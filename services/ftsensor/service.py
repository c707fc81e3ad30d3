"""`orbitemu ftsensor --id SENSOR`: one F/T sensor (sim, ATI Net CAN, or the UR10e's built-in sensor over RTDE) as
a Zenoh service."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import TYPE_CHECKING

from services.ftsensor.node import CanBackend, FtSensorNode, SensorBackend, SimBackend
from services.interfaces.keys import Keys
from services.interfaces.lab import LabSensor
from services.plan import Overrides, SensorPlan, load_plan
from services.runtime.service import ServiceConfig, run_node_service
from services.runtime.zenoh_bus import ZenohBus
from services.scenario_loader import ScenarioLoader

if TYPE_CHECKING:
    from services.ftsensor.ur_backend import UrFtBackend


def can_backend(cal: LabSensor, emulate: bool, physics: SimBackend) -> CanBackend:
    """The ATI Net CAN backend on the lab's bus, or on an in-process virtual bus against the device emulator."""
    import can

    from services.ftsensor.ati_netcan import AtiNetCanDriver

    emulator = None
    if emulate:
        from services.ftsensor.ati_emulator import AtiNetCanEmulator

        channel = f"orbitemu-{cal.id}"
        emulator = AtiNetCanEmulator(can.Bus(interface="virtual", channel=channel), base_id=cal.can_base_id).start()

        def factory() -> can.BusABC:
            return can.Bus(interface="virtual", channel=channel)
    else:

        def factory() -> can.BusABC:
            return can.Bus(interface=cal.can_interface, channel=cal.can_channel, bitrate=cal.can_bitrate)

    driver = AtiNetCanDriver(factory(), base_id=cal.can_base_id, timeout_s=cal.can_timeout_s, bus_factory=factory)
    driver.start(calibration_index=cal.calibration_index)
    return CanBackend(driver, emulator, physics if emulate else None)


def backend_factory(plan: SensorPlan) -> Callable[[SimBackend], SensorBackend] | None:
    """The backend the plan chose, as a factory of the node's simulated physics (None: the simulation itself)."""
    if plan.backend == "sim":
        return None
    if plan.backend == "ur":
        return ur_factory(plan)
    cal = plan.can
    if cal is None:
        raise ValueError(f"sensor {plan.sensor_id}: backend {plan.backend} needs the sensor in the lab file")
    emulate = plan.backend == "can_emulator"

    def factory(sim: SimBackend) -> CanBackend:
        return can_backend(cal, emulate, sim)

    return factory


def overrides_from_args(sensor_id: str, backend: str, can_emulator: bool) -> Overrides:
    """The plan overrides of `--backend` / `--can-emulator` for one sensor."""
    if can_emulator and backend not in ("", "can"):
        raise ValueError("--can-emulator needs --backend can (or a scenario sensor with backend can)")
    kind = "can_emulator" if can_emulator else backend
    return Overrides(sensor_backend={sensor_id: kind} if kind else {})


def make_node(bus: ZenohBus, cfg: ServiceConfig, args: argparse.Namespace) -> FtSensorNode:
    if not cfg.scenario:
        raise ValueError("no scenario: pass --scenario NAME|PATH or set `scenario` in the config file")
    if not cfg.id:
        raise ValueError("no sensor: pass --id SENSOR_ID or set `id` in the config file")
    ov = overrides_from_args(cfg.id, args.backend, args.can_emulator)
    overrides = Overrides(sensor_backend=ov.sensor_backend, seed=args.seed)
    plan = load_plan(cfg.scenario, cfg.lab, overrides)
    sensor = plan.sensor(cfg.id)
    # reloads: only the allowed folders (config `[options] scenario_dirs`) and this file, off the loop
    loader = ScenarioLoader.for_service(cfg.scenario, cfg.options, cfg.lab, overrides)
    return FtSensorNode(bus, Keys(cfg.key_prefix), sensor, backend_factory(sensor), loader=loader)


def ur_factory(plan: SensorPlan) -> Callable[[SimBackend], UrFtBackend]:
    """The robot's built-in F/T sensor over RTDE (`services.ftsensor.ur_backend`), configured from the plan (the
    robot's RTDE link, the lab's sensor entry and tool chain)."""
    from services.core.frames import pose_of_se3
    from services.ftsensor.ur_backend import UrFtBackend, UrFtParams

    cal, link = plan.can, plan.ur_rtde
    if cal is None or link is None:
        raise ValueError(f"sensor {plan.sensor_id}: backend ur needs the sensor and its robot in the lab file")
    params = UrFtParams(host=link.host, frequency_hz=link.frequency_hz, source=cal.ur_source,
                        force_range_n=cal.ur_force_range_n, torque_range_nm=cal.ur_torque_range_nm,
                        stale_after_s=cal.ur_stale_after_s, payload_mass_kg=plan.payload_mass_kg)
    sensor_T_com, flange_T_sensor = pose_of_se3(plan.sensor_T_com), pose_of_se3(plan.flange_T_sensor)

    def factory(_sim: SimBackend) -> UrFtBackend:
        return UrFtBackend(params, sensor_T_com, flange_T_sensor)

    return factory


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", default="", choices=["", "sim", "can", "ur"],
                   help="sensor backend (default: scenario's; ur = the robot's built-in sensor over RTDE)")
    p.add_argument("--can-emulator", action="store_true",
                   help="with --backend can: talk CAN to the in-process ATI device emulator on a virtual bus "
                        "(it feels the simulated contact physics and the scripted pushes) instead of the lab's bus; "
                        "run the ODS with --sensor-backend ID=can_emulator so that it does not apply them too")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated sensor noise")


def main(argv: list[str] | None = None) -> int:
    """Run one F/T sensor until SIGINT/SIGTERM."""
    return run_node_service(
        "orbitemu ftsensor", "F/T sensor service: raw wrench (sim or ATI Net CAN over python-can) → tare, gravity "
        "compensation, filter, adjoint to the mockup COM in R → emu/sat/{sat}/wrench (faulty on any fault).",
        "ftsensor", make_node, argv, needs_id=True, extra_args=add_args,
    )
