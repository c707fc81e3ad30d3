"""Circular reference orbit of the virtual observer (paper §2): Ω = √(μ/a³).

The CW frame R rotates at the mean motion Ω of a circular orbit of radius a = R_E + altitude.
Pure maths: stdlib only, no I/O, no globals beyond the two physical constants.
"""

from __future__ import annotations

import math

MU_EARTH = 3.986004418e14
"""Earth's standard gravitational parameter μ [m³/s²] (WGS-84 / EGM-96 value)."""

R_EARTH = 6378137.0
"""Earth's equatorial radius [m] (WGS-84), used to turn an altitude into an orbit radius."""


def orbit_radius(altitude_m: float, body_radius_m: float = R_EARTH) -> float:
    """Radius a [m] of the circular reference orbit at `altitude_m` [m] above the body's surface."""
    a = body_radius_m + altitude_m
    if not math.isfinite(a) or a <= 0.0:
        raise ValueError(f"orbit radius must be finite and > 0 m, got altitude {altitude_m!r} m")
    return a


def mean_motion(altitude_m: float, mu_m3ps2: float = MU_EARTH, body_radius_m: float = R_EARTH) -> float:
    """Orbital angular velocity Ω = √(μ/a³) [rad/s] of the virtual observer (paper §2, after eq. 3).

    800 km gives 1.038128881280236e-3 rad/s (docs/physics.md).
    """
    if not math.isfinite(mu_m3ps2) or mu_m3ps2 <= 0.0:
        raise ValueError(f"mu must be finite and > 0 m³/s², got {mu_m3ps2!r}")
    a = orbit_radius(altitude_m, body_radius_m)
    return math.sqrt(mu_m3ps2 / a**3)


def orbital_period(altitude_m: float, mu_m3ps2: float = MU_EARTH, body_radius_m: float = R_EARTH) -> float:
    """Period 2π/Ω [s] of the circular reference orbit (6052.41 s at 800 km)."""
    return 2.0 * math.pi / mean_motion(altitude_m, mu_m3ps2, body_radius_m)
