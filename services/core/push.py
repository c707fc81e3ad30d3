"""Pushes: a wrench applied at a satellite's COM for a time interval — the one push type of orbitemu.

A scripted push of a scenario (`[[satellite.push]]`, R axes, scenario time), an operator push from the dashboard
(lab or R axes, the sensor's clock) and the pushes a simulated sensor feels are all `Push`. `PushSchedule`
averages a satellite's pushes over an integration interval, so that every push delivers exactly its impulse
F·duration (paper eq. 1 integrated over the step) whatever the alignment of its ends with the steps.

Pure: no I/O, no clock (times are passed in [s]).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

Vec3 = tuple[float, float, float]
PushFrame = Literal["R", "lab"]


def _vec3(name: str, value: object) -> Vec3:
    try:
        v = tuple(float(x) for x in np.asarray(value, dtype=float).reshape(-1).tolist())
    except (TypeError, ValueError):
        raise ValueError(f"{name}: bad push: must be 3 finite numbers, got {value!r}") from None
    if len(v) != 3:
        raise ValueError(f"{name}: bad push: must have length 3, got {len(v)}")
    if not all(math.isfinite(x) for x in v):
        raise ValueError(f"{name}: bad push: every number must be finite")
    return v  # length checked above


@dataclass(frozen=True)
class Push:
    """A wrench at the COM from `t_s` for `duration_s` [s]: force [N], torque [N·m] in `frame` axes.

    Attributes:
        t_s: start [s] (scenario time for scripted pushes, the sensor's clock for operator pushes), ≥ 0.
        duration_s: how long it acts [s], > 0.
        force_n, torque_nm: the wrench on the satellite at its COM.
        frame: axes of force and torque: "R" (the CW frame; scenario pushes) or "lab" (operator pushes).
    """

    t_s: float
    duration_s: float
    force_n: Vec3 = (0.0, 0.0, 0.0)
    torque_nm: Vec3 = (0.0, 0.0, 0.0)
    frame: PushFrame = "R"

    def __post_init__(self) -> None:
        if not (isinstance(self.t_s, (int, float)) and math.isfinite(self.t_s) and self.t_s >= 0.0):
            raise ValueError(f"t_s: bad push: must be finite and >= 0, got {self.t_s!r}")
        if not (isinstance(self.duration_s, (int, float)) and math.isfinite(self.duration_s)
                and self.duration_s > 0.0):
            raise ValueError(f"duration_s: bad push: must be finite and > 0, got {self.duration_s!r}")
        if self.frame not in ("R", "lab"):
            raise ValueError(f"frame: bad push: must be 'R' or 'lab', got {self.frame!r}")
        object.__setattr__(self, "t_s", float(self.t_s))
        object.__setattr__(self, "duration_s", float(self.duration_s))
        object.__setattr__(self, "force_n", _vec3("force_n", self.force_n))
        object.__setattr__(self, "torque_nm", _vec3("torque_nm", self.torque_nm))

    @property
    def end_s(self) -> float:
        """End of the push [s] (exclusive)."""
        return self.t_s + self.duration_s

    def active(self, now_s: float) -> bool:
        """True while the push acts: t_s ≤ now_s < t_s + duration_s."""
        return self.t_s <= now_s < self.t_s + self.duration_s

    @property
    def impulse_ns(self) -> Vec3:
        """Linear impulse F·duration [N·s]."""
        f, d = self.force_n, self.duration_s
        return (f[0] * d, f[1] * d, f[2] * d)


class PushSchedule:
    """Pushes per satellite; `mean_wrench` averages them over an integration interval.

    Averaging over [t0, t1) makes every push deliver exactly its impulse F·duration (and angular impulse)
    whatever the alignment of its start and end with the integration steps. Every push is taken in the axes it
    was given in (scripted pushes: R).
    """

    def __init__(self, pushes: Sequence[Sequence[Push]]) -> None:
        """pushes[i]: the pushes of satellite i (any number, may overlap: they add)."""
        rows = []
        for sat, plist in enumerate(pushes):
            for p in plist:
                if not isinstance(p, Push):
                    raise ValueError(f"satellite {sat}: bad push {p!r} (not a Push)")
                rows.append((sat, p.t_s, p.t_s + p.duration_s, np.asarray(p.force_n, float),
                             np.asarray(p.torque_nm, float)))
        self.n_sats = len(pushes)
        self._sat = np.array([r[0] for r in rows], dtype=np.intp)
        self._start = np.array([r[1] for r in rows])
        self._end = np.array([r[2] for r in rows])
        self._wrench = np.array([np.r_[r[3], r[4]] for r in rows]).reshape(-1, 6)
        self._first_start = float(self._start.min()) if rows else math.inf
        self._last_end = float(self._end.max()) if rows else -math.inf

    def __bool__(self) -> bool:
        """True if any push is scheduled."""
        return bool(self._sat.size)

    def mean_wrench(self, t0_s: float, t1_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Push wrench averaged over [t0_s, t1_s) [s], t1 > t0: (force (N, 3) [N], torque (N, 3) [N·m])."""
        if not t1_s > t0_s:
            raise ValueError(f"need t1_s > t0_s, got [{t0_s!r}, {t1_s!r})")
        out = np.zeros((self.n_sats, 6))
        if self._sat.size == 0 or t1_s <= self._first_start or t0_s >= self._last_end:
            return out[:, :3], out[:, 3:]  # fast path: called every 1 ms step, pushes are rare
        overlap = np.minimum(self._end, t1_s) - np.maximum(self._start, t0_s)
        for p in np.flatnonzero(overlap > 0.0):
            out[self._sat[p]] += self._wrench[p] * (overlap[p] / (t1_s - t0_s))
        return out[:, :3], out[:, 3:]

    def active(self, t_s: float) -> np.ndarray:
        """(N,) bool: which satellites are being pushed at `t_s` [s]."""
        on = np.zeros(self.n_sats, dtype=bool)
        on[self._sat[(self._start <= t_s) & (t_s < self._end)]] = True
        return on
