"""Re-convergence: a bounded-speed straight-line reference from where the TCP stands to where it must be.

What: after a pause or an e-stop the robots stand where they stopped, a few millimetres or (after a long e-stop with
a drifting target) centimetres from their satellites' poses. Resuming with the tracking controller would close that
gap as fast as the set-point limiter lets it (measured: 6.4 cm at 0.14 m/s). Instead the TCP follows this reference:
translation along the straight line and rotation about the fixed axis of `log3(R_goal R_startᵀ)`, with one path
parameter s ∈ [0, 1] whose rate follows a trapezoidal profile, so that the reference moves at most `speed_mps` and
turns at most `rate_radps`, accelerating and braking within `accel_time_s`. The IK solver (VFDM, paper eqs. 10–13)
tracks the reference as it tracks a satellite.

Pure: numpy and pinocchio only, time passed in.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin


class Reconvergence:
    """The reference pose of one re-convergence, stepped once per control cycle (see module docstring)."""

    def __init__(self, start: pin.SE3, goal: pin.SE3, speed_mps: float, rate_radps: float,
                 accel_time_s: float = 0.25) -> None:
        """start, goal: TCP poses (base frame); speed_mps > 0, rate_radps > 0: the bounds; accel_time_s > 0."""
        if not (speed_mps > 0 and rate_radps > 0 and accel_time_s > 0):
            raise ValueError(f"need speed, rate, accel time > 0, got {speed_mps!r}, {rate_radps!r}, {accel_time_s!r}")
        self.goal = goal.copy()
        self._p0 = np.array(start.translation, float)
        self._R0 = np.array(start.rotation, float)
        self._dp = np.array(goal.translation, float) - self._p0
        self._w = np.asarray(pin.log3(goal.rotation @ self._R0.T), float)  # rotation vector, base axes
        self.distance_m = float(np.linalg.norm(self._dp))
        self.angle_rad = float(np.linalg.norm(self._w))
        duration = max(self.distance_m / speed_mps, self.angle_rad / rate_radps)
        at_goal = duration <= 1e-9  # (nanometres, or log3 round-off of an identity rotation: nothing to do)
        self._sdot_max = math.inf if at_goal else 1.0 / duration
        self._sddot = self._sdot_max / accel_time_s
        self.s = 1.0 if at_goal else 0.0
        self._sdot = 0.0

    @property
    def done(self) -> bool:
        """The reference has reached the goal."""
        return self.s >= 1.0

    def pose(self) -> pin.SE3:
        """The reference at the current path parameter."""
        if self.done:
            return self.goal.copy()
        return pin.SE3(pin.exp3(self._w * self.s) @ self._R0, self._p0 + self._dp * self.s)

    def step(self, dt_s: float) -> pin.SE3:
        """Advance the reference by dt_s [s] (accelerate, cruise, brake to rest exactly at the goal)."""
        if not self.done and dt_s > 0.0:
            brake = math.sqrt(2.0 * self._sddot * (1.0 - self.s))  # the rate from which it stops at s = 1
            self._sdot = min(self._sdot + self._sddot * dt_s, self._sdot_max, brake)
            self.s = min(1.0, self.s + self._sdot * dt_s)
            if 1.0 - self.s < 1e-12:
                self.s = 1.0
        return self.pose()

    def speed_mps(self) -> float:
        """The reference's current translational speed [m/s]."""
        return 0.0 if self.done else self._sdot * self.distance_m
