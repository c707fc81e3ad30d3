"""Delay-compensated measured contact: the energy a contact gives back shaped to the scenario's restitution.

In hardware in the loop the F/T sensors measure the contact between the *robots'* mockups, which follow the
ODS with a lag (servo smoothing, transport, filtering). A force measured on delayed poses acts as negative
damping and adds energy: measured in `orbitemu simulate collision` with the contact on the robots' actual poses,
restitution 10.5 for a pad of e = 0.2 (docs/physics.md, "Contact"). Nothing about the measured force *shape*
can be trusted under such a lag, but the energy it exchanges with the emulated bodies is known exactly in the
ODS, from its own undelayed velocities.

Stronge's energetic coefficient of restitution defines e² as the ratio of the work the contact force returns
(restitution) to the work it absorbs (compression), both taken on the bodies' relative motion. For a central
impact it equals Newton's and Poisson's e. `PairShaper` holds that ratio for one pair of satellites:

* the pair is *in contact* from the first ODS step where both sensors' forces exceed `threshold_n` and oppose
  each other, until both stayed below it for `release_s`;
* every step's contact work W = Σ (F·v̄ + τ·ω̄) Δt is settled after the step from the velocities before and
  after it (exact for the translation under a force held over the step); W < 0 is absorbed, W > 0 returned;
* a step whose work absorbs energy is applied as measured; a step that returns energy is scaled by
  s ∈ [0, 1] so that the returned work never exceeds e² × the absorbed work; once it is reached (s < 1), the
  pair's measured wrench is ignored until the contact ends ("spent").

Both wrenches of the pair get the same scale, so the momentum they exchange stays equal and opposite as far as
the two sensors measure it so (Newton's third law is a property of the measurement, not of this shaping). What
it cannot do: give back energy the measured force never returns (a restitution *shortfall*, counted), or fix the
force *during* compression (the compression impulse is whatever stops the relative motion: exact by definition).
Pure: no I/O, no clock; times [s], forces [N], torques [N·m], velocities [m/s], rates [rad/s], R axes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

__all__ = ["PairShaper", "ShapingParams"]

Vec = Sequence[float]
Phase = Literal["free", "contact", "spent"]


@dataclass(frozen=True)
class ShapingParams:
    """Restitution shaping of one pair's measured contact.

    Attributes:
        restitution: the wanted coefficient of restitution e ∈ (0, 1] (the scenario's `[contact] restitution`).
        threshold_n: force magnitude [N] above which a sensor counts as touching (above the sensor's noise).
        release_s: how long [s] both forces must stay below the threshold for the contact to end.
        min_opposition: the two forces oppose when cos(angle between them) ≤ −min_opposition.
    """

    restitution: float
    threshold_n: float = 0.2
    release_s: float = 0.05
    min_opposition: float = 0.5

    def __post_init__(self) -> None:
        if not (math.isfinite(self.restitution) and 0.0 < self.restitution <= 1.0):
            raise ValueError(f"restitution must be in (0, 1], got {self.restitution!r}")
        if not (math.isfinite(self.threshold_n) and self.threshold_n > 0.0):
            raise ValueError(f"threshold_n must be > 0 N, got {self.threshold_n!r}")
        if not (math.isfinite(self.release_s) and self.release_s >= 0.0):
            raise ValueError(f"release_s must be >= 0 s, got {self.release_s!r}")
        if not 0.0 <= self.min_opposition <= 1.0:
            raise ValueError(f"min_opposition must be in [0, 1], got {self.min_opposition!r}")


def _dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _norm(a: Vec) -> float:
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


class PairShaper:
    """The restitution shaping of one pair of satellites (indices `i`, `j` of the ODS), step by step.

    Call `scale` once per ODS integration step with the wrenches about to be applied and the velocities at the
    step's start; apply the returned factor to both wrenches of the pair.
    """

    def __init__(self, i: int, j: int, mass_i_kg: float, mass_j_kg: float, params: ShapingParams) -> None:
        if i == j:
            raise ValueError("a pair needs two different satellites")
        if not (mass_i_kg > 0.0 and mass_j_kg > 0.0):
            raise ValueError("masses must be > 0 kg")
        self.i, self.j = i, j
        self.inv_m = (1.0 / mass_i_kg, 1.0 / mass_j_kg)
        self.params = params
        self.e2 = params.restitution ** 2
        self.phase: Phase = "free"
        self.absorbed_j = 0.0
        """Work absorbed by the contact in the current (or last) contact [J]."""
        self.returned_j = 0.0
        """Work returned by the contact in the current (or last) contact [J]."""
        self.contacts = 0
        """Contacts begun."""
        self.cut = 0
        """Contacts whose returned work reached e² × absorbed (the rest of their measured force ignored)."""
        self.shortfalls = 0
        """Contacts that ended having returned less than e² × absorbed by more than 1 % (`SHORTFALL`)."""
        self.last_restitution: float | None = None
        """√(returned / absorbed) of the last contact that ended."""
        self._below_s = 0.0
        # the step in flight: its applied wrenches and the velocities at its start (settled at the next call)
        self._prev: tuple[float, Vec, Vec, Vec, Vec, Vec, Vec, Vec, Vec] | None = None

    #: a contact that returned less than (1 − SHORTFALL) × e² × absorbed counts as a shortfall
    SHORTFALL = 0.01

    @property
    def engaged(self) -> bool:
        """True while a contact is in progress or a step's work is still to be booked (call `scale` every step)."""
        return self.phase != "free" or self._prev is not None

    def scale(self, dt: float, f_i: Vec, tau_i: Vec, f_j: Vec, tau_j: Vec,
              v_i: Vec, w_i: Vec, v_j: Vec, w_j: Vec) -> float:
        """The factor s ∈ [0, 1] for both measured wrenches of the pair over the step [t, t + dt), given the
        wrenches (at the COMs) and the velocities and body rates at t."""
        self._settle(v_i, w_i, v_j, w_j)
        p = self.params
        ni, nj = _norm(f_i), _norm(f_j)
        touching = ni >= p.threshold_n and nj >= p.threshold_n
        if self.phase == "free":
            if not (touching and _dot(f_i, f_j) <= -p.min_opposition * ni * nj):
                return 1.0
            self.phase = "contact"
            self.contacts += 1
            self.absorbed_j = self.returned_j = 0.0
            self._below_s = 0.0
        # in contact (or spent): the end of the contact is both forces below the threshold for release_s
        if ni < p.threshold_n and nj < p.threshold_n:
            self._below_s += dt
            if self._below_s >= p.release_s - 1e-12:
                self._end()
                return 1.0
        else:
            self._below_s = 0.0
        if self.phase == "spent":
            return 0.0
        # the work this step does at a scale s: W(s) = a s² + b s with a = Σ |F|² Δt² / 2m (the velocity the
        # force itself adds over the step) and b = Δt Σ (F·v + τ·ω)
        ai, aj = self.inv_m
        a = 0.5 * dt * dt * (ai * _dot(f_i, f_i) + aj * _dot(f_j, f_j))
        b = dt * (_dot(f_i, v_i) + _dot(tau_i, w_i) + _dot(f_j, v_j) + _dot(tau_j, w_j))
        s = 1.0
        if a + b > 0.0:
            room = self.e2 * self.absorbed_j - self.returned_j
            if room < a + b:
                # the largest s in [0, 1) whose work fits the room: the positive root of a s² + b s = room
                if room <= 0.0:
                    s = 0.0
                elif a > 0.0:
                    s = 2.0 * room / (b + math.sqrt(b * b + 4.0 * a * room))  # the root, free of cancellation
                else:
                    s = room / b
                s = min(max(s, 0.0), 1.0)
                self.phase = "spent"
                self.cut += 1
        if s > 0.0:
            self._prev = (dt, _scaled(f_i, s), _scaled(tau_i, s), _scaled(f_j, s), _scaled(tau_j, s),
                          tuple(v_i), tuple(w_i), tuple(v_j), tuple(w_j))
        return s

    def _settle(self, v_i: Vec, w_i: Vec, v_j: Vec, w_j: Vec) -> None:
        """Book the work of the step just integrated, from the mean of the velocities before and after it."""
        prev = self._prev
        if prev is None:
            return
        self._prev = None
        dt, f_i, t_i, f_j, t_j, v0i, w0i, v0j, w0j = prev
        work = 0.5 * dt * (_dot(f_i, (v0i[0] + v_i[0], v0i[1] + v_i[1], v0i[2] + v_i[2]))
                           + _dot(t_i, (w0i[0] + w_i[0], w0i[1] + w_i[1], w0i[2] + w_i[2]))
                           + _dot(f_j, (v0j[0] + v_j[0], v0j[1] + v_j[1], v0j[2] + v_j[2]))
                           + _dot(t_j, (w0j[0] + w_j[0], w0j[1] + w_j[1], w0j[2] + w_j[2])))
        if work < 0.0:
            self.absorbed_j -= work
        else:
            self.returned_j += work

    def _end(self) -> None:
        if self.absorbed_j > 0.0:
            self.last_restitution = math.sqrt(self.returned_j / self.absorbed_j)
            if self.returned_j < (1.0 - self.SHORTFALL) * self.e2 * self.absorbed_j:
                self.shortfalls += 1
        self.phase = "free"
        self._below_s = 0.0

    def reset(self) -> None:
        """Forget the contact in progress (scenario reset); the counters are kept."""
        self.phase = "free"
        self._prev = None
        self._below_s = 0.0
        self.absorbed_j = self.returned_j = 0.0


def _scaled(v: Vec, s: float) -> tuple[float, float, float]:
    return (v[0] * s, v[1] * s, v[2] * s)
