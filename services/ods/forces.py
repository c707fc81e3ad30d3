"""The ODS's external forces as a list of typed force sources, summed per integration step (paper eq. 1: the
external force and torque on each satellite at its COM, R axes).

A source adds its wrench averaged over one step [t0, t0 + step) into the (N, 3) force and torque arrays:

* `HeldContactWrench`: the measured contact wrench of each sensor (`WrenchInput`: zero-order hold, stale after
  the timeout, scaled), sampled once per ODS tick; a contact between two sensed satellites shaped to the
  scenario's restitution (`services.core.restitution_shaping`: the robots' lag would add energy);
* `ContactPacketSource`: emulated contact impulses, each applied exactly once over the scenario-time interval it
  was computed for (`ContactPackets`);
* `ScriptedPushes`: the scenario's pushes that no sensor feels (`services.core.push.PushSchedule`);
* `ThrusterSource`: the thrust of each guided chaser (`services.core.rendezvous.RendezvousGuidance` through its
  `services.core.thrusters.ThrusterModel`), decided once per guidance period from the engine's state at the
  period's start and held constant over its steps.

`ExternalForces` routes each received `ContactWrench` to the held wrench or to the packets and sums the sources
in a fixed order. After a docking capture (`DockingEngine`) the contact between the two members is internal to
the stack: the engine sums the members' wrenches at the stack COM, where that pair cancels, and
`ExternalForces.awaited_packets` no longer holds the integration for their contact packets (`docked_with`).
`OdsNode` and `replay --resimulate` both build it with `external_forces(plan)`, so a new source
(thrusters, a docking latch) is one class added here and in that list.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Literal

import numpy as np

from services.core.attitude import quaternion_to_matrix
from services.core.push import Push, PushSchedule
from services.core.rendezvous import GuidanceCommand, RendezvousGuidance
from services.core.restitution_shaping import PairShaper
from services.ods.wrench_input import ContactPackets, WrenchInput

if TYPE_CHECKING:
    from services.plan import OdsPlan

Routed = Literal["held", "packet", "faulty_packet"]


class ForceSource(ABC):
    """One kind of external force on the satellites."""

    name: str = "source"

    def sample(self, now_s: float) -> None:  # noqa: B027 - optional hook
        """Called once per ODS tick, before its steps, with the bus-clock time [s]."""

    @abstractmethod
    def add(self, t0_s: float, step_s: float, force: np.ndarray, torque: np.ndarray) -> bool:
        """Add this source's wrench averaged over [t0_s, t0_s + step_s) (scenario time) into `force`, `torque`
        ((N, 3), R axes, at the COMs). True if it contributed a non-zero wrench (the ODS then publishes every
        tick)."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Forget the state (scenario reset)."""


#: The engine's state as the guidance reads it: per satellite (position, velocity, orientation xyzw, rate) in R
#: (`OdsEngine.rows`).
EngineRows = Callable[[], list[tuple[list[float], list[float], list[float], list[float]]]]


class HeldContactWrench(ForceSource):
    """Measured contact wrenches: zero-order hold with staleness (`WrenchInput`), the same for every step of a
    tick; a contact between the two satellites of a shaped pair returns at most e² of the energy it absorbed
    (`PairShaper`, `[contact] compensation`), judged step by step on the engine's velocities."""

    name = "held_contact_wrench"

    def __init__(self, wrenches: WrenchInput, shapers: Sequence[PairShaper] = ()) -> None:
        self.input = wrenches
        n = wrenches.n_sats
        self.force, self.torque = np.zeros((n, 3)), np.zeros((n, 3))
        self.shapers = list(shapers)
        self.state: EngineRows | None = None
        #: satellite index -> the id it is latched to ("" while free): a docked pair's contact is internal to the
        #: stack, never shaped (its preload would otherwise leave the pair "in contact" and its wrenches ignored)
        self.docked: Callable[[int], str] = _free
        self._k = np.ones((n, 1))

    def sample(self, now_s: float) -> None:
        """Take the held wrenches at `now_s` (stale ones count as zero)."""
        self.force, self.torque = self.input.current(now_s)

    def active(self) -> bool:
        """True if the held wrench is non-zero."""
        return bool(np.count_nonzero(self.force) or np.count_nonzero(self.torque))  # = .any(), faster

    def add(self, t0_s: float, step_s: float, force: np.ndarray, torque: np.ndarray) -> bool:
        """Add the held wrench (a shaped pair's scaled by its `PairShaper`)."""
        k = self._shape(step_s) if self.shapers else None
        if k is None:
            np.add(force, self.force, out=force)
            np.add(torque, self.torque, out=torque)
        else:
            force += self.force * k
            torque += self.torque * k
        return False  # its activity is judged once per tick (`active`)

    def _shape(self, step_s: float) -> np.ndarray | None:
        """Per satellite the factor of its measured wrench over this step ((N, 1)), or None if all are 1."""
        f, t = self.force, self.torque
        rows = None
        k = None
        for sh in self.shapers:
            i, j = sh.i, sh.j
            if not sh.engaged and not (np.count_nonzero(f[i]) and np.count_nonzero(f[j])):
                continue  # nothing of this pair in flight and not both touching: the measured wrench as it is
            if self.docked(i) or self.docked(j):
                sh.reset()  # latched: their contact is internal to the stack (the engine sums it at its COM)
                continue
            if rows is None:
                if self.state is None:
                    raise RuntimeError("HeldContactWrench: no engine state bound (ExternalForces.bind_state)")
                rows = self.state()
            ri, rj = rows[i], rows[j]
            s = sh.scale(step_s, f[i].tolist(), t[i].tolist(), f[j].tolist(), t[j].tolist(), ri[1], ri[3], rj[1],
                         rj[3])
            if s != 1.0:
                if k is None:
                    k = self._k
                    k.fill(1.0)
                k[i, 0], k[j, 0] = min(k[i, 0], s), min(k[j, 0], s)
        return k

    def reset(self) -> None:
        """Forget the held wrenches and any contact in progress."""
        self.input.clear()
        self.force[:] = 0.0
        self.torque[:] = 0.0
        for sh in self.shapers:
            sh.reset()


class ContactPacketSource(ForceSource):
    """Emulated contact impulses, each applied once over its interval (`ContactPackets`)."""

    name = "contact_packets"

    def __init__(self, packets: ContactPackets, n_sats: int) -> None:
        self.packets, self.n_sats = packets, n_sats

    def add(self, t0_s: float, step_s: float, force: np.ndarray, torque: np.ndarray) -> bool:
        """Add the packets due over this step (consumed)."""
        if not self.packets.pending():  # emulated contact impulses due now
            return False
        took = False
        for i in range(self.n_sats):
            pk = self.packets.take(i, t0_s, step_s)
            if pk is not None:
                force[i] += pk[0]
                torque[i] += pk[1]
                took = True
        return took

    def reset(self) -> None:
        """Forget every packet."""
        self.packets.clear()


class ScriptedPushes(ForceSource):
    """The scripted pushes the ODS applies itself (those no sensor feels), averaged over each step."""

    name = "scripted_pushes"

    def __init__(self, pushes: Sequence[Sequence[Push]]) -> None:
        self.schedule = PushSchedule(pushes)

    def add(self, t0_s: float, step_s: float, force: np.ndarray, torque: np.ndarray) -> bool:
        """Add the pushes' mean wrench over this step."""
        pf, pt = self.schedule.mean_wrench(t0_s, t0_s + step_s)
        np.add(force, pf, out=force)
        np.add(torque, pt, out=torque)
        return bool(np.count_nonzero(pf))


class ThrusterSource(ForceSource):
    """The thrust of every guided chaser: at each guidance period's first step the guidance reads the chaser's
    state relative to its passive target (the engine's, at that instant) and commands a force held constant over
    the period; every command is kept for publishing (`take_commands`). Thrust acts at the COM: no torque."""

    name = "thrusters"
    #: Commands kept for the ODS to publish between two of its ticks (a catch-up of 200 steps makes at most a few).
    MAX_PENDING = 64

    def __init__(self, plan: OdsPlan) -> None:
        self.step_s = plan.step_s
        self.chasers: list[tuple[int, int, RendezvousGuidance, int]] = []
        for ci, ti in plan.chasers:
            sp = plan.satellites[ci]
            assert sp.guidance is not None and sp.thrusters is not None  # `chasers` lists only guided ones
            steps = max(1, round(sp.guidance.period_s / plan.step_s))
            self.chasers.append((ci, ti, RendezvousGuidance(sp.guidance, sp.thrusters, sp.spec.mass_kg), steps))
        self.ids = [s.id for s in plan.satellites]
        self.targets = {ci: self.ids[ti] for ci, ti, _, _ in self.chasers}
        self.force = np.zeros((len(plan.satellites), 3))
        #: (chaser index, command) of every period decided since the last `take_commands`
        self.pending: list[tuple[int, GuidanceCommand]] = []
        self.dropped = 0
        self.state: EngineRows | None = None

    def add(self, t0_s: float, step_s: float, force: np.ndarray, torque: np.ndarray) -> bool:
        """At a guidance period's first step decide each chaser's thrust; add the thrust held over this step."""
        if not self.chasers:
            return False
        k = round(t0_s / self.step_s)
        rows = None
        for ci, ti, guidance, steps in self.chasers:
            if k % steps:
                continue
            if rows is None:
                if self.state is None:
                    raise RuntimeError("ThrusterSource: no engine state bound (ExternalForces.bind_state)")
                rows = self.state()
            (pc, vc, qc, _), (pt, vt, _, _) = rows[ci], rows[ti]
            cmd = guidance.update(k * self.step_s, np.subtract(pc, pt), np.subtract(vc, vt),
                                  quaternion_to_matrix(np.asarray(qc, float)))
            self.force[ci] = cmd.force_R
            if len(self.pending) < self.MAX_PENDING:
                self.pending.append((ci, cmd))
            else:
                self.dropped += 1
        np.add(force, self.force, out=force)
        # thrust is piecewise constant over whole guidance periods, not a force loop like a contact: the states
        # stay at `publish_hz` (they carry the acceleration the thrust gives, which the controllers predict with)
        return False

    def take_commands(self) -> list[tuple[int, GuidanceCommand]]:
        """The commands decided since the last call (for the ODS to publish on `emu/sat/{sat}/thrust`)."""
        out, self.pending = self.pending, []
        return out

    def reset(self) -> None:
        """Every chaser back to the start of its transfer, no thrust."""
        for _, _, guidance, _ in self.chasers:
            guidance.reset()
        self.force[:] = 0.0
        self.pending = []


class ExternalForces:
    """The force sources of a run, summed in a fixed order (held wrench, scripted pushes, contact packets,
    thrusters)."""

    def __init__(self, sources: Sequence[ForceSource], held: HeldContactWrench, packets: ContactPacketSource,
                 thrusters: ThrusterSource | None = None) -> None:
        self.sources = list(sources)
        self.held, self.packets = held, packets
        self.thrusters = thrusters
        #: satellite index -> the id it is latched to in a docked stack ("" while free): set by the ODS from its
        #: engine (`DockingEngine.partner_of`)
        self.docked_with: Callable[[int], str] = _free
        held.docked = lambda i: self.docked_with(i)  # the held wrench's shaping asks the same, whenever it is set

    def bind_state(self, rows: EngineRows) -> None:
        """Where the guidance reads the satellites' state: the engine's `rows` (the ODS and `replay --resimulate`
        bind their engine, and re-bind when they replace it)."""
        if self.thrusters is not None:
            self.thrusters.state = rows
        self.held.state = rows

    def awaited_packets(self, in_contact: Sequence[bool]) -> list[int]:
        """Satellites in an emulated contact whose next packet has not arrived yet (the ODS holds the step for
        them). A docked member is not waited for: its contact with its partner is internal to the stack (equal
        and opposite at the stack's COM, so it cannot change the motion)."""
        return [i for i, c in enumerate(in_contact)
                if c and not self.packets.packets.queued(i) and not self.docked_with(i)]

    def route(self, index: int, recv_s: float, force: np.ndarray, torque: np.ndarray, faulty: bool,
              apply_from_s: float | None, apply_for_s: float) -> Routed:
        """Give a received contact wrench of satellite `index` to the source it belongs to: a measured wrench
        (no `apply_from_s`) to the held wrench, an emulated contact impulse to the packets (exactly once, for its
        interval; a faulty one is dropped). Returns where it went."""
        if apply_from_s is None:  # a measured wrench: zero-order hold with staleness
            self.held.input.submit(index, recv_s, force, torque, faulty)
            return "held"
        if not faulty:
            self.packets.packets.add(index, apply_from_s, apply_for_s, force, torque)
            return "packet"
        return "faulty_packet"

    def sample(self, now_s: float) -> None:
        """Start of an ODS tick at bus-clock time `now_s` [s]."""
        for s in self.sources:
            s.sample(now_s)

    def step(self, t0_s: float, step_s: float, force: np.ndarray, torque: np.ndarray) -> bool:
        """The total external wrench over [t0_s, t0_s + step_s) into `force`, `torque` (overwritten). True if a
        source other than the held wrench contributed (a push or a packet)."""
        force.fill(0.0)
        torque.fill(0.0)
        active = False
        for s in self.sources:
            if s.add(t0_s, step_s, force, torque):
                active = True
        return active

    def reset(self) -> None:
        """Scenario reset: every source forgets its state."""
        for s in self.sources:
            s.reset()


def _free(index: int) -> str:
    """No satellite is docked (the free-body engine)."""
    return ""


def external_forces(plan: OdsPlan) -> ExternalForces:
    """The force sources of an ODS plan: held contact wrench, scripted pushes the ODS applies, contact packets,
    the chasers' thrusters (if the plan has any: bind the engine's state with `bind_state`)."""
    n = len(plan.satellites)
    shapers = [PairShaper(i, j, plan.satellites[i].spec.mass_kg, plan.satellites[j].spec.mass_kg, plan.shaping)
               for i, j in plan.shaped_pairs] if plan.shaping is not None else []
    held = HeldContactWrench(WrenchInput(n, plan.wrench_timeout_s, plan.force_scale, plan.torque_scale), shapers)
    packets = ContactPacketSource(ContactPackets(n, plan.force_scale, plan.torque_scale), n)
    sources: list[ForceSource] = [held, ScriptedPushes(plan.direct_pushes), packets]
    thrusters = ThrusterSource(plan) if plan.chasers else None
    if thrusters is not None:
        sources.append(thrusters)
    return ExternalForces(sources, held, packets, thrusters)
