"""Rendezvous guidance in the CW frame — pure (numpy only, no I/O): the two-impulse CW transfer to a hold point,
a straight-line V-bar / R-bar forced-motion approach with a braking profile, and the guidance that sequences them
(transfer → coast → hold → approach → stand-off) for a chaser with thrusters (`services.core.thrusters`) and a
passive target. docs/rendezvous.md has the derivations.

The chaser's state relative to a passive target is itself a CW state (eqs. 1–3 are linear), so with
Φ(t) = [[Φ_rr, Φ_rv], [Φ_vr, Φ_vv]] (`services.core.cw.cw_stm`) a transfer from (r₀, v₀) to r_f in time T needs

    v₀⁺ = Φ_rv(T)⁻¹ (r_f − Φ_rr(T) r₀),   Δv₁ = v₀⁺ − v₀,   Δv₂ = v_f − (Φ_vr(T) r₀ + Φ_vv(T) v₀⁺)

(Φ_rv is singular at T = k·2π/Ω and for the out-of-plane axis at T = kπ/Ω: refused). A forced-motion approach
keeps the chaser on a straight line towards the target along ±y (V-bar) or ±x (R-bar) at a commanded speed
that brakes to zero at the stand-off distance: v(d) = min(v_max, √(2 a_brake (d − d_stop))). The thrust that
holds a point on the line against the CW terms is the negative of the CW acceleration there (forced motion).

In the guidance (`RendezvousGuidance`) every burn is a constant acceleration over one guidance period T_g,
solved exactly with the CW input matrix Γ (`services.core.cw.cw_input_matrix`), so a finite burn lands where an
impulse would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from services.core.cw import cw_input_matrix, cw_stm
from services.core.thrusters import ThrusterModel


@dataclass(frozen=True)
class Transfer:
    """A two-impulse CW transfer: the velocity changes at departure and arrival [m/s] and the time of flight."""

    dv_depart: np.ndarray
    dv_arrive: np.ndarray
    time_s: float
    velocity_after_depart: np.ndarray


def two_impulse_transfer(omega: float, r0: np.ndarray, v0: np.ndarray, r_f: np.ndarray, time_s: float,
                         v_f: np.ndarray | None = None) -> Transfer:
    """The CW two-impulse transfer from (r0, v0) to r_f (arriving with v_f, default at rest) in `time_s`."""
    if not time_s > 0:
        raise ValueError(f"transfer time must be > 0 s, got {time_s!r}")
    phi = cw_stm(omega, time_s)
    rr, rv, vr, vv = phi[:3, :3], phi[:3, 3:], phi[3:, :3], phi[3:, 3:]
    if abs(np.linalg.det(rv)) < 1e-12 * max(1.0, time_s) ** 3:
        raise ValueError(f"no two-impulse transfer in {time_s:g} s: Φ_rv is singular (a multiple of half an "
                         "orbit for the out-of-plane axis, of a whole orbit in plane)")
    r0, v0, r_f = (np.asarray(x, float) for x in (r0, v0, r_f))
    v_after = np.linalg.solve(rv, r_f - rr @ r0)
    v_end = vr @ r0 + vv @ v_after
    target_v = np.zeros(3) if v_f is None else np.asarray(v_f, float)
    return Transfer(v_after - v0, target_v - v_end, float(time_s), v_after)


def cw_acceleration(omega: float, r: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The CW acceleration of a free particle at (r, v) in R (eqs. 1–3 with F = 0) [m/s²]."""
    x, _, z = r
    vx, vy, _ = v
    return np.array([3 * omega**2 * x + 2 * omega * vy, -2 * omega * vx, -(omega**2) * z])


def braking_speed(distance_m: float, stop_m: float, v_max: float, a_brake: float) -> float:
    """Commanded closing speed at `distance_m` from the target: cruise at v_max, brake at a_brake to zero at
    `stop_m` (0 inside it)."""
    if distance_m <= stop_m:
        return 0.0
    return min(v_max, math.sqrt(2.0 * a_brake * (distance_m - stop_m)))




# ---------------------------------------------------------------------------------------------------------------
# The guidance of a chaser: phases, laws, one command per guidance period
# ---------------------------------------------------------------------------------------------------------------

Phase = Literal["transfer", "coast", "hold", "approach", "standoff"]
#: The phases in the order the guidance runs them.
PHASES: tuple[str, ...] = ("transfer", "coast", "hold", "approach", "standoff")
ApproachAxis = Literal["r_bar", "v_bar"]
#: A transfer whose remaining time is shorter than this many guidance periods is not re-solved (Φ_rv → 0).
_MIN_PERIODS_LEFT = 2


def transfer_singular(omega: float, time_s: float) -> bool:
    """True if no two-impulse transfer of duration `time_s` exists (Φ_rv(T) singular: T a multiple of the orbit
    in plane, of half an orbit out of plane)."""
    rv = cw_stm(omega, time_s)[:3, 3:]
    return abs(float(np.linalg.det(rv))) < 1e-12 * max(1.0, time_s) ** 3


@dataclass(frozen=True)
class GuidanceParams:
    """The guidance of one chaser (`[satellite.guidance]`, docs/rendezvous.md).

    Positions are relative to the target's COM, R axes [m]; times are scenario time [s]."""

    omega_radps: float
    period_s: float  # the guidance period T_g (a whole number of ODS steps)
    hold_point_m: tuple[float, float, float]
    transfer_time_s: float  # the two-impulse transfer from scenario time 0 to the hold point
    hold_s: float  # how long it holds there before the approach
    axis: ApproachAxis
    standoff_m: float  # distance from the target where the approach stops
    approach_speed_mps: float  # v_max of the braking profile
    braking_mps2: float  # a_brake of the braking profile
    time_constant_s: float = 2.0  # τ of the linear region of the position law near its reference
    tolerance_m: float = 0.002  # the stand-off is reached within this distance (and speed tolerance_m / τ)

    @property
    def hold_point(self) -> np.ndarray:
        """r_hold (3,) [m]."""
        return np.asarray(self.hold_point_m, dtype=float)

    @property
    def standoff_point(self) -> np.ndarray:
        """The stand-off point on the approach line, `standoff_m` from the target (3,) [m]."""
        h = self.hold_point
        return h * (self.standoff_m / float(np.linalg.norm(h)))


@dataclass(frozen=True)
class GuidanceCommand:
    """One guidance period's output: the phase, the thrust held over [time_s, time_s + period_s) and the errors."""

    time_s: float
    period_s: float
    phase: str
    force_R: np.ndarray  # (3,) [N], R axes (what the ODS integrates)
    force_body: np.ndarray  # (3,) [N], body axes (what the thruster limits apply to)
    commanded_impulse_body: np.ndarray  # (3,) [N·s] asked of the thrusters, before deadband / saturation / bits
    delta_v_used_mps: float  # Σ over periods and axes of |delivered impulse| / m so far (this period included)
    reference_error_m: np.ndarray  # (3,) chaser − its phase's reference point (hold point or stand-off point)
    arrival_error_m: np.ndarray | None  # (3,) r − r_hold at the planned arrival (None before it)


@dataclass
class RendezvousGuidance:
    """Sequences a chaser's phases and turns its relative state into a thrust, once per guidance period.

    transfer: the finite-burn two-impulse departure — each period the constant acceleration a over the next
    period that makes the coast after it reach r_hold at t = T (`transfer_acceleration`), re-solved from the state
    reached until the thrusters deliver nothing (the command is within the deadband or half a bit); coast: no
    thrust until T; hold (from T: the arrival burn is its first period): the position law towards r_hold for
    `hold_s`; approach: the same law towards the stand-off point on the line (the braking profile); standoff:
    reached within `tolerance_m`, held there."""

    params: GuidanceParams
    thrusters: ThrusterModel
    mass_kg: float
    phase: str = "transfer"
    delta_v_used_mps: float = 0.0
    arrival_error_m: np.ndarray | None = None
    _phi: np.ndarray = field(init=False, repr=False)
    _gamma: np.ndarray = field(init=False, repr=False)
    _gamma_v_inv: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        p = self.params
        self._phi = cw_stm(p.omega_radps, p.period_s)
        self._gamma = cw_input_matrix(p.omega_radps, p.period_s)
        self._gamma_v_inv = np.linalg.inv(self._gamma[3:])

    def reset(self) -> None:
        """Back to the start of the transfer."""
        self.phase, self.delta_v_used_mps, self.arrival_error_m = "transfer", 0.0, None

    def transfer_acceleration(self, t_s: float, s_rel: np.ndarray) -> np.ndarray:
        """The constant acceleration (3,) [m/s², R] over [t, t + T_g) after which the free coast reaches r_hold at
        t = T: [Φ(τ')Γ(T_g)]_r a = r_hold − [Φ(τ')Φ(T_g) s]_r with τ' = T − t − T_g (exact CW, eqs. 1–3)."""
        p = self.params
        coast = p.transfer_time_s - t_s - p.period_s
        phi_c = cw_stm(p.omega_radps, coast)
        m = (phi_c @ self._gamma)[:3]
        rhs = p.hold_point - (phi_c @ (self._phi @ s_rel))[:3]
        return np.linalg.solve(m, rhs)

    def desired_velocity(self, error_m: np.ndarray) -> np.ndarray:
        """The position law: towards the reference at min(v_max, √(2 a_brake |e|), |e|/τ) — cruise, brake, then
        the linear region that settles without chattering (the braking profile of `braking_speed` with d_stop = 0
        measured from the reference)."""
        p = self.params
        d = float(np.linalg.norm(error_m))
        if d == 0.0:
            return np.zeros(3)
        speed = min(braking_speed(d, 0.0, p.approach_speed_mps, p.braking_mps2), d / p.time_constant_s)
        return -error_m * (speed / d)

    def track_acceleration(self, s_rel: np.ndarray, v_des: np.ndarray) -> np.ndarray:
        """Forced motion: the constant acceleration (3,) over one period after which the velocity is `v_des`
        despite the CW terms: Γ_v(T_g) a = v_des − [Φ(T_g) s]_v."""
        return self._gamma_v_inv @ (v_des - (self._phi @ s_rel)[3:])

    def update(self, t_s: float, r_rel: np.ndarray, v_rel: np.ndarray,
               body_to_R: np.ndarray | None = None) -> GuidanceCommand:
        """The command for the period starting at scenario time `t_s` from the chaser's state relative to the target
        (R axes) and its attitude (body → R rotation; None: aligned with R)."""
        p = self.params
        r_rel, v_rel = np.asarray(r_rel, float), np.asarray(v_rel, float)
        s = np.r_[r_rel, v_rel]
        rot = np.eye(3) if body_to_R is None else np.asarray(body_to_R, float)
        tiny = 1e-9 * p.period_s  # grid instants compared in float seconds
        if self.phase in ("transfer", "coast") and t_s >= p.transfer_time_s - tiny:
            self.phase = "hold"
            self.arrival_error_m = r_rel - p.hold_point
        if self.phase == "transfer" and t_s > p.transfer_time_s - _MIN_PERIODS_LEFT * p.period_s + tiny:
            self.phase = "coast"  # too close to the arrival to re-solve: the arrival burn takes what is left
        if self.phase == "hold" and t_s >= p.transfer_time_s + p.hold_s - tiny:
            self.phase = "approach"
        reference = p.standoff_point if self.phase in ("approach", "standoff") else p.hold_point
        error = r_rel - reference
        if self.phase == "approach" and (float(np.linalg.norm(error)) <= p.tolerance_m
                                         and float(np.linalg.norm(v_rel)) <= p.tolerance_m / p.time_constant_s):
            self.phase = "standoff"
        if self.phase == "transfer":
            accel = self.transfer_acceleration(t_s, s)
        elif self.phase == "coast":
            accel = np.zeros(3)
        else:
            accel = self.track_acceleration(s, self.desired_velocity(error))
        commanded = rot.T @ (self.mass_kg * accel * p.period_s)
        force_body = self.thrusters.force(commanded, self.mass_kg, p.period_s)
        if self.phase == "transfer" and not np.any(force_body):
            self.phase = "coast"  # the departure burn is complete: what is left is within the deadband / half a bit
        self.delta_v_used_mps += float(np.abs(force_body).sum()) * p.period_s / self.mass_kg
        return GuidanceCommand(
            time_s=t_s, period_s=p.period_s, phase=self.phase, force_R=rot @ force_body, force_body=force_body,
            commanded_impulse_body=commanded, delta_v_used_mps=self.delta_v_used_mps, reference_error_m=error,
            arrival_error_m=None if self.arrival_error_m is None else self.arrival_error_m.copy(),
        )
