"""The VFDM iteration compiled (numba) for serial chains of revolute joints: the 500 Hz hot loop of paper §3.

`VfdmSolver` runs its internal iterations (Eqs. 10, 12, 13) either through pinocchio's Python bindings
(≈ 10 µs of binding overhead per call, four calls per iteration) or, for the chains industrial arms are
(every joint a 1-DoF revolute joint whose parent is the previous one, the TCP on the last joint), through this
kernel: the same mathematics in one compiled call per control cycle. All constants come from the pinocchio
model (`SerialChain.from_model`), and the tests compare every stage with pinocchio's own algorithms
(`framesForwardKinematics`, `computeFrameJacobian`, `crba`, `aba`, `log3`) and the whole iteration with the
pinocchio path.

Per iteration, at joints q:
* forward kinematics: ⁰Mⱼ = ⁰Mⱼ₋₁ · ʲ⁻¹Mⱼ(placement) · exp(aⱼ qⱼ); the TCP pose;
* Jacobian in base axes at the TCP (pinocchio's LOCAL_WORLD_ALIGNED): Jᵥ,ⱼ = aⱼ × (p_tcp − pⱼ), J_ω,ⱼ = aⱼ;
* H(q) of the virtual model (Eq. 8) as Σₖ mₖ Jᶜₖᵀ Jᶜₖ + J_ω,ₖᵀ Iₖ J_ω,ₖ over the links (Jᶜₖ: the linear
  Jacobian at link k's centre of mass), then q̈ = H⁻¹ Jᵀ f (Eq. 10) by Cholesky — with zero velocity and
  gravity this is what `pin.aba` computes;
* the paper's step from rest (Eqs. 11–12): q ← q + ½ q̈ dt², f = K_P e (Eq. 13) with the error clamps.

Pure core: numpy and numba, no I/O, no globals beyond the compiled functions (cached on disk by numba).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import pinocchio as pin

#: Joint types the kernel handles, with their axis in the joint frame.
_AXES = {
    "JointModelRX": (1.0, 0.0, 0.0),
    "JointModelRY": (0.0, 1.0, 0.0),
    "JointModelRZ": (0.0, 0.0, 1.0),
}


@dataclass(frozen=True)
class SerialChain:
    """Constants of a serial chain of revolute joints, read from a pinocchio model (arrays, SI units).

    Attributes:
        placement_R, placement_p: ʲ⁻¹Mⱼ, joint j's frame in its parent's at q = 0 ((n, 3, 3), (n, 3)) [-, m].
        axis: joint axis in the joint frame ((n, 3)) [-].
        mass: link masses ((n,)) [kg]; com: centres of mass in the joint frame ((n, 3)) [m];
        inertia: rotational inertia about the centre of mass, joint axes ((n, 3, 3)) [kg·m²].
        tcp_R, tcp_p: the TCP frame in the last joint's frame ((3, 3), (3,)).
    """

    placement_R: np.ndarray
    placement_p: np.ndarray
    axis: np.ndarray
    mass: np.ndarray
    com: np.ndarray
    inertia: np.ndarray
    tcp_R: np.ndarray
    tcp_p: np.ndarray

    @property
    def nq(self) -> int:
        """Number of joints."""
        return int(self.axis.shape[0])

    @classmethod
    def from_model(cls, model: pin.Model, frame_id: int) -> SerialChain | None:
        """The chain of `model` up to frame `frame_id`, or None if the model is not a serial chain of 1-DoF
        revolute joints about a frame axis with the frame on the last joint (the pinocchio path is used then)."""
        n = model.njoints - 1
        if n < 1 or model.nq != n or model.nv != n:
            return None
        axes = []
        for j in range(1, model.njoints):
            axis = _AXES.get(model.joints[j].shortname())
            if axis is None or model.parents[j] != j - 1:
                return None
            axes.append(axis)
        frame = model.frames[frame_id]
        if frame.parentJoint != n:
            return None
        pl = [model.jointPlacements[j] for j in range(1, model.njoints)]
        inertias = [model.inertias[j] for j in range(1, model.njoints)]
        return cls(
            placement_R=np.ascontiguousarray([M.rotation for M in pl], dtype=float),
            placement_p=np.ascontiguousarray([M.translation for M in pl], dtype=float),
            axis=np.ascontiguousarray(axes, dtype=float),
            mass=np.ascontiguousarray([I.mass for I in inertias], dtype=float),
            com=np.ascontiguousarray([I.lever for I in inertias], dtype=float),
            inertia=np.ascontiguousarray([I.inertia for I in inertias], dtype=float),
            tcp_R=np.ascontiguousarray(frame.placement.rotation, dtype=float),
            tcp_p=np.ascontiguousarray(frame.placement.translation, dtype=float),
        )


class KernelWork:
    """Preallocated arrays of one solver (no allocation in the hot loop)."""

    def __init__(self, n: int) -> None:
        self.R = np.zeros((n, 3, 3))  # ⁰Rⱼ
        self.p = np.zeros((n, 3))  # ⁰pⱼ
        self.a = np.zeros((n, 3))  # world joint axes
        self.c = np.zeros((n, 3))  # world centres of mass
        self.H = np.zeros((n, n))
        self.L = np.zeros((n, n))
        self.tau = np.zeros(n)
        self.ddq = np.zeros(n)
        self.y = np.zeros(n)
        self.J = np.zeros((6, n))  # last iteration's TCP Jacobian
        self.J0 = np.zeros((6, n))  # first iteration's (at the input q)
        self.R_tcp = np.zeros((3, 3))
        self.p_tcp = np.zeros(3)
        self.R0 = np.zeros((3, 3))  # first iteration's TCP pose
        self.p0 = np.zeros(3)
        self.f = np.zeros(6)  # last iteration's force
        self.e_r = np.zeros(3)
        self.out = np.zeros(2)  # first-iteration error norms (position, rotation)


_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _forward(q, pR, pp, axis, tR, tp, R, p, a, R_tcp, p_tcp):  # type: ignore[no-untyped-def]
    """Joint frames, world axes and the TCP pose at q (world = the model's base frame)."""
    n = q.shape[0]
    for j in range(n):
        # ʲ⁻¹Mⱼ · exp(aⱼ qⱼ): rotation about the unit axis (Rodrigues), no translation
        ax, ay, az = axis[j, 0], axis[j, 1], axis[j, 2]
        s, co = math.sin(q[j]), math.cos(q[j])
        v = 1.0 - co
        e00, e01, e02 = co + ax * ax * v, ax * ay * v - az * s, ax * az * v + ay * s
        e10, e11, e12 = ay * ax * v + az * s, co + ay * ay * v, ay * az * v - ax * s
        e20, e21, e22 = az * ax * v - ay * s, az * ay * v + ax * s, co + az * az * v
        for r in range(3):
            if j == 0:
                b0, b1, b2 = pR[j, r, 0], pR[j, r, 1], pR[j, r, 2]
                p[j, r] = pp[j, r]
            else:
                # ⁰Rⱼ₋₁ · placement
                b0 = R[j - 1, r, 0] * pR[j, 0, 0] + R[j - 1, r, 1] * pR[j, 1, 0] + R[j - 1, r, 2] * pR[j, 2, 0]
                b1 = R[j - 1, r, 0] * pR[j, 0, 1] + R[j - 1, r, 1] * pR[j, 1, 1] + R[j - 1, r, 2] * pR[j, 2, 1]
                b2 = R[j - 1, r, 0] * pR[j, 0, 2] + R[j - 1, r, 1] * pR[j, 1, 2] + R[j - 1, r, 2] * pR[j, 2, 2]
                p[j, r] = (p[j - 1, r] + R[j - 1, r, 0] * pp[j, 0] + R[j - 1, r, 1] * pp[j, 1]
                           + R[j - 1, r, 2] * pp[j, 2])
            R[j, r, 0] = b0 * e00 + b1 * e10 + b2 * e20
            R[j, r, 1] = b0 * e01 + b1 * e11 + b2 * e21
            R[j, r, 2] = b0 * e02 + b1 * e12 + b2 * e22
        for r in range(3):
            a[j, r] = R[j, r, 0] * ax + R[j, r, 1] * ay + R[j, r, 2] * az
    k = n - 1
    for r in range(3):
        for c in range(3):
            R_tcp[r, c] = R[k, r, 0] * tR[0, c] + R[k, r, 1] * tR[1, c] + R[k, r, 2] * tR[2, c]
        p_tcp[r] = p[k, r] + R[k, r, 0] * tp[0] + R[k, r, 1] * tp[1] + R[k, r, 2] * tp[2]


@_jit
def _jacobian(p, a, p_tcp, J):  # type: ignore[no-untyped-def]
    """TCP Jacobian in base axes (LOCAL_WORLD_ALIGNED): [aⱼ × (p_tcp − pⱼ); aⱼ]."""
    for j in range(p.shape[0]):
        dx, dy, dz = p_tcp[0] - p[j, 0], p_tcp[1] - p[j, 1], p_tcp[2] - p[j, 2]
        J[0, j] = a[j, 1] * dz - a[j, 2] * dy
        J[1, j] = a[j, 2] * dx - a[j, 0] * dz
        J[2, j] = a[j, 0] * dy - a[j, 1] * dx
        J[3, j], J[4, j], J[5, j] = a[j, 0], a[j, 1], a[j, 2]


@_jit
def _mass_matrix(R, p, a, mass, com, inertia, c, H):  # type: ignore[no-untyped-def]
    """H(q) = Σₖ mₖ Jᶜₖᵀ Jᶜₖ + J_ω,ₖᵀ (⁰Rₖ Iₖ ⁰Rₖᵀ) J_ω,ₖ (Eq. 8), columns j ≤ k of link k."""
    n = p.shape[0]
    for k in range(n):
        for r in range(3):
            c[k, r] = p[k, r] + R[k, r, 0] * com[k, 0] + R[k, r, 1] * com[k, 1] + R[k, r, 2] * com[k, 2]
    for i in range(n):
        for j in range(i, n):
            H[i, j] = 0.0
    W = np.empty((3, 3))
    for k in range(n):
        m = mass[k]
        # world inertia of link k about its COM: W = Rₖ Iₖ Rₖᵀ
        for r in range(3):
            for s in range(3):
                acc = 0.0
                for u in range(3):
                    for w in range(3):
                        acc += R[k, r, u] * inertia[k, u, w] * R[k, s, w]
                W[r, s] = acc
        for i in range(k + 1):
            dx, dy, dz = c[k, 0] - p[i, 0], c[k, 1] - p[i, 1], c[k, 2] - p[i, 2]
            vix = a[i, 1] * dz - a[i, 2] * dy
            viy = a[i, 2] * dx - a[i, 0] * dz
            viz = a[i, 0] * dy - a[i, 1] * dx
            wx = W[0, 0] * a[i, 0] + W[0, 1] * a[i, 1] + W[0, 2] * a[i, 2]
            wy = W[1, 0] * a[i, 0] + W[1, 1] * a[i, 1] + W[1, 2] * a[i, 2]
            wz = W[2, 0] * a[i, 0] + W[2, 1] * a[i, 1] + W[2, 2] * a[i, 2]
            for j in range(i, k + 1):
                ex, ey, ez = c[k, 0] - p[j, 0], c[k, 1] - p[j, 1], c[k, 2] - p[j, 2]
                vjx = a[j, 1] * ez - a[j, 2] * ey
                vjy = a[j, 2] * ex - a[j, 0] * ez
                vjz = a[j, 0] * ey - a[j, 1] * ex
                H[i, j] += m * (vix * vjx + viy * vjy + viz * vjz) + wx * a[j, 0] + wy * a[j, 1] + wz * a[j, 2]
    for i in range(n):
        for j in range(i + 1, n):
            H[j, i] = H[i, j]


@_jit
def _solve_spd(H, b, L, y, x):  # type: ignore[no-untyped-def]
    """x = H⁻¹ b by Cholesky (H symmetric positive definite: the virtual link masses keep it so)."""
    n = b.shape[0]
    for i in range(n):
        for j in range(i + 1):
            s = H[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = math.sqrt(s) if s > 0.0 else math.nan
            else:
                L[i, j] = s / L[j, j]
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@_jit
def _log3(R, out):  # type: ignore[no-untyped-def]
    """log of a rotation (axis·angle, |angle| ≤ π), as pinocchio's log3: the antisymmetric part away from π,
    the quaternion route (2·atan2(|v|, w)) within 1e-2 rad of π, where the antisymmetric part vanishes."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr >= 3.0:
        theta = 0.0
    elif tr <= -1.0:
        theta = math.pi
    else:
        theta = math.acos((tr - 1.0) / 2.0)
    if theta < math.pi - 1e-2:
        t = (theta / math.sin(theta) if theta > 1e-5 else 1.0) / 2.0
        out[0] = t * (R[2, 1] - R[1, 2])
        out[1] = t * (R[0, 2] - R[2, 0])
        out[2] = t * (R[1, 0] - R[0, 1])
        return
    # Shepperd: the largest diagonal term gives a well-conditioned quaternion (x, y, z, w), w ≥ 0.
    i = 0
    if R[1, 1] > R[i, i]:
        i = 1
    if R[2, 2] > R[i, i]:
        i = 2
    j, k = (i + 1) % 3, (i + 2) % 3
    s = math.sqrt(max(R[i, i] - R[j, j] - R[k, k] + 1.0, 0.0)) * 2.0
    qv = np.empty(3)
    qv[i] = 0.25 * s
    qv[j] = (R[j, i] + R[i, j]) / s
    qv[k] = (R[k, i] + R[i, k]) / s
    w = (R[k, j] - R[j, k]) / s
    if w < 0.0:
        w = -w
        qv[0], qv[1], qv[2] = -qv[0], -qv[1], -qv[2]
    nv = math.sqrt(qv[0] * qv[0] + qv[1] * qv[1] + qv[2] * qv[2])
    angle = 2.0 * math.atan2(nv, w)
    for r in range(3):
        out[r] = qv[r] / nv * angle


@_jit
def paper_iterate(  # type: ignore[no-untyped-def]
    q, R_target, p_target, kp_t, kp_r, max_p, max_r, half_dt2, iterations,
    pR, pp, axis, mass, com, inertia, tR, tp,
    R, p, a, c, H, L, tau, ddq, y, J, J0, R_tcp, p_tcp, R0, p0, f, e_r, out,
):
    """`iterations` steps of the paper variant from q (updated in place): f = K_P e (Eq. 13, clamped norms),
    q̈ = H⁻¹Jᵀf (Eq. 10), q ← q + ½ q̈ dt² (each step from rest, Eqs. 11–12). Keeps the first step's TCP pose
    and Jacobian, the first error norms (out) and the last Jacobian and force."""
    n = q.shape[0]
    Rerr = np.empty((3, 3))
    for it in range(iterations):
        _forward(q, pR, pp, axis, tR, tp, R, p, a, R_tcp, p_tcp)
        _jacobian(p, a, p_tcp, J)
        ex, ey, ez = p_target[0] - p_tcp[0], p_target[1] - p_tcp[1], p_target[2] - p_tcp[2]
        for r in range(3):  # R_target · R_tcpᵀ
            for s in range(3):
                Rerr[r, s] = R_target[r, 0] * R_tcp[s, 0] + R_target[r, 1] * R_tcp[s, 1] + R_target[r, 2] * R_tcp[s, 2]
        _log3(Rerr, e_r)
        n_p = math.sqrt(ex * ex + ey * ey + ez * ez)
        n_r = math.sqrt(e_r[0] * e_r[0] + e_r[1] * e_r[1] + e_r[2] * e_r[2])
        if it == 0:
            out[0], out[1] = n_p, n_r
            for r in range(3):
                p0[r] = p_tcp[r]
                for s in range(3):
                    R0[r, s] = R_tcp[r, s]
            for r in range(6):
                for s in range(n):
                    J0[r, s] = J[r, s]
        c_p = kp_t if n_p <= max_p else kp_t * max_p / n_p  # clamp |e|, keep its direction
        c_r = kp_r if n_r <= max_r else kp_r * max_r / n_r
        f[0], f[1], f[2] = c_p * ex, c_p * ey, c_p * ez
        f[3], f[4], f[5] = c_r * e_r[0], c_r * e_r[1], c_r * e_r[2]
        for j in range(n):
            acc = 0.0
            for r in range(6):
                acc += J[r, j] * f[r]
            tau[j] = acc
        _mass_matrix(R, p, a, mass, com, inertia, c, H)
        _solve_spd(H, tau, L, y, ddq)
        for j in range(n):
            q[j] += ddq[j] * half_dt2


@_jit
def fk_jacobian(q, pR, pp, axis, tR, tp, R, p, a, R_tcp, p_tcp, J):  # type: ignore[no-untyped-def]
    """TCP pose (into R_tcp, p_tcp) and its LOCAL_WORLD_ALIGNED Jacobian (into J) at q."""
    _forward(q, pR, pp, axis, tR, tp, R, p, a, R_tcp, p_tcp)
    _jacobian(p, a, p_tcp, J)


@_jit
def joint_acceleration(q, tau_in, pR, pp, axis, tR, tp, mass, com, inertia,  # type: ignore[no-untyped-def]
                       R, p, a, c, H, L, y, R_tcp, p_tcp, ddq):
    """q̈ = H(q)⁻¹ τ (Eq. 10; zero velocity and gravity: what `pin.aba` gives on the virtual model)."""
    _forward(q, pR, pp, axis, tR, tp, R, p, a, R_tcp, p_tcp)
    _mass_matrix(R, p, a, mass, com, inertia, c, H)
    _solve_spd(H, tau_in, L, y, ddq)


@_jit
def log3(R, out):  # type: ignore[no-untyped-def]
    """Public entry of the kernel's log3 (tests compare it with `pin.log3`)."""
    _log3(R, out)


class CompiledChain:
    """A `SerialChain` with its work arrays: the kernel's entry points with the constants bound.

    Construction calls every entry point once (compiles them, or loads numba's on-disk cache), so the first
    control cycle does not pay for it."""

    def __init__(self, chain: SerialChain) -> None:
        self.chain = chain
        self.w = KernelWork(chain.nq)
        q = np.zeros(chain.nq)
        self.iterate(q, pin.SE3.Identity(), 1.0, 1.0, 1.0, 1.0, 0.1, 1)
        self.joint_acceleration(np.zeros(chain.nq), np.zeros(chain.nq))
        self.fk_jacobian(q)

    def iterate(
        self, q: np.ndarray, base_T_target: pin.SE3, kp_t: float, kp_r: float, max_p: float, max_r: float,
        half_dt2: float, iterations: int,
    ) -> None:
        """Run the paper variant in place on `q` (float64, contiguous); results in `self.w`. Scalars are cast so
        that one compiled signature serves every call (an int gain from a TOML file would otherwise compile a
        second specialisation in the middle of a control loop)."""
        ch, w = self.chain, self.w
        paper_iterate(
            q, np.ascontiguousarray(base_T_target.rotation), np.ascontiguousarray(base_T_target.translation),
            float(kp_t), float(kp_r), float(max_p), float(max_r), float(half_dt2), int(iterations),  # one signature
            ch.placement_R, ch.placement_p, ch.axis, ch.mass, ch.com, ch.inertia, ch.tcp_R, ch.tcp_p,
            w.R, w.p, w.a, w.c, w.H, w.L, w.tau, w.ddq, w.y, w.J, w.J0, w.R_tcp, w.p_tcp, w.R0, w.p0, w.f, w.e_r,
            w.out,
        )

    def joint_acceleration(self, q: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """q̈ = H⁻¹ τ at q (a new array)."""
        ch, w = self.chain, self.w
        ddq = np.empty(ch.nq)
        joint_acceleration(
            np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(tau, dtype=float), ch.placement_R,
            ch.placement_p, ch.axis, ch.tcp_R, ch.tcp_p, ch.mass, ch.com, ch.inertia, w.R, w.p, w.a, w.c, w.H, w.L,
            w.y, w.R_tcp, w.p_tcp, ddq,
        )
        return ddq

    def fk_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(R_tcp, p_tcp, J) at q (new arrays)."""
        ch, w = self.chain, self.w
        R_tcp, p_tcp, J = np.empty((3, 3)), np.empty(3), np.empty((6, ch.nq))
        fk_jacobian(np.ascontiguousarray(q, dtype=float), ch.placement_R, ch.placement_p, ch.axis, ch.tcp_R,
                    ch.tcp_p, w.R, w.p, w.a, R_tcp, p_tcp, J)
        return R_tcp, p_tcp, J


def warm_cache(n: int = 6) -> None:
    """Compile every kernel into numba's on-disk cache (scripts/bootstrap calls it once); the types are those
    of any chain, the constants of this synthetic n-joint one do not matter. (The joint limiter's kernel
    compiles when a `JointLimiter` is built: `VfdmSolver` builds one.)"""
    eye = np.tile(np.eye(3), (n, 1, 1))
    CompiledChain(SerialChain(
        placement_R=eye, placement_p=np.tile([0.0, 0.0, 0.1], (n, 1)), axis=np.tile([0.0, 0.0, 1.0], (n, 1)),
        mass=np.ones(n), com=np.zeros((n, 3)), inertia=eye.copy(), tcp_R=np.eye(3), tcp_p=np.zeros(3),
    ))
