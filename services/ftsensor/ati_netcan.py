"""ATI Net CAN OEM driver (manual 9610-05-1030) over python-can.

Protocol (all fields big-endian, standard 11-bit IDs ``(base_id << 4) | opcode``; base 0x20 → 0x200–0x20F):

======  ==========================  =========================================================================
opcode  request (DLC)               reply
======  ==========================  =========================================================================
0x0     poll gauges (0)             +0x0 DLC 8: status u16, SG0, SG2, SG4 i16; +0x1 DLC 6: SG1, SG3, SG5 i16
0x2     matrix row (1: row 0–5)     +0x2, +0x3, +0x4 DLC 8: two float32 each (columns SG0–1, SG2–3, SG4–5)
0x5     serial number (0)           +0x5 DLC 8: ASCII, NUL-padded
0x6     select calibration (1)      +0x6 DLC 1: the selected index
0x7     counts per unit (0)         +0x7 DLC 8: counts per force u32, counts per torque u32
0x8     unit codes (0)              +0x8 DLC 2: force unit u8, torque unit u8
0xC     reset (0)                   none
0xF     firmware version (0)        +0xF DLC 4: major u8, minor u8, build u16
======  ==========================  =========================================================================

Scaling: wrench_units = M·(SG − bias); forces ÷ counts-per-force, torques ÷ counts-per-torque, then unit codes → SI.
Unit codes (ATI's table, as printed in ATI manual 9610-05-Ethernet Axia §10.5 "Read Calibration Info Response",
the same codes as the Net CAN OEM manual): force 1 lbf, 2 N, 3 klbf, 4 kN, 5 kgf, 6 gf; torque 1 lbf·in,
2 lbf·ft, 3 N·m, 4 N·mm, 5 kgf·cm, 6 kN·m. The matrix-row reply IDs +0x2/+0x3/+0x4 follow the open-source
griloHBG/ati-netcanoem-cpp driver.

Robustness rules: replies are matched by arbitration ID (never by arrival order); every read has a timeout;
replies with a wrong DLC are rejected; stale frames are drained before each request; error frames and send
failures mark the bus as errored and `poll` recovers (re-opening the bus through `bus_factory` if one is given).
`poll` never raises for communication faults: it returns a reading with ``faulty=True`` and the typed error.

Late replies: the protocol has no sequence numbers, so a reply that arrives after its request timed out would
look exactly like the answer to the next request. After any incomplete transaction the driver therefore sends
nothing until the board's reply IDs have been quiet for `quiet_s` (default twice the timeout), discarding what
arrives meanwhile; `poll` does not wait for that (it reports faulty readings until the bus is quiet). A reply
later than the timeout plus the quiet time cannot be told from a fresh one by any driver of this protocol.
Own frames (buses that echo what they send: python-can's `receive_own_messages`, SocketCAN loopback) are
recognised by `Message.is_rx` and never taken as a reply. Start-up requests are retried `startup_attempts` times.
"""

from __future__ import annotations

import dataclasses
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

import can
import numpy as np

T = TypeVar("T")

__all__ = [
    "FORCE_UNITS",
    "STATUS_BITS",
    "TORQUE_UNITS",
    "AtiNetCanConfig",
    "AtiNetCanDriver",
    "AtiNetCanError",
    "BusFaultError",
    "CalibrationError",
    "DeviceInfo",
    "LateReplyPendingError",
    "Opcode",
    "RawReading",
    "ReplyTimeoutError",
    "TareError",
    "WrongDlcError",
    "decode_status",
    "open_bus",
]


class Opcode:
    """Net CAN OEM opcodes (low nibble of the arbitration ID)."""

    READ_SG = 0x0
    READ_SG_2 = 0x1  # second reply frame of READ_SG
    READ_MATRIX = 0x2
    READ_SERIAL = 0x5
    SELECT_CALIBRATION = 0x6
    READ_COUNTS = 0x7
    READ_UNITS = 0x8
    RESET = 0xC
    READ_FIRMWARE = 0xF


STATUS_BITS: dict[int, str] = {
    0: "watchdog_reset",
    1: "adc_check_high",
    2: "adc_check_low",
    3: "ground_out_of_range",
    4: "supply_high",
    5: "supply_low",
    6: "bad_calibration",
    7: "eeprom_failure",
    8: "invalid_configuration",
    11: "temperature_high",
    12: "temperature_low",
    14: "can_bus_error",
    15: "any_error",
}
"""Status word bit (0 = LSB) → name."""

LBF_N = 4.4482216152605
"""One pound-force [N] (exact by definition of the avoirdupois pound and g_n)."""
G_N = 9.80665
"""Standard gravity [m/s²] (kgf, gf)."""
INCH_M = 0.0254
FOOT_M = 0.3048

FORCE_UNITS: dict[int, tuple[str, float]] = {
    1: ("lbf", LBF_N),
    2: ("N", 1.0),
    3: ("klbf", 1000.0 * LBF_N),
    4: ("kN", 1000.0),
    5: ("kgf", G_N),
    6: ("gf", 1e-3 * G_N),
}
"""ATI force unit code → (name, newtons per unit)."""

TORQUE_UNITS: dict[int, tuple[str, float]] = {
    1: ("lbf-in", LBF_N * INCH_M),
    2: ("lbf-ft", LBF_N * FOOT_M),
    3: ("N-m", 1.0),
    4: ("N-mm", 1e-3),
    5: ("kgf-cm", G_N * 0.01),
    6: ("kN-m", 1000.0),
}
"""ATI torque unit code → (name, newton-metres per unit)."""

GAUGE_LIMIT = 32767
"""|SG| at or above this is saturated (i16 full scale) [counts]."""

REPLY_DLC: dict[int, int] = {0x0: 8, 0x1: 6, 0x2: 8, 0x3: 8, 0x4: 8, 0x5: 8, 0x6: 1, 0x7: 8, 0x8: 2, 0xF: 4}
"""Expected DLC of each reply, by opcode slot."""


def decode_status(status: int) -> tuple[str, ...]:
    """Names of the set status bits, LSB first (unknown bits as ``bit<N>``)."""
    return tuple(STATUS_BITS.get(b, f"bit{b}") for b in range(16) if status >> b & 1)


# --------------------------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------------------------
class AtiNetCanError(Exception):
    """Base class of the driver's errors."""


class ReplyTimeoutError(AtiNetCanError):
    """Not every expected reply arrived in time.

    Attributes: opcode, missing (arbitration IDs), received ({id: data}), timeout_s.
    """

    def __init__(self, opcode: int, missing: list[int], received: dict[int, bytes], timeout_s: float) -> None:
        self.opcode, self.missing, self.received, self.timeout_s = opcode, missing, received, timeout_s
        super().__init__(
            f"opcode 0x{opcode:X}: no reply on {[hex(i) for i in missing]} within {timeout_s * 1e3:.1f} ms "
            f"(got {({hex(k): v.hex() for k, v in received.items()})})"
        )


class WrongDlcError(AtiNetCanError):
    """A reply had an unexpected data length. Attributes: arbitration_id, expected, got, data."""

    def __init__(self, arbitration_id: int, expected: int, got: int, data: bytes) -> None:
        self.arbitration_id, self.expected, self.got, self.data = arbitration_id, expected, got, data
        super().__init__(f"reply 0x{arbitration_id:03X}: DLC {got} (expected {expected}), data {data.hex()}")


class BusFaultError(AtiNetCanError):
    """The bus reported an error (error frame, bus-off, send failure). Attributes: detail, error_frame_id."""

    def __init__(self, detail: str, error_frame_id: int | None = None) -> None:
        self.detail, self.error_frame_id = detail, error_frame_id
        super().__init__(detail)


class CalibrationError(AtiNetCanError):
    """The device's calibration is unusable. Attributes: detail, matrix, units."""

    def __init__(self, detail: str, matrix: np.ndarray | None = None, units: tuple[int, int] | None = None):
        self.detail, self.matrix, self.units = detail, matrix, units
        super().__init__(detail)


class LateReplyPendingError(AtiNetCanError):
    """A request timed out and its reply may still arrive: nothing is sent until the bus is quiet."""

    def __init__(self, quiet_s: float, discarded: int) -> None:
        super().__init__(f"waiting for {quiet_s * 1e3:.3g} ms of bus silence after a timed-out request "
                         f"({discarded} late frames discarded so far)")


class TareError(AtiNetCanError):
    """Too few good samples for a tare. Attributes: wanted, got, last_error."""

    def __init__(self, wanted: int, got: int, last_error: Exception | None) -> None:
        self.wanted, self.got, self.last_error = wanted, got, last_error
        super().__init__(f"tare: {got}/{wanted} good samples; last error: {last_error}")


CAN_ERR_BUSOFF = 0x40
"""Linux SocketCAN error class bit for bus-off in an error frame's ID."""


# --------------------------------------------------------------------------------------------------------------
# Config and results
# --------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AtiNetCanConfig:
    """Lab configuration of the CAN backend.

    Attributes:
        interface: python-can interface ("socketcan" in the lab, "virtual" in tests).
        channel: bus channel ("can0").
        bitrate: bit rate [bit/s] (1 Mbit/s, the Net CAN default).
        base_id: the board's base ID (7 bits), IDs are (base_id << 4) | opcode.
        poll_rate_hz: gauge polling rate [Hz].
        timeout_s: per-request reply timeout [s].
        tare_samples: gauge samples averaged at start-up tare.
        calibration_index: calibration selected at start-up (0–15).
    """

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    base_id: int = 0x20
    poll_rate_hz: float = 500.0
    timeout_s: float = 0.01
    tare_samples: int = 100
    calibration_index: int = 0


def open_bus(config: AtiNetCanConfig) -> can.BusABC:
    """Open the configured python-can bus (SocketCAN ignores the bit rate: set it with `ip link`)."""
    if config.interface == "socketcan":
        return can.Bus(interface="socketcan", channel=config.channel)
    return can.Bus(interface=config.interface, channel=config.channel, bitrate=config.bitrate)


@dataclass(frozen=True)
class DeviceInfo:
    """What start-up read from the board.

    Attributes: serial, firmware (major, minor, build), calibration_index, matrix (6×6 float32 values),
    counts_per_force, counts_per_torque, force_unit / torque_unit codes and names, bias (6,) gauge counts.
    """

    serial: str
    firmware: tuple[int, int, int]
    calibration_index: int
    matrix: np.ndarray
    counts_per_force: int
    counts_per_torque: int
    force_unit: int
    torque_unit: int
    force_unit_name: str
    torque_unit_name: str
    bias: np.ndarray


@dataclass(frozen=True)
class RawReading:
    """One gauge poll.

    Attributes:
        gauges: SG0..SG5 [counts] (zeros if the poll failed).
        status: status word; status_names: its set bits by name.
        wrench_sensor: [Fx, Fy, Fz, Tx, Ty, Tz] in SI (N, N·m), sensor axes (NaN if the poll failed).
        faulty: any status error bit, timeout, wrong DLC, bus fault or non-finite value.
        saturated: a gauge at ±32767.
        error: the communication error, if any.
        t_s: monotonic time the poll completed [s].
    """

    gauges: np.ndarray
    status: int
    status_names: tuple[str, ...]
    wrench_sensor: np.ndarray
    faulty: bool
    saturated: bool
    error: AtiNetCanError | None = None
    t_s: float = 0.0


STATUS_ERROR_MASK = 0xFFFF
"""Status bits that make a reading faulty (all defined bits are faults)."""


# --------------------------------------------------------------------------------------------------------------
@dataclass
class AtiNetCanDriver:
    """Request/response driver for one Net CAN OEM board.

    Args:
        bus: an open python-can bus.
        base_id: board base ID (0x20 → IDs 0x200–0x20F).
        timeout_s: reply timeout per request [s].
        bus_factory: optional callable re-opening the bus after bus-off (the old bus is shut down).
        recovery_interval_s: minimum time between two recovery attempts [s].
        clock: monotonic clock [s] (injectable for tests).
        quiet_s: bus silence required after a timed-out request before the next one [s] (None: 2 × timeout_s).
        startup_attempts: tries of each start-up request (a lost reply during start-up is retried).
    """

    bus: can.BusABC
    base_id: int = 0x20
    timeout_s: float = 0.01
    bus_factory: Callable[[], can.BusABC] | None = None
    recovery_interval_s: float = 0.05
    clock: Callable[[], float] = time.monotonic
    quiet_s: float | None = None
    startup_attempts: int = 3
    info: DeviceInfo | None = field(default=None, init=False)
    bus_errored: bool = field(default=False, init=False)
    stale_frames_dropped: int = field(default=0, init=False)
    own_echoes_skipped: int = field(default=0, init=False)
    recoveries: int = field(default=0, init=False)
    #: Frames from the board discarded while waiting for a quiet bus (also counted in `stale_frames_dropped`).
    late_frames_discarded: int = field(default=0, init=False)
    startup_retries: int = field(default=0, init=False)
    _resync: bool = field(default=False, init=False, repr=False)
    _last_rx_s: float = field(default=0.0, init=False, repr=False)
    _last_recovery_s: float = field(default=-1e9, init=False, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)
    _bias: np.ndarray = field(default_factory=lambda: np.zeros(6), init=False, repr=False)
    _scale: np.ndarray | None = field(default=None, init=False, repr=False)
    _matrix: np.ndarray = field(default_factory=lambda: np.eye(6), init=False, repr=False)

    def __post_init__(self) -> None:
        if not 0 <= self.base_id <= 0x7F:
            raise ValueError(f"base_id must be a 7-bit value (0..0x7F), got 0x{self.base_id:X}")
        if self.timeout_s <= 0.0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")
        if self.quiet_s is not None and self.quiet_s < 0.0:
            raise ValueError(f"quiet_s must be >= 0, got {self.quiet_s}")
        if self.startup_attempts < 1:
            raise ValueError(f"startup_attempts must be >= 1, got {self.startup_attempts}")

    # ---------------------------------------------------------------- low level
    def can_id(self, opcode: int) -> int:
        """Arbitration ID of an opcode slot."""
        return (self.base_id << 4) | opcode

    def _drain(self) -> None:
        """Discard frames already queued (late replies to earlier requests) before a new request."""
        while True:
            try:
                msg = self.bus.recv(0.0)
            except can.CanError as exc:
                self.bus_errored = True
                raise BusFaultError(f"receive failed: {exc}") from exc
            if msg is None:
                return
            if msg.is_error_frame:
                self.bus_errored = True
            self.stale_frames_dropped += 1

    @property
    def quiet_time_s(self) -> float:
        """The bus silence required after a timed-out request [s]."""
        return 2.0 * self.timeout_s if self.quiet_s is None else self.quiet_s

    def _quiet(self, block: bool) -> bool:
        """After a timed-out request: True once the board's reply IDs have been silent for `quiet_time_s` since
        the timeout or the last frame's arrival (late replies are discarded meanwhile). Without `block` it only
        takes what is queued; with it, it waits at most 10 quiet times."""
        quiet = self.quiet_time_s
        give_up = self.clock() + (10.0 * quiet if block else 0.0)
        while True:
            self._take_late(0.0)
            now = self.clock()
            left = self._last_rx_s + quiet - now
            if left <= 0.0:
                self._resync = False
                return True
            if not block or now >= give_up:
                return False
            self._take_late(min(left, give_up - now))

    def _take_late(self, timeout_s: float) -> None:
        """Discard what is queued (timeout 0) or the next frame within `timeout_s`; a frame from the board moves
        the start of the quiet time to its arrival."""
        while True:
            try:
                msg = self.bus.recv(timeout_s)
            except can.CanError as exc:
                self.bus_errored = True
                raise BusFaultError(f"receive failed: {exc}") from exc
            if msg is None:
                return
            if msg.is_error_frame:
                self.bus_errored = True
                raise BusFaultError(f"error frame while waiting for a quiet bus (class 0x{msg.arbitration_id:X})",
                                    msg.arbitration_id)
            self.stale_frames_dropped += 1
            if msg.is_rx and msg.arbitration_id >> 4 == self.base_id:  # a late reply: discarded, never an answer
                self.late_frames_discarded += 1
                # its arrival on the driver's clock (python-can stamps frames with the wall clock)
                age = min(max(time.time() - msg.timestamp, 0.0), 1.0) if msg.timestamp > 0 else 0.0
                self._last_rx_s = max(self._last_rx_s, self.clock() - age)
            if timeout_s > 0.0:
                return

    def _send(self, opcode: int, data: bytes = b"") -> None:
        try:
            self.bus.send(can.Message(arbitration_id=self.can_id(opcode), data=data, is_extended_id=False),
                          timeout=self.timeout_s)
        except can.CanError as exc:
            self.bus_errored = True
            raise BusFaultError(f"send 0x{self.can_id(opcode):03X} failed: {exc}") from exc

    def transact(self, opcode: int, data: bytes, reply_slots: tuple[int, ...]) -> dict[int, bytes]:
        """Send one request and collect one reply on each slot (by arbitration ID, any order).

        Raises ReplyTimeoutError, WrongDlcError or BusFaultError. Frames on other IDs are ignored (counted as stale).
        """
        with self._lock:
            if self._resync and not self._quiet(block=True):
                raise LateReplyPendingError(self.quiet_time_s, self.late_frames_discarded)
            self._drain()
            try:
                return self._exchange(opcode, data, reply_slots)
            except (ReplyTimeoutError, WrongDlcError):
                # the (rest of the) reply may still come: it must never be taken as the next request's answer
                self._resync, self._last_rx_s = True, self.clock()
                raise

    def _exchange(self, opcode: int, data: bytes, reply_slots: tuple[int, ...]) -> dict[int, bytes]:
        """Send the request and collect its replies (the lock is held)."""
        self._send(opcode, data)
        want = {self.can_id(s): s for s in reply_slots}
        got: dict[int, bytes] = {}
        # Interfaces that deliver a node's own frames (virtual or SocketCAN with receive_own_messages) mark
        # them `is_rx=False`: never a reply (the calibration-select request looks exactly like its reply).
        # For interfaces that do not mark them, skip one echo of the request that cannot be the reply.
        echo: tuple[int, bytes] | None = (self.can_id(opcode), bytes(data))
        deadline = self.clock() + self.timeout_s
        while len(got) < len(want):
            remaining = deadline - self.clock()
            if remaining <= 0.0:
                break
            try:
                msg = self.bus.recv(remaining)
            except can.CanError as exc:
                self.bus_errored = True
                raise BusFaultError(f"receive failed: {exc}") from exc
            if msg is None:
                break
            if msg.is_error_frame:
                self.bus_errored = True
                kind = "bus-off" if msg.arbitration_id & CAN_ERR_BUSOFF else "error frame"
                raise BusFaultError(f"{kind} (error class 0x{msg.arbitration_id:X})", msg.arbitration_id)
            if not msg.is_rx:  # our own frame, echoed by the interface
                self.own_echoes_skipped += 1
                continue
            expected_dlc = REPLY_DLC.get(want.get(msg.arbitration_id, -1), -1)
            if (echo is not None and msg.dlc != expected_dlc
                    and (msg.arbitration_id, bytes(msg.data[: msg.dlc])) == echo):
                echo = None
                self.own_echoes_skipped += 1
                continue
            slot = want.get(msg.arbitration_id)
            if slot is None or msg.is_remote_frame or msg.is_extended_id:
                self.stale_frames_dropped += 1
                continue
            if msg.dlc != REPLY_DLC[slot]:
                raise WrongDlcError(msg.arbitration_id, REPLY_DLC[slot], msg.dlc, bytes(msg.data))
            got[msg.arbitration_id] = bytes(msg.data[: msg.dlc])
        missing = [i for i in want if i not in got]
        if missing:
            raise ReplyTimeoutError(opcode, missing, got, self.timeout_s)
        return {want[i]: d for i, d in got.items()}

    # ---------------------------------------------------------------- commands
    def read_serial(self) -> str:
        """Serial number (ASCII, NUL-stripped)."""
        data = self.transact(Opcode.READ_SERIAL, b"", (0x5,))[0x5]
        return data.split(b"\0", 1)[0].decode("ascii", errors="replace")

    def read_firmware(self) -> tuple[int, int, int]:
        """(major, minor, build)."""
        return struct.unpack(">BBH", self.transact(Opcode.READ_FIRMWARE, b"", (0xF,))[0xF])

    def select_calibration(self, index: int) -> int:
        """Select calibration `index` (0–15); returns the index the board echoed."""
        if not 0 <= index <= 15:
            raise ValueError(f"calibration index must be 0..15, got {index}")
        echoed = self.transact(Opcode.SELECT_CALIBRATION, bytes([index]), (0x6,))[0x6][0]
        if echoed != index:
            raise CalibrationError(f"selected calibration {index}, board reports {echoed}")
        return echoed

    def read_matrix_row(self, row: int) -> np.ndarray:
        """Row `row` (0 Fx … 5 Tz) of the calibration matrix: coefficients of SG0..SG5."""
        replies = self.transact(Opcode.READ_MATRIX, bytes([row]), (0x2, 0x3, 0x4))
        return np.array([v for s in (0x2, 0x3, 0x4) for v in struct.unpack(">ff", replies[s])])

    def read_counts(self) -> tuple[int, int]:
        """(counts per force unit, counts per torque unit)."""
        return struct.unpack(">II", self.transact(Opcode.READ_COUNTS, b"", (0x7,))[0x7])

    def read_units(self) -> tuple[int, int]:
        """(force unit code, torque unit code)."""
        return struct.unpack(">BB", self.transact(Opcode.READ_UNITS, b"", (0x8,))[0x8])

    def reset(self) -> None:
        """Reset the board (no reply)."""
        with self._lock:
            self._send(Opcode.RESET)

    def read_gauges(self) -> tuple[np.ndarray, int]:
        """One gauge poll: (SG0..SG5 [counts], status word). Raises on communication faults."""
        r = self.transact(Opcode.READ_SG, b"", (0x0, 0x1))
        status, sg0, sg2, sg4 = struct.unpack(">Hhhh", r[0x0])
        sg1, sg3, sg5 = struct.unpack(">hhh", r[0x1])
        return np.array([sg0, sg1, sg2, sg3, sg4, sg5], dtype=np.int64), status

    # ---------------------------------------------------------------- start-up, scaling, tare
    def _retried(self, read: Callable[..., T], *args: int) -> T:
        """One start-up request, retried up to `startup_attempts` times on a lost, late or malformed reply."""
        for attempt in range(1, self.startup_attempts + 1):
            try:
                return read(*args)
            except (ReplyTimeoutError, WrongDlcError, LateReplyPendingError):
                if attempt == self.startup_attempts:
                    raise
                self.startup_retries += 1
        raise AssertionError("unreachable")

    def start(self, calibration_index: int = 0, tare_samples: int = 100) -> DeviceInfo:
        """Start-up: serial → firmware → calibration → matrix rows → counts → units → tare (each request retried
        up to `startup_attempts` times)."""
        serial = self._retried(self.read_serial)
        firmware = self._retried(self.read_firmware)
        cal = self._retried(self.select_calibration, calibration_index)
        matrix = np.vstack([self._retried(self.read_matrix_row, r) for r in range(6)])
        cpf, cpt = self._retried(self.read_counts)
        fu, tu = self._retried(self.read_units)
        if not np.all(np.isfinite(matrix)) or abs(np.linalg.det(matrix)) == 0.0:
            raise CalibrationError("calibration matrix is singular or non-finite", matrix, (fu, tu))
        if fu not in FORCE_UNITS or tu not in TORQUE_UNITS:
            raise CalibrationError(f"unknown unit codes force={fu} torque={tu}", matrix, (fu, tu))
        if cpf == 0 or cpt == 0:
            raise CalibrationError(f"zero counts per unit ({cpf}, {cpt})", matrix, (fu, tu))
        self._scale = np.array([FORCE_UNITS[fu][1] / cpf] * 3 + [TORQUE_UNITS[tu][1] / cpt] * 3)
        self._matrix = matrix
        self.info = DeviceInfo(serial, firmware, cal, matrix, cpf, cpt, fu, tu, FORCE_UNITS[fu][0],
                               TORQUE_UNITS[tu][0], np.zeros(6))
        if tare_samples > 0:
            self.tare(tare_samples)
        return self.info

    def wrench_from_gauges(self, gauges: np.ndarray) -> np.ndarray:
        """SI wrench (6,) from gauge counts with the current bias: M·(SG − bias) ÷ counts, unit codes → SI."""
        if self._scale is None:
            raise AtiNetCanError("driver not started: call start() first")
        return self._scale * (self._matrix @ (np.asarray(gauges, dtype=float) - self._bias))

    @property
    def bias(self) -> np.ndarray:
        """Gauge bias [counts] subtracted before the matrix."""
        return self._bias.copy()

    def tare(self, n_samples: int = 100, max_failures: int | None = None) -> np.ndarray:
        """Average `n_samples` good gauge polls into the bias; raises TareError after too many failures."""
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}")
        max_failures = n_samples if max_failures is None else max_failures
        acc = np.zeros(6)
        good = fails = 0
        last: Exception | None = None
        while good < n_samples:
            try:
                g, status = self.read_gauges()
                if status & STATUS_ERROR_MASK or np.any(np.abs(g) >= GAUGE_LIMIT):
                    raise AtiNetCanError(f"status 0x{status:04X} {decode_status(status)} during tare")
                acc += g
                good += 1
            except AtiNetCanError as exc:
                last = exc
                fails += 1
                if fails > max_failures:
                    raise TareError(n_samples, good, last) from exc
        self._bias = acc / n_samples
        if self.info is not None:
            self.info = dataclasses.replace(self.info, bias=self._bias.copy())
        return self._bias.copy()

    # ---------------------------------------------------------------- polling and recovery
    def recover(self) -> bool:
        """Try to bring the link back after a bus fault: re-open the bus (if a factory was given), drain, and
        check the board answers a firmware read. Returns True on success."""
        self._last_recovery_s = self.clock()
        if self.bus_factory is not None:
            try:
                self.bus.shutdown()
            except can.CanError:
                pass
            self.bus = self.bus_factory()
        self.bus_errored = False
        try:
            self.read_firmware()
        except AtiNetCanError:
            self.bus_errored = True
            return False
        self.recoveries += 1
        return True

    def poll(self) -> RawReading:
        """One poll; never raises for device or communication faults (see `RawReading.faulty` / `.error`)."""
        nan = np.full(6, np.nan)
        if self.bus_errored:
            if self.clock() - self._last_recovery_s < self.recovery_interval_s or not self.recover():
                err = BusFaultError("bus fault; recovery pending")
                return RawReading(np.zeros(6, np.int64), 0, (), nan, True, False, err, self.clock())
        try:
            if self._resync and not self._quiet(block=False):  # never waits: the loop goes on, faulty meanwhile
                raise LateReplyPendingError(self.quiet_time_s, self.late_frames_discarded)
            g, status = self.read_gauges()
        except AtiNetCanError as exc:
            return RawReading(np.zeros(6, np.int64), 0, (), nan, True, False, exc, self.clock())
        w = self.wrench_from_gauges(g)
        saturated = bool(np.any(np.abs(g) >= GAUGE_LIMIT))
        faulty = bool(status & STATUS_ERROR_MASK) or not bool(np.all(np.isfinite(w)))
        return RawReading(g, status, decode_status(status), w, faulty, saturated, None, self.clock())

    def poll_periodically(
        self, on_reading: Callable[[RawReading], None], stop: threading.Event, rate_hz: float = 500.0
    ) -> None:
        """Poll at `rate_hz` [Hz] on absolute deadlines (no drift) until `stop` is set; hands each reading to
        `on_reading` (which must not block). Overruns skip missed periods instead of bursting."""
        period = 1.0 / rate_hz
        next_t = self.clock()
        while not stop.is_set():
            on_reading(self.poll())
            next_t += period
            now = self.clock()
            if next_t < now:
                next_t = now + period - ((now - next_t) % period)
            stop.wait(max(0.0, next_t - now))
