"""The ODS engine: N satellites relative to a virtual observer, CW translation + gravity-gradient attitude.

One fixed internal step = the exact CW discretisation (eqs. 1–3, `services.core.cw`) for the translation
and one RK4 step of eqs. (4)–(7) (`services.core.attitude`) for the attitude, with the contact wrench
held constant over the step. Pure: no I/O, no clock — the live service and the deterministic simulation
both drive it. Public state speaks the lab's language: attitude of the body relative to R, body rate
relative to R (docs/physics.md: "at rest in the lab" is ω_rel = 0); internally ω is the inertial rate.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.core.attitude import AttitudePropagator, relative_to_inertial_rate
from services.core.cw import CWPropagator

_UNIT_QUATERNION_TOL = 1e-6
"""Allowed | |q| − 1 | of a spec's initial quaternion before it is rejected (it is then renormalised)."""


def _vector(name: str, sat: str, value: np.ndarray, size: int) -> np.ndarray:
    v = np.array(value, dtype=float)
    if v.shape != (size,) or not np.all(np.isfinite(v)):
        raise ValueError(f"satellite {sat!r}: {name} must be {size} finite numbers, got {value!r}")
    return v


@dataclass(frozen=True, eq=False)
class SatelliteSpec:
    """Initial state and mass properties of one satellite, in the lab's language (R frame)."""

    id: str
    mass_kg: float  # [kg] > 0
    inertia_kgm2: np.ndarray  # (3,) principal inertias [kg·m²], body axes
    position_m: np.ndarray  # (3,) COM position in R [m]
    velocity_mps: np.ndarray  # (3,) COM velocity in R [m/s]
    orientation_xyzw: np.ndarray  # (4,) body relative to R, unit quaternion x, y, z, w
    angular_velocity_radps: np.ndarray  # (3,) body rate relative to R, body axes [rad/s] (0 = at rest in R)

    def validated(self) -> SatelliteSpec:
        """A copy with float arrays, checked: positive finite mass and inertias, unit quaternion."""
        if not (np.isfinite(self.mass_kg) and self.mass_kg > 0.0):
            raise ValueError(f"satellite {self.id!r}: mass_kg must be finite and > 0 kg, got {self.mass_kg!r}")
        inertia = _vector("inertia_kgm2", self.id, self.inertia_kgm2, 3)
        if np.any(inertia <= 0.0):
            raise ValueError(f"satellite {self.id!r}: inertia_kgm2 must be > 0 kg·m², got {inertia.tolist()}")
        q = _vector("orientation_xyzw", self.id, self.orientation_xyzw, 4)
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > _UNIT_QUATERNION_TOL:
            raise ValueError(f"satellite {self.id!r}: orientation_xyzw must be a unit quaternion, |q| = {norm}")
        return SatelliteSpec(
            id=str(self.id),
            mass_kg=float(self.mass_kg),
            inertia_kgm2=inertia,
            position_m=_vector("position_m", self.id, self.position_m, 3),
            velocity_mps=_vector("velocity_mps", self.id, self.velocity_mps, 3),
            orientation_xyzw=q / norm,
            angular_velocity_radps=_vector("angular_velocity_radps", self.id, self.angular_velocity_radps, 3),
        )


@dataclass(frozen=True, eq=False)
class OdsSnapshot:
    """Read-only copy of all satellites' state at `time_s` [s]; rows follow `ids`."""

    time_s: float
    ids: tuple[str, ...]
    position: np.ndarray  # (N, 3) COM in R [m]
    velocity: np.ndarray  # (N, 3) COM velocity in R [m/s]
    orientation_xyzw: np.ndarray  # (N, 4) body relative to R
    angular_velocity_R: np.ndarray  # (N, 3) body rate relative to R, R axes [rad/s]
    angular_velocity_body: np.ndarray  # (N, 3) body rate relative to R, body axes [rad/s]


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


class OdsEngine:
    """Fixed-step simulator of N satellites (paper §2, eqs. 1–7), allocation-free per step.

    A batch of N satellites gives bit-for-bit the results of N single-satellite engines.
    """

    def __init__(self, specs: Sequence[SatelliteSpec], omega: float, step_s: float) -> None:
        """specs: ≥ 1 satellites with unique ids; omega: orbital rate Ω [rad/s] ≥ 0; step_s: step [s] > 0."""
        if len(specs) == 0:
            raise ValueError("need at least one satellite spec")
        checked = [s.validated() for s in specs]
        ids = tuple(s.id for s in checked)
        if len(set(ids)) != len(ids):
            raise ValueError(f"satellite ids must be unique, got {ids}")
        self.ids: tuple[str, ...] = ids
        self.omega = float(omega)
        self.step_s = float(step_s)
        n = len(checked)
        self._n = n
        self._cw = CWPropagator(self.omega, self.step_s)
        self._cw_kernel = self._cw.kernel(n)
        self._attitude = AttitudePropagator(np.stack([s.inertia_kgm2 for s in checked]), self.omega, self.step_s)
        self._inv_mass = np.array([1.0 / s.mass_kg for s in checked])
        # initial state: translation rows [x y z ẋ ẏ ż] (6, N), attitude q and inertial ω (N, 4), (N, 3)
        self._trans0 = np.concatenate(
            [np.stack([s.position_m for s in checked]).T, np.stack([s.velocity_mps for s in checked]).T]
        )
        self._q0 = np.stack([s.orientation_xyzw for s in checked])
        self._w0 = relative_to_inertial_rate(
            self._q0, np.stack([s.angular_velocity_radps for s in checked]), self.omega
        )
        self._trans = np.empty((9, n))  # [state rows; acceleration rows], component-major
        self._trans_flat = self._trans.reshape(-1)
        self._trans_state, self._accel = self._trans[:6], self._trans[6:]
        self._steps = 0
        self.reset()

    @property
    def time_s(self) -> float:
        """Scenario time [s] = steps taken × step_s (no accumulated round-off)."""
        return self._steps * self.step_s

    @property
    def steps(self) -> int:
        """Internal steps taken since the last reset."""
        return self._steps

    def reset(self) -> None:
        """Back to the specs' initial state at time 0 (exactly)."""
        self._trans[:6] = self._trans0
        self._trans[6:] = 0.0
        self._attitude.reset(self._q0, self._w0)
        self._steps = 0

    def step(self, force_R: np.ndarray, torque_R: np.ndarray) -> None:
        """Advance one step_s with a wrench at each COM, in R axes, held constant over the step.

        force_R (N, 3) [N], torque_R (N, 3) [N·m]; the torque is rotated into body axes inside the
        attitude step (it stays fixed in R while the body turns). Inputs must be finite (see WrenchInput).
        """
        np.multiply(force_R.T, self._inv_mass, out=self._accel)
        self._cw_kernel.apply(self._trans_flat, self._trans_state, self._trans_state)
        self._attitude.step(None, torque_R)
        self._steps += 1

    def snapshot(self) -> OdsSnapshot:
        """Frozen copies of the state (see OdsSnapshot; the numbers of `rows`)."""
        return OdsSnapshot(
            time_s=self.time_s,
            ids=self.ids,
            position=_frozen(self._trans[0:3].T),
            velocity=_frozen(self._trans[3:6].T),
            orientation_xyzw=_frozen(self._attitude.quaternion_xyzw),
            angular_velocity_R=_frozen(np.array([w for _, w in self._attitude.rows()])),
            angular_velocity_body=_frozen(self._attitude.relative_rate_body),
        )

    def rows(self) -> list[tuple[list[float], list[float], list[float], list[float]]]:
        """Per satellite (order of `ids`), plain floats: position, velocity, orientation xyzw, body rate relative
        to R in R axes — `snapshot`'s numbers without the arrays (the ODS publishes these every tick)."""
        t = self._trans[:6].tolist()
        return [([t[0][n], t[1][n], t[2][n]], [t[3][n], t[4][n], t[5][n]], q, w)
                for n, (q, w) in enumerate(self._attitude.rows())]

    @property
    def angular_velocity_inertial_body(self) -> np.ndarray:
        """Internal ω of eqs. (4)–(6) (N, 3) [rad/s]: inertial body rate, body axes (a copy, for tests)."""
        return self._attitude.angular_velocity


__all__ = ["OdsEngine", "OdsSnapshot", "SatelliteSpec"]
