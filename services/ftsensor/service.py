"""`orbitemu ftsensor --id SENSOR`: one F/T sensor (sim or ATI Net CAN) as a Zenoh service."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import TYPE_CHECKING

from services.ftsensor.node import CanBackend, FtSensorNode, SimBackend
from services.interfaces.keys import Keys
from services.interfaces.lab import Lab, LabSensor, load_lab
from services.interfaces.scenario import load_scenario
from services.runtime.service import ServiceConfig, run_node_service
from services.runtime.zenoh_bus import ZenohBus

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


def _make(bus: ZenohBus, cfg: ServiceConfig, args: argparse.Namespace) -> FtSensorNode:
    if not cfg.scenario:
        raise ValueError("no scenario: pass --scenario NAME|PATH or set `scenario` in the config file")
    if not cfg.id:
        raise ValueError("no sensor: pass --id SENSOR_ID or set `id` in the config file")
    scenario = load_scenario(cfg.scenario)
    lab = load_lab(cfg.lab or scenario.lab)
    kind = args.backend or scenario.sensor_by_id(cfg.id).backend
    factory = None
    if kind == "can":
        cal = lab.sensor_by_id(cfg.id)

        def factory(sim: SimBackend) -> CanBackend:
            return can_backend(cal, args.can_emulator, sim)

    elif kind == "ur":
        factory = ur_factory(lab, cfg.id, scenario.satellite_of_sensor(cfg.id).robot)
    return FtSensorNode(bus, Keys(cfg.key_prefix), scenario, lab, cfg.id, factory, seed=args.seed)


def ur_factory(lab: Lab, sensor_id: str, robot_id: str) -> Callable[[SimBackend], UrFtBackend]:
    """The robot's built-in F/T sensor over RTDE (`services.ftsensor.ur_backend`), configured from the lab file."""
    from services.core.frames import pose_of_se3
    from services.ftsensor.ur_backend import UrFtBackend, UrFtParams

    cal = lab.sensor_by_id(sensor_id)
    rob = lab.robot_by_id(robot_id)
    params = UrFtParams(host=rob.ur_rtde.host, frequency_hz=rob.ur_rtde.frequency_hz, source=cal.ur_source,
                        force_range_n=cal.ur_force_range_n, torque_range_nm=cal.ur_torque_range_nm,
                        stale_after_s=cal.ur_stale_after_s, payload_mass_kg=rob.payload_mass_kg)

    def factory(_sim: SimBackend) -> UrFtBackend:
        return UrFtBackend(params, pose_of_se3(rob.sensor_T_com.se3()), pose_of_se3(rob.flange_T_sensor.se3()))

    return factory


def _extra(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", default="", choices=["", "sim", "can", "ur"],
                   help="sensor backend (default: scenario's; ur = the robot's built-in sensor over RTDE)")
    p.add_argument("--can-emulator", action="store_true",
                   help="with --backend can: talk CAN to the in-process ATI device emulator on a virtual bus "
                        "(it feels the simulated contact physics) instead of the lab's bus")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated sensor noise")


def main(argv: list[str] | None = None) -> int:
    """Run one F/T sensor until SIGINT/SIGTERM."""
    return run_node_service(
        "orbitemu ftsensor", "F/T sensor service: raw wrench (sim or ATI Net CAN over python-can) → tare, gravity "
        "compensation, filter, adjoint to the mockup COM in R → emu/sat/{sat}/wrench (faulty on any fault).",
        "ftsensor", _make, argv, needs_id=True, extra_args=_extra,
    )
