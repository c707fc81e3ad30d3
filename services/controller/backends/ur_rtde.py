"""The real UR10e over RTDE (ur-rtde ≥ 1.5; signatures of 1.6.5), driven with servoJ at 500 Hz.

* ``send``: ``servoJ(q, speed, acceleration, period, lookahead_time, gain)`` (UR: speed and acceleration are not used
  by servoj; lookahead 0.03–0.2 s and gain 100–2000 from the config), then ``kickWatchdog``. With
  ``pace_with_robot`` the call is framed by ``initPeriod``/``waitPeriod`` so the loop runs on the robot's clock.
  A False from servoJ or kickWatchdog (the script did not take the command) is a fault: the next ``read`` reports
  the mode ``command_rejected`` and the controller holds.
* RTDE watchdog: ``setWatchdog(min_frequency)`` with the first set-point (and again after a script restart); if
  the loop stalls, the robot's script stops (a hold sends no set-points: after a long hold ``recover`` restarts it).
* ``hold``: ``servoStop(a)`` once per hold (decelerate and leave servo mode); its result is checked and counted.
* ``read``, every cycle: ``getActualQ``, ``getActualQd``, ``getActualTCPForce`` and the robot's modes —
  ``getSafetyMode`` (1 normal; 2 reduced, 3 protective stop, 7 robot e-stop, ... by name), ``getRobotMode``
  (7 running), ``getRobotStatus`` bit 1 (program running), ``getTimestamp`` (advancing). Anything but normal is
  reported as ``robot_mode`` (its name) and the controller holds. A dropped connection is retried with
  ``reconnect`` at most every ``reconnect_interval_s`` (it blocks) and reported as ``connection_lost`` meanwhile.
* ``recover``: after the operator's release, restart the control script (``reuploadScript``) once the robot is
  back in normal mode.

The ``ur_rtde`` modules are an optional dependency (``pip install orbitemu[ur]``), imported only when a backend is
created without explicit factories; ``ORBITEMU_RTDE_MODULE`` selects a fake for tests (``rtde_module.py``).
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.controller.backends.base import RobotBackend, RobotMeasurement
from services.controller.backends.rtde_module import rtde_classes

log = logging.getLogger("orbitemu.controller.ur_rtde")

#: UR safety modes (RTDE ``safety_mode``) by number.
SAFETY_MODES = {
    1: "normal", 2: "reduced", 3: "protective_stop", 4: "recovery", 5: "safeguard_stop",
    6: "system_emergency_stop", 7: "robot_emergency_stop", 8: "violation", 9: "fault", 10: "validate_joint_id",
    11: "undefined_safety_mode", 12: "automatic_mode_safeguard_stop", 13: "system_three_position_enabling_stop",
}
#: UR robot modes (RTDE ``robot_mode``) by number; 7 (running) is the only one that follows set-points.
ROBOT_MODES = {
    -1: "no_controller", 0: "disconnected", 1: "confirm_safety", 2: "booting", 3: "power_off", 4: "power_on",
    5: "idle", 6: "backdrive", 7: "running", 8: "updating_firmware",
}
#: getRobotStatus bit 1: the control script (ur_rtde's program) runs.
PROGRAM_RUNNING_BIT = 1


def robot_mode_name(safety_mode: int, robot_mode: int, program_running: bool) -> str:
    """The mode word the controller reports: "normal" only when the robot is running, in normal safety mode and
    the control script runs (the first abnormal condition otherwise, safety first)."""
    if safety_mode != 1:
        return SAFETY_MODES.get(safety_mode, f"safety_mode_{safety_mode}")
    if robot_mode != 7:
        return ROBOT_MODES.get(robot_mode, f"robot_mode_{robot_mode}")
    if not program_running:
        return "program_stopped"
    return "normal"


@dataclass(frozen=True)
class UrRtdeParams:
    """RTDE backend configuration.

    Attributes:
        host: robot controller IP or host name.
        frequency_hz: RTDE frequency [Hz] (UR e-Series: 500).
        lookahead_time_s: servoJ lookahead time [s], UR range 0.03–0.2.
        gain: servoJ proportional gain [-], UR range 100–2000.
        servo_speed_rad_s: servoJ ``speed`` argument [rad/s] (not used by servoj on current firmware).
        servo_acceleration_rad_s2: servoJ ``acceleration`` argument [rad/s²] (not used by servoj).
        servo_stop_deceleration_rad_s2: deceleration of ``servoStop`` on hold [rad/s²].
        watchdog_min_frequency_hz: RTDE watchdog: the robot stops if kicked less often than this [Hz].
        reconnect_attempts: reconnect tries per attempt window when the connection dropped [-].
        reconnect_interval_s: at most one reconnect attempt per this interval [s] (a reconnect blocks).
        stale_after_s: the data package's timestamp not advancing for this long is ``stale_data`` [s].
        pace_with_robot: frame each send with initPeriod/waitPeriod (the loop then runs on the robot's clock).
    """

    host: str
    frequency_hz: float = 500.0
    lookahead_time_s: float = 0.1
    gain: float = 300.0
    servo_speed_rad_s: float = 0.5
    servo_acceleration_rad_s2: float = 0.5
    servo_stop_deceleration_rad_s2: float = 10.0
    watchdog_min_frequency_hz: float = 10.0
    reconnect_attempts: int = 3
    reconnect_interval_s: float = 1.0
    stale_after_s: float = 0.02
    pace_with_robot: bool = False

    def __post_init__(self) -> None:
        if not 0.03 <= self.lookahead_time_s <= 0.2:
            raise ValueError(f"lookahead_time_s must be in [0.03, 0.2] s (UR servoj), got {self.lookahead_time_s}")
        if not 100.0 <= self.gain <= 2000.0:
            raise ValueError(f"gain must be in [100, 2000] (UR servoj), got {self.gain}")


def _default_factories() -> tuple[Callable[..., Any], Callable[..., Any]]:
    control, receive, _ = rtde_classes()
    return control, receive


class UrRtdeRobot(RobotBackend):
    """UR10e over RTDE (see module docstring).

    Args:
        params: configuration.
        control_factory, receive_factory: classes/callables with the signatures of
            ``rtde_control.RTDEControlInterface(hostname, frequency)`` and
            ``rtde_receive.RTDEReceiveInterface(hostname, frequency)``; default: ``rtde_module.rtde_classes()``.
        clock: monotonic clock [s] (reconnect pacing, staleness).
    """

    #: A real arm: the controller never drives it to a start pose by itself (operator approach, docs/controller.md).
    requires_approach = True

    def __init__(
        self,
        params: UrRtdeParams,
        control_factory: Callable[..., Any] | None = None,
        receive_factory: Callable[..., Any] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.params = params
        self._clock = clock
        if control_factory is None or receive_factory is None:
            default_control, default_receive = _default_factories()
            control_factory = control_factory or default_control
            receive_factory = receive_factory or default_receive
        try:
            self._rtde_r = receive_factory(params.host, params.frequency_hz)
            self._rtde_c = control_factory(params.host, params.frequency_hz)
        except RuntimeError as exc:
            raise ConnectionError(f"cannot connect to UR controller at {params.host!r}: {exc}") from exc
        self._watchdog_armed = False  # armed by the first send: between connect and the loop nobody would kick it
        self._last_q = np.asarray(self._rtde_r.getActualQ(), dtype=float)
        self._closed = False
        self._servoing = False
        self._command_fault = ""
        self._last_stamp: float | None = None
        self._stamp_changed_at = clock()
        self._next_reconnect = 0.0
        self.mode = "normal"
        self.reconnects = 0
        self.rejected_commands = 0
        self.failed_stops = 0

    # ---- connection -------------------------------------------------------------------------------------------
    def _ensure_connected(self) -> bool:
        if self._rtde_r.isConnected() and self._rtde_c.isConnected():
            return True
        now = self._clock()
        if now < self._next_reconnect:
            return False
        self._next_reconnect = now + self.params.reconnect_interval_s
        for iface in (self._rtde_r, self._rtde_c):
            if iface.isConnected():
                continue
            for _ in range(self.params.reconnect_attempts):
                if iface.reconnect():
                    self.reconnects += 1
                    break
            else:
                return False
        self._servoing = False
        self._stamp_changed_at = self._clock()
        return True

    # ---- the cycle --------------------------------------------------------------------------------------------
    def _mode_now(self) -> str:
        mode = robot_mode_name(int(self._rtde_r.getSafetyMode()), int(self._rtde_r.getRobotMode()),
                               bool(int(self._rtde_r.getRobotStatus()) >> PROGRAM_RUNNING_BIT & 1))
        stamp = float(self._rtde_r.getTimestamp())
        now = self._clock()
        if self._last_stamp is None or stamp != self._last_stamp:
            self._last_stamp, self._stamp_changed_at = stamp, now
        elif now - self._stamp_changed_at > self.params.stale_after_s and mode == "normal":
            mode = "stale_data"
        if mode == "normal" and self._command_fault:
            mode = self._command_fault
        return mode

    def read(self) -> RobotMeasurement:
        """Actual joints, velocities, TCP wrench (base axes) and the robot's mode (every cycle)."""
        if not self._ensure_connected():
            self.mode = "connection_lost"
            return RobotMeasurement(
                q=self._last_q.copy(), dq=np.zeros(6), tcp_force=None, protective_stop=True,
                message=f"RTDE connection to {self.params.host} lost", robot_mode="connection_lost",
            )
        q = np.asarray(self._rtde_r.getActualQ(), dtype=float)
        dq = np.asarray(self._rtde_r.getActualQd(), dtype=float)
        force = np.asarray(self._rtde_r.getActualTCPForce(), dtype=float)
        mode = self._mode_now()
        if q.shape != (6,) or dq.shape != (6,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            mode, q, dq = "invalid_data", self._last_q.copy(), np.zeros(6)
        self._last_q = q
        if mode != self.mode:
            (log.info if mode == "normal" else log.warning)("robot mode %s", mode, extra={"host": self.params.host})
        self.mode = mode
        stopped = mode != "normal"
        return RobotMeasurement(
            q=q, dq=dq, tcp_force=force if force.shape == (6,) else None, protective_stop=stopped,
            message=mode if stopped else "", robot_mode=mode,
        )

    def send(self, q_set: np.ndarray, dq_set: np.ndarray, period_s: float) -> None:
        """servoJ to ``q_set`` [rad] for ``period_s`` [s] (``dq_set`` unused: servoj is position-only); results
        checked (a rejected command is a fault the controller holds on)."""
        if self._closed:
            raise RuntimeError("UrRtdeRobot is closed")
        q = [float(x) for x in np.asarray(q_set, dtype=float)]
        if len(q) != 6 or not all(math.isfinite(x) for x in q):
            raise ValueError(f"q_set must be 6 finite joint angles [rad], got {q_set!r}")
        p = self.params
        if not self._watchdog_armed:
            if not self._rtde_c.setWatchdog(p.watchdog_min_frequency_hz):
                self.rejected_commands += 1
                self._command_fault = "command_rejected"
                log.warning("robot rejected setWatchdog", extra={"host": p.host})
                return
            self._watchdog_armed = True
        t_start = self._rtde_c.initPeriod() if p.pace_with_robot else None
        ok = self._rtde_c.servoJ(
            q, p.servo_speed_rad_s, p.servo_acceleration_rad_s2, float(period_s), p.lookahead_time_s, p.gain
        )
        kicked = self._rtde_c.kickWatchdog()
        if t_start is not None:
            self._rtde_c.waitPeriod(t_start)
        if not ok or not kicked:
            self.rejected_commands += 1
            if not self._command_fault:
                log.warning("robot rejected %s", "servoJ" if not ok else "kickWatchdog",
                            extra={"host": p.host, "rejected": self.rejected_commands})
            self._command_fault = "command_rejected"
            self._servoing = False
        else:
            self._servoing = True

    def hold(self) -> None:
        """servoStop once per hold: decelerate and leave servo mode (a failed stop is logged and counted; the
        robot's own watchdog stops it if the link is gone)."""
        if self._closed or not self._servoing:
            return
        self._servoing = False
        if not self._rtde_c.servoStop(self.params.servo_stop_deceleration_rad_s2):
            self.failed_stops += 1
            log.warning("servoStop failed", extra={"host": self.params.host, "failed_stops": self.failed_stops})

    def recover(self) -> tuple[bool, str]:
        """After the operator's release: once the robot is normal again, restart the control script if it stopped
        and clear a rejected-command fault. (ok, mode or reason)."""
        if self._closed:
            return False, "closed"
        if not self._ensure_connected():
            return False, "connection_lost"
        self._command_fault = ""
        mode = self._mode_now()
        if mode == "program_stopped":
            if not self._rtde_c.reuploadScript():
                return False, "reuploadScript failed"
            self._watchdog_armed = False  # a fresh script: arm it again with the next set-point
            mode = self._mode_now()
        if mode == "program_stopped":  # the package after the restart has not arrived yet: the script runs
            mode = "normal" if self._rtde_c.isProgramRunning() else mode
        self.mode = mode
        return mode == "normal", mode

    def close(self) -> None:
        """Stop servoing, stop the control script and disconnect (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            if not self._rtde_c.servoStop(self.params.servo_stop_deceleration_rad_s2):
                self.failed_stops += 1
            self._rtde_c.stopScript()
        finally:
            self._rtde_c.disconnect()
            self._rtde_r.disconnect()
