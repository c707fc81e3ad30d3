"""The common differential-IK interface, its result type, the pose error and the joint set-point limiter.

Every IK solver (the VFDM of paper §3 and the classical baselines) runs once per control cycle: it starts from the
*measured* joints (re-synchronisation, so modelling errors never accumulate), iterates towards ``base_T_target``
and returns joint set-points for the robot's position interface.

Pure core: imports only the standard library, numpy and pinocchio; no I/O, no clock (``cycle_dt_s`` is passed in).
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import Any, cast

import numba
import numpy as np
import pinocchio as pin


@dataclass(frozen=True)
class IKGains:
    """Gains of the Cartesian PD law f = K_P e + K_D ė, Eq. (13), shared by all solvers.

    Defaults are the paper's Table 1 values (P 10 / 1, D 0) with unit error scale and the 10 internal iterations of
    cartesian_controllers' motion controller.

    Attributes:
        p_translation: K_P for the translational error [N/m on the unit-mass virtual model, i.e. 1/s²].
        p_rotation: K_P for the rotational error [N·m/rad on the unit-inertia virtual model, 1/s²].
        d_translation: K_D for the translational error rate [N·s/m, 1/s].
        d_rotation: K_D for the rotational error rate [N·m·s/rad, 1/s].
        error_scale: overall factor multiplying f (cartesian_controllers' ``error_scale``) [-].
        iterations: internal solver iterations per control cycle [-].
    """

    p_translation: float = 10.0
    p_rotation: float = 1.0
    d_translation: float = 0.0
    d_rotation: float = 0.0
    error_scale: float = 1.0
    iterations: int = 10

    def __post_init__(self) -> None:
        for name in ("p_translation", "p_rotation", "d_translation", "d_rotation", "error_scale"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0.0:
                raise ValueError(f"IKGains.{name} must be finite and >= 0, got {value!r}")
        if int(self.iterations) != self.iterations or self.iterations < 1:
            raise ValueError(f"IKGains.iterations must be an integer >= 1, got {self.iterations!r}")


@dataclass(frozen=True)
class IKResult:
    """Output of one control cycle of an IK solver.

    Attributes:
        q_cmd: joint position set-point [rad], shape (6,). Always finite.
        dq_cmd: joint velocity set-point [rad/s], shape (6,) (= change of q_cmd over the cycle / cycle_dt_s).
        position_error_m: |p_target − p_tcp| at the *measured* joints at the start of the cycle [m].
        rotation_error_rad: |log3(R_target R_tcpᵀ)| at the measured joints [rad].
        limited: True if the set-point was changed by the speed, acceleration or position limiter.
        finite: False if the solver produced a non-finite value (the output then holds the previous set-point).
        joint_limit_clamped: True if the solution wanted to move a joint further beyond a position limit.
        raw_dq_peak_rad_s: largest |raw (unlimited) set-point speed| over the joints [rad/s] (diagnostics).
        message: human-readable note on limiting or faults ("" when nothing happened).
    """

    q_cmd: np.ndarray
    dq_cmd: np.ndarray
    position_error_m: float
    rotation_error_rad: float
    limited: bool = False
    finite: bool = True
    joint_limit_clamped: bool = False
    raw_dq_peak_rad_s: float = 0.0
    message: str = ""


class IKSolver(ABC):
    """One differential-IK solver behind a common interface (VFDM, pseudo-inverse, DLS, transpose)."""

    name: str = "abstract"
    _gains: IKGains

    @property
    def gains(self) -> IKGains:
        """The current gains."""
        return self._gains

    def set_gains(self, gains: IKGains | None = None, **changes: float) -> IKGains:
        """Replace the gains (whole object and/or named fields, e.g. ``set_gains(p_translation=20)``); returns them."""
        self._gains = merge_gains(self._gains, gains, changes)
        self._on_gains_changed()
        return self._gains

    @abstractmethod
    def _on_gains_changed(self) -> None:
        """Recompute whatever the solver derives from its gains (called after every change)."""

    @abstractmethod
    def reset(self, q: np.ndarray) -> None:
        """Forget all internal state and start from joints ``q`` [rad] at rest."""

    @abstractmethod
    def solve(self, q_measured: np.ndarray, base_T_target: pin.SE3, cycle_dt_s: float) -> IKResult:
        """Run one control cycle from the measured joints towards ``base_T_target`` (TCP pose in base)."""


def merge_gains(current: IKGains, gains: IKGains | None, changes: dict[str, float]) -> IKGains:
    """Helper for ``set_gains``: apply a whole object, then named changes; validates field names."""
    base = current if gains is None else gains
    valid = set(IKGains.__dataclass_fields__)
    unknown = set(changes) - valid
    if unknown:
        raise ValueError(f"unknown gain(s) {sorted(unknown)}; valid: {sorted(valid)}")
    if "iterations" in changes:
        changes = {**changes, "iterations": int(changes["iterations"])}
    return replace(base, **cast(dict[str, Any], changes))


def pose_error(
    base_T_tcp: pin.SE3,
    base_T_target: pin.SE3,
    max_position_error_m: float,
    max_rotation_error_rad: float,
    end_effector_frame: bool = False,
) -> tuple[np.ndarray, float, float]:
    """The 6-vector error e = x_d − x of Eq. (13): [translation; rotation] with norm clamps.

    Translation p_target − p_tcp; rotation log3(R_target R_tcpᵀ) (the axis-angle that turns the TCP onto the
    target, in base axes). With ``end_effector_frame`` both parts are expressed in TCP axes instead (R_tcpᵀ e).
    Each part is clamped to its maximum norm with its direction preserved (large errors do not distort direction).

    Returns:
        (e (6,) clamped, unclamped position error norm [m], unclamped rotation error norm [rad]).
    """
    R = base_T_tcp.rotation
    e_p = base_T_target.translation - base_T_tcp.translation
    e_r = pin.log3(base_T_target.rotation @ R.T)
    n_p = float(np.linalg.norm(e_p))
    n_r = float(np.linalg.norm(e_r))
    if n_p > max_position_error_m:
        e_p = e_p * (max_position_error_m / n_p)
    if n_r > max_rotation_error_rad:
        e_r = e_r * (max_rotation_error_rad / n_r)
    if end_effector_frame:
        e_p = R.T @ e_p
        e_r = R.T @ e_r
    return np.concatenate([e_p, e_r]), n_p, n_r


@dataclass(frozen=True)
class JointLimits:
    """Joint limits used by the set-point limiter (from :class:`services.controller.ur10e.Ur10eModel`).

    Attributes:
        q_min_rad, q_max_rad: position limits [rad].
        dq_max_rad_s: set-point speed limits [rad/s].
        ddq_max_rad_s2: set-point acceleration limits [rad/s²].
    """

    q_min_rad: np.ndarray
    q_max_rad: np.ndarray
    dq_max_rad_s: np.ndarray
    ddq_max_rad_s2: np.ndarray


@dataclass(frozen=True)
class LimiterParams:
    """Parameters of the joint set-point limiter.

    Attributes:
        speed_scale: fraction of the robot's speed limits the set-points may use [-].
        acceleration_scale: fraction of the robot's acceleration limits the set-points may use [-].
        resync_threshold_rad: if the previous set-point is further than this from the measured joints (the robot
            did not follow, e.g. after a protective stop), the limiter restarts from the measured joints at rest [rad].
    """

    speed_scale: float = 1.0
    acceleration_scale: float = 1.0
    resync_threshold_rad: float = 0.2


@dataclass
class JointLimiter:
    """Limits joint set-points in position, speed and acceleration.

    The set-point velocity the solver asks for is v = (q_raw − q_prev)/dt (q_prev = the previous set-point); it is
    scaled down (uniformly over the joints, keeping the direction) to the speed limit and to the braking speed,
    its change per cycle to a·dt, and the position is kept in the joint range. A smoothly
    moving solution within the limits passes through unchanged. A joint that starts beyond a position limit is
    brought back along an acceleration-limited profile (no jump). Because the solvers re-synchronise with the
    measured joints every cycle, an overshoot caused by acceleration-limited braking is corrected by the solver's
    feedback in the following cycles.
    """

    limits: JointLimits
    params: LimiterParams = field(default_factory=LimiterParams)
    q_prev: np.ndarray | None = None
    dq_prev: np.ndarray | None = None

    def reset(self, q: np.ndarray) -> None:
        """Start from joints ``q`` [rad] at rest."""
        self.q_prev = np.array(q, dtype=float)
        self.dq_prev = np.zeros_like(self.q_prev)

    def __post_init__(self) -> None:
        lim, p = self.limits, self.params
        self._v_max = np.asarray(lim.dq_max_rad_s, dtype=float) * p.speed_scale
        self._a_max = np.asarray(lim.ddq_max_rad_s2, dtype=float) * p.acceleration_scale
        self._q_min = np.asarray(lim.q_min_rad, dtype=float)
        self._q_max = np.asarray(lim.q_max_rad, dtype=float)
        # Plain-float copies for the fast path of `apply`: valid when every limit is finite, the speed and
        # acceleration limits are > 0 (no division by zero) and q_min < 0 < q_max (a clamp tie is then between
        # equal non-zero numbers, so which operand np.minimum/np.maximum return does not matter).
        self._floats = (self._v_max.tolist(), self._a_max.tolist(), self._q_min.tolist(), self._q_max.tolist())
        n = self._v_max.shape[0] if self._v_max.ndim == 1 else -1
        self._n = n
        self._fast = bool(
            n > 0
            and self._a_max.shape == (n,)
            and self._q_min.shape == (n,)
            and self._q_max.shape == (n,)
            and np.all(np.isfinite(self._v_max))
            and np.all(np.isfinite(self._a_max))
            and np.all(np.isfinite(self._q_min))
            and np.all(np.isfinite(self._q_max))
            and np.all(self._v_max > 0.0)
            and np.all(self._a_max > 0.0)
            and np.all(self._q_min < 0.0)
            and np.all(self._q_max > 0.0)
        )
        if self._fast:  # compile (or load numba's cache) now, not in the first control cycle
            z = np.zeros(n)
            _limit_kernel(z, z, z, z, z, True, 0.002, self._v_max, self._a_max, self._q_min, self._q_max, 0.2,
                          np.empty(n), np.empty(n))

    def apply(
        self,
        q_measured: np.ndarray,
        q_raw: np.ndarray,
        dt_s: float,
        distance_to_go: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, bool]:
        """Limit ``q_raw``; returns (q_cmd [rad], dq_cmd [rad/s], limited).

        ``distance_to_go`` [rad] is the solver's estimate of the joint motion still needed to reach the target
        from the previous set-point; where given, the joints moving towards it are held to the braking speed
        sqrt(2·a·|d|) (+ a·dt) so that they can stop within the acceleration limit (no overshoot, no limit cycle).
        All scalings are uniform over the joints, so the direction of joint motion (and hence, to first order,
        the Cartesian direction of the TCP) is preserved.
        """
        if self.q_prev is None or self.dq_prev is None:
            self.reset(q_measured)
        assert self.q_prev is not None and self.dq_prev is not None
        if self._fast:
            out = self._apply_floats(q_measured, q_raw, dt_s, distance_to_go)
            if out is not None:
                return out
        return self._apply_arrays(q_measured, q_raw, dt_s, distance_to_go)

    def _apply_floats(
        self,
        q_measured: np.ndarray,
        q_raw: np.ndarray,
        dt_s: float,
        distance_to_go: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """`apply` compiled (`_limit_kernel`): the same elementwise IEEE operations in the same order as
        :meth:`_apply_arrays` (max-reductions are exact), so the same numbers bit for bit. Only for finite float64
        inputs of the limits' shape and dt_s > 0 (else None: the array form handles it, NaN rules included)."""
        n = self._n
        for a in (q_measured, q_raw, self.q_prev, self.dq_prev):
            if type(a) is not np.ndarray or a.dtype != np.float64 or a.shape != (n,):
                return None
        if distance_to_go is not None and (
            type(distance_to_go) is not np.ndarray or distance_to_go.dtype != np.float64
            or distance_to_go.shape != (n,)
        ):
            return None
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            return None
        q_cmd, v = np.empty(n), np.empty(n)
        limited = _limit_kernel(
            q_measured, q_raw, self.q_prev, self.dq_prev,
            distance_to_go if distance_to_go is not None else q_raw, distance_to_go is not None, float(dt_s),
            self._v_max, self._a_max, self._q_min, self._q_max, float(self.params.resync_threshold_rad), q_cmd, v,
        )
        if limited < 0:  # a non-finite intermediate: the array form decides
            return None
        self.q_prev = q_cmd
        self.dq_prev = v
        return q_cmd.copy(), v.copy(), bool(limited)

    def _apply_arrays(
        self,
        q_measured: np.ndarray,
        q_raw: np.ndarray,
        dt_s: float,
        distance_to_go: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray, bool]:
        """`apply` on numpy arrays (the reference form; any input)."""
        assert self.q_prev is not None and self.dq_prev is not None
        if float(np.abs(self.q_prev - q_measured).max()) > self.params.resync_threshold_rad:
            self.reset(q_measured)
            assert self.q_prev is not None and self.dq_prev is not None
        q_prev, dq_prev, a_dt = self.q_prev, self.dq_prev, self._a_max * dt_s
        q_goal = np.minimum(np.maximum(q_raw, self._q_min), self._q_max)
        v = (q_goal - q_prev) / dt_s
        ratio = float((np.abs(v) / self._v_max).max())
        if ratio > 1.0:
            v /= ratio
        if distance_to_go is not None:
            v_brake = np.sqrt(2.0 * self._a_max * np.abs(distance_to_go)) + a_dt
            ratio = float((np.abs(v) * (v * distance_to_go > 0.0) / v_brake).max())
            if ratio > 1.0:
                v /= ratio
        dv = v - dq_prev
        ratio = float((np.abs(dv) / a_dt).max())
        if ratio > 1.0:
            dv /= ratio
        v = dq_prev + dv
        q_cmd = q_prev + v * dt_s
        # Never step further out of the position range than the previous set-point already was.
        q_cmd = np.minimum(np.maximum(q_cmd, np.minimum(self._q_min, q_prev)), np.maximum(self._q_max, q_prev))
        v = (q_cmd - q_prev) / dt_s
        limited = float(np.abs(q_cmd - q_raw).max()) > 1e-9
        self.q_prev = q_cmd
        self.dq_prev = v
        return q_cmd.copy(), v.copy(), limited

    def hold(self, q: np.ndarray) -> None:
        """Record that the robot was commanded to hold at ``q`` (keeps the limiter continuous)."""
        self.q_prev = np.array(q, dtype=float)
        self.dq_prev = np.zeros_like(self.q_prev)



@numba.njit(cache=True, error_model="numpy")
def _limit_kernel(qm, qr, qp_in, dqp_in, dg, use_dg, dt, v_max, a_max, q_min, q_max, resync, q_cmd, v):  # type: ignore[no-untyped-def]
    """`JointLimiter._apply_arrays` for finite inputs, joint by joint in the same operation order (see there);
    writes q_cmd and v, returns limited (0/1), or −1 if a non-finite value turned up (the caller falls back)."""
    n = qm.shape[0]
    total = 0.0
    for i in range(n):
        total += qm[i] + qr[i] + qp_in[i] + dqp_in[i] + (dg[i] if use_dg else 0.0)
    if not math.isfinite(total):
        return -1
    worst = 0.0
    for i in range(n):
        worst = max(worst, abs(qp_in[i] - qm[i]))
    reset = worst > resync  # reset(q_measured): from the measured joints at rest
    qp = np.empty(n)
    dqp = np.empty(n)
    for i in range(n):
        qp[i] = qm[i] if reset else qp_in[i]
        dqp[i] = 0.0 if reset else dqp_in[i]
    # q_goal = clip(q_raw); v = (q_goal − q_prev)/dt; scaled to the speed limit
    ratio = -math.inf
    for i in range(n):
        x, lo, hi = qr[i], q_min[i], q_max[i]
        g = (x if x < hi else hi) if x > lo else lo
        v[i] = (g - qp[i]) / dt
        ratio = max(ratio, abs(v[i]) / v_max[i])
    if not math.isfinite(ratio):
        return -1
    if ratio > 1.0:
        for i in range(n):
            v[i] = v[i] / ratio
    if use_dg:  # braking: joints moving towards the goal at most at sqrt(2·a·|d|) + a·dt
        ratio = -math.inf
        for i in range(n):
            r = abs(v[i]) / (math.sqrt(2.0 * a_max[i] * abs(dg[i])) + a_max[i] * dt) if v[i] * dg[i] > 0.0 else 0.0
            ratio = max(ratio, r)
        if not math.isfinite(ratio):
            return -1
        if ratio > 1.0:
            for i in range(n):
                v[i] = v[i] / ratio
    ratio = -math.inf
    for i in range(n):
        ratio = max(ratio, abs(v[i] - dqp[i]) / (a_max[i] * dt))
    if not math.isfinite(ratio):
        return -1
    limited = 0.0
    for i in range(n):
        dv = v[i] - dqp[i]
        if ratio > 1.0:
            dv = dv / ratio
        # q_cmd = q_prev + (dq_prev + dv)·dt, within [min(q_min, q_prev), max(q_max, q_prev)]
        p = qp[i]
        c = p + (dqp[i] + dv) * dt
        upper = q_max[i] if q_max[i] > p else p
        lower = q_min[i] if q_min[i] < p else p
        c = (c if c < upper else upper) if c > lower else lower
        q_cmd[i] = c
        v[i] = (c - p) / dt
        limited = max(limited, abs(c - qr[i]))
    return 1 if limited > 1e-9 else 0
