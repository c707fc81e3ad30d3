"""The ODS engine with docking: N free bodies (`OdsEngine`) until two ports meet inside their capture envelope,
then those two as one rigid stack (`services.core.docking`) — pure: no I/O, no clock.

Per step: the free bodies advance; each armed port pair with a latch is checked (`check_ports`) when its axial
gap first falls to the capture distance. Inside the envelope the latch closes at that instant: the two members'
states become one stack body (combined mass, COM, principal inertia; momentum conserved) propagated by its own
one-body `OdsEngine` (CW for the COM, eqs. 4–7 with the stack's inertia for the attitude), and the members' rows
are the stack's pose composed with their fixed places on it. Outside the envelope the pair is disarmed for this
approach (they touch and bounce through the contact model) and re-armed once the gap opens again.

After capture the members' external wrenches are summed at the stack's COM: a contact *between* the two
mockups is equal and opposite on them and cancels in the sum (internal), anything else (a push on either)
moves the stack. Same interface as `OdsEngine` (ids, time_s, steps, step, rows, snapshot, reset).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from services.core.attitude import quaternion_to_matrix
from services.core.docking import BodyState, Envelope, Port, PortCheck, Stack, check_ports, merge
from services.core.frames import cross3, mat_mul, mat_vec, quat_of_rotation, quat_rotation, quat_xyzw
from services.ods.engine import OdsEngine, OdsSnapshot, SatelliteSpec

#: A disarmed pair re-arms when its axial gap exceeds this multiple of the capture distance (plus 1 mm).
REARM_FACTOR = 2.0
#: Ports only "meet" when laterally within this multiple of the lateral limit (else they pass beside each other).
MEET_LATERAL_FACTOR = 4.0


@dataclass(frozen=True)
class DockPair:
    """Two satellites' ports (engine indices i < j), the stricter envelope, and whether either latches."""

    i: int
    j: int
    port_i: Port
    port_j: Port
    envelope: Envelope
    latch: bool


@dataclass
class CaptureEvent:
    """One meeting of two ports: when, the geometry, captured or not (and why not), and the members' states at
    that instant before and (if captured) after the merge."""

    time_s: float
    ids: tuple[str, str]
    check: PortCheck
    captured: bool
    before: tuple[BodyState, BodyState]
    after: tuple[BodyState, BodyState] | None = None
    reasons: tuple[str, ...] = field(default_factory=tuple)


class DockingEngine:
    """`OdsEngine` plus docking ports: capture, then the two members propagate as one rigid stack."""

    def __init__(self, specs: Sequence[SatelliteSpec], omega: float, step_s: float, pairs: Sequence[DockPair]):
        self.free = OdsEngine(specs, omega, step_s)
        self.ids = self.free.ids
        self.omega, self.step_s = float(omega), float(step_s)
        self._mass = [float(s.mass_kg) for s in specs]
        self._inertia = [np.diag(np.asarray(s.inertia_kgm2, float)) for s in specs]
        self.pairs = list(pairs)
        self.events: list[CaptureEvent] = []
        self.reset()

    # ---- OdsEngine's interface ---------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Scenario time [s] = steps × step_s."""
        return self._steps * self.step_s

    @property
    def steps(self) -> int:
        """Steps since the last reset."""
        return self._steps

    def reset(self) -> None:
        """Back to the initial state: every body free, every pair armed, no events."""
        self.free.reset()
        self._steps = 0
        self._stack: Stack | None = None
        self._stack_engine: OdsEngine | None = None
        self._members: tuple[int, int] | None = None
        self._armed = [True] * len(self.pairs)
        self.events = []
        self._rows_cache: list[tuple[list[float], list[float], list[float], list[float]]] | None = None
        self._stack_f, self._stack_t = np.zeros((1, 3)), np.zeros((1, 3))
        # broad phase: beyond this COM distance² the ports are farther apart than the rearm distance
        self._reach2 = [(float(np.linalg.norm(p.port_i.position_body) + np.linalg.norm(p.port_j.position_body))
                         + REARM_FACTOR * p.envelope.capture_distance_m + 0.002
                         + MEET_LATERAL_FACTOR * p.envelope.max_lateral_m) ** 2 for p in self.pairs]

    def step(self, force_R: np.ndarray, torque_R: np.ndarray) -> None:
        """One step; free bodies take their own wrench, a stack the sum of its members' at its COM."""
        if self._stack_engine is None:
            self.free.step(force_R, torque_R)
            self._steps += 1
            self._rows_cache = None
            self._check_pairs()
            return
        assert self._members is not None  # set together with the stack engine at capture
        i, j = self._members
        rows = self.rows()
        c = self._stack_row[0]
        fi, fj = force_R[i].tolist(), force_R[j].tolist()
        ai = (rows[i][0][0] - c[0], rows[i][0][1] - c[1], rows[i][0][2] - c[2])
        aj = (rows[j][0][0] - c[0], rows[j][0][1] - c[1], rows[j][0][2] - c[2])
        mi, mj = cross3(ai, fi), cross3(aj, fj)
        ti, tj = torque_R[i].tolist(), torque_R[j].tolist()
        self._stack_f[0] = (fi[0] + fj[0], fi[1] + fj[1], fi[2] + fj[2])
        self._stack_t[0] = (ti[0] + tj[0] + mi[0] + mj[0], ti[1] + tj[1] + mi[1] + mj[1],
                            ti[2] + tj[2] + mi[2] + mj[2])
        self._stack_engine.step(self._stack_f, self._stack_t)
        if len(self.ids) > 2:
            self.free.step(force_R, torque_R)  # the others (the members' free rows are not used any more)
        self._steps += 1
        self._rows_cache = None

    def rows(self) -> list[tuple[list[float], list[float], list[float], list[float]]]:
        """Per satellite: position, velocity, orientation xyzw, rate relative to R (R axes) — members from the
        stack (its pose composed with their fixed places on it; plain floats)."""
        if self._rows_cache is not None:
            return self._rows_cache
        if self._stack_engine is None or self._members is None:
            self._rows_cache = self.free.rows()
            return self._rows_cache
        rows = self._free_rows if len(self.ids) == 2 else self.free.rows()
        rows = list(rows)
        p, v, q, w = self._stack_row = self._stack_engine.rows()[0]
        rot = quat_rotation(*q)
        for k, idx in enumerate(self._members):
            arm = mat_vec(rot, self._offsets[k])
            spin = cross3(w, arm)
            rows[idx] = ([p[0] + arm[0], p[1] + arm[1], p[2] + arm[2]],
                         [v[0] + spin[0], v[1] + spin[1], v[2] + spin[2]],
                         list(quat_of_rotation(mat_mul(rot, self._member_rot[k]))), list(w))
        self._rows_cache = rows
        return rows

    def snapshot(self) -> OdsSnapshot:
        """Frozen copies of the state (as `OdsEngine.snapshot`)."""
        rows = self.rows()
        pos = np.array([r[0] for r in rows])
        vel = np.array([r[1] for r in rows])
        quat = np.array([r[2] for r in rows])
        w_R = np.array([r[3] for r in rows])
        w_b = np.einsum("nji,nj->ni", quaternion_to_matrix(quat), w_R)
        arrays = []
        for a in (pos, vel, quat, w_R, w_b):
            a.flags.writeable = False
            arrays.append(a)
        return OdsSnapshot(self.time_s, self.ids, *arrays)

    # ---- docking ---------------------------------------------------------------------------------------------
    def partner_of(self, index: int) -> str:
        """The id of the satellite this one is latched to ("" when free)."""
        if self._members is None or index not in self._members:
            return ""
        i, j = self._members
        return self.ids[j if index == i else i]

    @property
    def stack(self) -> Stack | None:
        """The stack formed at capture (None while every body is free)."""
        return self._stack

    def body(self, index: int) -> BodyState:
        """Satellite `index` now as a rigid body state."""
        p, v, q, w = self.rows()[index]
        rot = quaternion_to_matrix(np.asarray(q))
        return BodyState(np.asarray(p), np.asarray(v), rot, np.asarray(w), self._mass[index], self._inertia[index])

    def _check_pairs(self) -> None:
        if self._members is not None:
            return
        rows = None
        for n, pair in enumerate(self.pairs):
            if rows is None:
                rows = self.rows()
            pi, pj = rows[pair.i][0], rows[pair.j][0]
            d2 = (pi[0] - pj[0]) ** 2 + (pi[1] - pj[1]) ** 2 + (pi[2] - pj[2]) ** 2
            if d2 > self._reach2[n]:  # broad phase: the ports cannot be within the rearm distance
                self._armed[n] = True
                continue
            a, b = self.body(pair.i), self.body(pair.j)
            chk = check_ports(a, pair.port_i, b, pair.port_j, pair.envelope)
            env = pair.envelope
            meeting = (chk.gap_m <= env.capture_distance_m
                       and chk.lateral_m <= MEET_LATERAL_FACTOR * env.max_lateral_m)
            if not self._armed[n]:
                if chk.gap_m > REARM_FACTOR * env.capture_distance_m + 0.001:
                    self._armed[n] = True
                continue
            if not meeting:
                continue
            self._armed[n] = False
            reasons = chk.failed + (() if pair.latch else ("no latch on either port",))
            ev = CaptureEvent(self.time_s, (self.ids[pair.i], self.ids[pair.j]), chk, not reasons, (a, b),
                              reasons=reasons)
            self.events.append(ev)
            if not reasons:
                self._capture(pair, a, b)
                ev.after = (self.body(pair.i), self.body(pair.j))
                return

    def _capture(self, pair: DockPair, a: BodyState, b: BodyState) -> None:
        st = merge(a, b)
        spec = SatelliteSpec(
            id="stack", mass_kg=st.mass, inertia_kgm2=np.asarray(st.principal_inertia, float),
            position_m=st.position, velocity_mps=st.velocity, orientation_xyzw=quat_xyzw(st.rotation),
            angular_velocity_radps=st.rotation.T @ st.rate_R,
        )
        self._stack = st
        self._stack_engine = OdsEngine([spec], self.omega, self.step_s)
        self._members = (pair.i, pair.j)
        self._offsets = tuple(tuple(o.tolist()) for o in st.member_offset)
        self._member_rot = tuple(tuple(r.reshape(9).tolist()) for r in st.member_rotation)
        self._free_rows = self.free.rows()  # with two satellites, both are members: the free engine stops
        self._rows_cache = None


@dataclass(frozen=True)
class DockingPort:
    """One satellite's `[satellite.docking]` as the ODS uses it: the port, its own capture limits, its latch."""

    port: Port
    envelope: Envelope
    latch: bool


def dock_pairs(ports: Sequence[DockingPort | None]) -> tuple[DockPair, ...]:
    """Every pair of satellites (in engine order) that both have a docking port, with the stricter envelope."""
    pairs = []
    for i in range(len(ports)):
        for j in range(i + 1, len(ports)):
            di, dj = ports[i], ports[j]
            if di is None or dj is None:
                continue
            a, b = di.envelope, dj.envelope
            env = Envelope(
                capture_distance_m=max(a.capture_distance_m, b.capture_distance_m),
                max_relative_speed_mps=min(a.max_relative_speed_mps, b.max_relative_speed_mps),
                max_lateral_m=min(a.max_lateral_m, b.max_lateral_m),
                max_angle_rad=min(a.max_angle_rad, b.max_angle_rad),
            )
            pairs.append(DockPair(i, j, di.port, dj.port, env, bool(di.latch or dj.latch)))
    return tuple(pairs)


def make_engine(specs: Sequence[SatelliteSpec], omega: float, step_s: float,
                pairs: Sequence[DockPair]) -> OdsEngine | DockingEngine:
    """The plan's engine (`OdsPlan.engine`): with dock pairs a `DockingEngine`, else the plain `OdsEngine`."""
    return DockingEngine(specs, omega, step_s, pairs) if pairs else OdsEngine(specs, omega, step_s)
