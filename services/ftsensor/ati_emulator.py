"""A faithful ATI Net CAN OEM board emulator on a python-can bus (for tests and demos without hardware).

It answers every opcode `ati_netcan` uses from a stored calibration (a non-trivial 6×6 matrix, counts per unit
≠ 1e6, selectable unit codes), encodes the wrench the transducer "feels" (`set_wrench`, SI) into strain-gauge
counts by inverting the calibration (SG = M⁻¹·[F/u_F·cpf, T/u_T·cpt] + offset, rounded, saturated at ±32767), and
injects faults: status bits, dropped replies, late replies, wrong DLC, out-of-order multi-frame replies and
bus-off (an error frame with the SocketCAN bus-off class, then silence for a while).

It runs in its own thread on its own bus object (on `virtual`, another `Bus` on the same channel; across
processes, `udp_multicast` inside a loopback-only network namespace). Protocol table: see `ati_netcan`.
"""

from __future__ import annotations

import heapq
import itertools
import struct
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import can
import numpy as np

from services.ftsensor.ati_netcan import CAN_ERR_BUSOFF, FORCE_UNITS, GAUGE_LIMIT, TORQUE_UNITS, Opcode

__all__ = ["AtiNetCanEmulator", "EmulatorCalibration", "default_calibration"]


@dataclass(frozen=True)
class EmulatorCalibration:
    """One stored calibration of the emulated board.

    Attributes:
        matrix: 6×6 gauge → wrench-counts matrix (stored and sent as float32).
        counts_per_force, counts_per_torque: counts per force / torque unit.
        force_unit, torque_unit: ATI unit codes (see `ati_netcan.FORCE_UNITS` / `TORQUE_UNITS`).
    """

    matrix: np.ndarray
    counts_per_force: int = 640_000
    counts_per_torque: int = 225_000
    force_unit: int = 2
    torque_unit: int = 3


def default_calibration(force_unit: int = 2, torque_unit: int = 3) -> EmulatorCalibration:
    """A deterministic, well-conditioned, fully coupled calibration.

    Scale: ~500 gauge counts per N and ~12 500 per N·m in SI units (so ±32767 ≈ ±65 N, ±2.6 N·m), with
    every gauge contributing to every axis (off-diagonal couplings up to 0.25).
    """
    cpf, cpt = 640_000, 225_000
    fu, tu = FORCE_UNITS[force_unit][1], TORQUE_UNITS[torque_unit][1]
    i, j = np.meshgrid(np.arange(6), np.arange(6), indexing="ij")
    coupling = np.where(i == j, 1.0, 0.25 * np.sin(1.7 * i + 2.3 * j + 0.4))
    # wrench_counts = D·A·SG with SG per SI unit = 500 (force), 12500 (torque) on the diagonal
    d = np.array([cpf / (fu * 500.0)] * 3 + [cpt / (tu * 12_500.0)] * 3)
    matrix = (d[:, None] * coupling).astype(np.float32)
    return EmulatorCalibration(matrix, cpf, cpt, force_unit, torque_unit)


@dataclass
class _Faults:
    status_bits: int = 0
    drop: int = 0
    drop_slots: frozenset[int] | None = None
    wrong_dlc: int = 0
    delay_s: float = 0.0
    out_of_order: bool = False
    bus_off_until: float = -1.0


@dataclass
class AtiNetCanEmulator:
    """Emulated Net CAN OEM board answering on `bus` (its own bus object) in a background thread.

    Args:
        bus: the emulator's bus (not the driver's object).
        calibrations: stored calibrations by index (index 0 must exist).
        base_id: board base ID.
        serial: serial number (≤ 8 ASCII characters).
        firmware: (major, minor, build).
        gauge_offset: bridge zero offset [counts] that a tare removes.
        noise_counts: Gaussian gauge noise σ [counts] (seeded by `rng_seed`).
        log_limit: entries kept in `requests` / `sent` (oldest dropped) so a long demo does not grow memory.
    """

    bus: can.BusABC
    calibrations: dict[int, EmulatorCalibration] = field(default_factory=lambda: {0: default_calibration()})
    base_id: int = 0x20
    serial: str = "FT31337"
    firmware: tuple[int, int, int] = (2, 3, 45)
    gauge_offset: np.ndarray = field(default_factory=lambda: np.array([120, -340, 55, 210, -75, 18]))
    noise_counts: float = 0.0
    rng_seed: int = 0
    log_limit: int = 100_000
    requests: list[tuple[float, int, bytes]] = field(default_factory=list, init=False)
    sent: list[tuple[float, int, bytes]] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        if 0 not in self.calibrations:
            raise ValueError("calibration 0 must exist")
        self._lock = threading.Lock()
        self._faults = _Faults()
        self._selected = 0
        self._wrench_si = np.zeros(6)
        self._rng = np.random.default_rng(self.rng_seed)
        self._queue: list[tuple[float, int, can.Message]] = []
        self._seq = itertools.count()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> AtiNetCanEmulator:
        """Start answering in a daemon thread."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="ati-netcan-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread (bounded wait)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def __enter__(self) -> AtiNetCanEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---------------------------------------------------------------- physics
    @property
    def calibration(self) -> EmulatorCalibration:
        """The selected calibration (falls back to 0 for an index with none stored)."""
        return self.calibrations.get(self._selected, self.calibrations[0])

    @property
    def selected_calibration(self) -> int:
        """Index last selected with opcode 0x6."""
        return self._selected

    def set_wrench(self, force: np.ndarray | Sequence[float], torque: np.ndarray | Sequence[float]) -> None:
        """What the transducer feels: force [N] and torque [N·m] in sensor axes."""
        with self._lock:
            self._wrench_si = np.concatenate([np.asarray(force, float), np.asarray(torque, float)])

    def gauges_for(self, wrench_si: np.ndarray) -> tuple[np.ndarray, bool]:
        """Ideal (noise-free) gauge counts for an SI wrench with the selected calibration, and whether saturated."""
        cal = self.calibration
        fu, tu = FORCE_UNITS[cal.force_unit][1], TORQUE_UNITS[cal.torque_unit][1]
        counts = np.asarray(wrench_si, float) * np.array(
            [cal.counts_per_force / fu] * 3 + [cal.counts_per_torque / tu] * 3
        )
        sg = np.linalg.solve(cal.matrix.astype(np.float64), counts) + self.gauge_offset
        saturated = bool(np.any(np.abs(sg) >= GAUGE_LIMIT))
        return np.clip(np.rint(sg), -GAUGE_LIMIT, GAUGE_LIMIT).astype(np.int64), saturated

    # ---------------------------------------------------------------- fault injection
    def set_status_bits(self, bits: int) -> None:
        """Status bits reported from now on (bit 15 'any error' is added when any other bit is set)."""
        with self._lock:
            self._faults.status_bits = bits & 0xFFFF

    def drop_replies(self, n: int, slots: set[int] | None = None) -> None:
        """Drop the next `n` reply frames (only on these opcode slots, if given)."""
        with self._lock:
            self._faults.drop = n
            self._faults.drop_slots = frozenset(slots) if slots is not None else None

    def wrong_dlc(self, n: int) -> None:
        """Send the next `n` reply frames one byte short."""
        with self._lock:
            self._faults.wrong_dlc = n

    def set_reply_delay(self, delay_s: float) -> None:
        """Delay every reply by `delay_s` [s] (late replies)."""
        with self._lock:
            self._faults.delay_s = delay_s

    def set_out_of_order(self, enabled: bool) -> None:
        """Send multi-frame replies in reverse slot order."""
        with self._lock:
            self._faults.out_of_order = enabled

    def bus_off(self, duration_s: float) -> None:
        """Signal bus-off (error frame with class 0x40) and stay silent for `duration_s` [s]."""
        with self._lock:
            self._faults.bus_off_until = time.monotonic() + duration_s
            err = can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, is_extended_id=False)
            heapq.heappush(self._queue, (time.monotonic(), next(self._seq), err))

    def clear_faults(self) -> None:
        """Remove every injected fault."""
        with self._lock:
            self._faults = _Faults()

    # ---------------------------------------------------------------- protocol
    def _id(self, slot: int) -> int:
        return (self.base_id << 4) | slot

    def _status_word(self) -> int:
        bits = self._faults.status_bits
        return bits | 0x8000 if bits & 0x7FFF else bits

    def _replies(self, opcode: int, data: bytes) -> list[tuple[int, bytes]]:
        cal = self.calibration
        if opcode == Opcode.READ_SG and len(data) == 0:
            ideal, _ = self.gauges_for(self._wrench_si)
            sg = ideal.astype(float)
            if self.noise_counts > 0.0:
                sg = sg + self._rng.normal(0.0, self.noise_counts, 6)
            g = np.clip(np.rint(sg), -GAUGE_LIMIT, GAUGE_LIMIT).astype(int)
            return [
                (0x0, struct.pack(">Hhhh", self._status_word(), g[0], g[2], g[4])),
                (0x1, struct.pack(">hhh", g[1], g[3], g[5])),
            ]
        if opcode == Opcode.READ_MATRIX and len(data) == 1 and data[0] < 6:
            row = cal.matrix[data[0]].astype(np.float32)
            return [(0x2 + k, struct.pack(">ff", row[2 * k], row[2 * k + 1])) for k in range(3)]
        if opcode == Opcode.READ_SERIAL and len(data) == 0:
            return [(0x5, self.serial.encode("ascii")[:8].ljust(8, b"\0"))]
        if opcode == Opcode.SELECT_CALIBRATION and len(data) == 1:
            self._selected = data[0] & 0x0F
            return [(0x6, bytes([self._selected]))]
        if opcode == Opcode.READ_COUNTS and len(data) == 0:
            return [(0x7, struct.pack(">II", cal.counts_per_force, cal.counts_per_torque))]
        if opcode == Opcode.READ_UNITS and len(data) == 0:
            return [(0x8, struct.pack(">BB", cal.force_unit, cal.torque_unit))]
        if opcode == Opcode.READ_FIRMWARE and len(data) == 0:
            return [(0xF, struct.pack(">BBH", *self.firmware))]
        if opcode == Opcode.RESET and len(data) == 0:
            self._selected = 0
            self._faults = _Faults()
            return []
        return []  # not a request we answer (e.g. another device's reply)

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_extended_id or msg.arbitration_id >> 4 != self.base_id:
            return
        now = time.monotonic()
        opcode, data = msg.arbitration_id & 0xF, bytes(msg.data[: msg.dlc])
        with self._lock:
            self.requests.append((now, opcode, data))
            if len(self.requests) > self.log_limit:
                del self.requests[: len(self.requests) - self.log_limit]
            if now < self._faults.bus_off_until:
                return
            replies = self._replies(opcode, data)
            f = self._faults
            if f.out_of_order:
                replies.reverse()
            for slot, payload in replies:
                if f.drop > 0 and (f.drop_slots is None or slot in f.drop_slots):
                    f.drop -= 1
                    continue
                if f.wrong_dlc > 0:
                    f.wrong_dlc -= 1
                    payload = payload[:-1]
                out = can.Message(arbitration_id=self._id(slot), data=payload, is_extended_id=False)
                heapq.heappush(self._queue, (now + f.delay_s, next(self._seq), out))

    def _flush_due(self) -> float | None:
        """Send queued frames that are due; return seconds until the next one (None if the queue is empty)."""
        while True:
            with self._lock:
                if not self._queue:
                    return None
                t, _, msg = self._queue[0]
                wait = t - time.monotonic()
                if wait > 0.0:
                    return wait
                heapq.heappop(self._queue)
            try:
                self.bus.send(msg)
                self.sent.append((time.monotonic(), msg.arbitration_id, bytes(msg.data)))
                if len(self.sent) > self.log_limit:
                    del self.sent[: len(self.sent) - self.log_limit]
            except can.CanError:
                pass  # a real board would retry; losing the frame is the worst case we want tested

    def _run(self) -> None:
        while not self._stop.is_set():
            wait = self._flush_due()
            timeout = 0.01 if wait is None else min(wait, 0.01)
            msg = self.bus.recv(timeout)
            if msg is not None:
                self._handle(msg)
                self._flush_due()
