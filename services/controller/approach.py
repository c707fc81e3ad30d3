"""Safe start of a real arm: the joint-space approach to the scenario's start pose, planned and checked before
the arm moves, run only on the operator's command (docs/controller.md, "Approach").

The path is a straight line in joint space from the measured joints to the IK solution of the start pose, timed
with a cosine profile s(τ) = (1 − cos πτ)/2 so that every joint starts and ends at rest; its duration makes the
fastest joint reach at most ``speed_fraction`` of its speed limit (peak Δq·π/(2T)) and its acceleration at most
``speed_fraction`` of the set-point acceleration limit (peak Δq·π²/(2T²)). Before anything moves, the TCP along the
path (every 0.01 rad of the largest joint motion) is checked against the workspace box and the joints against
their limits; a path that leaves either is refused with the first offending point.

Pure: no I/O, no clock.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from services.controller.ur10e import Ur10eModel

#: The arm is "at the start pose" (the controller may track) within these of its target [m], [rad].
AT_START_POSITION_M = 0.005
AT_START_ROTATION_RAD = 0.02
#: Default fraction of the joint speed (and set-point acceleration) limits for the approach (UR's 10 %).
DEFAULT_SPEED_FRACTION = 0.1
#: Path check resolution: one FK check per this much motion of the largest joint [rad].
CHECK_STEP_RAD = 0.01


@dataclass(frozen=True)
class ApproachPlan:
    """A timed joint-space path (see module docstring)."""

    q_from: np.ndarray
    q_to: np.ndarray
    duration_s: float
    distance_m: float

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(joints [rad], joint velocities [rad/s]) at ``t_s`` after the start (held at the end)."""
        T = self.duration_s
        if T <= 0.0 or t_s >= T:
            return self.q_to.copy(), np.zeros_like(self.q_to)
        tau = max(0.0, t_s) / T
        s = 0.5 * (1.0 - math.cos(math.pi * tau))
        ds = 0.5 * math.pi / T * math.sin(math.pi * tau)
        dq = self.q_to - self.q_from
        return self.q_from + s * dq, ds * dq

    def progress(self, t_s: float) -> float:
        """Fraction of the duration done, 0–1."""
        return 1.0 if self.duration_s <= 0.0 else min(1.0, max(0.0, t_s / self.duration_s))


def pose_error(model: Ur10eModel, q: np.ndarray, base_T_goal: pin.SE3) -> tuple[float, float]:
    """(position [m], rotation [rad]) of the TCP at ``q`` from ``base_T_goal``."""
    M = model.tcp_pose(np.asarray(q, float))
    return (float(np.linalg.norm(M.translation - base_T_goal.translation)),
            float(np.linalg.norm(pin.log3(base_T_goal.rotation @ M.rotation.T))))


def plan_approach(model: Ur10eModel, q_from: np.ndarray, q_to: np.ndarray, speed_fraction: float,
                  workspace_min_m: tuple[float, float, float], workspace_max_m: tuple[float, float, float]
                  ) -> ApproachPlan:
    """Plan and check the approach from ``q_from`` to ``q_to`` (ValueError naming the reason if it is unsafe)."""
    if not 0.0 < speed_fraction <= 1.0:
        raise ValueError(f"speed_fraction must be in (0, 1], got {speed_fraction}")
    q0, q1 = np.asarray(q_from, float), np.asarray(q_to, float)
    if q0.shape != (model.nq,) or q1.shape != (model.nq,) or not (np.all(np.isfinite(q0)) and np.all(np.isfinite(q1))):
        raise ValueError("approach: joints must be 6 finite angles")
    dq = np.abs(q1 - q0)
    v_max = np.asarray(model.dq_max_rad_s, float) * speed_fraction
    a_max = float(np.max(model.ddq_max_rad_s2)) * speed_fraction
    t_speed = float(np.max(math.pi * dq / (2.0 * v_max)))
    t_acc = float(np.max(math.pi * np.sqrt(dq / (2.0 * a_max))))
    duration = max(t_speed, t_acc)
    lo, hi = np.asarray(workspace_min_m, float), np.asarray(workspace_max_m, float)
    n = max(2, math.ceil(float(np.max(dq)) / CHECK_STEP_RAD) + 1)
    for k in range(n):
        q = q0 + (q1 - q0) * (k / (n - 1))
        if np.any(q < model.q_min_rad) or np.any(q > model.q_max_rad):
            j = int(np.argmax((q < model.q_min_rad) | (q > model.q_max_rad)))
            raise ValueError(f"approach refused: joint {j} leaves its limits at {k / (n - 1):.0%} of the path")
        p = model.tcp_pose(q).translation
        if np.any(p < lo) or np.any(p > hi):
            raise ValueError(f"approach refused: the TCP leaves the workspace box at {k / (n - 1):.0%} of the path "
                             f"(at {np.round(p, 3).tolist()} m, box {lo.tolist()}..{hi.tolist()})")
    distance = float(np.linalg.norm(model.tcp_pose(q1).translation - model.tcp_pose(q0).translation))
    return ApproachPlan(q0.copy(), q1.copy(), duration, distance)
