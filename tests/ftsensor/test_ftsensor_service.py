"""The `ftsensor` service over a real Zenoh session (issue 5): sim and CAN (ATI emulator) backends publish, an
operator push comes out as the contact wrench in R, and a fault injected on the CAN bus marks the wrench
faulty within one poll period.

The test plays the controller (robot state: where the mockup is) and the ODS (satellite state).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services.core.frames import se3
from services.interfaces import codec
from services.interfaces.convert import pose_msg, twist_msg, vec, wrench_msg
from services.interfaces.keys import Keys
from services.interfaces.lab import load_lab
from services.interfaces.messages import (
    ContactWrench,
    RawWrench,
    RobotState,
    SatelliteState,
    SensorCommandReply,
    SensorCommandRequest,
    Time,
)
from tests.support import Proc, ZenohTap, free_port, orbitemu, wait_until

pytestmark = pytest.mark.live


class FakeWorld:
    """Publishes robot_1's state (mockup at sat1's initial pose) and sat1's state at 500 / 100 Hz."""

    def __init__(self, tap: ZenohTap) -> None:
        lab = load_lab("default")
        sat_R = se3((0.2, 0.0, 0.0))
        self.tcp_base = lab.base_T_R("robot_1") * sat_R
        self.tcp_R = sat_R
        self.pub_r = tap.session.declare_publisher("emu/robot/robot_1/state")
        self.pub_s = tap.session.declare_publisher("emu/sat/sat1/state")
        self.stop = threading.Event()
        self.t0 = time.time()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop publishing and wait for the thread (before the tap's session closes under it)."""
        self.stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        k = 0
        zero = np.zeros(3)
        while not self.stop.is_set():
            now = time.time_ns()
            self.pub_r.put(codec.encode(RobotState(
                timestamp=Time.from_ns(now), robot_id="robot_1", sat_id="sat1", q=[0.0] * 6, dq=[0.0] * 6,
                q_cmd=[0.0] * 6, tcp_base=pose_msg(self.tcp_base), tcp_R=pose_msg(self.tcp_R),
                tcp_twist_R=twist_msg(zero, zero), mode="tracking", hold_reason="", position_error_m=0.0,
                rotation_error_rad=0.0, cycle=k, overruns=0)))
            if k % 5 == 0:
                self.pub_s.put(codec.encode(SatelliteState(
                    timestamp=Time.from_ns(now), sat_id="sat1", scenario_time_s=time.time() - self.t0,
                    run_state="running", pose=pose_msg(self.tcp_R), twist=twist_msg(zero, zero),
                    applied_wrench=wrench_msg(zero, zero))))
            k += 1
            self.stop.wait(0.002)


def force(m: ContactWrench) -> np.ndarray:
    return vec(m.wrench.force)


def check_sensor(tap: ZenohTap, backend: str) -> None:
    """Publishes raw at ~the sensor rate, becomes healthy after the tare, and an operator push along R y of
    0.5 N comes out as ≈ (0, 0.5, 0) N in R (gravity and bias compensated) while it lasts."""
    wait_until(lambda: len(tap.of("emu/ft/ft_1/raw")) > 50, 20, "raw wrenches")
    raw = tap.last("emu/ft/ft_1/raw")
    assert isinstance(raw, RawWrench) and raw.backend == backend and raw.frame_id == "sensor/ft_1"
    # the weight of the 1.2 kg mockup is in the raw reading ...
    assert 10.0 < np.linalg.norm(vec(raw.wrench.force)) < 14.0, raw.wrench
    wait_until(lambda: (m := tap.last("emu/sat/sat1/wrench")) is not None and not m.faulty, 10, "healthy wrench")
    t = time.time_ns()
    wait_until(lambda: len(tap.of("emu/sat/sat1/wrench", t)) > 100, 5, "wrenches")
    quiet = np.array([force(m) for _, m in tap.of("emu/sat/sat1/wrench", t)])
    assert np.abs(quiet).max() < 0.06, np.abs(quiet).max()  # ... and compensated away (deadband 0.05 N)
    reply = tap.query("emu/ft/ft_1/command", SensorCommandRequest(command="push", direction=[0.0, 1.0, 0.0],
                                                                   magnitude_n=0.5, duration_s=0.5),
                      SensorCommandReply)
    assert reply.ok, reply
    t = time.time_ns()
    wait_until(lambda: any(np.linalg.norm(force(m)) > 0.3 for _, m in tap.of("emu/sat/sat1/wrench", t)), 3,
               "the push")
    t_seen = time.time_ns()
    wait_until(lambda: time.time_ns() > t_seen + 0.7e9 and not any(
        np.linalg.norm(force(m)) > 0.3 for _, m in tap.of("emu/sat/sat1/wrench", time.time_ns() - int(0.05e9))),
        5, "the end of the 0.5 s push")
    pushed = np.array([force(m) for _, m in tap.of("emu/sat/sat1/wrench", t) if np.linalg.norm(force(m)) > 0.3])
    assert len(pushed) > 50
    # CAN: quantisation of the 16-bit gauges and the emulator's coupled matrix add a few mN
    assert np.allclose(np.median(pushed, axis=0), [0.0, 0.5, 0.0], atol=0.03), np.median(pushed, axis=0)
    bad = tap.query("emu/ft/ft_1/command", SensorCommandRequest(command="spin"), SensorCommandReply)
    assert not bad.ok and "allowed" in bad.message


@pytest.mark.parametrize("backend", ["sim", "can"])
def test_ftsensor_service_publishes_and_takes_pushes(backend: str) -> None:
    """Both backends, each in its own process: `sim`, and `can` talking ATI Net CAN frames to the device emulator
    on a python-can virtual bus (the emulator feels the same simulated physics)."""
    port = free_port()
    extra = ["--backend", "can", "--can-emulator"] if backend == "can" else []
    proc = Proc(orbitemu("ftsensor", "--scenario", "collision", "--id", "ft_1",
                         "--listen", f"tcp/127.0.0.1:{port}", *extra))
    tap = world = None
    try:
        tap = ZenohTap(f"tcp/127.0.0.1:{port}")
        tap.wait_alive(["ftsensor/ft_1"], 60)
        # without a robot state the sensor cannot compensate gravity: faulty, never a push
        wait_until(lambda: tap.last("emu/sat/sat1/wrench"), 10, "a wrench message")
        first = tap.last("emu/sat/sat1/wrench")
        assert first.faulty and first.fault, first
        world = FakeWorld(tap)
        check_sensor(tap, backend)
    finally:
        if world is not None:
            world.close()
        if tap is not None:
            tap.close()
        assert proc.stop() == 0, proc.text()[-3000:]


def test_can_fault_marks_the_wrench_faulty_within_one_poll() -> None:
    """The node on a real Zenoh session with the CAN backend against the emulator in the same process: a status
    bit, a bus-off and dropped replies each turn the published wrench faulty on the next poll (≤ one period)."""
    import can

    from services.ftsensor.ati_emulator import AtiNetCanEmulator
    from services.ftsensor.ati_netcan import AtiNetCanDriver
    from services.ftsensor.node import CanBackend, FtSensorNode
    from services.runtime.loop import FixedRateLoop
    from services.runtime.zenoh_bus import ZenohBus, ZenohOptions

    port = free_port()
    keys = Keys()
    bus = ZenohBus(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), keys, "ftsensor", "ft_1")
    channel = f"test-fault-{port}"
    emulator = AtiNetCanEmulator(can.Bus(interface="virtual", channel=channel)).start()
    tap = world = None
    stop = threading.Event()

    def factory(sim: object) -> CanBackend:
        drv = AtiNetCanDriver(can.Bus(interface="virtual", channel=channel), timeout_s=0.005,
                              bus_factory=lambda: can.Bus(interface="virtual", channel=channel))
        drv.start()
        return CanBackend(drv, emulator, sim)  # type: ignore[arg-type]

    from services.plan import load_plan

    node = FtSensorNode(bus, keys, load_plan("collision").sensor("ft_1"), factory)
    loop = FixedRateLoop(node.rate_hz)
    thread = threading.Thread(target=loop.run, args=(lambda _t: (bus.poll_queries(), node.tick(bus.clock.now_ns())),
                                                     stop), daemon=True)
    thread.start()
    try:
        tap = ZenohTap(f"tcp/127.0.0.1:{port}")
        tap.wait_alive(["ftsensor/ft_1"], 20)
        world = FakeWorld(tap)
        wait_until(lambda: (m := tap.last("emu/sat/sat1/wrench")) is not None and not m.faulty, 10, "healthy")
        period_ns = 1e9 / node.rate_hz
        for inject, clear in ((lambda: emulator.set_status_bits(1 << 4), lambda: emulator.set_status_bits(0)),
                              (lambda: emulator.bus_off(0.2), lambda: None),
                              (lambda: emulator.drop_replies(50), lambda: emulator.clear_faults())):
            t = time.time_ns()
            inject()
            wait_until(lambda t=t: any(m.faulty for _, m in tap.of("emu/sat/sat1/wrench", t)), 2, "a faulty wrench")
            # by the node's own stamps (when it published), not this tap's receive times (its scheduling)
            got = [(m.timestamp.to_ns(), m) for _, m in tap.of("emu/sat/sat1/wrench", t)]
            first_bad = min(ts for ts, m in got if m.faulty)
            good_after = [ts for ts, m in got if not m.faulty and t <= ts < first_bad]
            # at most the one poll that was already in flight is published healthy
            assert len(good_after) <= 2, len(good_after)
            assert first_bad - t < 3 * period_ns + 20e6  # one poll period plus scheduling slack
            bad = [m for _, m in tap.of("emu/sat/sat1/wrench", t) if m.faulty]
            assert all(np.allclose(force(m), 0.0) for m in bad) and bad[0].fault
            clear()
            t = time.time_ns()
            wait_until(lambda t=t: (m := tap.last("emu/sat/sat1/wrench")) is not None and not m.faulty, 5,
                       "healthy again")
    finally:
        stop.set()
        thread.join(5)
        if world is not None:
            world.close()
        if tap is not None:
            tap.close()
        node.close()
        bus.close()
