"""Reaction-control thrusters of a chaser — pure (numpy only, no I/O): one pair of opposed on-off thrusters per
body axis, commanded once per guidance period with the impulse wanted along each axis.

What the model delivers for a commanded impulse J_i [N·s] along body axis i over one guidance period T:

1. **Deadband**: |J_i|/m ≤ `deadband_mps` (a velocity change too small to bother with), or |J_i| below the
   numerical floor `MIN_COMMAND_NS`, fires nothing.
2. **Saturation**: |J_i| is clamped to max_force_n[i] · T (the thruster on for the whole period).
3. **Minimum impulse bit** b: the thruster fires whole pulses of its shortest on-time, so the impulse delivered
   is a whole number of bits, n_i = ⌊|J_i|/b + ½⌋ (rounded to the nearest, never more than fit in the period).
   *A commanded impulse below half a bit fires nothing; from half a bit up to one bit it fires one full bit.*
   The delivered impulse therefore differs from the (saturated) command by at most b/2 per axis.

The delivered impulse is spread evenly over the period: the ODS integrates a constant force J/T on each of the
period's steps (the average of the pulses; docs/rendezvous.md), which never exceeds max_force_n on any axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Commanded impulses below this [N·s] are round-off of the guidance's solve, not a command: never fired (a real
#: thruster's smallest pulse is many orders of magnitude larger; it only stops ideal thrusters chattering at 1e-18).
MIN_COMMAND_NS = 1e-9


@dataclass(frozen=True)
class ThrusterModel:
    """Per body axis: force limit [N], minimum impulse bit [N·s] (0: continuous), velocity deadband [m/s]."""

    max_force_n: tuple[float, float, float]
    min_impulse_ns: float = 0.0
    deadband_mps: float = 0.0

    def __post_init__(self) -> None:
        f = self.max_force_n
        if len(f) != 3 or not all(math.isfinite(x) and x > 0 for x in f):
            raise ValueError(f"max_force_n: three finite forces > 0 N, got {f!r}")
        for name in ("min_impulse_ns", "deadband_mps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be finite and >= 0, got {v!r}")

    def check_period(self, period_s: float) -> None:
        """ValueError if one minimum impulse bit does not fit into one period on some axis (it could never fire)."""
        for i, f in enumerate(self.max_force_n):
            if self.min_impulse_ns > f * period_s * (1 + 1e-12):
                raise ValueError(f"min_impulse_ns: {self.min_impulse_ns:g} N s is more than axis {'xyz'[i]} can give "
                                 f"in one guidance period ({f:g} N x {period_s:g} s = {f * period_s:g} N s)")

    def impulse(self, commanded_ns: np.ndarray, mass_kg: float, period_s: float) -> np.ndarray:
        """The impulse (3,) [N·s, body axes] delivered over one period for the commanded one (module docstring)."""
        j = np.asarray(commanded_ns, dtype=float)
        out = np.zeros(3)
        bit = self.min_impulse_ns
        for i in range(3):
            c = float(j[i])
            if not math.isfinite(c) or abs(c) < MIN_COMMAND_NS or abs(c) / mass_kg <= self.deadband_mps:
                continue
            cap = self.max_force_n[i] * period_s
            mag = min(abs(c), cap)
            if bit > 0.0:
                n = min(math.floor(mag / bit + 0.5), math.floor(cap / bit * (1 + 1e-12)))
                mag = n * bit
            out[i] = math.copysign(mag, c)
        return out

    def force(self, commanded_ns: np.ndarray, mass_kg: float, period_s: float) -> np.ndarray:
        """The constant force (3,) [N, body axes] held over the period: `impulse` / period, within the limits."""
        f = self.impulse(commanded_ns, mass_kg, period_s) / period_s
        lim = np.asarray(self.max_force_n)
        return np.clip(f, -lim, lim)  # n·b/T may exceed the limit by one ulp of the division


__all__ = ["MIN_COMMAND_NS", "ThrusterModel"]
