"""Smooth reference TCP paths with exact velocities and accelerations, for `orbitemu track`, its tests and
`bench/feedforward.py` (issue 17's acceptance: smooth paths up to 0.25 m/s and 0.5 rad/s at 50 Hz waypoints).

Each path starts at the TCP pose of a well-conditioned UR10e configuration and eases in and out over `ramp_s` (a
quintic speed ramp), so it starts and ends at rest; positions, velocities and accelerations are closed forms:
- `lissajous`: x, y, z sines at 1 : 2 : 1 frequency ratio (peak TCP speed `speed_mps`), the tool turning about a
  fixed tilted axis as a sine (peak rate `rate_radps`);
- `circle`: a horizontal circle of radius 0.1 m at constant speed `speed_mps` (centripetal 0.6 m/s² at 0.25 m/s),
  the tool swinging about base z (peak rate `rate_radps`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from services.controller.ur10e import Ur10eModel

#: A well-conditioned UR10e configuration (the benchmark's "regular" start; every joint far from its limits).
Q_REGULAR = np.array([0.3, -1.2, 1.5, -1.8, -1.5, 0.2])
PATHS = ("lissajous", "circle")

Sample = tuple[pin.SE3, np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # pose, v, ω, a, α (base axes)


@dataclass(frozen=True)
class ReferencePath:
    """A named analytic path: `at(t)` → (pose, v, ω, a, α) in base axes; starts at `q0`."""

    name: str
    q0: np.ndarray
    at: Callable[[float], Sample]
    duration_s: float


def _ease(t: float, ramp_s: float) -> tuple[float, float, float]:
    """s, ṡ, s̈ of a speed easing from 0 to 1 over `ramp_s` (quintic smoothstep), then s = t − ramp/2."""
    if t >= ramp_s:
        return t - 0.5 * ramp_s, 1.0, 0.0
    x = max(t, 0.0) / ramp_s
    s = ramp_s * (2.5 * x**4 - 3 * x**5 + x**6)
    ds = 10 * x**3 - 15 * x**4 + 6 * x**5
    dds = (30 * x**2 - 60 * x**3 + 30 * x**4) / ramp_s
    return s, ds, dds


def _ramp(t: float, ramp_s: float, duration_s: float) -> tuple[float, float, float]:
    """Path parameter s(t), ṡ, s̈: eases in over the first `ramp_s` and out over the last, so the path starts
    and ends at rest (then holds its last pose)."""
    if t <= 0.5 * duration_s:
        return _ease(t, ramp_s)
    s, ds, dds = _ease(duration_s - t, ramp_s)
    return (duration_s - ramp_s) - s, ds, -dds


def make_path(name: str, model: Ur10eModel, speed_mps: float = 0.25, rate_radps: float = 0.5,
              duration_s: float = 8.0, ramp_s: float = 1.0) -> ReferencePath:
    """One of `PATHS` (module docstring) at peak TCP speed `speed_mps` and peak rotation rate `rate_radps`."""
    T0 = model.tcp_pose(Q_REGULAR)
    p0, R0 = T0.translation.copy(), T0.rotation.copy()
    if not duration_s >= 2 * ramp_s:
        raise ValueError(f"duration_s must be at least 2 × ramp_s = {2 * ramp_s} s")
    if name == "lissajous":
        amp = np.array([0.12, 0.06, 0.05])
        om = np.array([1.0, 2.0, 1.0])
        peak = float(np.linalg.norm(amp * om))  # upper bound of |v| for unit frequency
        k = speed_mps / peak  # frequency scale
        axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
        wr = 1.3 * k
        th_amp = rate_radps / wr

        def at(t: float) -> Sample:
            s, ds, dds = _ramp(min(t, duration_s), ramp_s, duration_s)
            f = om * k
            pos = amp * np.sin(f * s)
            dpos = amp * f * np.cos(f * s)
            ddpos = -amp * f * f * np.sin(f * s)
            th, dth, ddth = th_amp * np.sin(wr * s), th_amp * wr * np.cos(wr * s), -th_amp * wr * wr * np.sin(wr * s)
            return (pin.SE3(pin.exp3(axis * th) @ R0, p0 + pos), dpos * ds, axis * dth * ds,
                    ddpos * ds * ds + dpos * dds, axis * (ddth * ds * ds + dth * dds))
    elif name == "circle":
        r = 0.1
        wc = speed_mps / r
        axis = np.array([0.0, 0.0, 1.0])
        wr = 0.8
        th_amp = rate_radps / wr

        def at(t: float) -> Sample:
            s, ds, dds = _ramp(min(t, duration_s), ramp_s, duration_s)
            c, sn = np.cos(wc * s), np.sin(wc * s)
            pos = r * np.array([c - 1.0, sn, 0.0])
            dpos = r * wc * np.array([-sn, c, 0.0])
            ddpos = -r * wc * wc * np.array([c, sn, 0.0])
            th, dth, ddth = th_amp * np.sin(wr * s), th_amp * wr * np.cos(wr * s), -th_amp * wr * wr * np.sin(wr * s)
            return (pin.SE3(pin.exp3(axis * th) @ R0, p0 + pos), dpos * ds, axis * dth * ds,
                    ddpos * ds * ds + dpos * dds, axis * (ddth * ds * ds + dth * dds))
    else:
        raise ValueError(f"unknown path {name!r}; valid: {', '.join(PATHS)}")
    return ReferencePath(name, Q_REGULAR.copy(), at, duration_s)


def write_csv(path: ReferencePath, out: Path, rate_hz: float = 50.0) -> Path:
    """The path as an `orbitemu track` CSV: waypoints at `rate_hz` with velocity and acceleration columns and
    a `# q0:` header."""
    n = round(path.duration_s * rate_hz) + 1
    lines = [f"# q0: {','.join(repr(float(v)) for v in path.q0)}",
             "t,x,y,z,qx,qy,qz,qw,vx,vy,vz,wx,wy,wz,ax,ay,az,alx,aly,alz"]
    for k in range(n):
        t = k / rate_hz
        M, v, w, a, al = path.at(t)
        vals = [t, *pin.SE3ToXYZQUAT(M), *v, *w, *a, *al]
        lines.append(",".join(repr(float(x)) for x in vals))
    out.write_text("\n".join(lines) + "\n")
    return out
