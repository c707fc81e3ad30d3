"""A fixed-rate loop with overrun and deadline accounting (wall clock, live mode).

Ticks are scheduled on an absolute grid (`t0 + k·period`), so jitter never accumulates; a tick that starts
later than `overrun_tolerance` after its slot counts as an overrun (a late start), and when the loop falls more
than one period behind it skips the missed slots (counted) instead of bursting to catch up.

Event-driven (optional): a loop given a `wake` event and a `ready(period_start_ns)` predicate ticks as soon as
the data of this period has arrived (e.g. the ODS on the sensors' readings, a controller on its satellite's
state), at the latest at its slot, which is then a deadline. One tick per period either way: the data flow
sensor → ODS → controller completes within one period without the slack a fixed phase offset must leave.

A *deadline miss* is a cycle that did not complete within one period of its slot (the implicit deadline
slot + period: the next cycle was due before this one was done), or a skipped slot. For a controller that is a
500 Hz cycle whose set-point was not out before the next one was due.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field


@dataclass
class LoopStats:
    """What the loop measured: cycles run, overruns (late starts), skipped slots, deadline misses (cycles not done
    within one period of their slot, skipped slots included), ticks started by data before their slot, lateness
    and tick cost."""

    rate_hz: float
    cycles: int = 0
    overruns: int = 0
    skipped: int = 0
    deadline_misses: int = 0
    triggered: int = 0
    max_lateness_s: float = 0.0
    max_tick_s: float = 0.0
    total_tick_s: float = 0.0
    lateness_hist: list[int] = field(default_factory=lambda: [0] * 8)  # <0.25,<0.5,<1,<2,<4,<8,<16,≥16 ms

    @property
    def mean_tick_s(self) -> float:
        """Mean compute time of a tick [s]."""
        return self.total_tick_s / self.cycles if self.cycles else 0.0

    def record(self, lateness_s: float, tick_s: float, overrun: bool) -> None:
        """Account one tick."""
        self.cycles += 1
        self.overruns += int(overrun)
        self.max_lateness_s = max(self.max_lateness_s, lateness_s)
        self.max_tick_s = max(self.max_tick_s, tick_s)
        self.total_tick_s += tick_s
        ms = lateness_s * 1e3
        for i, edge in enumerate((0.25, 0.5, 1, 2, 4, 8, 16)):
            if ms < edge:
                self.lateness_hist[i] += 1
                break
        else:
            self.lateness_hist[7] += 1


class FixedRateLoop:
    """Run `tick(now_monotonic_ns)` at `rate_hz` until `stop` is set."""

    def __init__(
        self,
        rate_hz: float,
        overrun_tolerance_s: float | None = None,
        spin_s: float = 0.0,
        monotonic_ns: Callable[[], int] = time.monotonic_ns,
        phase_s: float | None = None,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.period_ns = round(1e9 / rate_hz)
        self.tolerance_ns = round((overrun_tolerance_s if overrun_tolerance_s is not None else 0.5 / rate_hz) * 1e9)
        self.spin_ns = round(spin_s * 1e9)
        self._mono = monotonic_ns
        self.phase_ns = None if phase_s is None else round(phase_s * 1e9)
        self.stats = LoopStats(rate_hz=rate_hz)

    def first_slot(self) -> int:
        """The first tick time (monotonic ns). With a phase, slots sit on the wall-clock grid
        `k·period + phase`, so loops of different processes (and machines with synchronised clocks) tick in a
        fixed order: sensor, then ODS, then controller — the data flows within one period."""
        now = self._mono()
        if self.phase_ns is None:
            return now
        offset = time.time_ns() - time.monotonic_ns()
        wall = now + offset
        slot = (wall // self.period_ns + 1) * self.period_ns + self.phase_ns % self.period_ns
        return slot - offset

    def _wait_until(self, deadline_ns: int, stop: threading.Event) -> None:
        """Sleep to just before `deadline_ns`, then spin (`spin_s`) for precision."""
        wait = deadline_ns - self._mono()
        if wait > self.spin_ns:
            stop.wait((wait - self.spin_ns) / 1e9)
            if stop.is_set():
                return
        while self._mono() < deadline_ns:
            pass

    def _wait_for_data(
        self, open_ns: int, deadline_ns: int, stop: threading.Event, wake: threading.Event, ready: Callable[[int], bool]
    ) -> bool:
        """From `open_ns` (the period's start) until `deadline_ns`, wait for `ready`; True if the data came first.

        `ready` gets the period's start on the wall clock [ns] (message stamps are wall-clock times)."""
        if open_ns > self._mono():
            self._wait_until(open_ns, stop)
        period_start_wall = open_ns + (time.time_ns() - self._mono())
        while not stop.is_set():
            wake.clear()  # before the check: a delivery after it sets the event again
            if ready(period_start_wall):
                return True
            remaining = deadline_ns - self._mono()
            if remaining <= 0:
                return False
            wake.wait(remaining / 1e9)
        return False

    def run(
        self,
        tick: Callable[[int], None],
        stop: threading.Event,
        wake: threading.Event | None = None,
        ready: Callable[[int], bool] | None = None,
    ) -> None:
        """Loop until `stop` is set: one tick per period, at its slot or (event-driven) when `ready` says so."""
        next_ns = self.first_slot()
        phase = (self.phase_ns or 0) % self.period_ns
        while not stop.is_set():
            if wake is not None and ready is not None:
                early = self._wait_for_data(next_ns - phase, next_ns, stop, wake, ready)
                if stop.is_set():
                    break
                if not early:
                    self._wait_until(next_ns, stop)
            else:
                early = False
                self._wait_until(next_ns, stop)
            if stop.is_set():
                break
            start = self._mono()
            late = start - next_ns
            tick(start)
            end = self._mono()
            self.stats.record(max(late, 0) / 1e9, (end - start) / 1e9, late > self.tolerance_ns)
            self.stats.triggered += int(early)
            next_ns += self.period_ns
            self.stats.deadline_misses += int(end > next_ns)  # implicit deadline: release (slot) + period
            if end > next_ns + self.period_ns:  # more than a period behind: skip missed slots
                missed = (end - next_ns) // self.period_ns
                self.stats.skipped += int(missed)
                self.stats.deadline_misses += int(missed)
                next_ns += missed * self.period_ns
