"""Contact between two mockups evaluated on the ODS states (`[contact] pose_source = "ods"`).

Why: each simulated sensor runs in its own process. If each integrated the contact from its own view of the
world at its own tick times, scheduling jitter would make the two sensors disagree (measured: impulses of
0.021 vs 0.074 N·s for one live impact). Here the contact is a function of the *messages*: it is stepped once
per new pair of satellite states carrying the same scenario time, so both sensors of a pair compute the same
numbers from the same inputs — Newton's third law holds exactly, live or simulated, whatever the timing.

Timing: the packet computed from the state at scenario time t_k covers [t_{k-1} + lead, t_k + lead): packets
tile scenario time without gaps or overlaps even when the ODS publishes irregularly. With a lead of one ODS
tick and regular states this is [t_k, t_k + tick): the force over the next tick from the state at its start,
an explicit step with no extra delay (the poses are predicted to the interval start at constant twist, and
`ContactModel.step` integrates the Hunt–Crossley force over the interval). The pair is put in a
canonical order (A = the smaller satellite id) so both sides evaluate the same geometry.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from services.core.contact import ContactModel, ContactParams, extrapolate_pose
from services.core.frames import Pose3, Vec3, mat_vec, pose_mul, pose_of_se3, quat_rotation
from services.interfaces.messages import SatelliteState

_ZERO = np.zeros(3)
_ZERO.flags.writeable = False


def _predicted(lab_T_R: Pose3, st: SatelliteState, lead_s: float) -> tuple[Pose3, Vec3, Vec3]:
    """COM pose (lab frame) and twist (lab axes) of a satellite, predicted `lead_s` ahead at constant twist;
    plain floats (the numbers of `lab_T_R * pose_se3(st.pose)`, `exp3(ω·lead) R`, `p + v·lead`)."""
    R_lab = lab_T_R[0]
    lin, ang, q, p = st.twist.linear, st.twist.angular, st.pose.orientation, st.pose.position
    v = mat_vec(R_lab, (lin.x, lin.y, lin.z))
    w = mat_vec(R_lab, (ang.x, ang.y, ang.z))
    R, t = pose_mul(lab_T_R, (quat_rotation(q.x, q.y, q.z, q.w), (p.x, p.y, p.z)))
    R_s, t_s = extrapolate_pose(R, t, v, w, lead_s)
    return (R_s, t_s), v, w  # type: ignore[return-value]


def _face_gap(Pa: Pose3, ha: Vec3, Pb: Pose3, hb: Vec3) -> float:
    """Largest separation of two oriented boxes along their 6 face normals [m] (≤ 0 when overlapping on all):
    a lower bound of their distance, enough to know that contact is near. Plain floats, row-major rotations."""
    (A, pa), (B, pb) = Pa, Pb
    d0, d1, d2 = pb[0] - pa[0], pb[1] - pa[1], pb[2] - pa[2]
    best = -math.inf
    for M in (A, B):
        for c in range(3):
            u0, u1, u2 = M[c], M[3 + c], M[6 + c]  # column c: a face normal
            ra = (abs(A[0] * u0 + A[3] * u1 + A[6] * u2) * ha[0] + abs(A[1] * u0 + A[4] * u1 + A[7] * u2) * ha[1]
                  + abs(A[2] * u0 + A[5] * u1 + A[8] * u2) * ha[2])
            rb = (abs(B[0] * u0 + B[3] * u1 + B[6] * u2) * hb[0] + abs(B[1] * u0 + B[4] * u1 + B[7] * u2) * hb[1]
                  + abs(B[2] * u0 + B[5] * u1 + B[8] * u2) * hb[2])
            best = max(best, abs(d0 * u0 + d1 * u1 + d2 * u2) - ra - rb)
    return best


class StateContact:
    """The contact wrench on one mockup (`own`) from the ODS states of both satellites."""

    #: Unmatched states kept waiting for their partner.
    MAX_PENDING = 16
    #: The pair is "engaged" (reported with each packet; every pair's packet goes out, zero force included)
    #: when the boxes' face-axis separation is within this many seconds of closing at the current speed, plus a
    #: margin: a late first contact packet can then never let the bodies interpenetrate unopposed.
    ENGAGE_HORIZON_S = 0.03
    ENGAGE_MARGIN_M = 0.002

    def __init__(
        self,
        own_id: str,
        own_size_m: np.ndarray,
        other_id: str,
        other_size_m: np.ndarray,
        params: ContactParams,
        lead_s: float,
        hold_s: float,
    ) -> None:
        self.own_is_a = own_id < other_id
        sizes = (own_size_m, other_size_m) if self.own_is_a else (other_size_m, own_size_m)
        self.model = ContactModel(np.asarray(sizes[0], float), np.asarray(sizes[1], float), params)
        half = (0.5 * np.asarray(sizes[0], float), 0.5 * np.asarray(sizes[1], float))
        self._half: tuple[Vec3, Vec3] = (tuple(half[0].tolist()), tuple(half[1].tolist()))
        self._radii = float(np.linalg.norm(half[0]) + np.linalg.norm(half[1]))
        self._lab_src: pin.SE3 | None = None
        self._lab: Pose3 | None = None
        #: near or in contact at the last stepped pair
        self.engaged = False
        self.lead_s, self.hold_s = lead_s, hold_s
        self.force_lab = np.zeros(3)
        self.torque_lab = np.zeros(3)
        self._t_last: float | None = None
        #: the scenario-time interval the current wrench is meant for: [apply_from_s, + apply_for_s) [s]
        self.apply_from_s: float | None = None
        self.apply_for_s = hold_s
        self._own: dict[float, SatelliteState] = {}
        self._other: dict[float, SatelliteState] = {}
        self.updates = 0

    def offer(
        self, own: list[SatelliteState], other: list[SatelliteState], lab_T_R: pin.SE3
    ) -> list[tuple[np.ndarray, np.ndarray, float | None, float, bool]]:
        """Take newly received states of both satellites (oldest first) and step the contact once for every
        scenario time present in both, in order; returns (force_lab, torque_lab, start, duration, engaged) of each
        stepped pair, oldest first (a sensor publishes one reading per pair, so no interval is lost).

        States arrive in two streams and one may run ahead of the other, so unmatched ones wait (a few ticks
        at most) for their partner; both sensors of the pair thus step exactly the same sequence.
        """
        for states, held in ((own, self._own), (other, self._other)):
            for st in states:
                prev = held.get(st.scenario_time_s)
                # the paused state at the same scenario time must not replace the running one not yet paired:
                # its packet (the force over the next interval) is the one the ODS needs when it resumes
                if prev is None or st.run_state == "running" or prev.run_state != "running":
                    held[st.scenario_time_s] = st
        common = sorted(t for t in self._own if t in self._other)
        stepped: list[tuple[np.ndarray, np.ndarray, float | None, float, bool]] = []
        for t in common:
            if self.step_pair(self._own.pop(t), self._other.pop(t), lab_T_R):
                stepped.append((self.force_lab, self.torque_lab, self.apply_from_s, self.apply_for_s,
                                self.engaged))
        last = common[-1] if common else None
        for d in (self._own, self._other):  # drop partners that can no longer match
            for t in [t for t in d if (last is not None and t < last) or len(d) > self.MAX_PENDING]:
                d.pop(t, None)
        return stepped

    def step_pair(self, own: SatelliteState, other: SatelliteState, lab_T_R: pin.SE3) -> bool:
        """Step the contact for one pair of states at one scenario time; returns True if it stepped.

        While the scenario is not running the wrench is zero (nothing moves); a scenario time that goes back
        (reset) restarts the contact model.
        """
        t = own.scenario_time_s
        if other.scenario_time_s != t or (self._t_last is not None and t == self._t_last):
            return False
        if self._t_last is not None and t < self._t_last:  # a reset: nothing of the old run is sent again
            self.model.reset()
            self._t_last = None
            self.clear()
            self.apply_from_s = None
        if own.run_state != "running" or other.run_state != "running":
            # nothing moves: no wrench, and the scenario time is not consumed. The running state at this time
            # (lost, or overtaken in a full inbox while the ODS publishes its paused states) may still come
            # after a resume, and its packet is the one the ODS then waits for; an engaged contact stays engaged
            # (had a paused pair ended it, the ODS would leave contact mode on the resume and integrate the
            # bodies into each other unopposed: measured live, restitution 0.8–4.7 instead of 0.2)
            return False
        t_prev, self._t_last = self._t_last, t
        # packets tile scenario time: this one covers [t_prev + lead, t + lead) (regular states 2 ms apart and a
        # 2 ms lead: [t, t + 2 ms), i.e. the force over the next ODS tick from the state at its start). Every
        # pair has its packet, zero force when far apart: the ODS integrates no interval without it (lockstep)
        duration = t - t_prev if t_prev is not None else self.hold_s
        start = t + self.lead_s - duration
        if self._far_apart(own, other, duration):
            self.force_lab, self.torque_lab = _ZERO, _ZERO  # nothing can touch before the next pair: no work
            self.apply_from_s, self.apply_for_s = start, duration
            self.engaged = False
            return True
        a, b = (own, other) if self.own_is_a else (other, own)
        if lab_T_R is not self._lab_src or self._lab is None:
            self._lab_src, self._lab = lab_T_R, pose_of_se3(lab_T_R)
        Pa, va, wa = _predicted(self._lab, a, start - t)
        Pb, vb, wb = _predicted(self._lab, b, start - t)
        cw = self.model.step_floats(Pa, (va, wa), Pb, (vb, wb), duration)
        f, tq = (cw.force_a, cw.torque_a) if self.own_is_a else (cw.force_b, cw.torque_b)
        self.force_lab, self.torque_lab = np.asarray(f, float), np.asarray(tq, float)
        self.apply_from_s, self.apply_for_s = start, duration
        gap = _face_gap(Pa, self._half[0], Pb, self._half[1])
        ux, uy, uz = va[0] - vb[0], va[1] - vb[1], va[2] - vb[2]
        closing = math.sqrt(ux * ux + uy * uy + uz * uz)
        self.engaged = bool(cw.contact is not None or np.count_nonzero(self.force_lab)
                            or gap < closing * self.ENGAGE_HORIZON_S + self.ENGAGE_MARGIN_M)
        self.updates += 1
        return True

    def _far_apart(self, own: SatelliteState, other: SatelliteState, duration: float) -> bool:
        """Broad phase on the raw states (R frame; distances are frame-independent): True if the bounding
        spheres stay apart by more than the engage distance over the lead and this interval."""
        p, q = own.pose.position, other.pose.position
        v, w = own.twist.linear, other.twist.linear
        dx, dy, dz = p.x - q.x, p.y - q.y, p.z - q.z
        ux, uy, uz = v.x - w.x, v.y - w.y, v.z - w.z
        closing = math.sqrt(ux * ux + uy * uy + uz * uz)
        horizon = self.ENGAGE_HORIZON_S + abs(self.lead_s) + duration
        reach = self._radii + closing * horizon + self.ENGAGE_MARGIN_M
        return dx * dx + dy * dy + dz * dz > reach * reach

    def clear(self) -> None:
        """Forget the held wrench (the states went stale)."""
        self.force_lab = np.zeros(3)
        self.torque_lab = np.zeros(3)
