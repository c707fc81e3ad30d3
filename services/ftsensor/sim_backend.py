"""Simulated F/T sensor: the reading a sensor between flange and mockup would produce.

Sign convention (docs/conventions.md): the reading is the wrench the mockup applies to the sensor, in sensor
axes, torque about the sensor origin = external wrench on the mockup (contact with the other mockup,
scripted and operator pushes) + the mockup's own weight (on the ground) + a constant bias + Gaussian noise.

Pure and deterministic: time is passed in (`now_s`), noise comes from a seeded numpy Generator, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pinocchio as pin

from services.core.contact import ContactModel, ContactParams, ContactWrenches
from services.core.frames import Mat3, Pose3, Vec3, act_force, mat_t, mat_vec, pose_mul
from services.core.push import Push
from services.core.wrench import STANDARD_GRAVITY_LAB, gravity_wrench_floats

__all__ = ["OtherBody", "Push", "SimSensor", "SimSensorParams", "SimSensorReading"]


@dataclass(frozen=True)
class OtherBody:
    """The other mockup as seen by this sensor's contact model.

    Attributes:
        lab_T_com: its COM (box centre) pose in the lab. linear_mps, angular_radps: its COM twist in lab axes.
        size_m: full box edge lengths [m].
    """

    lab_T_com: pin.SE3
    linear_mps: np.ndarray
    angular_radps: np.ndarray
    size_m: np.ndarray


@dataclass(frozen=True)
class SimSensorParams:
    """Simulated sensor configuration.

    Attributes:
        box_size_m: this mockup's box (full edge lengths) [m], centred on its COM.
        mass_kg: mockup mass below the sensor [kg] (its weight is in the reading).
        gravity_lab: gravity in the lab frame [m/s²]; set to zeros to model a weightless reading.
        contact: Hunt–Crossley parameters for the pair.
        force_bias_n, torque_bias_nm: constant sensor offsets [N], [N·m] (sensor axes).
        force_noise_std_n, torque_noise_std_nm: Gaussian white-noise standard deviations per axis.
        pushes: pushes felt from the start (`services.core.push.Push`; scripted ones in frame "R").
    """

    box_size_m: np.ndarray = field(default_factory=lambda: np.array([0.2, 0.2, 0.1]))
    mass_kg: float = 1.0
    gravity_lab: np.ndarray = field(default_factory=lambda: STANDARD_GRAVITY_LAB.copy())
    contact: ContactParams = field(default_factory=ContactParams)
    force_bias_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    torque_bias_nm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    force_noise_std_n: float = 0.0
    torque_noise_std_nm: float = 0.0
    pushes: tuple[Push, ...] = ()


@dataclass(frozen=True)
class SimSensorReading:
    """One simulated reading plus its ground-truth parts (for tests and logging).

    Attributes:
        force, torque: the sensor reading (sensor axes, about the sensor origin) [N], [N·m].
        external_force_lab, external_torque_lab: true external wrench on the mockup at its COM, lab axes.
        contact: the pair model's output for this interval (None if no other body was given).
    """

    force: np.ndarray
    torque: np.ndarray
    external_force_lab: np.ndarray
    external_torque_lab: np.ndarray
    contact: ContactWrenches | None


class SimSensor:
    """The wrench a sensor on the flange reads; see the module docstring for what goes in.

    Contact uses a `ContactModel` with this mockup as body A. Each sensor process holds its own model of
    the same pair; both compute the same contact from the same poses, so the two readings are equal and
    opposite. The contact force over [last now_s, now_s] is averaged with sub-steps extrapolated from the
    poses given now.
    """

    def __init__(self, params: SimSensorParams | None = None, rng_seed: int = 0) -> None:
        self.params = params or SimSensorParams()
        self._rng = np.random.default_rng(rng_seed)
        self._pushes: list[Push] = list(self.params.pushes)
        self._contact_models: dict[tuple[float, ...], ContactModel] = {}
        self._models_by_size: dict[tuple[float, ...], ContactModel] = {}
        self._last_now_s: float | None = None
        self._consts: tuple | None = None

    def add_push(self, push: Push) -> None:
        """Schedule a push (e.g. from a scenario at run time)."""
        self._pushes.append(push)

    def operator_push(
        self,
        direction: np.ndarray,
        magnitude_n: float,
        start_s: float,
        duration_s: float,
        frame: Literal["R", "lab"] = "lab",
    ) -> Push:
        """Schedule an operator push of `magnitude_n` [N] along `direction` (normalised) at the COM, from
        `start_s` for `duration_s` > 0 [s]."""
        d = np.asarray(direction, dtype=float).reshape(3)
        norm = float(np.linalg.norm(d))
        if norm == 0.0 or not magnitude_n >= 0.0 or not duration_s > 0.0:
            raise ValueError(
                f"need a non-zero direction, a magnitude >= 0 and a duration > 0; got {d}, {magnitude_n}, "
                f"{duration_s}"
            )
        push = Push(start_s, duration_s, tuple((magnitude_n * d / norm).tolist()), (0.0, 0.0, 0.0), frame)
        self._pushes.append(push)
        return push

    def clear_pushes(self) -> None:
        """Drop every push (scripted and operator)."""
        self._pushes.clear()

    def _contact_model(self, other_size: np.ndarray) -> ContactModel:
        key = tuple(np.asarray(other_size, dtype=float).round(9).tolist())
        model = self._contact_models.get(key)
        if model is None:
            model = ContactModel(self.params.box_size_m, np.asarray(other_size, float), self.params.contact)
            self._contact_models[key] = model
        return model

    def read_detailed(
        self,
        now_s: float,
        lab_T_sensor: pin.SE3,
        sensor_T_com: pin.SE3,
        own_twist_lab: tuple[np.ndarray, np.ndarray],
        other: OtherBody | None,
        lab_T_R: pin.SE3,
    ) -> SimSensorReading:
        """The reading at now_s [s] with its ground-truth parts.

        Args:
            lab_T_sensor: sensor pose in the lab. sensor_T_com: mockup COM (box centre) in the sensor frame.
            own_twist_lab: (COM linear velocity [m/s], angular velocity [rad/s]) in lab axes.
            other: the other mockup, or None (no contact possible).
            lab_T_R: pose of the CW frame R in the lab (for pushes given in R axes).
        """
        other_f = None
        if other is not None:
            other_f = (_pose(other.lab_T_com), (_v3(other.linear_mps), _v3(other.angular_radps)),
                       tuple(np.asarray(other.size_m, dtype=float).reshape(3).tolist()))
        force, torque, f_ext, t_ext, cw = self.read_floats(
            now_s, _pose(lab_T_sensor), _pose(sensor_T_com), (_v3(own_twist_lab[0]), _v3(own_twist_lab[1])),
            other_f, tuple(lab_T_R.rotation.reshape(9).tolist()),
        )
        return SimSensorReading(np.array(force), np.array(torque), np.array(f_ext), np.array(t_ext), cw)

    def read_floats(
        self,
        now_s: float,
        lab_T_sensor: Pose3,
        sensor_T_com: Pose3,
        own_twist_lab: tuple[Vec3, Vec3],
        other: tuple[Pose3, tuple[Vec3, Vec3], tuple[float, ...]] | None,
        lab_R_R: Mat3,
    ) -> tuple[Vec3, Vec3, Vec3, Vec3, ContactWrenches | None]:
        """`read_detailed` on plain floats (poses as (row-major rotation 9-tuple, translation); `other` as
        (pose, (linear, angular), size)): (force, torque, external force, external torque, contact)."""
        p = self.params
        if self._consts is None:
            self._consts = (
                tuple(np.asarray(p.gravity_lab, dtype=float).reshape(3).tolist()),
                tuple(np.asarray(p.force_bias_n, dtype=float).reshape(3).tolist()),
                tuple(np.asarray(p.torque_bias_nm, dtype=float).reshape(3).tolist()),
            )
        grav, bias_f, bias_t = self._consts
        dt = 0.0 if self._last_now_s is None else max(0.0, now_s - self._last_now_s)
        self._last_now_s = now_s
        lab_T_com = pose_mul(lab_T_sensor, sensor_T_com)

        fx = fy = fz = tx = ty = tz = 0.0
        cw: ContactWrenches | None = None
        if other is not None:
            model = self._models_by_size.get(other[2])
            if model is None:
                model = self._models_by_size[other[2]] = self._contact_model(np.array(other[2]))
            cw = model.step_floats(lab_T_com, own_twist_lab, other[0], other[1], dt)
            (ax, ay, az), (bx, by, bz) = cw.force_a.tolist(), cw.torque_a.tolist()
            fx, fy, fz, tx, ty, tz = fx + ax, fy + ay, fz + az, tx + bx, ty + by, tz + bz
        for push in self._pushes:
            if push.active(now_s):
                pf = tuple(np.asarray(push.force_n, dtype=float).reshape(3).tolist())
                pt = tuple(np.asarray(push.torque_nm, dtype=float).reshape(3).tolist())
                if push.frame == "R":  # "lab": already in lab axes
                    pf, pt = mat_vec(lab_R_R, pf), mat_vec(lab_R_R, pt)
                fx, fy, fz, tx, ty, tz = fx + pf[0], fy + pf[1], fz + pf[2], tx + pt[0], ty + pt[1], tz + pt[2]

        # external wrench at the COM in lab axes → sensor axes about the sensor origin
        Rs = lab_T_sensor[0]
        c = sensor_T_com[1]
        f_s, t_s = act_force((mat_t(Rs), c), (fx, fy, fz), (tx, ty, tz))
        w_f, w_t = gravity_wrench_floats(Rs, p.mass_kg, c, grav)
        force = ((f_s[0] + w_f[0]) + bias_f[0], (f_s[1] + w_f[1]) + bias_f[1], (f_s[2] + w_f[2]) + bias_f[2])
        torque = ((t_s[0] + w_t[0]) + bias_t[0], (t_s[1] + w_t[1]) + bias_t[1], (t_s[2] + w_t[2]) + bias_t[2])
        if p.force_noise_std_n > 0.0:
            nf = self._rng.normal(0.0, p.force_noise_std_n, 3).tolist()
            force = (force[0] + nf[0], force[1] + nf[1], force[2] + nf[2])
        if p.torque_noise_std_nm > 0.0:
            nt = self._rng.normal(0.0, p.torque_noise_std_nm, 3).tolist()
            torque = (torque[0] + nt[0], torque[1] + nt[1], torque[2] + nt[2])
        return force, torque, (fx, fy, fz), (tx, ty, tz), cw

    def read(
        self,
        now_s: float,
        lab_T_sensor: pin.SE3,
        sensor_T_com: pin.SE3,
        own_twist_lab: tuple[np.ndarray, np.ndarray],
        other: OtherBody | None,
        lab_T_R: pin.SE3,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(force (3,), torque (3,)) in sensor axes about the sensor origin; see `read_detailed`."""
        r = self.read_detailed(now_s, lab_T_sensor, sensor_T_com, own_twist_lab, other, lab_T_R)
        return r.force, r.torque


def _pose(T: pin.SE3) -> Pose3:
    return tuple(T.rotation.reshape(9).tolist()), tuple(T.translation.tolist())


def _v3(x: object) -> Vec3:
    return tuple(np.asarray(x, dtype=float).reshape(3).tolist())
