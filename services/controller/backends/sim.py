"""A simulated, position-controlled UR10e that follows joint set-points like the servoJ loop of the real robot.

Servo model (per joint, sub-stepped at ``substep_s``, deterministic):

1. set-point smoothing: q_f ← q_f + (q_set − q_f)·(1 − exp(−h/τ)), a first-order filter with time constant
   τ = ``smoothing_time_s`` (default: the servoJ lookahead time, 0.1 s);
2. proportional tracking: v = gain·(q_f − q) with servoJ's gain (default 300 1/s), then the speed and
   acceleration the joint can deliver are clipped; q ← q + v·h.

Why this model and this lag: UR's URScript manual describes servoj's ``lookahead_time`` (0.03–0.2 s) as the time
over which the controller "smoothens the trajectory", and ``gain`` (100–2000) as the "proportional gain for
following target position"; the velocity and acceleration arguments are "not used in the current version". So the
robot follows the *position* set-point through a smoothing stage of the order of the lookahead time and a
proportional loop of bandwidth ≈ gain. UR publishes no transfer function; the first-order filter with τ equal to
the lookahead time is our assumption, giving a ramp-following lag of τ + 1/gain ≈ 0.103 s at the defaults (this is
what the controller's latency feed-forward must compensate). Identify τ on the real robot (step response of
servoJ) and configure it here.

Protective stop (latched until :meth:`SimRobot.release_protective_stop`): the set-point *stream* is checked as the
robot checks its servo targets — a set-point speed above the joint limit × (1 + ``speed_tolerance``) or a set-point
acceleration above ``protective_acceleration_rad_s2`` (our stand-in for the joint torque limits: UR10e shoulder
≈ 330 N·m over ≈ 13 kg·m² of stretched-arm inertia ≈ 25 rad/s²) stops the arm where it is, as the real controller
does after a joint-speed or torque violation. The servo's own motion is clipped to the speed limit and that
acceleration. Discretisation (set-point held over each period, 2 kHz Euler steps) changes the measured ramp lag by
about −1.5 ms.

``dq_set`` is accepted (interface) but, like servoJ, not used.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numba
import numpy as np

from services.controller.backends.base import RobotBackend, RobotMeasurement
from services.controller.ur10e import Ur10eModel
from services.core.finite import all_finite

log = logging.getLogger("orbitemu.controller.sim")


@dataclass(frozen=True)
class SimRobotParams:
    """Parameters of the simulated servo loop (defaults: UR10e under servoJ, lookahead 0.1 s, gain 300).

    Attributes:
        lookahead_time_s: servoJ lookahead time [s] (0.03–0.2).
        gain: servoJ proportional gain [1/s] (100–2000).
        smoothing_time_s: time constant of the set-point smoothing [s]; None = ``lookahead_time_s``.
        substep_s: internal integration step [s] (2 kHz).
        speed_tolerance: relative speed over the joint limit that triggers a protective stop [-].
        protective_acceleration_rad_s2: joint acceleration that triggers a protective stop [rad/s²].
        enforce_limits: clip the servo's speed/acceleration to the joint's capability.
        protective_stop_enabled: stop on a violation (True, like the robot); False only counts violations in
            ``SimRobot.violations`` (the benchmark uses this to keep measuring raw solvers).
    """

    lookahead_time_s: float = 0.1
    gain: float = 300.0
    smoothing_time_s: float | None = None
    substep_s: float = 0.0005
    speed_tolerance: float = 0.05
    protective_acceleration_rad_s2: float = 25.0
    enforce_limits: bool = True
    protective_stop_enabled: bool = True

    @property
    def lag_s(self) -> float:
        """Ramp-following lag of the continuous model, τ + 1/gain [s] (discretisation: ≈ −1.5 ms)."""
        tau = self.lookahead_time_s if self.smoothing_time_s is None else self.smoothing_time_s
        return tau + 1.0 / self.gain


class SimRobot(RobotBackend):
    """Deterministic simulated UR10e position servo (see module docstring).

    Args:
        model: the UR10e model (limits).
        q0: initial joints [rad].
        params: servo parameters.
    """

    def __init__(self, model: Ur10eModel, q0: np.ndarray, params: SimRobotParams | None = None) -> None:
        self.model = model
        self.params = params if params is not None else SimRobotParams()
        q0 = np.array(q0, dtype=float)
        if q0.shape != (model.nq,) or not np.all(np.isfinite(q0)):
            raise ValueError(f"q0 must be {model.nq} finite joint angles [rad], got {q0!r}")
        self.q = q0.copy()
        self.dq = np.zeros_like(q0)
        self.q_filtered = q0.copy()
        self.q_set = q0.copy()
        self.time_s = 0.0
        self.protective_stop = False
        self.message = ""
        self._v_set = np.zeros_like(q0)
        self.violations = 0
        self._holding = False
        self._closed = False
        self._alpha_cache: dict[tuple[float, float], float] = {}
        warm_cache()  # compile (or load numba's cache) now, not in the first control cycle

    def read(self) -> RobotMeasurement:
        """Actual joints, velocities and protective-stop state (no force sensor in the sim: tcp_force None)."""
        return RobotMeasurement(
            q=self.q.copy(),
            dq=self.dq.copy(),
            tcp_force=None,
            protective_stop=self.protective_stop,
            message=self.message,
        )

    def send(self, q_set: np.ndarray, dq_set: np.ndarray, period_s: float) -> None:
        """Follow ``q_set`` for ``period_s`` seconds (advances the simulation; sub-stepped).

        The set-point stream is checked like the robot checks its servo targets: a set-point speed above the joint
        limit × (1 + speed_tolerance) or a set-point acceleration above ``protective_acceleration_rad_s2`` is a
        protective stop (latched).
        """
        if self._closed:
            raise RuntimeError("SimRobot is closed")
        q_set = np.array(q_set, dtype=float)  # our own contiguous, writable copy: one compiled signature
        p = self.params
        if q_set.shape != self.q.shape or not all_finite(q_set):
            self._stop(f"invalid set-point {q_set!r}")
        elif not self.protective_stop and period_s > 0.0:
            # Compiled (`_check_setpoints`): the elementwise IEEE operations of the array expressions
            # (q_set − q_set_prev)/T, (v − v_prev)/T, |v| > v_max·(1 + tol), |a| > a_max, bit for bit.
            v_set, a_set = np.empty_like(q_set), np.empty_like(q_set)
            tol = 1.0 + p.speed_tolerance
            j = _check_setpoints(q_set, self.q_set, self._v_set, float(period_s), self.model.dq_max_rad_s,
                                 tol, float(p.protective_acceleration_rad_s2), v_set, a_set)
            if j >= 0:
                self.violations += 1
                if p.protective_stop_enabled:
                    vj, aj = float(v_set[j]), float(a_set[j])
                    kind = "speed" if abs(vj) > float(self.model.dq_max_rad_s[j]) * tol else "acceleration"
                    self._stop(
                        f"protective stop: joint {j} set-point {kind} limit at t={self.time_s:.4f} s "
                        f"(v={vj:.3f} rad/s, a={aj:.1f} rad/s²)"
                    )
                    self.advance(period_s)
                    return
            self._v_set = v_set
            self.q_set = q_set
            self._holding = False
        self.advance(period_s)

    def advance(self, period_s: float) -> None:
        """Advance the servo by ``period_s`` [s] towards the current set-point (speed and acceleration clipped
        to the joint's capability)."""
        p = self.params
        n = max(1, round(period_s / p.substep_s))
        h = period_s / n
        tau = p.lookahead_time_s if p.smoothing_time_s is None else p.smoothing_time_s
        alpha = self._alpha(h, tau)
        if self.protective_stop:
            for _ in range(n):
                self.time_s += h
            self.dq[:] = 0.0
            return
        q, dq, qf = self.q.copy(), self.dq.copy(), self.q_filtered.copy()
        _servo_steps(q, dq, qf, self.q_set, self.model.dq_max_rad_s, n, float(h), float(alpha), float(p.gain),
                     float(p.protective_acceleration_rad_s2 * h), bool(p.enforce_limits), not self._holding)
        time_s = self.time_s
        for _ in range(n):
            time_s += h
        self.time_s = time_s
        self.q, self.dq = q, dq
        if not self._holding:
            self.q_filtered = qf

    def _alpha(self, h: float, tau: float) -> float:
        """Smoothing factor 1 − exp(−h/τ) of a sub-step (numpy's exp, as the array form; cached per (h, τ))."""
        key = (h, tau)
        alpha = self._alpha_cache.get(key)
        if alpha is None:
            alpha = float(1.0 - np.exp(-h / tau)) if tau > 0.0 else 1.0
            if len(self._alpha_cache) < 64:
                self._alpha_cache[key] = alpha
        return alpha

    def _stop(self, message: str) -> None:
        if not self.protective_stop:  # what the robot's log would say (the controller reports the stop itself)
            log.warning("sim robot: %s", message)
        self.protective_stop = True
        self.message = message
        self.dq[:] = 0.0
        self._v_set[:] = 0.0
        self.q_filtered = self.q.copy()

    def release_protective_stop(self) -> None:
        """Unlock after a protective stop (the operator's "unlock" on the pendant); the arm stays where it is."""
        self.protective_stop = False
        self.message = ""
        self.q_filtered = self.q.copy()
        self.q_set = self.q.copy()
        self._v_set[:] = 0.0

    def hold(self) -> None:
        """Stop following set-points: the servo settles on its current smoothed set-point."""
        self._holding = True
        self.q_set = self.q_filtered.copy()
        self._v_set[:] = 0.0

    def close(self) -> None:
        """Mark closed (idempotent)."""
        self._closed = True


_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _check_setpoints(qs, q_prev, v_prev, period, v_max, tol, a_lim, v, a):
    """Set-point speed and acceleration per joint into `v`, `a`; the first joint over a limit, or −1."""
    first = -1
    for i in range(qs.shape[0]):
        v[i] = (qs[i] - q_prev[i]) / period
        a[i] = (v[i] - v_prev[i]) / period
        if first < 0 and (abs(v[i]) > v_max[i] * tol or abs(a[i]) > a_lim):
            first = i
    return first


@_jit
def _servo_steps(q, dq, qf, q_set, v_max, n, h, alpha, gain, a_h, enforce, smooth):
    """`n` servo sub-steps of length `h` in place, per joint, the elementwise operations of the array form in
    the same order:  q_f += (q_set − q_f)·α;  v = gain·(q_f − q);  v = clip(v, −v_max, v_max);
    v = clip(v, dq − a_max·h, dq + a_max·h);  dq = v;  q = q + v·h
    (clip(x, lo, hi) = min(max(x, lo), hi) with numpy's tie rule: x ≤ lo → lo, x ≥ hi → hi)."""
    for i in range(q.shape[0]):  # the joints are independent: each joint's sub-steps with its state in locals
        f, x, d, qs, lim = qf[i], q[i], dq[i], q_set[i], v_max[i]
        for _ in range(n):
            if smooth:
                f = f + (qs - f) * alpha
            v = gain * (f - x)
            if enforce:
                if v <= -lim:
                    v = -lim
                if v >= lim:
                    v = lim
                lo = d - a_h
                if v <= lo:
                    v = lo
                hi = d + a_h
                if v >= hi:
                    v = hi
            d = v
            x = x + v * h
        qf[i], q[i], dq[i] = f, x, d


def warm_cache() -> None:
    """Compile the servo kernels into numba's on-disk cache (scripts/bootstrap; `SimRobot` does it too)."""
    z = np.zeros(6)
    _check_setpoints(z, z, z, 0.002, np.ones(6), 1.05, 25.0, np.empty(6), np.empty(6))
    _servo_steps(z.copy(), z.copy(), z.copy(), z, np.ones(6), 1, 0.0005, 0.005, 300.0, 0.0125, True, True)

