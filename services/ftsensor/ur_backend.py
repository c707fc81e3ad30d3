"""Sensor backend `ur`: the UR10e's built-in F/T sensor over RTDE (paper §4: "measured by inbuilt F/T sensors of
the robot"), read at the robot's 500 Hz through its own ``RTDEReceiveInterface``.

Two sources (lab file ``[[sensor]] ur_source``; docs/ftsensor.md says which and why):

* ``"tcp"`` (default): ``getActualTCPForce`` — every e-Series firmware offers it. UR reports it in **base axes**,
  torque **about the TCP**, with the payload set on the robot already compensated. Converted here, once, into
  the processing's input convention (sensor axes, torque about the sensor origin) with the TCP orientation of the
  same data package (``getActualTCPPose``, a rotation vector) and the lab's ``sensor_T_com`` (the robot's TCP is
  the mockup COM). The robot's payload must be the lab's identified payload (checked at connect); the processing
  then compensates no second time (``payload_compensated``).
* ``"raw"``: ``getFtRawWrench`` — where the firmware offers it: the uncompensated reading in **flange axes**,
  torque about the flange origin; converted with the lab's ``flange_T_sensor`` and compensated by the processing
  with the lab's identified payload, exactly as the CAN sensor.

Every reading is validated before it can reach the ODS: a lost connection (reconnect tried at most once a
second), a data package whose timestamp does not advance for ``stale_after_s``, a non-finite value, or a value
beyond the sensor's range marks the sample faulty (beyond range also saturated: latched by the processing).
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from services.core.frames import Mat3, Pose3, Vec3, cross3, mat_mul, mat_t, mat_tvec
from services.ftsensor.node import RawSample

log = logging.getLogger("orbitemu.ftsensor.ur")


@dataclass(frozen=True)
class UrFtParams:
    """The built-in sensor's configuration.

    Attributes:
        host: robot controller address (the robot's `ur_rtde.host`).
        frequency_hz: RTDE frequency [Hz].
        source: "tcp" (getActualTCPForce) or "raw" (getFtRawWrench).
        force_range_n, torque_range_nm: the sensor's range per axis [N], [N·m] (UR10e: 100 N, 10 N·m).
        stale_after_s: a timestamp not advancing for this long is stale [s] (2.5 RTDE periods at 500 Hz).
        reconnect_interval_s: at most one reconnect attempt per this interval [s].
        payload_mass_kg: the lab's identified payload [kg]; with source "tcp" the robot's own payload must match.
        payload_tolerance_kg: allowed difference of the robot's payload [kg].
    """

    host: str
    frequency_hz: float = 500.0
    source: str = "tcp"
    force_range_n: float = 100.0
    torque_range_nm: float = 10.0
    stale_after_s: float = 0.005
    reconnect_interval_s: float = 1.0
    payload_mass_kg: float = 0.0
    payload_tolerance_kg: float = 0.05


def rotation_of_rotvec(r: Vec3) -> Mat3:
    """UR rotation vector (axis·angle) → row-major rotation (Rodrigues)."""
    x, y, z = r
    a = math.sqrt(x * x + y * y + z * z)
    if a < 1e-12:
        return (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
    kx, ky, kz = x / a, y / a, z / a
    c, s = math.cos(a), math.sin(a)
    v = 1.0 - c
    return (c + kx * kx * v, kx * ky * v - kz * s, kx * kz * v + ky * s,
            ky * kx * v + kz * s, c + ky * ky * v, ky * kz * v - kx * s,
            kz * kx * v - ky * s, kz * ky * v + kx * s, c + kz * kz * v)


def tcp_wrench_to_sensor(force_base: Vec3, torque_tcp_base: Vec3, base_R_tcp: Mat3, sensor_T_com: Pose3
                         ) -> tuple[Vec3, Vec3]:
    """UR's TCP wrench (base axes, about the TCP = COM) → sensor axes, torque about the sensor origin."""
    sensor_R_com, p_com = sensor_T_com
    base_R_sensor = mat_mul(base_R_tcp, mat_t(sensor_R_com))
    f_s = mat_tvec(base_R_sensor, force_base)
    t_com_s = mat_tvec(base_R_sensor, torque_tcp_base)
    c = cross3(p_com, f_s)
    return f_s, (t_com_s[0] + c[0], t_com_s[1] + c[1], t_com_s[2] + c[2])


def flange_wrench_to_sensor(force_fl: Vec3, torque_fl: Vec3, flange_T_sensor: Pose3) -> tuple[Vec3, Vec3]:
    """The raw flange wrench (flange axes, about the flange origin) → sensor axes, about the sensor origin."""
    fl_R_s, p = flange_T_sensor
    c = cross3(p, force_fl)
    t = (torque_fl[0] - c[0], torque_fl[1] - c[1], torque_fl[2] - c[2])
    return mat_tvec(fl_R_s, force_fl), mat_tvec(fl_R_s, t)


class UrFtBackend:
    """The built-in F/T sensor (see module docstring); ``read`` returns the node's ``RawSample``."""

    name = "ur"

    def __init__(self, params: UrFtParams, sensor_T_com: Pose3, flange_T_sensor: Pose3,
                 receive_factory: Callable[..., Any] | None = None, clock: Callable[[], float] = time.monotonic
                 ) -> None:
        if params.source not in ("tcp", "raw"):
            raise ValueError(f"ur_source must be tcp or raw, got {params.source!r}")
        self.params, self._clock = params, clock
        self._sensor_T_com, self._flange_T_sensor = sensor_T_com, flange_T_sensor
        if receive_factory is None:
            from services.controller.backends.rtde_module import rtde_classes

            receive_factory = rtde_classes()[1]
        try:
            self._rtde_r = receive_factory(params.host, params.frequency_hz)
        except RuntimeError as exc:
            raise ConnectionError(f"cannot connect to the UR controller at {params.host!r} for its F/T sensor: "
                                  f"{exc}") from exc
        #: the payload's weight is already removed by the robot (source "tcp"): the processing must not again
        self.payload_compensated = params.source == "tcp"
        if params.source == "raw":
            w = self._rtde_r.getFtRawWrench()
            if len(w) != 6:
                raise ValueError(f"{params.host}: the robot's firmware offers no raw F/T wrench (getFtRawWrench "
                                 "returned nothing); use ur_source = \"tcp\"")
        else:
            robot_payload = float(self._rtde_r.getPayload())
            if abs(robot_payload - params.payload_mass_kg) > params.payload_tolerance_kg:
                raise ValueError(
                    f"{params.host}: the robot's payload is {robot_payload:.3f} kg but the lab's identified payload "
                    f"is {params.payload_mass_kg:.3f} kg: set it on the robot (getActualTCPForce is compensated "
                    "with the robot's payload) or use ur_source = \"raw\"")
        self._last_stamp: float | None = None
        self._stamp_changed_at = clock()
        self._next_reconnect = 0.0
        self.reconnects = 0
        log.info("UR built-in F/T sensor", extra={"host": params.host, "source": params.source})

    def _faulty(self, error: str, saturated: bool = False) -> RawSample:
        nan = (math.nan, math.nan, math.nan)
        return RawSample(nan, nan, faulty=True, saturated=saturated, error=error)

    def _connected(self) -> bool:
        if self._rtde_r.isConnected():
            return True
        now = self._clock()
        if now >= self._next_reconnect:
            self._next_reconnect = now + self.params.reconnect_interval_s
            if self._rtde_r.reconnect():
                self.reconnects += 1
                self._last_stamp, self._stamp_changed_at = None, now
                return True
        return False

    def read(self, now_s: float, world: object) -> RawSample:
        """One validated reading in sensor axes, torque about the sensor origin (faulty if anything is off)."""
        p = self.params
        if not self._connected():
            return self._faulty(f"RTDE connection to {p.host} lost")
        stamp = float(self._rtde_r.getTimestamp())
        t = self._clock()
        if self._last_stamp is None or stamp > self._last_stamp:
            self._last_stamp, self._stamp_changed_at = stamp, t
        elif stamp < self._last_stamp:
            return self._faulty(f"RTDE timestamp went back ({stamp:.4f} < {self._last_stamp:.4f} s)")
        elif t - self._stamp_changed_at > p.stale_after_s:
            return self._faulty(f"stale RTDE data (timestamp {stamp:.4f} s not advancing for "
                                f"{(t - self._stamp_changed_at) * 1e3:.0f} ms)")
        w = self._rtde_r.getActualTCPForce() if p.source == "tcp" else self._rtde_r.getFtRawWrench()
        pose = self._rtde_r.getActualTCPPose() if p.source == "tcp" else (0.0,) * 6
        if len(w) != 6 or len(pose) != 6:
            return self._faulty("RTDE wrench or pose of the wrong length")
        vals = [float(x) for x in (*w, *pose)]
        if not all(math.isfinite(x) for x in vals):
            return self._faulty("non-finite RTDE wrench or pose")
        if max(abs(x) for x in vals[:3]) > p.force_range_n or max(abs(x) for x in vals[3:6]) > p.torque_range_nm:
            return self._faulty(f"beyond the sensor's range ({p.force_range_n:g} N, {p.torque_range_nm:g} N·m): "
                                f"{[round(x, 2) for x in vals[:6]]}", saturated=True)
        f, tq = (vals[0], vals[1], vals[2]), (vals[3], vals[4], vals[5])
        if p.source == "tcp":
            f_s, t_s = tcp_wrench_to_sensor(f, tq, rotation_of_rotvec((vals[9], vals[10], vals[11])),
                                            self._sensor_T_com)
        else:
            f_s, t_s = flange_wrench_to_sensor(f, tq, self._flange_T_sensor)
        return RawSample(f_s, t_s)

    def close(self) -> None:
        """Disconnect the receive interface."""
        self._rtde_r.disconnect()

