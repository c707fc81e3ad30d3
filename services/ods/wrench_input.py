"""Wrench inputs of the ODS: measured contact wrenches (held, staleness-checked, scaled) and contact packets.

Pure (no I/O, no clock): every time is passed in [s] on the scenario clock. Wrenches act at each
satellite's COM, in R axes (docs/conventions.md: `emu/sat/{sat}/wrench`). The ODS sums them with the scripted
pushes (`services.core.push`) as force sources (`services.ods.forces`).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from services.core.push import Push, PushSchedule

__all__ = ["REJECT_REASONS", "ContactPackets", "Push", "PushSchedule", "WrenchInput"]

REJECT_REASONS = ("bad_index", "bad_shape", "faulty", "non_finite", "out_of_order")
"""Why `WrenchInput.submit` can refuse a wrench (keys of `WrenchInput.rejected`)."""


class WrenchInput:
    """Latest contact wrench per satellite, zero-order hold with a staleness timeout, scaled.

    A wrench older than `staleness_timeout_s` (or none received yet) counts as zero and is reported
    stale. Non-finite, faulty-flagged, malformed or out-of-order wrenches are refused and counted.
    Scaling (the paper scales torques by 1/2000) is applied here, once, on the way out.
    """

    def __init__(self, n_sats: int, staleness_timeout_s: float, force_scale: float, torque_scale: float) -> None:
        """n_sats ≥ 1; staleness_timeout_s [s] > 0; force_scale, torque_scale: finite factors [-]."""
        if n_sats < 1:
            raise ValueError(f"n_sats must be >= 1, got {n_sats}")
        if not (math.isfinite(staleness_timeout_s) and staleness_timeout_s > 0.0):
            raise ValueError(f"staleness_timeout_s must be finite and > 0 s, got {staleness_timeout_s!r}")
        for name, v in (("force_scale", force_scale), ("torque_scale", torque_scale)):
            if not math.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v!r}")
        self.n_sats = n_sats
        self.staleness_timeout_s = float(staleness_timeout_s)
        self.force_scale = float(force_scale)
        self.torque_scale = float(torque_scale)
        self._force = np.zeros((n_sats, 3))
        self._torque = np.zeros((n_sats, 3))
        self._stamp = np.full(n_sats, -math.inf)
        self._stale = np.ones(n_sats, dtype=bool)
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        """Refused submissions per reason (see REJECT_REASONS)."""
        self.stale_counts = np.zeros(n_sats, dtype=np.int64)
        """Per satellite: how many `current` calls found its wrench stale (or missing)."""
        self.accepted = 0
        """Accepted submissions."""

    def submit(
        self, index: int, stamp_s: float, force_R: np.ndarray, torque_R: np.ndarray, faulty: bool = False
    ) -> bool:
        """Offer satellite `index`'s wrench measured at `stamp_s` [s]: force [N], torque [N·m] (3,), R axes.

        Returns True if held; False (and counts the reason) if faulty, non-finite, malformed, or older
        than the wrench already held.
        """
        reason = self._check(index, stamp_s, force_R, torque_R, faulty)
        if reason is not None:
            self.rejected[reason] += 1
            return False
        self._force[index] = force_R
        self._torque[index] = torque_R
        self._stamp[index] = stamp_s
        self.accepted += 1
        return True

    def _check(self, index: int, stamp_s: float, force: np.ndarray, torque: np.ndarray, faulty: bool) -> str | None:
        if not isinstance(index, (int, np.integer)) or not 0 <= index < self.n_sats:
            return "bad_index"
        if faulty:
            return "faulty"
        f = np.asarray(force, dtype=float)
        t = np.asarray(torque, dtype=float)
        if f.shape != (3,) or t.shape != (3,):
            return "bad_shape"
        isfinite = math.isfinite
        if not (isfinite(stamp_s) and all(map(isfinite, f.tolist())) and all(map(isfinite, t.tolist()))):
            return "non_finite"
        if stamp_s < self._stamp[index]:
            return "out_of_order"
        return None

    def current(self, now_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(force (N, 3) [N], torque (N, 3) [N·m]) in R to apply at `now_s` [s]: held, scaled, stale → 0.

        Updates `stale` and `stale_counts`.
        """
        stale = self._stale
        np.greater(now_s - self._stamp, self.staleness_timeout_s, out=stale)
        self.stale_counts += stale
        force = self._force * self.force_scale
        torque = self._torque * self.torque_scale
        if np.count_nonzero(stale):  # same as np.where(fresh, x, 0.0)
            force[stale] = 0.0
            torque[stale] = 0.0
        return force, torque

    @property
    def stale(self) -> np.ndarray:
        """(N,) bool: whose wrench counted as zero at the last `current` call (True before any)."""
        return self._stale.copy()

    @property
    def last_stamp_s(self) -> np.ndarray:
        """(N,) stamp [s] of each held wrench (−inf if none yet)."""
        return self._stamp.copy()

    def clear(self) -> None:
        """Forget the held wrenches (e.g. on scenario reset); counters are kept."""
        self._force[:] = 0.0
        self._torque[:] = 0.0
        self._stamp[:] = -math.inf
        self._stale[:] = True


class ContactPackets:
    """Contact impulses computed for a scenario-time interval (`ContactWrench.apply_from_s`), per satellite.

    Each packet (force, torque held for `duration`) is applied exactly once, for its full duration: on time
    when it arrives in time, shifted when it arrives late, never twice (duplicates are recognised by their
    interval start). Both bodies of a contact receive the same sequence of packets, so the impulses they
    exchange are equal and opposite whatever the transport timing. Scaling is applied here, like in
    `WrenchInput`.
    """

    #: Interval starts remembered for de-duplication, per satellite.
    SEEN = 512
    #: Packets queued per satellite at most (a flood while the scenario is not running cannot grow it).
    MAX_QUEUED = 4096
    #: A packet whose force [N] and torque [N·m] components are all below this carries nothing. Far above the
    #: rounding residue a sensor's gravity compensation leaves on "no contact" (≈ 1e-21–1e-15 N for a 10 N
    #: payload: measured 1e-26–5e-21 N live) and far below any F/T sensor's resolution (mN at best).
    NEGLIGIBLE = 1e-9

    def __init__(self, n_sats: int, force_scale: float, torque_scale: float) -> None:
        self.force_scale, self.torque_scale = float(force_scale), float(torque_scale)
        #: [start, remaining, f, t, taken, end]: `taken` once a step has used part of it
        self._queue: list[deque[list]] = [deque() for _ in range(n_sats)]
        # the interval starts seen, per satellite: in arrival order (the oldest is forgotten first) and as a set
        # (a membership test in the 512-deep deque alone took 14 µs, several per period)
        self._seen: list[deque[float]] = [deque() for _ in range(n_sats)]
        self._seen_set: list[set[float]] = [set() for _ in range(n_sats)]
        self.applied = 0
        self.duplicates = 0
        self.late = 0
        self.skipped = 0
        self.overflow = 0

    def add(self, index: int, t_from: float, duration: float, force_R: np.ndarray, torque_R: np.ndarray) -> bool:
        """Queue a packet for [t_from, t_from + duration) [s]; False if a duplicate, empty or not finite."""
        f = np.asarray(force_R, dtype=float)
        t = np.asarray(torque_R, dtype=float)
        if not (math.isfinite(t_from) and duration > 0.0 and np.all(np.isfinite(f)) and np.all(np.isfinite(t))):
            return False
        key = round(t_from, 9)
        seen, seen_set = self._seen[index], self._seen_set[index]
        if key in seen_set:
            self.duplicates += 1
            return False
        seen.append(key)
        seen_set.add(key)
        if len(seen) > self.SEEN:
            seen_set.discard(seen.popleft())
        q = self._queue[index]
        if len(q) >= self.MAX_QUEUED:
            self.overflow += 1
            return False
        q.append([t_from, duration, f * self.force_scale, t * self.torque_scale, False, t_from + duration])
        if len(q) > 1 and q[-2][0] > t_from:  # keep start order (a packet overtaken in transport): insert it
            entry, i = q.pop(), len(q)
            while i > 0 and q[i - 1][0] > t_from:
                i -= 1
            q.insert(i, entry)
        return True

    def take(self, index: int, t0_s: float, step_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The packet wrench to apply over the step [t0, t0 + step) and consume it, or None if none is due."""
        q = self._queue[index]
        # a zero-force packet wholly in the past carries nothing: drop it, so that a late first packet of a
        # contact (sent while the bodies approach) cannot shift every packet after it. "Zero" within NEGLIGIBLE:
        # with the deadband off, the packets of bodies far apart carry the compensation's rounding residue, and
        # taken as force they shifted every later packet, the whole contact included, by the ticks the ODS ran
        # before the first packet came (measured live, one process per node: 0.25-0.72 % on the outcome)
        while q and q[0][5] <= t0_s + 1e-9 and self._negligible(q[0]):  # its end, not start + what is left
            q.popleft()
            self.skipped += 1
        if not q or q[0][0] > t0_s + 1e-9:
            return None
        head = q[0]
        if not head[4]:  # its first step: late if it started a step or more before (arrived late, shifted)
            head[4] = True
            self.late += int(head[0] < t0_s - step_s + 1e-9)
        used = min(step_s, head[1])
        head[1] -= used
        f, t = head[2] * (used / step_s), head[3] * (used / step_s)
        if head[1] <= 1e-12:
            q.popleft()
            self.applied += 1
        return f, t

    @classmethod
    def _negligible(cls, packet: list) -> bool:
        """True if the queued packet's force and torque are below NEGLIGIBLE in every component."""
        f, t = packet[2], packet[3]
        lim = cls.NEGLIGIBLE
        return bool(np.all(np.abs(f) < lim) and np.all(np.abs(t) < lim))

    def queued(self, index: int) -> bool:
        """True if any packet is queued for this satellite."""
        return bool(self._queue[index])

    def due(self, index: int, t0_s: float) -> bool:
        """True if a packet is queued that starts at or before scenario time `t0_s`."""
        q = self._queue[index]
        return bool(q) and q[0][0] <= t0_s + 1e-9

    def pending(self) -> bool:
        """True if any packet waits."""
        return any(self._queue)

    def clear(self) -> None:
        """Forget everything (reset)."""
        for q in self._queue:
            q.clear()
        for s in self._seen:
            s.clear()
        for ss in self._seen_set:
            ss.clear()
