"""ATI Net CAN driver defects of issue #14 (item 5), against the independent board emulator, real CAN frames over
python-can's `virtual` bus: late replies never become the next poll's answer, own frames on echoing buses are
never a reply, start-up requests are retried a bounded number of times."""

from __future__ import annotations

import uuid

import can
import numpy as np
import pytest

from services.ftsensor.ati_emulator import AtiNetCanEmulator, default_calibration
from services.ftsensor.ati_netcan import AtiNetCanDriver, LateReplyPendingError, Opcode, ReplyTimeoutError
from tests.support import wait_until


class EchoRig:
    """Driver and emulator on one private virtual channel; the driver's bus may echo its own frames."""

    def __init__(self, receive_own_messages: bool = False, **emulator_kwargs: object) -> None:
        channel = f"ati-faults-{uuid.uuid4().hex}"
        self.emu_bus = can.Bus(interface="virtual", channel=channel)
        self.emu = AtiNetCanEmulator(self.emu_bus, **emulator_kwargs).start()  # type: ignore[arg-type]
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=receive_own_messages)
        self.driver = AtiNetCanDriver(self.bus, timeout_s=0.2)

    def close(self) -> None:
        self.emu.stop()
        self.bus.shutdown()
        self.emu_bus.shutdown()


def good_poll(driver: AtiNetCanDriver, seen: list | None = None) -> object:
    """One poll: the reading if it is good, else None (every reading appended to `seen`)."""
    r = driver.poll()
    if seen is not None:
        seen.append(r)
    return None if r.faulty else r


@pytest.fixture
def rig() -> EchoRig:
    r = EchoRig()
    yield r  # type: ignore[misc]
    r.close()


@pytest.mark.parametrize("delay_ms", [12.0, 15.0, 25.0])
def test_late_replies_never_become_a_good_reading(rig: EchoRig, delay_ms: float) -> None:
    """Regression (27 of 30 polls reported a stale reading as good with replies 12 ms late at the 10 ms default).
    Truth: the emulated transducer feels a different wrench before every poll (i·0.5 N), so a good reading must
    decode to *this* poll's wrench; with every reply later than the timeout no reading may be good at all, and
    after the delay goes away the readings are good and current again."""
    rig.driver.start(tare_samples=10)
    rig.driver.timeout_s = 0.010  # the driver's default; quiet time 2 × 10 ms
    rig.emu.set_reply_delay(delay_ms * 1e-3)
    good = stale = faulty = 0
    for i in range(1, 31):  # back to back, as poll_periodically does after an overrun
        rig.emu.set_wrench(np.array([0.5 * i, 0.0, 0.0]), np.zeros(3))
        r = rig.driver.poll()
        if r.faulty:
            faulty += 1
            assert isinstance(r.error, ReplyTimeoutError | LateReplyPendingError), r.error
        elif abs(r.wrench_sensor[0] - 0.5 * i) < 0.05:  # 0.05 N: ±0.5 count rounding is ~2e-3 N here
            good += 1
        else:
            stale += 1
    assert (good, stale, faulty) == (0, 0, 30)
    rig.emu.set_reply_delay(0.0)
    rig.emu.set_wrench(np.array([-7.0, 0.0, 0.0]), np.zeros(3))
    r = wait_until(lambda: good_poll(rig.driver), 3.0, "a good poll again")
    assert r.wrench_sensor[0] == pytest.approx(-7.0, abs=0.05)  # type: ignore[union-attr]
    assert rig.driver.late_frames_discarded >= 2  # the late replies were seen and thrown away
    for i in range(10):  # and every following poll is current
        rig.emu.set_wrench(np.array([0.3 * i, 0.0, 0.0]), np.zeros(3))
        r = rig.driver.poll()
        assert not r.faulty and r.wrench_sensor[0] == pytest.approx(0.3 * i, abs=0.05)


def test_late_reply_after_a_lost_one_is_not_taken_for_the_next_answer(rig: EchoRig) -> None:
    """One request's reply is delayed past the timeout, the wrench changes, the next request is answered on
    time: the driver must not send (and so cannot mismatch) until the late frames have landed and the bus was
    quiet; the next good reading shows the new wrench, never the old one."""
    rig.driver.start(tare_samples=10)
    rig.driver.timeout_s = 0.010
    rig.emu.set_wrench(np.array([5.0, 0.0, 0.0]), np.zeros(3))
    rig.emu.set_reply_delay(0.015)
    assert isinstance(rig.driver.poll().error, ReplyTimeoutError)
    rig.emu.set_reply_delay(0.0)
    rig.emu.set_wrench(np.array([-3.0, 0.0, 0.0]), np.zeros(3))
    readings = []
    r = wait_until(lambda: good_poll(rig.driver, readings), 3.0, "a good poll")
    assert r.wrench_sensor[0] == pytest.approx(-3.0, abs=0.05)  # type: ignore[union-attr]
    assert all(x.faulty for x in readings[:-1])
    assert rig.driver.late_frames_discarded == 2  # both frames of the late reply (0x200, 0x201)


def test_own_frames_on_an_echoing_bus_are_never_a_reply() -> None:
    """Regression: on a bus that echoes own frames, the calibration-select request (0x206, [index]) is
    byte-for-byte its own acknowledgement and was taken as it. Truth: with no board answering, selecting must
    time out; with the board, start-up selects the stored calibration and every echo is counted as skipped."""
    r = EchoRig(receive_own_messages=True, calibrations={0: default_calibration(), 3: default_calibration(1, 1)})
    try:
        r.emu.stop()  # nobody answers: only our own echo comes back
        r.driver.timeout_s = 0.05
        with pytest.raises(ReplyTimeoutError):
            r.driver.select_calibration(3)
        assert r.driver.own_echoes_skipped == 1
        r.emu.start()
        r.driver.timeout_s = 0.2
        wait_until(lambda: r.driver._quiet(block=False), 3.0, "a quiet bus")
        info = r.driver.start(calibration_index=3, tare_samples=10)
        assert info.calibration_index == 3 and r.emu.selected_calibration == 3
        assert (info.force_unit, info.torque_unit) == (1, 1)
        # one echo per request: serial, firmware, select, 6 matrix rows, counts, units, 10 tare polls (+1 above)
        assert r.driver.own_echoes_skipped == 1 + 11 + 10
        assert not r.driver.poll().faulty
    finally:
        r.close()


def test_startup_requests_are_retried_a_bounded_number_of_times(rig: EchoRig) -> None:
    """Regression: one lost reply during start-up aborted `start()`. Truth: the request log of the emulator —
    lost replies are retried (at most `startup_attempts` tries each), then start-up fails with the typed error."""
    rig.driver.timeout_s = 0.05
    rig.emu.drop_replies(2, slots={0x5})  # the serial number's reply, twice
    info = rig.driver.start(tare_samples=10)
    assert info.serial == "FT31337" and rig.driver.startup_retries == 2
    assert sum(1 for _, op, _ in rig.emu.requests if op == Opcode.READ_SERIAL) == 3
    rig.emu.drop_replies(3, slots={0x8})  # the unit codes' reply, three times: more than 3 attempts allow
    n0 = sum(1 for _, op, _ in rig.emu.requests if op == Opcode.READ_UNITS)
    with pytest.raises(ReplyTimeoutError):
        rig.driver.start(tare_samples=10)
    assert sum(1 for _, op, _ in rig.emu.requests if op == Opcode.READ_UNITS) - n0 == rig.driver.startup_attempts
