"""Driver (services.ftsensor.ati_netcan) against the emulator (services.ftsensor.ati_emulator), frame by frame,
over python-can's in-process `virtual` bus."""

from __future__ import annotations

import math
import struct
import threading
import time
import uuid
from collections.abc import Iterator

import can
import numpy as np
import pinocchio as pin
import pytest

from services.core.wrench import ProcessorConfig, WrenchProcessor
from services.ftsensor.ati_emulator import AtiNetCanEmulator, default_calibration
from services.ftsensor.ati_netcan import (
    FORCE_UNITS,
    STATUS_BITS,
    TORQUE_UNITS,
    AtiNetCanDriver,
    BusFaultError,
    LateReplyPendingError,
    RawReading,
    ReplyTimeoutError,
    WrongDlcError,
    decode_status,
)
from services.ftsensor.sim_backend import Push, SimSensor, SimSensorParams
from tests.support import wait_until

TIMEOUT_S = 0.2  # generous: replies take ~0.1 ms, but the machine is shared and busy


class Rig:
    """A driver and an emulator on one private virtual channel."""

    def __init__(self, emulator_kwargs: dict | None = None, timeout_s: float = TIMEOUT_S) -> None:
        self.channel = f"ati-{uuid.uuid4().hex}"
        self.emu_bus = can.Bus(interface="virtual", channel=self.channel)
        self.emu = AtiNetCanEmulator(self.emu_bus, **(emulator_kwargs or {})).start()
        self.buses = [can.Bus(interface="virtual", channel=self.channel)]

        def factory() -> can.BusABC:
            b = can.Bus(interface="virtual", channel=self.channel)
            self.buses.append(b)
            return b

        self.driver = AtiNetCanDriver(self.buses[0], timeout_s=timeout_s, bus_factory=factory,
                                      recovery_interval_s=0.02)

    def close(self) -> None:
        self.emu.stop()
        for b in [*self.buses, self.emu_bus]:
            b.shutdown()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


@pytest.fixture
def started(rig: Rig) -> Rig:
    rig.driver.start(tare_samples=100)
    return rig


def _tolerance(emu: AtiNetCanEmulator) -> np.ndarray:
    """SI error of ±0.5 count rounding per gauge (plus float32 matrix storage), per axis."""
    cal = emu.calibration
    scale = np.array([FORCE_UNITS[cal.force_unit][1] / cal.counts_per_force] * 3
                     + [TORQUE_UNITS[cal.torque_unit][1] / cal.counts_per_torque] * 3)
    return 0.5 * scale * np.abs(cal.matrix.astype(float)).sum(axis=1) * 1.01 + 1e-9


def test_startup_sequence_in_order(rig: Rig) -> None:
    """Truth: the issue's start-up order — serial → firmware → calibration 0 → matrix rows 0..5 → counts → units →
    tare (100 gauge polls) — read from the emulator's request log; DeviceInfo equals the emulator's stored data."""
    info = rig.driver.start(tare_samples=100)
    reqs = [(op, data) for _, op, data in rig.emu.requests]
    expected = [(0x5, b""), (0xF, b""), (0x6, b"\x00")] + [(0x2, bytes([r])) for r in range(6)]
    expected += [(0x7, b""), (0x8, b"")] + [(0x0, b"")] * 100
    assert reqs == expected
    cal = rig.emu.calibration
    assert info.serial == "FT31337" and info.firmware == (2, 3, 45) and info.calibration_index == 0
    np.testing.assert_array_equal(info.matrix, cal.matrix.astype(float))
    assert (info.counts_per_force, info.counts_per_torque) == (640_000, 225_000)
    assert (info.force_unit_name, info.torque_unit_name) == ("N", "N-m")
    np.testing.assert_allclose(info.bias, rig.emu.gauge_offset, atol=0.5)


def test_poll_frames_frame_by_frame(started: Rig) -> None:
    """Truth: the protocol layout — request 0x200 DLC 0; replies 0x200 DLC 8 (status, SG0, SG2, SG4) and 0x201
    DLC 6 (SG1, SG3, SG5), big-endian, decoded here by hand with struct and compared with the emulator's gauges."""
    emu = started.emu
    emu.set_wrench(np.array([3.0, -2.0, 10.0]), np.array([0.2, 0.1, -0.3]))
    n_sent = len(emu.sent)
    r = started.driver.poll()
    assert emu.requests[-1][1:] == (0x0, b"")
    frames = {arb: data for _, arb, data in emu.sent[n_sent:]}
    assert set(frames) == {0x200, 0x201} and len(frames[0x200]) == 8 and len(frames[0x201]) == 6
    status, sg0, sg2, sg4 = struct.unpack(">Hhhh", frames[0x200])
    sg1, sg3, sg5 = struct.unpack(">hhh", frames[0x201])
    ideal, _ = emu.gauges_for(np.array([3.0, -2.0, 10.0, 0.2, 0.1, -0.3]))
    np.testing.assert_array_equal([sg0, sg1, sg2, sg3, sg4, sg5], ideal)
    np.testing.assert_array_equal(r.gauges, ideal)
    assert status == r.status == 0 and not r.faulty and not r.saturated


@pytest.mark.parametrize(("force_unit", "torque_unit"), [(2, 3), (1, 1), (5, 4)])
def test_scaling_nontrivial_matrix_and_units(force_unit: int, torque_unit: int) -> None:
    """Truth: the wrench given to the emulator (SI) is read back in SI through a fully coupled float32 matrix,
    counts 640000/225000 and unit codes N/N·m, lbf/lbf·in, kgf/N·mm, within one gauge count of quantisation."""
    cal = default_calibration(force_unit, torque_unit)
    r = Rig({"calibrations": {0: cal}})
    try:
        info = r.driver.start(tare_samples=100)
        assert info.force_unit_name == FORCE_UNITS[force_unit][0]
        rng = np.random.default_rng(11)
        tol = _tolerance(r.emu)
        for _ in range(10):
            w = np.concatenate([rng.uniform(-40, 40, 3), rng.uniform(-1.5, 1.5, 3)])
            r.emu.set_wrench(w[:3], w[3:])
            reading = r.driver.poll()
            assert not reading.faulty and not reading.saturated
            assert np.all(np.abs(reading.wrench_sensor - w) <= tol), (reading.wrench_sensor - w, tol)
    finally:
        r.close()


def test_calibration_selection_uses_stored_calibration() -> None:
    """Truth: the emulator's calibration table — selecting index 3 (lbf/lbf·in) yields that table's matrix."""
    cals = {0: default_calibration(), 3: default_calibration(1, 1)}
    r = Rig({"calibrations": cals})
    try:
        info = r.driver.start(calibration_index=3, tare_samples=100)
        assert info.calibration_index == 3 and r.emu.selected_calibration == 3
        np.testing.assert_array_equal(info.matrix, cals[3].matrix.astype(float))
        assert (info.force_unit_name, info.torque_unit_name) == ("lbf", "lbf-in")
    finally:
        r.close()


@pytest.mark.parametrize("bit", sorted(STATUS_BITS))
def test_every_status_bit_decoded_and_faulty_within_one_poll(started: Rig, bit: int) -> None:
    """Truth: the issue's status-bit table — each injected bit is decoded by name, with 'any_error' (bit 15) set
    alongside, and the very next poll is faulty; clearing it makes the next poll good."""
    started.emu.set_status_bits(1 << bit)
    r = started.driver.poll()
    assert STATUS_BITS[bit] in r.status_names
    assert "any_error" in r.status_names
    assert r.faulty and r.error is None
    started.emu.clear_faults()
    assert not started.driver.poll().faulty


def test_decode_status_names() -> None:
    """Truth: bit 0 = LSB; unknown bits are reported by number."""
    assert decode_status(0) == ()
    assert decode_status(0b1000_0000_0100_0001) == ("watchdog_reset", "bad_calibration", "any_error")
    assert decode_status(1 << 9) == ("bit9",)


def test_timeout_is_bounded_and_typed() -> None:
    """Truth: the timeout definition — a dropped second frame gives ReplyTimeoutError naming 0x201 as missing and
    carrying the frame that did arrive, within timeout + scheduling margin; the next poll is good again."""
    r = Rig(timeout_s=0.05)
    try:
        r.driver.start(tare_samples=100)
        r.emu.drop_replies(1, slots={0x1})
        t0 = time.monotonic()
        reading = r.driver.poll()
        elapsed = time.monotonic() - t0
        assert reading.faulty and isinstance(reading.error, ReplyTimeoutError)
        assert reading.error.missing == [0x201] and 0x200 in reading.error.received
        assert 0.05 <= elapsed < 0.05 + 0.5
        assert np.all(np.isnan(reading.wrench_sensor))
        # the missing frame may still come: faulty until the bus has been quiet, then good again
        assert isinstance(r.driver.poll().error, LateReplyPendingError)
        wait_until(lambda: not r.driver.poll().faulty, 2.0, "a good poll once the bus is quiet")
    finally:
        r.close()


def test_late_replies_time_out_and_are_drained() -> None:
    """Truth: a reply later than the timeout is a timeout; once it arrives it is stale and must not be taken as
    the answer to the next request (dropped by the drain before the next request)."""
    r = Rig(timeout_s=0.03)
    try:
        r.driver.start(tare_samples=100)
        r.emu.set_wrench(np.array([5.0, 0, 0]), np.zeros(3))
        r.emu.set_reply_delay(0.08)
        late = r.driver.poll()
        assert late.faulty and isinstance(late.error, ReplyTimeoutError)
        r.emu.set_reply_delay(0.0)
        r.emu.set_wrench(np.array([-7.0, 0, 0]), np.zeros(3))
        time.sleep(0.12)  # let the late frames land
        dropped = r.driver.stale_frames_dropped
        good = r.driver.poll()
        assert not good.faulty
        assert good.wrench_sensor[0] == pytest.approx(-7.0, abs=0.05)
        assert r.driver.stale_frames_dropped >= dropped + 2
    finally:
        r.close()


def test_wrong_dlc_rejected(started: Rig) -> None:
    """Truth: the DLC table — a 7-byte 0x200 reply is rejected with WrongDlcError(expected 8, got 7, data)."""
    started.emu.wrong_dlc(1)
    r = started.driver.poll()
    assert r.faulty and isinstance(r.error, WrongDlcError)
    assert (r.error.arbitration_id, r.error.expected, r.error.got) == (0x200, 8, 7)
    assert len(r.error.data) == 7
    wait_until(lambda: not started.driver.poll().faulty, 2.0, "a good poll once the bus is quiet")


def test_out_of_order_replies(rig: Rig) -> None:
    """Truth: matching by arbitration ID — with every multi-frame reply reversed (0x201 before 0x200, matrix
    0x204, 0x203, 0x202) start-up reads the same matrix and polls decode the same wrench."""
    rig.emu.set_out_of_order(True)
    info = rig.driver.start(tare_samples=100)
    np.testing.assert_array_equal(info.matrix, rig.emu.calibration.matrix.astype(float))
    w = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    rig.emu.set_wrench(w[:3], w[3:])
    n_sent = len(rig.emu.sent)
    r = rig.driver.poll()
    assert [arb for _, arb, _ in rig.emu.sent[n_sent:]] == [0x201, 0x200]
    assert np.all(np.abs(r.wrench_sensor - w) <= _tolerance(rig.emu))


def test_bus_off_and_recovery(started: Rig) -> None:
    """Truth: bus-off semantics — after the error frame the driver reports BusFaultError/timeouts (faulty), re-opens
    the bus through its factory and resumes good readings once the board is back (bounded wait)."""
    started.emu.set_wrench(np.array([0.0, 0.0, 4.0]), np.zeros(3))
    t_off = time.monotonic()
    started.emu.bus_off(0.15)
    time.sleep(0.005)
    first = started.driver.poll()
    assert first.faulty and isinstance(first.error, BusFaultError | ReplyTimeoutError)
    t0 = time.monotonic()
    good: RawReading | None = None
    while time.monotonic() - t0 < 3.0:
        r = started.driver.poll()
        if not r.faulty:
            good = r
            break
        time.sleep(0.01)
    assert good is not None, "driver did not recover within 3 s"
    assert time.monotonic() - t_off >= 0.14  # not before the board came back
    assert started.driver.recoveries >= 1 and len(started.buses) >= 2
    assert good.wrench_sensor[2] == pytest.approx(4.0, abs=0.05)


def test_send_failure_is_a_bus_fault_then_recovers(started: Rig) -> None:
    """Truth: python-can raises CanOperationError on a closed bus; the poll reports BusFaultError (faulty) and the
    next polls recover through the bus factory."""
    started.driver.bus.shutdown()
    r = started.driver.poll()
    assert r.faulty and isinstance(r.error, BusFaultError)
    t0 = time.monotonic()
    while started.driver.poll().faulty:
        assert time.monotonic() - t0 < 2.0
        time.sleep(0.01)


def test_saturation_flag() -> None:
    """Truth: i16 full scale — a 200 N load (±32767 ≈ ±65 N here) pins gauges at ±32767 and sets `saturated`."""
    r = Rig()
    try:
        r.driver.start(tare_samples=100)
        r.emu.set_wrench(np.array([200.0, 0, 0]), np.zeros(3))
        reading = r.driver.poll()
        assert reading.saturated and np.max(np.abs(reading.gauges)) == 32767
    finally:
        r.close()


def test_tare_removes_offset_and_preload(rig: Rig) -> None:
    """Truth: tare = mean of gauge counts; with a preload at start-up the reading after tare is zero, and a later
    change of load reads as the difference."""
    rig.emu.set_wrench(np.array([2.0, 0, 0]), np.zeros(3))
    rig.driver.start(tare_samples=100)
    assert np.all(np.abs(rig.driver.poll().wrench_sensor) <= _tolerance(rig.emu))
    rig.emu.set_wrench(np.array([5.0, 0, 0]), np.zeros(3))
    assert rig.driver.poll().wrench_sensor[0] == pytest.approx(3.0, abs=0.05)


def test_poll_rate(started: Rig) -> None:
    """Truth: wall-clock rate — poll_periodically at 500 Hz for 0.3 s yields about 150 readings (50–160 allowed on
    a busy machine: late periods are skipped, never bursted)."""
    readings: list[RawReading] = []
    stop = threading.Event()
    th = threading.Thread(target=started.driver.poll_periodically, args=(readings.append, stop, 500.0))
    th.start()
    time.sleep(0.3)
    stop.set()
    th.join(2.0)
    assert not th.is_alive()
    assert 50 <= len(readings) <= 160
    assert sum(r.faulty for r in readings) == 0


def test_pipeline_over_can_recovers_push_in_R(rig: Rig) -> None:
    """Truth: a scripted push (at the COM, R axes) given to SimSensor, felt by the emulated transducer, read over
    CAN and processed (tare with the mockup weight in, gravity compensation at a new orientation) comes back as
    the same push in R, within CAN quantisation (~0.01 N)."""
    lab_T_R = pin.SE3(pin.exp3(np.array([0.0, 0.0, 0.5])), np.array([1.0, 0.0, 1.0]))
    push = Push(t_s=1.0, duration_s=1.0, force_n=(2.0, -1.0, 0.5), torque_nm=(0.05, 0.0, 0.02))
    sim = SimSensor(SimSensorParams(mass_kg=1.0, pushes=(push,)), rng_seed=0)
    sensor_T_com = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.08]))
    proc = WrenchProcessor(ProcessorConfig(sensor_T_com=sensor_T_com, payload_mass_kg=1.0))
    pose0 = pin.SE3(pin.exp3(np.array([math.pi, 0.0, 0.0])), np.array([0.5, 0.0, 1.2]))
    zero = (np.zeros(3), np.zeros(3))

    def feel(now: float, pose: pin.SE3) -> None:
        f, t = sim.read(now, pose, sensor_T_com, zero, None, lab_T_R)
        rig.emu.set_wrench(f, t)

    feel(0.0, pose0)
    rig.driver.start(tare_samples=100)  # zeroes gauge offset and the weight at pose0
    proc.start_tare()
    for k in range(100):
        r = rig.driver.poll()
        proc.process(r.wrench_sensor[:3], r.wrench_sensor[3:], 0.01 * k, pose0, lab_T_R, faulty=r.faulty)
    assert not proc.taring
    pose1 = pin.SE3(pin.exp3(np.array([math.pi - 0.4, 0.3, 0.0])), np.array([0.5, 0.1, 1.2]))
    feel(1.5, pose1)
    r = rig.driver.poll()
    out = proc.process(r.wrench_sensor[:3], r.wrench_sensor[3:], 1.5, pose1, lab_T_R, faulty=r.faulty,
                       saturated=r.saturated)
    assert out.usable
    np.testing.assert_allclose(out.force_R, push.force_n, atol=0.02)
    np.testing.assert_allclose(out.torque_R, push.torque_nm, atol=0.002)
