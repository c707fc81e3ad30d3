"""One real-time loop ticking several nodes, each on its own phase of the shared wall-clock grid (`orbitemu host`).

The live counterpart of `Simulation.advance` (services/sim.py): every node has its slot `k·period + phase`; the
loop ticks the node with the earliest slot next (ties: the order given — sensors, ODS, controllers), so a period's
data flows sensor → ODS → controller exactly as in `simulate`, but on the wall clock. Event-driven nodes (the ODS,
the controllers: `Node.wake_sources`) tick as soon as their data of this period is in — with in-process delivery
(`HostBus`) that is right after the node before them — and at their slot at the latest, which is then a deadline.
Each node keeps its own `LoopStats`, counted as `FixedRateLoop` counts them: lateness from its slot, a late start
beyond the tolerance, a deadline miss when a tick ends after slot + period, skipped slots when it falls more than a
period behind.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from services.runtime.loop import LoopStats


@dataclass
class PhasedEntry:
    """One node in the loop: its tick, its period and phase [ns], its readiness check (event-driven) and stats."""

    name: str
    tick: Callable[[int], None]
    period_ns: int
    phase_ns: int
    ready: Callable[[int], bool] | None = None
    tolerance_ns: int = 0
    stats: LoopStats = field(default_factory=lambda: LoopStats(rate_hz=0.0))
    next_ns: int = 0


class PhasedLoop:
    """Ticks every entry once per its period on its phase until `stop` is set (see the module doc)."""

    def __init__(self, entries: Sequence[PhasedEntry], monotonic_ns: Callable[[], int] = time.monotonic_ns,
                 before_tick: Callable[[int], None] | None = None) -> None:
        if not entries:
            raise ValueError("a phased loop needs at least one node")
        self.entries = list(entries)
        for e in self.entries:
            if e.period_ns <= 0:
                raise ValueError(f"{e.name}: period must be > 0")
            e.phase_ns %= e.period_ns
            e.stats.rate_hz = 1e9 / e.period_ns
            if e.tolerance_ns <= 0:
                e.tolerance_ns = e.period_ns // 2
        self._mono = monotonic_ns
        #: Called (monotonic ns) before every tick: queries and watchdog pings of the whole process.
        self.before_tick = before_tick
        #: Set by every delivery on any event-driven node's inputs (wire it as the holders' `notify`).
        self.wake = threading.Event()

    def _first_slots(self) -> None:
        """Each entry's first slot on the wall-clock grid `k·period + phase`, after now (one reading of the clocks
        for all, so a period's order is the phase order from the first period on)."""
        now = self._mono()
        offset = time.time_ns() - time.monotonic_ns()
        wall = now + offset
        for e in self.entries:
            e.next_ns = (wall // e.period_ns + 1) * e.period_ns + e.phase_ns - offset

    def _sleep_until(self, deadline_ns: int, stop: threading.Event) -> None:
        wait = deadline_ns - self._mono()
        if wait > 0:
            stop.wait(wait / 1e9)

    def _wait_for(self, e: PhasedEntry, stop: threading.Event) -> bool:
        """Wait until `e` is ready (event-driven) or its slot; True if the data came first."""
        open_ns = e.next_ns - e.phase_ns  # the period's start: no tick of this period before it
        if open_ns > self._mono():
            self._sleep_until(open_ns, stop)
        if e.ready is not None:
            period_start_wall = open_ns + (time.time_ns() - self._mono())
            while not stop.is_set():
                self.wake.clear()  # before the check: a delivery after it sets the event again
                if e.ready(period_start_wall):
                    return True
                remaining = e.next_ns - self._mono()
                if remaining <= 0:
                    return False
                self.wake.wait(remaining / 1e9)
            return False
        self._sleep_until(e.next_ns, stop)
        return False

    def run(self, stop: threading.Event) -> None:
        """Loop until `stop` is set."""
        self._first_slots()
        entries = self.entries
        while not stop.is_set():
            e = min(entries, key=lambda x: x.next_ns)  # min keeps the first of equal slots: the given order
            early = self._wait_for(e, stop)
            if stop.is_set():
                break
            start = self._mono()
            if self.before_tick is not None:
                self.before_tick(start)
            late = start - e.next_ns
            e.tick(start)
            end = self._mono()
            s = e.stats
            s.record(max(late, 0) / 1e9, (end - start) / 1e9, late > e.tolerance_ns)
            s.triggered += int(early)
            deadline = e.next_ns + e.period_ns
            e.next_ns = deadline
            s.deadline_misses += int(end > deadline)  # implicit deadline: release (slot) + period
            if end > deadline + e.period_ns:  # more than a period behind: skip the missed slots
                missed = (end - deadline) // e.period_ns
                s.skipped += int(missed)
                s.deadline_misses += int(missed)
                e.next_ns += missed * e.period_ns
