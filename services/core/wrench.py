"""F/T processing: from a raw sensor wrench to the external contact wrench at the satellite COM in R.

Sign convention (docs/conventions.md): a sensor reports the wrench the tool side (the mockup) applies to the
sensor, in sensor axes, torque about the sensor origin. Quasi-statically that is the external contact
wrench on the mockup plus the mockup's weight, so: contact = reading − bias − weight (no sign flip).

Chain (`WrenchProcessor`): bias → gravity compensation → low-pass → adjoint to the COM → rotate into R.

Adjoint (docs/physics.md "F/T processing"): f_C = R_CS f_S, τ_C = R_CS τ_S + r × f_C with r the sensor origin in
C, i.e. pinocchio's `C_T_S.act(pin.Force(f_S, τ_S))`.

Pure: stdlib, numpy and pinocchio only; no globals, time is passed in.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pinocchio as pin

from services.core.frames import act_inv_force, cross3, mat_mul, mat_t, mat_tvec, mat_vec

__all__ = [
    "STANDARD_GRAVITY_LAB",
    "LowPassFilter",
    "OverloadDetector",
    "PayloadEstimate",
    "ProcessedWrench",
    "ProcessorConfig",
    "Tare",
    "WrenchProcessor",
    "gravity_wrench_in_sensor",
    "identify_payload",
    "transform_wrench",
    "wrench_sensor_to_com",
]

STANDARD_GRAVITY_LAB = np.array([0.0, 0.0, -9.80665])
"""Gravity acceleration in the lab frame (z up) [m/s²]."""


def transform_wrench(
    A_T_B: pin.SE3, force_B: np.ndarray, torque_B: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Express a wrench given in frame B (B axes, about B's origin) in frame A (A axes, about A's origin).

    f_A = R_AB f_B, τ_A = R_AB τ_B + p_AB × f_A (the rigid-body adjoint, pinocchio `SE3.act` on a `Force`).
    """
    F = A_T_B.act(pin.Force(np.asarray(force_B, dtype=float), np.asarray(torque_B, dtype=float)))
    return F.linear.copy(), F.angular.copy()


def wrench_sensor_to_com(
    sensor_T_com: pin.SE3, force_sensor: np.ndarray, torque_sensor: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Move a wrench from the sensor frame S to the COM frame C (docs/physics.md "F/T processing").

    f_C = R_CS f_S, τ_C = R_CS τ_S + r × f_C with r the sensor origin in C: `sensor_T_com.actInv(Force)`.
    """
    F = sensor_T_com.actInv(pin.Force(np.asarray(force_sensor, dtype=float), np.asarray(torque_sensor, float)))
    return F.linear.copy(), F.angular.copy()


def gravity_wrench_in_sensor(
    ref_R_sensor: np.ndarray, mass_kg: float, com_sensor_m: np.ndarray, gravity_ref: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The payload's weight as the sensor sees it: f = m·R_sᵀ g, τ = c × f (sensor axes, about its origin).

    Args:
        ref_R_sensor: orientation of the sensor in the frame `gravity_ref` is expressed in (e.g. lab).
        mass_kg: payload mass below the sensor [kg].
        com_sensor_m: payload COM in sensor coordinates [m].
        gravity_ref: gravity acceleration in the reference frame [m/s²].
    """
    f, t = gravity_wrench_floats(
        tuple(np.asarray(ref_R_sensor, dtype=float).reshape(9).tolist()), float(mass_kg),
        tuple(np.asarray(com_sensor_m, dtype=float).reshape(3).tolist()),
        tuple(np.asarray(gravity_ref, dtype=float).reshape(3).tolist()),
    )
    return np.array(f), np.array(t)


def gravity_wrench_floats(
    ref_R_sensor: tuple[float, ...], mass_kg: float, com_sensor_m: tuple[float, float, float],
    gravity_ref: tuple[float, float, float],
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """`gravity_wrench_in_sensor` on plain floats (rotation as a row-major 9-tuple)."""
    g = mat_tvec(ref_R_sensor, gravity_ref)  # type: ignore[arg-type]
    f = (mass_kg * g[0], mass_kg * g[1], mass_kg * g[2])
    return f, cross3(com_sensor_m, f)


# ------------------------------------------------------------------------------------------------------------
@dataclass
class Tare:
    """Bias estimate by averaging readings (≥ `min_samples`).

    Feed samples with `add`, then `finish` returns the mean wrench; `weight_at_tare` (if given) is
    subtracted so
    the bias is the sensor offset alone and gravity compensation can run afterwards.
    """

    min_samples: int = 100
    _sum: np.ndarray = field(default_factory=lambda: np.zeros(6), init=False, repr=False)
    _n: int = field(default=0, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.min_samples < 1:
            raise ValueError(f"min_samples must be >= 1, got {self.min_samples}")

    @property
    def count(self) -> int:
        """Samples accumulated so far."""
        return self._n

    @property
    def ready(self) -> bool:
        """True once at least `min_samples` were added."""
        return self._n >= self.min_samples

    def add(self, force: np.ndarray, torque: np.ndarray) -> None:
        """Accumulate one reading [N], [N·m]; non-finite readings are rejected with ValueError."""
        w = np.concatenate([np.asarray(force, dtype=float), np.asarray(torque, dtype=float)])
        if not np.all(np.isfinite(w)):
            raise ValueError(f"non-finite reading in tare: {w}")
        self._sum += w
        self._n += 1

    def finish(
        self, weight_at_tare: tuple[np.ndarray, np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Mean (force, torque) bias; raises if fewer than `min_samples` samples were added."""
        if not self.ready:
            raise ValueError(f"tare needs >= {self.min_samples} samples, got {self._n}")
        mean = self._sum / self._n
        f, t = mean[:3].copy(), mean[3:].copy()
        if weight_at_tare is not None:
            f -= weight_at_tare[0]
            t -= weight_at_tare[1]
        return f, t

    def reset(self) -> None:
        """Drop accumulated samples."""
        self._sum[:] = 0.0
        self._n = 0


# ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PayloadEstimate:
    """Least-squares payload identification result.

    Attributes:
        mass_kg: payload mass [kg]. com_m: COM in sensor coordinates [m].
        force_bias: sensor force offset [N]. torque_bias: torque offset [N·m].
        residual: RMS of the fit residual over all 6·N equations [N or N·m mixed].
    """

    mass_kg: float
    com_m: np.ndarray
    force_bias: np.ndarray
    torque_bias: np.ndarray
    residual: float


def identify_payload(
    rotations: Sequence[np.ndarray],
    readings: Sequence[np.ndarray],
    gravity_ref: np.ndarray = STANDARD_GRAVITY_LAB,
) -> PayloadEstimate:
    """Fit mass, COM and bias from static readings at several sensor orientations (linear least squares).

    Model per pose i with g_i = R_iᵀ g:  f_i = m g_i + b_f;  τ_i = (m c) × g_i + b_τ = −[g_i]× (m c) + b_τ.
    Unknowns x = [m, m·c (3), b_f (3), b_τ (3)]; ≥ 3 well-spread orientations make it full rank
    (6–12 advised).

    Args:
        rotations: ref_R_sensor for each pose (3×3).
        readings: the (6,) reading [f, τ] in sensor axes at each pose, with no external contact.
        gravity_ref: gravity in the frame of `rotations` [m/s²].
    """
    if len(rotations) != len(readings) or len(rotations) < 3:
        raise ValueError(f"need >= 3 poses with one reading each, got {len(rotations)} and {len(readings)}")
    A = np.zeros((6 * len(rotations), 10))
    y = np.zeros(6 * len(rotations))
    for i, (R, w) in enumerate(zip(rotations, readings, strict=True)):
        g = np.asarray(R, dtype=float).T @ np.asarray(gravity_ref, dtype=float)
        r = 6 * i
        A[r : r + 3, 0] = g
        A[r : r + 3, 4:7] = np.eye(3)
        A[r + 3 : r + 6, 1:4] = -pin.skew(g)
        A[r + 3 : r + 6, 7:10] = np.eye(3)
        y[r : r + 6] = np.asarray(w, dtype=float).reshape(6)
    x, *_ = np.linalg.lstsq(A, y, rcond=None)
    if np.linalg.matrix_rank(A) < 10:
        raise ValueError("poses do not excite all parameters (rank-deficient); spread the orientations more")
    m = float(x[0])
    com = x[1:4] / m if abs(m) > 1e-12 else np.zeros(3)
    res = float(np.sqrt(np.mean((A @ x - y) ** 2)))
    return PayloadEstimate(m, com, x[4:7].copy(), x[7:10].copy(), res)


# ------------------------------------------------------------------------------------------------------------
@dataclass
class LowPassFilter:
    """First-order low-pass y ← y + α(x − y), α = 1 − exp(−2π f_c Δt), on a 6-vector.

    Time stamps are passed in, so irregular sample intervals are handled. `cutoff_hz=None` disables it.
    Group delay at low frequency ≈ 1/(2π f_c) (16 ms at 10 Hz).
    """

    cutoff_hz: float | None = None
    _y: np.ndarray | None = field(default=None, init=False, repr=False)
    _t: float | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.cutoff_hz is not None and self.cutoff_hz <= 0.0:
            raise ValueError(f"cutoff_hz must be > 0 or None, got {self.cutoff_hz}")

    @property
    def delay_s(self) -> float:
        """Low-frequency group delay 1/(2π f_c) [s]; 0 when off."""
        return 0.0 if self.cutoff_hz is None else 1.0 / (2.0 * math.pi * self.cutoff_hz)

    def reset(self) -> None:
        """Forget the state; the next sample initialises the output."""
        self._y = None
        self._t = None

    def update(self, x: np.ndarray, t_s: float) -> np.ndarray:
        """Filter one sample taken at t_s [s]; returns the filtered 6-vector."""
        x = np.asarray(x, dtype=float)
        if self.cutoff_hz is None:
            return x.copy()
        if self._y is None or self._t is None or not np.all(np.isfinite(self._y)):
            self._y = x.copy()
        else:
            dt = max(0.0, t_s - self._t)
            alpha = 1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * dt)
            self._y = self._y + alpha * (x - self._y)
        self._t = t_s
        return self._y.copy()


@dataclass
class OverloadDetector:
    """Latched overload/saturation detection.

    `force_limit_n`/`torque_limit_nm` are magnitude limits (None = no check) on the raw reading;
    `saturated` input
    comes from the backend (e.g. gauge counts at ±32767). Flags stay set until `clear()`.
    """

    force_limit_n: float | None = None
    torque_limit_nm: float | None = None
    overload: bool = False
    saturated: bool = False

    def update(self, force: np.ndarray, torque: np.ndarray, saturated: bool = False) -> tuple[bool, bool]:
        """Check one reading; returns the latched (overload, saturated)."""
        if self.force_limit_n is not None and float(np.linalg.norm(force)) > self.force_limit_n:
            self.overload = True
        if self.torque_limit_nm is not None and float(np.linalg.norm(torque)) > self.torque_limit_nm:
            self.overload = True
        self.saturated = self.saturated or bool(saturated)
        return self.overload, self.saturated

    def update_floats(self, force: tuple[float, ...], torque: tuple[float, ...], saturated: bool = False
                      ) -> tuple[bool, bool]:
        """`update` on plain-float 3-tuples."""
        if self.force_limit_n is not None and math.sqrt(
                force[0] * force[0] + force[1] * force[1] + force[2] * force[2]) > self.force_limit_n:
            self.overload = True
        if self.torque_limit_nm is not None and math.sqrt(
                torque[0] * torque[0] + torque[1] * torque[1] + torque[2] * torque[2]) > self.torque_limit_nm:
            self.overload = True
        self.saturated = self.saturated or bool(saturated)
        return self.overload, self.saturated

    def clear(self) -> None:
        """Clear the latched flags."""
        self.overload = False
        self.saturated = False


# ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ProcessorConfig:
    """Configuration of `WrenchProcessor`.

    Attributes:
        sensor_T_com: pose of the mockup COM frame in the sensor frame (fixed mounting).
        payload_mass_kg: mockup mass below the sensor [kg] (0 disables gravity compensation).
        payload_com_sensor_m: mockup COM in sensor coordinates [m]; defaults to sensor_T_com.translation.
        gravity_lab: gravity in the lab frame [m/s²].
        cutoff_hz: low-pass cut-off [Hz] or None (off).
        force_limit_n, torque_limit_nm: overload thresholds on the raw magnitude (None = off).
        tare_samples: samples averaged by a tare (≥ 100).
    """

    sensor_T_com: pin.SE3 = field(default_factory=pin.SE3.Identity)
    payload_mass_kg: float = 0.0
    payload_com_sensor_m: np.ndarray | None = None
    gravity_lab: np.ndarray = field(default_factory=lambda: STANDARD_GRAVITY_LAB.copy())
    cutoff_hz: float | None = None
    force_limit_n: float | None = None
    torque_limit_nm: float | None = None
    tare_samples: int = 100

    @property
    def com_sensor_m(self) -> np.ndarray:
        """The payload COM used for gravity compensation [m]."""
        if self.payload_com_sensor_m is not None:
            return np.asarray(self.payload_com_sensor_m, dtype=float)
        return self.sensor_T_com.translation.copy()


@dataclass(frozen=True)
class ProcessedWrench:
    """Output of `WrenchProcessor.process`: the external wrench on the satellite, at its COM, in R axes.

    Attributes:
        force_R [N], torque_R [N·m]: contact wrench (what the ODS applies).
        t_s: time stamp of the reading [s]. delay_s: filter group delay [s].
        faulty: input faulty or non-finite — the ODS must ignore this wrench.
        overload, saturated: latched flags (also make the wrench unusable: `usable` is False).
    """

    force_R: np.ndarray
    torque_R: np.ndarray
    t_s: float
    delay_s: float
    faulty: bool
    overload: bool
    saturated: bool

    @property
    def usable(self) -> bool:
        """True if the ODS may apply this wrench."""
        return not (self.faulty or self.overload or self.saturated)


@dataclass
class WrenchProcessor:
    """bias → gravity compensation → low-pass → adjoint to the COM → rotate into R."""

    config: ProcessorConfig = field(default_factory=ProcessorConfig)
    force_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    torque_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    _filter: LowPassFilter = field(init=False, repr=False)
    _detector: OverloadDetector = field(init=False, repr=False)
    _tare: Tare | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self._filter = LowPassFilter(self.config.cutoff_hz)
        self._detector = OverloadDetector(self.config.force_limit_n, self.config.torque_limit_nm)
        self._cached_for: ProcessorConfig | None = None

    def _constants(self) -> tuple[float, tuple[float, float, float], tuple[float, float, float], tuple[Any, ...],
                                  tuple[Any, ...], float]:
        """Plain-float copies of the (frozen) configuration, refreshed if `config` is replaced."""
        c = self.config
        if self._cached_for is not c:
            sc = c.sensor_T_com
            self._consts = (
                float(c.payload_mass_kg), tuple(c.com_sensor_m.reshape(3).tolist()),
                tuple(np.asarray(c.gravity_lab, dtype=float).reshape(3).tolist()),
                (tuple(sc.rotation.reshape(9).tolist()), tuple(sc.translation.tolist())),
                tuple(sc.rotation.reshape(9).tolist()), self._filter.delay_s,
            )
            self._cached_for = c
        return self._consts

    @property
    def delay_s(self) -> float:
        """Group delay of the configured filter [s]."""
        return self._filter.delay_s

    @property
    def taring(self) -> bool:
        """True while a tare is collecting samples."""
        return self._tare is not None

    def start_tare(self) -> None:
        """Begin a tare: the next `tare_samples` good readings passed to `process` set the bias."""
        self._tare = Tare(self.config.tare_samples)

    def set_payload_bias(self, estimate: PayloadEstimate) -> None:
        """Use an identified bias (from `identify_payload`)."""
        self.force_bias = np.asarray(estimate.force_bias, dtype=float).copy()
        self.torque_bias = np.asarray(estimate.torque_bias, dtype=float).copy()

    def clear_faults(self) -> None:
        """Clear latched overload/saturation and restart the filter."""
        self._detector.clear()
        self._filter.reset()

    def weight(self, lab_R_sensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The mockup weight wrench in sensor axes for this orientation."""
        c = self.config
        return gravity_wrench_in_sensor(lab_R_sensor, c.payload_mass_kg, c.com_sensor_m, c.gravity_lab)

    def process(
        self,
        force_sensor: np.ndarray,
        torque_sensor: np.ndarray,
        t_s: float,
        lab_T_sensor: pin.SE3,
        lab_T_R: pin.SE3,
        faulty: bool = False,
        saturated: bool = False,
    ) -> ProcessedWrench:
        """Process one raw reading (sensor axes, about the sensor origin) taken at t_s [s].

        Args:
            lab_T_sensor: sensor pose in the lab (from the robot's kinematics).
            lab_T_R: pose of the CW frame R in the lab.
            faulty, saturated: flags from the backend.
        """
        f = tuple(np.asarray(force_sensor, dtype=float).reshape(3).tolist())
        tq = tuple(np.asarray(torque_sensor, dtype=float).reshape(3).tolist())
        fR, tR, faulty, overload, sat = self.process_floats(
            f, tq, t_s, tuple(lab_T_sensor.rotation.reshape(9).tolist()),
            mat_t(tuple(lab_T_R.rotation.reshape(9).tolist())), faulty, saturated,
        )
        return ProcessedWrench(np.array(fR), np.array(tR), t_s, self.delay_s, faulty, overload, sat)

    def process_floats(
        self,
        f: tuple[float, ...],
        tq: tuple[float, ...],
        t_s: float,
        lab_R_sensor: tuple[float, ...],
        R_R_lab: tuple[float, ...],
        faulty: bool = False,
        saturated: bool = False,
    ) -> tuple[tuple[float, float, float], tuple[float, float, float], bool, bool, bool]:
        """`process` on plain floats: rotations as row-major 9-tuples (lab_R_sensor, and R_R_lab = lab_R_Rᵀ).

        Returns (force_R, torque_R, faulty, overload, saturated); force/torque are zero when faulty.
        """
        mass, com, grav, sensor_T_com, R_sensor_com, _ = self._constants()
        finite = (math.isfinite(f[0]) and math.isfinite(f[1]) and math.isfinite(f[2]) and math.isfinite(tq[0])
                  and math.isfinite(tq[1]) and math.isfinite(tq[2]))
        faulty = faulty or not finite
        overload, sat = self._detector.update_floats(f, tq, saturated) if finite else (
            self._detector.overload,
            self._detector.saturated or saturated,
        )
        w_f, w_t = gravity_wrench_floats(lab_R_sensor, mass, com, grav)
        if self._tare is not None and not faulty:
            # per sample: valid even if the robot moves while taring
            self._tare.add(np.subtract(f, w_f), np.subtract(tq, w_t))
            if self._tare.ready:
                self.force_bias, self.torque_bias = self._tare.finish()
                self._tare = None
                self._filter.reset()
        if faulty:
            return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), True, overload, sat
        bf = self.force_bias.tolist() if isinstance(self.force_bias, np.ndarray) else list(self.force_bias)
        bt = self.torque_bias.tolist() if isinstance(self.torque_bias, np.ndarray) else list(self.torque_bias)
        cf = (f[0] - bf[0] - w_f[0], f[1] - bf[1] - w_f[1], f[2] - bf[2] - w_f[2])
        ct = (tq[0] - bt[0] - w_t[0], tq[1] - bt[1] - w_t[1], tq[2] - bt[2] - w_t[2])
        if self._filter.cutoff_hz is not None:
            y = self._filter.update(np.array(cf + ct), t_s).tolist()
            cf, ct = (y[0], y[1], y[2]), (y[3], y[4], y[5])
        f_com, t_com = act_inv_force(sensor_T_com, cf, ct)
        R_R_com = mat_mul(mat_mul(R_R_lab, lab_R_sensor), R_sensor_com)  # type: ignore[arg-type]
        return mat_vec(R_R_com, f_com), mat_vec(R_R_com, t_com), False, overload, sat
