"""Rendezvous guidance in the CW frame — pure (numpy only, no I/O): the two-impulse CW transfer to a hold point,
a straight-line V-bar / R-bar forced-motion approach with a braking profile, and a thruster model (per-axis
force limit, minimum impulse bit, deadband).

The chaser's state relative to a passive target is itself a CW state (eqs. 1–3 are linear), so with
Φ(t) = [[Φ_rr, Φ_rv], [Φ_vr, Φ_vv]] (`services.core.cw.cw_stm`) a transfer from (r₀, v₀) to r_f in time T needs

    v₀⁺ = Φ_rv(T)⁻¹ (r_f − Φ_rr(T) r₀),   Δv₁ = v₀⁺ − v₀,   Δv₂ = v_f − (Φ_vr(T) r₀ + Φ_vv(T) v₀⁺)

(Φ_rv is singular at T = k·2π/Ω and for the out-of-plane axis at T = kπ/Ω: refused). A forced-motion approach
keeps the chaser on a straight line towards the target along ±y (V-bar) or ±x (R-bar) at a commanded speed
that brakes to zero at the stand-off distance: v(d) = min(v_max, √(2 a_brake (d − d_stop))). The thrust that
holds a point on the line against the CW terms is the negative of the CW acceleration there (forced motion).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.core.cw import cw_stm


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


@dataclass(frozen=True)
class Thrusters:
    """Per-axis thrusters: force limit [N], minimum impulse bit [N·s], velocity deadband [m/s]."""

    max_force_n: float
    min_impulse_ns: float = 0.0
    deadband_mps: float = 0.0

    def command(self, mass_kg: float, dv: np.ndarray, period_s: float) -> np.ndarray:
        """The force (3,) [N] held over one guidance period that best delivers the velocity change `dv`: per
        axis clamped to the limit; an axis whose |Δv| is inside the deadband, or whose impulse would be below
        the minimum impulse bit, does not fire. Never exceeds max_force_n on any axis."""
        dv = np.asarray(dv, float)
        f = np.clip(mass_kg * dv / period_s, -self.max_force_n, self.max_force_n)
        off = (np.abs(dv) <= self.deadband_mps) | (np.abs(f) * period_s < self.min_impulse_ns)
        f[off] = 0.0
        return f
