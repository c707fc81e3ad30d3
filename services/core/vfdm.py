"""Virtual Forward Dynamics Model (VFDM) IK solver, paper §3, Eqs. (8)–(13).

A *virtual* copy of the robot (same kinematics, all inertias overwritten, no gravity, no Coriolis) is pushed by a
Cartesian force f = K_P e + K_D ė (Eq. 13) at the TCP; its joint accelerations q̈ = H⁻¹ Jᵀ f (Eq. 10) are integrated
for a few internal steps per control cycle and the resulting joint positions are the robot's set-points.

Virtual model (Table 1; docs/physics.md "The VFDM solver"): the end-effector link has mass m_e = 1 kg at the TCP and
rotational inertia I_e = diag(1, 1, 1) kg·m²; every other moving link has mass m_l = 0.01 kg at its joint origin and
inertia I_l = 1e-6·I_e. Then H = JᵀJ + (small link terms) with J the TCP Jacobian in base axes, so that
J H⁻¹ Jᵀ ≈ I (Eq. 12: unit decoupled operational-space inertia) while the link terms bound q̈ at singularities.

Two integration variants (``VfdmParams.variant``):

* ``"paper"`` — each internal step starts at rest (J̇q̇ = 0, Eqs. 11–12): q̈ = H⁻¹Jᵀf, q ← q + ½ q̈ dt².
  In the decoupled (regular) case the TCP error shrinks by (1 − ½·s·K_P·dt²) per step (s = error scale).
* ``"accumulating"`` — what FZI's cartesian_controllers does today: explicit Euler with the old velocity,
  q ← q + q̇ dt, q̇ ← γ (q̇ + q̈ dt) with velocity damping γ = 0.9, and q̇ carried across control cycles.
  ė = −J q̇ (the target is held constant within a cycle), so K_D damps the virtual motion.

Beyond cartesian_controllers: joint set-point speed and acceleration limited to the robot's limits without
overshoot (:class:`services.core.ik.JointLimiter`), smooth return when a joint starts beyond a position limit, and
never a NaN: any non-finite intermediate result holds the previous set-point and is reported (``finite=False``).

Pure core: stdlib, numpy, pinocchio only; no I/O, no clock, no globals.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pinocchio as pin

from services.core.finite import all_finite
from services.core.ik import (
    IKGains,
    IKResult,
    IKSolver,
    JointLimiter,
    JointLimits,
    LimiterParams,
)
from services.core.vfdm_kernel import CompiledChain, SerialChain

Variant = Literal["paper", "accumulating"]

#: Default internal step of the paper variant [s]: ½·K_P·dt² = 0.97 with Table 1's K_P = 10 (see VfdmParams).
PAPER_INTERNAL_DT_S = 0.44
#: Default internal step of the accumulating variant [s]: cartesian_controllers' fixed 0.02 s.
ACCUMULATING_INTERNAL_DT_S = 0.02


@dataclass(frozen=True)
class VirtualModelParams:
    """Inertias of the virtual model (paper Table 1).

    Attributes:
        end_effector_mass_kg: m_e, placed at the TCP [kg].
        end_effector_inertia_kgm2: I_e = value·diag(1,1,1) about the TCP [kg·m²].
        link_mass_kg: m_l, every other moving link, at its joint origin [kg].
        link_inertia_ratio: I_l = ratio·I_e [-].
    """

    end_effector_mass_kg: float = 1.0
    end_effector_inertia_kgm2: float = 1.0
    link_mass_kg: float = 0.01
    link_inertia_ratio: float = 1e-6


@dataclass(frozen=True)
class VfdmParams:
    """Every constant of the VFDM solver, with its unit.

    Attributes:
        variant: "paper" (each step starts at rest, default) or "accumulating" (cartesian_controllers).
        internal_dt_s: internal integration step dt [s]; None = the variant's default (paper 0.44 s,
            accumulating 0.02 s as cartesian_controllers). Only K_P·dt² matters (the virtual time is not real
            time). Paper default 0.44 s: with Table 1's K_P = 10 the translational step gain ½·K_P·dt² = 0.97, so the
            solver (nearly) converges within one 10-iteration cycle. That is required because every cycle restarts
            from the *measured* joints, which lag the set-point by the servo lag (≈ 0.1 s under servoJ): a solver
            that closes only a fraction β of the error per cycle leaves (1/β − 1)·lag of it (with
            cartesian_controllers' 0.02 s, β ≈ 2 %: ≈ 0.2 m behind at 0.1 m/s in our sim). Rotations (K_P = 1)
            close 10× slower per step, as Table 1 intends. See :meth:`cartesian_controllers` for FZI's constants.
        velocity_damping: γ, factor on q̇ after each accumulating step [-] (cartesian_controllers: 0.9).
        max_position_error_m: clamp of the translational error norm [m] (cartesian_controllers: 1 m).
        max_rotation_error_rad: clamp of the rotational error norm [rad] (cartesian_controllers: 1 rad).
        end_effector_frame: express e and f in TCP axes instead of base axes (identical for isotropic gains
            except for the clamps).
        limit_setpoints: apply the joint speed/acceleration/position limiter to the output.
        limiter: limiter parameters.
        virtual: inertias of the virtual model.
        compiled: run the paper variant's iterations through the compiled kernel (services.core.vfdm_kernel)
            where it applies (serial revolute chains, base-frame errors); the pinocchio path otherwise. Same
            mathematics, results equal to ~1e-11 rad; ≈ 7× faster per internal iteration (bench/vfdm_cycle.py).
    """

    variant: Variant = "paper"
    internal_dt_s: float | None = None
    velocity_damping: float = 0.9
    max_position_error_m: float = 1.0
    max_rotation_error_rad: float = 1.0
    end_effector_frame: bool = False
    limit_setpoints: bool = True
    limiter: LimiterParams = field(default_factory=LimiterParams)
    virtual: VirtualModelParams = field(default_factory=VirtualModelParams)
    compiled: bool = True

    @classmethod
    def cartesian_controllers(cls) -> VfdmParams:
        """FZI cartesian_controllers' constants today: accumulating, dt = 0.02 s, damping 0.9, link mass 0.1 kg."""
        return cls(
            variant="accumulating",
            internal_dt_s=0.02,
            velocity_damping=0.9,
            virtual=VirtualModelParams(link_mass_kg=0.1),
        )

    def __post_init__(self) -> None:
        if self.variant not in ("paper", "accumulating"):
            raise ValueError(f"VfdmParams.variant must be 'paper' or 'accumulating', got {self.variant!r}")
        if self.internal_dt_s is None:
            default = PAPER_INTERNAL_DT_S if self.variant == "paper" else ACCUMULATING_INTERNAL_DT_S
            object.__setattr__(self, "internal_dt_s", default)
        if not (self.internal_dt_s is not None and self.internal_dt_s > 0.0):
            raise ValueError(f"VfdmParams.internal_dt_s must be > 0 s, got {self.internal_dt_s!r}")
        if not 0.0 <= self.velocity_damping <= 1.0:
            raise ValueError(f"VfdmParams.velocity_damping must be in [0, 1], got {self.velocity_damping!r}")


def build_virtual_model(
    model: pin.Model, tcp_frame_id: int, params: VirtualModelParams | None = None
) -> pin.Model:
    """Copy ``model`` and overwrite every inertia with the virtual ones (Table 1); gravity zero.

    The last joint carries m_e at the TCP with isotropic I_e, so the end-effector term of H is Jᵀ diag(m_e, I_e) J
    with J the TCP Jacobian in base axes; the other joints carry m_l at their origin with I_l = ratio·I_e.
    """
    p = params if params is not None else VirtualModelParams()
    virtual = pin.Model(model)
    tcp = virtual.frames[tcp_frame_id]
    ee_joint = tcp.parentJoint
    link_inertia = p.link_inertia_ratio * p.end_effector_inertia_kgm2 * np.eye(3)
    for j in range(1, virtual.njoints):
        if j == ee_joint:
            virtual.inertias[j] = pin.Inertia(
                p.end_effector_mass_kg, tcp.placement.translation.copy(), p.end_effector_inertia_kgm2 * np.eye(3)
            )
        else:
            virtual.inertias[j] = pin.Inertia(p.link_mass_kg, np.zeros(3), link_inertia)
    virtual.gravity = pin.Motion.Zero()
    return virtual


class VirtualModel:
    """The virtual model with its own pinocchio Data (reused every call: no per-iteration allocation)."""

    def __init__(self, model: pin.Model, tcp_frame_id: int, params: VirtualModelParams | None = None) -> None:
        self.model = build_virtual_model(model, tcp_frame_id, params)
        self.data = self.model.createData()
        self.tcp_frame_id = tcp_frame_id
        self._zero_v = np.zeros(self.model.nv)
        self.live_views = self._views_are_live()

    def _views_are_live(self) -> bool:
        """True if ``data.oMf[tcp].rotation`` / ``.translation`` are views that follow later computations (so the
        hot loop may fetch them once per call)."""
        q0 = pin.neutral(self.model)
        q1 = q0 + 0.5
        rf = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        pin.computeFrameJacobian(self.model, self.data, q0, self.tcp_frame_id, rf)
        M = self.data.oMf[self.tcp_frame_id]
        R, t = M.rotation, M.translation
        pin.computeFrameJacobian(self.model, self.data, q1, self.tcp_frame_id, rf)
        now = self.data.oMf[self.tcp_frame_id]
        live = bool(np.array_equal(R, now.rotation) and np.array_equal(t, now.translation))
        pin.computeFrameJacobian(self.model, self.data, q0, self.tcp_frame_id, rf)
        now = self.data.oMf[self.tcp_frame_id]
        return live and bool(np.array_equal(R, now.rotation) and np.array_equal(t, now.translation))

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """TCP Jacobian in base axes (LOCAL_WORLD_ALIGNED) [m/rad; rad/rad]; also updates ``tcp_pose``."""
        return pin.computeFrameJacobian(
            self.model, self.data, q, self.tcp_frame_id, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )

    @property
    def tcp_pose(self) -> pin.SE3:
        """base_T_tcp at the q of the last :meth:`jacobian` call."""
        return self.data.oMf[self.tcp_frame_id]

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """H(q) of the virtual model (symmetric, Eq. 8) [kg·m²]."""
        H = pin.crba(self.model, self.data, q)
        return np.triu(H) + np.triu(H, 1).T

    def joint_acceleration(self, q: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """q̈ = H⁻¹ τ (Eq. 10 with τ = Jᵀf), by the articulated-body algorithm with zero velocity and gravity."""
        return pin.aba(self.model, self.data, q, self._zero_v, tau)


class VfdmSolver(IKSolver):
    """The VFDM IK solver (paper §3) behind the :class:`IKSolver` interface.

    Args:
        model: the robot's pinocchio model (kinematics are used, inertias are replaced).
        tcp_frame_id: id of the controlled frame (the TCP = mockup COM).
        limits: joint limits for the set-point limiter.
        gains: initial gains (Table 1 by default).
        params: solver constants.
    """

    name = "vfdm"

    def __init__(
        self,
        model: pin.Model,
        tcp_frame_id: int,
        limits: JointLimits,
        gains: IKGains | None = None,
        params: VfdmParams | None = None,
    ) -> None:
        self.params = params if params is not None else VfdmParams()
        self._gains = gains if gains is not None else IKGains()
        self.virtual = VirtualModel(model, tcp_frame_id, self.params.virtual)
        chain = SerialChain.from_model(self.virtual.model, tcp_frame_id) if self.params.compiled else None
        #: The compiled iteration (None: the pinocchio path runs).
        self.kernel = CompiledChain(chain) if chain is not None else None
        self.limits = limits
        self.limiter = JointLimiter(limits, self.params.limiter)
        self._dq_virtual = np.zeros(model.nv)
        self._q_last = np.zeros(model.nq)
        self._kp = np.zeros(6)
        self._kd = np.zeros(6)
        self._e = np.zeros(6)
        self._kd_any = False
        self._kp_positive = False
        self._kin_q = b""
        self._kin: tuple[tuple[tuple[float, ...], tuple[float, ...]], np.ndarray] | None = None
        self._J_last = np.zeros((6, model.nv))
        self._f_last = np.zeros(6)
        self._first_error = (0.0, 0.0)
        self._q_raw_prev: np.ndarray | None = None
        self._on_gains_changed()

    # -- gains ---------------------------------------------------------------------------------------------
    def _on_gains_changed(self) -> None:
        g = self._gains
        self._kp = g.error_scale * np.array([g.p_translation] * 3 + [g.p_rotation] * 3)
        self._kd = g.error_scale * np.array([g.d_translation] * 3 + [g.d_rotation] * 3)
        self._kd_any = bool(np.any(self._kd > 0.0))
        self._kp_positive = bool(np.all(self._kp > 0.0))

    # -- state ---------------------------------------------------------------------------------------------
    def reset(self, q: np.ndarray) -> None:
        """Start from ``q`` [rad] at rest (virtual velocity and limiter state cleared)."""
        q = np.asarray(q, dtype=float)
        self._dq_virtual[:] = 0.0
        self._q_last = q.copy()
        self._q_raw_prev = None
        self.limiter.reset(q)

    # -- one control cycle ---------------------------------------------------------------------------------
    def iterate(self, q: np.ndarray, base_T_target: pin.SE3, iterations: int) -> np.ndarray:
        """Run ``iterations`` internal steps from ``q`` (no limiting); returns the raw joint solution [rad].

        Updates the carried virtual velocity in the accumulating variant. Written for speed (this is the 500 Hz
        hot loop): pinocchio Data reused, no per-iteration array allocation beyond pinocchio's return values.
        The first step's TCP pose and Jacobian (at ``q``) are kept for :meth:`kinematics_at`.
        """
        p = self.params
        dt = float(p.internal_dt_s)  # type: ignore[arg-type]  # resolved in VfdmParams.__post_init__
        half_dt2 = 0.5 * dt * dt
        accumulating = p.variant == "accumulating"
        ee_frame = p.end_effector_frame
        max_p, max_r = p.max_position_error_m, p.max_rotation_error_rad
        if self.kernel is not None and not accumulating and not ee_frame and iterations >= 1:
            return self._iterate_compiled(q, base_T_target, iterations, half_dt2)
        # Below these squared norms (plain-float estimate) the clamp is certainly inactive: the estimate and the
        # exact dot product differ by a few ulps, far inside the 1e-12 margin (see `_clamp_threshold`).
        lim_p2, lim_r2 = _clamp_threshold(max_p), _clamp_threshold(max_r)
        g = self._gains
        kp_t, kp_r = g.error_scale * g.p_translation, g.error_scale * g.p_rotation
        kd = self._kd
        use_kd = accumulating and self._kd_any
        model, data, fid = self.virtual.model, self.virtual.data, self.virtual.tcp_frame_id
        rf = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        jacobian, log3, aba, multiply = pin.computeFrameJacobian, pin.log3, pin.aba, np.multiply
        sqrt = math.sqrt
        oMf = data.oMf
        zero_v = self.virtual._zero_v
        px, py, pz = base_T_target.translation.tolist()
        R_target = base_T_target.rotation
        array = np.array
        q = np.array(q, dtype=float)
        self._kin_q = q.tobytes()
        self._kin = None
        dq = self._dq_virtual
        f = self._e
        J = self._J_last
        live = self.virtual.live_views
        # Numerics: e_p, f = c·e and the squared-norm estimates in plain floats (elementwise IEEE operations, the
        # same as numpy's); products of arrays with `ndarray.dot`, which reaches the same BLAS kernel with the same
        # operands as `@` (identical results, half the call overhead).
        for k in range(iterations):
            J = jacobian(model, data, q, fid, rf)
            if k == 0 or not live:
                # With live views (pinocchio's usual binding) M, R, t and Rᵀ always show data.oMf[fid] as it is now.
                M = oMf[fid]
                R = M.rotation
                t = M.translation
                RT = R.T
            tx, ty, tz = t.tolist()
            ex, ey, ez = px - tx, py - ty, pz - tz  # e_p = p_target − p_tcp
            e_r = log3(R_target.dot(RT))
            rx, ry, rz = e_r.tolist()
            if k == 0:
                e_p = array((ex, ey, ez))
                n_p = sqrt(e_p.dot(e_p))
                n_r = sqrt(e_r.dot(e_r))
                self._first_error = (n_p, n_r)
                self._kin = ((tuple(R.reshape(9).tolist()), (tx, ty, tz)), J)
                c_p = kp_t if n_p <= max_p else kp_t * max_p / n_p  # clamp |e_p|, keep its direction
                c_r = kp_r if n_r <= max_r else kp_r * max_r / n_r
            else:
                if ex * ex + ey * ey + ez * ez < lim_p2:
                    c_p = kp_t
                else:
                    e_p = array((ex, ey, ez))
                    n_p = sqrt(e_p.dot(e_p))
                    c_p = kp_t if n_p <= max_p else kp_t * max_p / n_p
                if rx * rx + ry * ry + rz * rz < lim_r2:
                    c_r = kp_r
                else:
                    n_r = sqrt(e_r.dot(e_r))
                    c_r = kp_r if n_r <= max_r else kp_r * max_r / n_r
            if ee_frame:  # e and f in TCP axes; mapped back to base axes for τ = Jᵀ f
                e_p = array((ex, ey, ez))
                f = self._e
                f[:3] = R @ (c_p * (R.T @ e_p))
                f[3:] = R @ (c_r * (R.T @ e_r))
            else:
                f = array((c_p * ex, c_p * ey, c_p * ez, c_r * rx, c_r * ry, c_r * rz))  # Eq. (13), P part
            if use_kd:
                f -= kd * (J @ dq)  # ė = −J q̇ for a target held constant within the cycle (isotropic K_D)
            ddq = aba(model, data, q, zero_v, J.T.dot(f))  # Eq. (10): q̈ = H⁻¹ Jᵀ f
            if accumulating:
                q += dq * dt
                dq += ddq * dt
                dq *= p.velocity_damping
            else:
                multiply(ddq, half_dt2, out=ddq)  # each step from rest: J̇q̇ = 0, Eqs. (11)-(12)
                q += ddq
        self._J_last = J
        if f is self._e:
            self._f_last = f.copy()
        else:
            self._e[:] = f
            self._f_last = f
        return q

    def _iterate_compiled(self, q: np.ndarray, base_T_target: pin.SE3, iterations: int, half_dt2: float) -> np.ndarray:
        """:meth:`iterate` of the paper variant through the compiled kernel (the same steps and bookkeeping)."""
        p, g, k = self.params, self._gains, self.kernel
        assert k is not None
        q = np.array(q, dtype=float)
        self._kin_q = q.tobytes()
        k.iterate(q, base_T_target, g.error_scale * g.p_translation, g.error_scale * g.p_rotation,
                  p.max_position_error_m, p.max_rotation_error_rad, half_dt2, iterations)
        w = k.w
        n_p, n_r = w.out.tolist()
        self._first_error = (n_p, n_r)
        self._kin = ((tuple(w.R0.reshape(9).tolist()), tuple(w.p0.tolist())), w.J0.copy())
        self._J_last = w.J.copy()
        self._e[:] = w.f
        self._f_last = w.f.copy()
        return q

    def kinematics_at(self, q: np.ndarray) -> tuple[tuple[tuple[float, ...], tuple[float, ...]], np.ndarray] | None:
        """TCP pose (row-major rotation 9-tuple, translation 3-tuple) and LOCAL_WORLD_ALIGNED TCP Jacobian at
        joints ``q``, as the last :meth:`iterate` computed them in its first step; None unless that step was at
        exactly ``q`` (bit for bit). These are the numbers of ``framesForwardKinematics`` and
        ``computeFrameJacobian`` on any model with this kinematics (the virtual model only changes inertias).
        The Jacobian is shared: do not modify it."""
        kin = self._kin
        if kin is None or type(q) is not np.ndarray or q.dtype != np.float64 or q.tobytes() != self._kin_q:
            return None
        return kin

    def solve(self, q_measured: np.ndarray, base_T_target: pin.SE3, cycle_dt_s: float,
              moving_target: bool = False) -> IKResult:
        """One control cycle (see :class:`IKSolver`): sync with ``q_measured``, iterate, limit, check finiteness.

        ``moving_target``: the target is a moving command the solver lands on every cycle (the predicted
        feed-forward, whose convergence gains make the raw solution the command itself). The limiter's braking
        (sized for a target at rest) then brakes towards where the command could stop: the distance to go is
        (q_raw − q_prev) + q̇_raw·|q̇_raw|/(2a), q̇_raw = (q_raw − q_raw,prev)/dt the command's joint rate, so a
        set-point that keeps up with a moving command is not braked (it brakes when the command stops or when the
        set-point is behind it). False (default): the braking as for a target at rest.
        """
        q_meas = np.asarray(q_measured, dtype=float)
        if not (all_finite(q_meas) and cycle_dt_s > 0.0 and _se3_finite(base_T_target)):
            return self._fault(q_meas, "non-finite input (q_measured, target or cycle_dt_s)")
        try:
            q_raw = self.iterate(q_meas, base_T_target, int(self._gains.iterations))
            err_p, err_r = self._first_error
        except (ValueError, RuntimeError, FloatingPointError) as exc:  # pinocchio raises on invalid input
            return self._fault(q_meas, f"solver error: {exc}")
        if not (all_finite(q_raw) and all_finite(self._dq_virtual)):
            return self._fault(q_meas, "non-finite joint solution")
        raw_list = q_raw.tolist()
        last = self._q_last
        steps = None
        if last.shape == q_raw.shape:
            steps = [abs(a - b) for a, b in zip(raw_list, last.tolist(), strict=True)]
        if steps and math.isfinite(sum(steps)):  # no NaN: Python's max is numpy's max
            raw_peak = max(steps) / cycle_dt_s
        else:
            raw_peak = float(np.abs(q_raw - self._q_last).max()) / cycle_dt_s
        clamped = _outward_beyond_limits(q_raw, q_meas, self.limits, raw_list)
        if self.params.limit_setpoints:
            if moving_target:
                prev_raw = self._q_raw_prev if self._q_raw_prev is not None else q_raw
                prev_cmd = self.limiter.q_prev if self.limiter.q_prev is not None else q_raw
                qd = (q_raw - prev_raw) / cycle_dt_s
                d = (q_raw - prev_cmd) + qd * np.abs(qd) / (2.0 * self.limiter._a_max)
            else:
                d = self._distance_to_go(q_raw)
            q_cmd, dq_cmd, limited = self.limiter.apply(q_meas, q_raw, cycle_dt_s, d)
            if limited and self.params.variant == "accumulating":
                self._anti_windup(q_meas, q_raw, q_cmd)
        else:
            q_cmd, dq_cmd, limited = q_raw, (q_raw - self._q_last) / cycle_dt_s, False
        self._q_last = q_cmd.copy()
        self._q_raw_prev = q_raw if moving_target else None
        message = "set-point limited" if limited else ""
        if clamped:
            message = "joint position limit"
        return IKResult(
            q_cmd=q_cmd,
            dq_cmd=dq_cmd,
            position_error_m=err_p,
            rotation_error_rad=err_r,
            limited=limited,
            finite=True,
            joint_limit_clamped=clamped,
            raw_dq_peak_rad_s=raw_peak,
            message=message,
        )

    def _distance_to_go(self, q_raw: np.ndarray) -> np.ndarray:
        """Joint motion from the previous set-point to the target, (q_raw − q_prev) + H⁻¹Jᵀe [rad].

        Used only for braking in the limiter. J and e are those of the last internal iteration (already computed;
        e is recovered from the last force f = K e, gains > 0); the remaining step is H⁻¹Jᵀe.
        """
        J = self._J_last
        if self._kp_positive:
            e = self._f_last / self._kp  # = [f_p / k_t, f_r / k_r] elementwise (the same divisions)
        else:
            g = self._gains
            k_t, k_r = g.error_scale * g.p_translation, g.error_scale * g.p_rotation
            e = self._f_last.copy()
            e[:3] = e[:3] / k_t if k_t > 0.0 else 0.0
            e[3:] = e[3:] / k_r if k_r > 0.0 else 0.0
        # H⁻¹Jᵀe: the virtual model's own map (≈ J⁻¹e where regular, bounded by the link masses at singularities)
        tau = J.T.dot(e)  # = J.T @ e (same BLAS call)
        accel = self.kernel.joint_acceleration if self.kernel else self.virtual.joint_acceleration
        step = accel(q_raw, tau)
        prev = self.limiter.q_prev if self.limiter.q_prev is not None else q_raw
        return (q_raw - prev) + step

    def _anti_windup(self, q_meas: np.ndarray, q_raw: np.ndarray, q_cmd: np.ndarray) -> None:
        """Scale the carried virtual velocity by the fraction of the raw motion the limiter let through.

        Without this the virtual model keeps the speed the limiter refused (integrator wind-up) and its solution
        runs past the target, which the limited set-point then follows: overshoot.
        """
        raw = q_raw - q_meas
        done = q_cmd - q_meas
        raw2 = float(raw @ raw)
        if raw2 > 0.0:
            self._dq_virtual *= min(1.0, max(0.0, float(done @ raw) / raw2))

    def _fault(self, q_meas: np.ndarray, message: str) -> IKResult:
        """Hold the last finite set-point (or the measured joints) and report the fault."""
        self._dq_virtual[:] = 0.0
        q_hold = self._q_last if np.all(np.isfinite(self._q_last)) else np.zeros_like(self._q_last)
        resync = self.limiter.params.resync_threshold_rad
        if np.all(np.isfinite(q_meas)) and float(np.max(np.abs(q_hold - q_meas))) > resync:
            q_hold = q_meas.copy()
        self.limiter.hold(q_hold)
        return IKResult(
            q_cmd=q_hold.copy(),
            dq_cmd=np.zeros_like(q_hold),
            position_error_m=0.0,
            rotation_error_rad=0.0,
            limited=True,
            finite=False,
            message=message,
        )


def _clamp_threshold(max_norm: float) -> float:
    """A squared norm below which ``sqrt(e @ e) <= max_norm`` is certain when it is estimated in plain floats
    (x·x + y·y + z·z): estimate and numpy's dot product (BLAS, fused multiply-adds) are each within ~3 ulps of the
    exact sum of squares, far inside the 1e-12 relative margin; −1 (never certain) for a non-positive, tiny or
    non-finite limit, where the exact norm is always computed."""
    if not (1e-100 < max_norm < 1e100):
        return -1.0
    return max_norm * max_norm * (1.0 - 1e-12)


def _se3_finite(M: pin.SE3) -> bool:
    return all_finite(M.rotation) and all_finite(M.translation)


def _outward_beyond_limits(
    q_raw: np.ndarray, q_meas: np.ndarray, limits: JointLimits, raw_list: list[float] | None = None
) -> bool:
    """True if a joint of ``q_raw`` is beyond a position limit and further out than the measured joint.

    ``raw_list``: ``q_raw.tolist()`` if already at hand (plain-float comparisons, the same as the array ones).
    """
    q_max, q_min = limits.q_max_rad, limits.q_min_rad
    if (
        raw_list is not None
        and type(q_meas) is np.ndarray
        and q_meas.shape == q_raw.shape == q_max.shape == q_min.shape
        and q_raw.ndim == 1
    ):
        # The same differences and comparisons as the array form below (a NaN compares False either way).
        hi, lo, meas = q_max.tolist(), q_min.tolist(), q_meas.tolist()
        if all([a - b <= 0.0 and a - c >= 0.0 for a, b, c in zip(raw_list, hi, lo, strict=True)]):
            return False
        return any([
            (x > h and x > m) or (x < lw and x < m) for x, h, lw, m in zip(raw_list, hi, lo, meas, strict=True)
        ])
    if float((q_raw - q_max).max()) <= 0.0 and float((q_raw - q_min).min()) >= 0.0:
        return False
    above = (q_raw > q_max) & (q_raw > q_meas)
    below = (q_raw < q_min) & (q_raw < q_meas)
    return bool(np.any(above | below))
