"""The robot backend interface: what the controller needs from a position-controlled arm (sim or real UR10e)."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RobotMeasurement:
    """One reading of the robot state.

    Attributes:
        q: actual joint positions [rad], shape (6,).
        dq: actual joint velocities [rad/s], shape (6,).
        tcp_force: TCP wrench [Fx, Fy, Fz, Tx, Ty, Tz] in base axes [N, N·m] as the controller reports it, or None
            if the backend has no force measurement.
        protective_stop: True while the robot is in a (latched) protective stop.
        message: why it stopped, or "" (human-readable).
        robot_mode: the robot's own mode by name, "normal" when it accepts set-points; anything else (e.g.
            "protective_stop", "robot_emergency_stop", "reduced", "connection_lost") makes the controller hold
            until the operator's release (a real arm's backend reads it every cycle).
    """

    q: np.ndarray
    dq: np.ndarray
    tcp_force: np.ndarray | None
    protective_stop: bool
    message: str = ""
    robot_mode: str = "normal"


class RobotBackend(ABC):
    """A position-controlled robot arm driven at a fixed rate with joint set-points."""

    @abstractmethod
    def read(self) -> RobotMeasurement:
        """The latest measurement (non-blocking)."""

    @abstractmethod
    def send(self, q_set: np.ndarray, dq_set: np.ndarray, period_s: float) -> None:
        """Send joint set-points q_set [rad] (and the set-point velocity dq_set [rad/s]) for one period [s]."""

    @abstractmethod
    def hold(self) -> None:
        """Stop following set-points and bring the arm to rest where it is."""

    @abstractmethod
    def close(self) -> None:
        """Release the robot (idempotent)."""
