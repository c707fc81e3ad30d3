"""Gravity-gradient attitude dynamics of N rigid satellites (paper eqs. 4–7), with the frames made explicit.

Formulation (see docs/ods.md and docs/physics.md, Attitude):

- ℂ = rotation matrix of the body relative to R (maps body coordinates to R coordinates), from the
  quaternion q = q_R_body (x, y, z, w). Row 1 of ℂ is the radial unit vector r̂ in body axes, row 3 the
  orbit normal ĥ in body axes.
- ω in Euler's equations (4)–(6) is the body rate relative to the **inertial** frame, body axes:
  I ω̇ = (Iω) × ω + 3Ω² r̂ × (I r̂) + T  (the gravity-gradient term is eqs. 4–6's 3ℂ₁ⱼℂ₁ₖΩ²).
- The quaternion of the body relative to **R** is driven by the relative rate
  ω_rel = ω − Ω ĥ = ω − Ω (ℂ₃₁, ℂ₃₂, ℂ₃₃):  q̇ = ½ q ⊗ (ω_rel, 0)  (eq. 7 with ω_rel).
  Eq. (7) read literally (driven by ω) makes a body that is at rest in the lab (ω_rel = 0, so ω = Ωĥ)
  turn at Ω in R: 10° of pitch would read 100° after a quarter orbit. "At rest in R" is ω_rel = 0.

Integrator (`AttitudePropagator`): classical RK4 at a fixed step on the state [q, ω, r̂, ĝ, ĥ] where the
three rows of ℂ (ĝ = along-track in body axes) ride along as auxiliary states (ṙ = r̂ × ω_rel). That makes
the right-hand side a fixed bilinear form, evaluated for all N satellites with one gather–multiply–reduce
(allocation-free, bit-for-bit independent of N). After every step q is renormalised and the rows of ℂ are
recomputed from q, so q is the one source of truth. The readable reference form is `attitude_rhs`. The step
runs compiled (numba: one call instead of ≈ 40 small numpy operations per step; the same operations in the
same order).
"""

from __future__ import annotations

import numba
import numpy as np

# ------------------------------------------------------------------ plain vectorised helpers


def box_inertia(mass_kg: float, size_m: np.ndarray) -> np.ndarray:
    """Principal inertias (3,) [kg·m²] of a uniform box of `mass_kg` [kg] and edges `size_m` (3,) [m].

    I_x = m(b² + c²)/12 etc. for edges (a, b, c) along body x, y, z; 1 kg 0.2×0.2×0.1 m → 4.1667e-3,
    4.1667e-3, 6.6667e-3 kg·m² (docs/physics.md).
    """
    size = np.asarray(size_m, dtype=float)
    if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0.0):
        raise ValueError(f"size_m must be 3 finite edges > 0 m, got {size_m!r}")
    if not np.isfinite(mass_kg) or mass_kg <= 0.0:
        raise ValueError(f"mass_kg must be finite and > 0 kg, got {mass_kg!r}")
    sq = size**2
    return mass_kg / 12.0 * np.array([sq[1] + sq[2], sq[0] + sq[2], sq[0] + sq[1]])


def quaternion_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) x, y, z, w (pinocchio's convention).

    Batched, since pinocchio's `Quaternion.matrix()` takes one quaternion at a time.
    """
    q = np.asarray(q_xyzw, dtype=float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty((*q.shape[:-1], 3, 3))
    m[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    m[..., 0, 1] = 2.0 * (x * y - z * w)
    m[..., 0, 2] = 2.0 * (x * z + y * w)
    m[..., 1, 0] = 2.0 * (x * y + z * w)
    m[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    m[..., 1, 2] = 2.0 * (y * z - x * w)
    m[..., 2, 0] = 2.0 * (x * z - y * w)
    m[..., 2, 1] = 2.0 * (y * z + x * w)
    m[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return m


def _rows(q_R_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Radial r̂ = ℂ row 1 and orbit normal ĥ = ℂ row 3, in body axes (..., 3)."""
    c = quaternion_to_matrix(q_R_body)
    return c[..., 0, :], c[..., 2, :]


def relative_to_inertial_rate(q_R_body: np.ndarray, omega_rel: np.ndarray, omega: float) -> np.ndarray:
    """ω = ω_rel + Ω·(ℂ₃₁, ℂ₃₂, ℂ₃₃) [rad/s], body axes: the inertial rate of a body with rate ω_rel in R."""
    _, h = _rows(q_R_body)
    return np.asarray(omega_rel, dtype=float) + omega * h


def inertial_to_relative_rate(q_R_body: np.ndarray, omega_inertial: np.ndarray, omega: float) -> np.ndarray:
    """ω_rel = ω − Ω·(ℂ₃₁, ℂ₃₂, ℂ₃₃) [rad/s], body axes: body rate relative to R (0 = at rest in the lab)."""
    _, h = _rows(q_R_body)
    return np.asarray(omega_inertial, dtype=float) - omega * h


def gravity_gradient_torque(q_R_body: np.ndarray, inertia_kgm2: np.ndarray, omega: float) -> np.ndarray:
    """Gravity-gradient torque 3Ω² r̂ × (I r̂) [N·m] in body axes (..., 3) (the ℂ₁ⱼℂ₁ₖ terms of eqs. 4–6)."""
    r, _ = _rows(q_R_body)
    return 3.0 * omega**2 * np.cross(r, np.asarray(inertia_kgm2, dtype=float) * r)


def quaternion_rate(q_xyzw: np.ndarray, rate_body: np.ndarray) -> np.ndarray:
    """q̇ = ½ q ⊗ (ω, 0) (..., 4): eq. (7)'s matrix, for a body-axes rate [rad/s]."""
    q = np.asarray(q_xyzw, dtype=float)
    w = np.asarray(rate_body, dtype=float)
    qv, qw = q[..., :3], q[..., 3:]
    out = np.empty(np.broadcast_shapes(q.shape, (*w.shape[:-1], 4)))
    out[..., :3] = 0.5 * (qw * w + np.cross(qv, w))
    out[..., 3] = -0.5 * np.sum(qv * w, axis=-1)
    return out


def attitude_rhs(
    q_R_body: np.ndarray,
    omega_inertial: np.ndarray,
    inertia_kgm2: np.ndarray,
    omega: float,
    torque_body: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(q̇, ω̇) of eqs. (4)–(6) and eq. (7) driven by ω_rel: the readable reference form.

    q_R_body (..., 4) xyzw; omega_inertial ω (..., 3) [rad/s] body axes; inertia (..., 3) [kg·m²];
    omega Ω [rad/s]; torque_body T (..., 3) [N·m] (default 0).
    """
    w = np.asarray(omega_inertial, dtype=float)
    inertia = np.asarray(inertia_kgm2, dtype=float)
    t = np.zeros_like(w) if torque_body is None else np.asarray(torque_body, dtype=float)
    w_dot = (np.cross(inertia * w, w) + gravity_gradient_torque(q_R_body, inertia, omega) + t) / inertia
    q_dot = quaternion_rate(q_R_body, inertial_to_relative_rate(q_R_body, w, omega))
    return q_dot, w_dot


def attitude_energy_integral(
    q_R_body: np.ndarray, omega_inertial: np.ndarray, inertia_kgm2: np.ndarray, omega: float
) -> np.ndarray:
    """Jacobi-type integral E = ½ω_relᵀIω_rel + (3/2)Ω² r̂ᵀIr̂ − ½Ω² ĥᵀIĥ [J] (...,), conserved torque-free.

    Holds for the gravity-gradient motion on a circular orbit (docs/physics.md); at Ω = 0 it is the kinetic energy.
    """
    inertia = np.asarray(inertia_kgm2, dtype=float)
    r, h = _rows(q_R_body)
    w_rel = np.asarray(omega_inertial, dtype=float) - omega * h
    return (
        0.5 * np.sum(inertia * w_rel**2, axis=-1)
        + 1.5 * omega**2 * np.sum(inertia * r**2, axis=-1)
        - 0.5 * omega**2 * np.sum(inertia * h**2, axis=-1)
    )


# ------------------------------------------------------------------ the batched RK4 integrator

# Column layout of the per-satellite work row (state first, then inputs and a constant 1).
_Q, _W, _R, _G, _H = 0, 4, 7, 10, 13  # q (xyzw), ω inertial, ℂ rows 1..3 (body axes)
_STATE = 16
_TB, _TR, _ONE = 16, 19, 22  # torque in body axes, torque in R axes [N·m], constant 1
_WIDTH = 23
_TERMS = 6  # max bilinear terms of one derivative
_CYCLIC = ((0, 1, 2), (1, 2, 0), (2, 0, 1))
# q ⊗ (v, 0): component i gets Σₖ sign · q[j] · v[k], listed as (j, sign) for k = 0, 1, 2 (eq. 7).
_QUAT_PRODUCT = (
    ((3, 1.0), (2, -1.0), (1, 1.0)),
    ((2, 1.0), (3, 1.0), (0, -1.0)),
    ((1, -1.0), (0, 1.0), (3, 1.0)),
    ((0, -1.0), (1, -1.0), (2, -1.0)),
)


def _rhs_terms(inertia: np.ndarray, omega: float) -> list[list[tuple[int, int, float]]]:
    """Bilinear terms (col a, col b, coefficient) of each of the 16 state derivatives, one satellite."""
    terms: list[list[tuple[int, int, float]]] = []
    for i in range(4):  # q̇ = ½ q ⊗ (ω − Ω ĥ)
        row = []
        for k, (j, sign) in enumerate(_QUAT_PRODUCT[i]):
            row.append((_Q + j, _W + k, 0.5 * sign))
            row.append((_Q + j, _H + k, -0.5 * omega * sign))
        terms.append(row)
    for i, b, c in _CYCLIC:  # eqs. (4)–(6), torque in body axes and torque in R axes (ℂᵀ T_R)
        k_i = (inertia[c] - inertia[b]) / inertia[i]
        terms.append(
            [
                (_R + b, _R + c, 3.0 * omega**2 * k_i),
                (_W + b, _W + c, -k_i),
                (_TB + i, _ONE, 1.0 / inertia[i]),
                (_TR + 0, _R + i, 1.0 / inertia[i]),
                (_TR + 1, _G + i, 1.0 / inertia[i]),
                (_TR + 2, _H + i, 1.0 / inertia[i]),
            ]
        )
    for base in (_R, _G, _H):  # v̇ = v × ω_rel for a vector fixed in R, in body axes
        for _i, b, c in _CYCLIC:
            row = [(base + b, _W + c, 1.0), (base + c, _W + b, -1.0)]
            if base != _H:  # ĥ × ĥ = 0
                row += [(base + b, _H + c, -omega), (base + c, _H + b, omega)]
            terms.append(row)
    return terms


def _matrix_terms() -> list[list[tuple[int, int, float]]]:
    """Terms of the 9 entries of ℂ (rows r̂, ĝ, ĥ) from q: 1 − 2(y²+z²), 2(xy − zw), ..."""
    x, y, z, w, one = 0, 1, 2, 3, _ONE
    return [
        [(one, one, 1.0), (y, y, -2.0), (z, z, -2.0)],
        [(x, y, 2.0), (z, w, -2.0)],
        [(x, z, 2.0), (y, w, 2.0)],
        [(x, y, 2.0), (z, w, 2.0)],
        [(one, one, 1.0), (x, x, -2.0), (z, z, -2.0)],
        [(y, z, 2.0), (x, w, -2.0)],
        [(x, z, 2.0), (y, w, -2.0)],
        [(y, z, 2.0), (x, w, 2.0)],
        [(one, one, 1.0), (x, x, -2.0), (y, y, -2.0)],
    ]


class _BilinearKernel:
    """out[i, n] = Σₜ c[t,i,n] · src[a[t,i], n] · src[b[t,i], n]: fixed term order, preallocated.

    Component-major buffers (src (width, N), out (n_out, N)) in flat index arrays; the sum over terms runs in
    the same order for every satellite, so results do not depend on N.
    """

    def __init__(self, per_sat_terms: list[list[list[tuple[int, int, float]]]], n_terms: int) -> None:
        n, n_out = len(per_sat_terms), len(per_sat_terms[0])
        a = np.zeros((n_terms, n_out, n), dtype=np.intp)
        b = np.zeros((n_terms, n_out, n), dtype=np.intp)
        c = np.zeros((n_terms, n_out, n))
        for s, rows in enumerate(per_sat_terms):
            for i, row in enumerate(rows):
                for t, (ja, jb, coef) in enumerate(row):
                    a[t, i, s], b[t, i, s], c[t, i, s] = ja, jb, coef
        sats = np.arange(n, dtype=np.intp)[None, None, :]
        self.a = (a * n + sats).reshape(-1)
        self.b = (b * n + sats).reshape(-1)
        self.c = c.reshape(-1)
        self.size = n_out * n

    def apply(self, src_flat: np.ndarray, out: np.ndarray) -> None:
        """Evaluate into `out` (n_out, N) (contiguous)."""
        _bilinear(src_flat, self.a, self.b, self.c, out.reshape(-1))


_jit = numba.njit(cache=True, error_model="numpy")


@_jit
def _bilinear(src, a, b, c, out):  # type: ignore[no-untyped-def]
    """out[j] = Σₜ (src[a[t·m+j]] · src[b[t·m+j]]) · c[t·m+j], t ascending (m = out.size)."""
    m = out.shape[0]
    nt = c.shape[0] // m
    for j in range(m):
        acc = (src[a[j]] * src[b[j]]) * c[j]
        for t in range(1, nt):
            i = t * m + j
            acc = acc + (src[a[i]] * src[b[i]]) * c[i]
        out[j] = acc


@_jit
def _renormalise(s_flat, n, q_off, ma, mb, mc, c_out):  # type: ignore[no-untyped-def]
    """q ← q/|q| for every satellite, then the rows of ℂ from q (into `c_out`, a view of the state)."""
    for k in range(n):
        q0, q1, q2, q3 = (s_flat[q_off + k], s_flat[q_off + n + k], s_flat[q_off + 2 * n + k],
                          s_flat[q_off + 3 * n + k])
        norm = np.sqrt(((q0 * q0 + q1 * q1) + q2 * q2) + q3 * q3)
        s_flat[q_off + k] = q0 / norm
        s_flat[q_off + n + k] = q1 / norm
        s_flat[q_off + 2 * n + k] = q2 / norm
        s_flat[q_off + 3 * n + k] = q3 / norm
    _bilinear(s_flat, ma, mb, mc, c_out)


@_jit
def _rk4(s_flat, u_flat, m, k, h, w, ra, rb, rc):  # type: ignore[no-untyped-def]
    """One classical RK4 step of the first m entries (the state) of s_flat; u_flat is the stage point (its
    inputs already set); k (4, m) the stage derivatives; w the four weights h/6, h/3, h/3, h/6."""
    for j in range(m):
        u_flat[j] = s_flat[j]
    _bilinear(u_flat, ra, rb, rc, k[0])
    for st in range(1, 4):
        f = h if st == 3 else 0.5 * h
        for j in range(m):
            u_flat[j] = s_flat[j] + k[st - 1, j] * f
        _bilinear(u_flat, ra, rb, rc, k[st])
    w0, w1, w2, w3 = w[0], w[1], w[2], w[3]
    for j in range(m):
        s_flat[j] = s_flat[j] + (((k[0, j] * w0 + k[1, j] * w1) + k[2, j] * w2) + k[3, j] * w3)


class AttitudePropagator:
    """RK4 at a fixed step of N satellites' attitude, eqs. (4)–(7) with ω_rel in eq. (7) (module docstring).

    State: q_R_body (N, 4) xyzw and ω (N, 3) [rad/s] inertial rate in body axes. Torques are held constant
    over a step, in body axes (`torque_body`) and/or in R axes (`torque_R`, rotated with the body inside
    the step). Deterministic; a batch gives bit-for-bit the results of single-satellite runs.
    """

    def __init__(self, inertia_kgm2: np.ndarray, omega: float, step_s: float) -> None:
        """inertia_kgm2 (N, 3) principal [kg·m²] > 0; omega Ω [rad/s] ≥ 0; step_s [s] > 0."""
        inertia = np.array(inertia_kgm2, dtype=float)
        if inertia.ndim != 2 or inertia.shape[1] != 3 or inertia.shape[0] < 1:
            raise ValueError(f"inertia_kgm2 must have shape (N, 3), N ≥ 1, got {inertia.shape}")
        if not np.all(np.isfinite(inertia)) or np.any(inertia <= 0.0):
            raise ValueError(f"principal inertias must be finite and > 0 kg·m², got {inertia.tolist()}")
        if not (np.isfinite(omega) and omega >= 0.0):
            raise ValueError(f"omega must be finite and >= 0 rad/s, got {omega!r}")
        if not (np.isfinite(step_s) and step_s > 0.0):
            raise ValueError(f"step_s must be finite and > 0 s, got {step_s!r}")
        n = inertia.shape[0]
        self.n = n
        self.omega = float(omega)
        self.step_s = float(step_s)
        self.inertia = inertia
        self._rhs = _BilinearKernel([_rhs_terms(i, self.omega) for i in inertia], _TERMS)
        self._mat = _BilinearKernel([_matrix_terms()] * n, 3)
        # component-major work rows (_WIDTH, N): accepted state + inputs, and the RK stage point + inputs
        self._s = np.zeros((_WIDTH, n))
        self._u = np.zeros((_WIDTH, n))
        self._s[_ONE] = 1.0
        self._u[_ONE] = 1.0
        self._s_flat, self._u_flat = self._s.reshape(-1), self._u.reshape(-1)
        self._u_tb, self._u_tr = self._u[_TB : _TB + 3], self._u[_TR : _TR + 3]
        self._k = np.empty((4, _STATE * n))
        h = self.step_s
        self._weights = np.array([h / 6.0, h / 3.0, h / 3.0, h / 6.0])
        self._c_flat = self._s_flat[_R * n : (_H + 3) * n]  # the rows of ℂ, a view of the state
        # compile (or load from numba's cache) now, on scratch copies, not in the first step of a live loop
        r = self._rhs
        _rk4(self._s_flat.copy(), self._u_flat.copy(), _STATE * n, self._k.copy(), self.step_s, self._weights,
             r.a, r.b, r.c)

    def reset(self, q_R_body: np.ndarray, omega_inertial: np.ndarray) -> None:
        """Set the state: q_R_body (N, 4) xyzw (normalised here), ω (N, 3) [rad/s] inertial, body axes."""
        q = np.asarray(q_R_body, dtype=float)
        w = np.asarray(omega_inertial, dtype=float)
        if q.shape != (self.n, 4) or w.shape != (self.n, 3):
            raise ValueError(f"need q ({self.n}, 4) and ω ({self.n}, 3), got {q.shape}, {w.shape}")
        norms = np.linalg.norm(q, axis=1)
        if not (np.all(np.isfinite(norms)) and np.all(norms > 0.0) and np.all(np.isfinite(w))):
            raise ValueError("q must be finite non-zero quaternions and ω finite")
        self._s[_Q : _Q + 4] = (q / norms[:, None]).T
        self._s[_W : _W + 3] = w.T
        self._sync_matrix()

    def step(self, torque_body: np.ndarray | None = None, torque_R: np.ndarray | None = None) -> None:
        """Advance one step with torques (N, 3) [N·m] held constant (body axes and/or R axes; None = 0)."""
        if torque_body is None:
            self._u_tb.fill(0.0)
        else:
            np.copyto(self._u_tb, torque_body.T)
        if torque_R is None:
            self._u_tr.fill(0.0)
        else:
            np.copyto(self._u_tr, torque_R.T)
        self._advance()

    def _advance(self) -> None:
        """One classical RK4 step with the inputs already in the stage buffer."""
        r = self._rhs
        _rk4(self._s_flat, self._u_flat, _STATE * self.n, self._k, self.step_s, self._weights, r.a, r.b, r.c)
        self._sync_matrix()

    def _sync_matrix(self) -> None:
        """Renormalise q and recompute the rows of ℂ from it (q is the source of truth)."""
        m = self._mat
        _renormalise(self._s_flat, self.n, _Q * self.n, m.a, m.b, m.c, self._c_flat)

    @property
    def quaternion_xyzw(self) -> np.ndarray:
        """q_R_body (N, 4) x, y, z, w, unit (a copy)."""
        return self._s[_Q : _Q + 4].T.copy()

    @property
    def angular_velocity(self) -> np.ndarray:
        """ω (N, 3) [rad/s]: inertial body rate in body axes (a copy)."""
        return self._s[_W : _W + 3].T.copy()

    @property
    def rotation_R_body(self) -> np.ndarray:
        """ℂ (N, 3, 3): body → R rotation matrices, consistent with the quaternion (a copy)."""
        return self._s[_R : _H + 3].T.reshape(self.n, 3, 3).copy()

    def rows(self) -> list[tuple[list[float], list[float]]]:
        """Per satellite, plain floats: (q_R_body xyzw, body rate relative to R in R axes ℂ·ω_rel), ω_rel = ω − Ω ĥ
        elementwise as `relative_rate_body`, each row of ℂ·ω_rel summed left to right (`snapshot` uses these)."""
        s = self._s[: _H + 3].tolist()
        om = self.omega
        out = []
        for n in range(self.n):
            w0, w1, w2 = (s[_W + j][n] - om * s[_H + j][n] for j in range(3))
            c = [s[_R + k][n] for k in range(9)]
            out.append(([s[_Q + k][n] for k in range(4)],
                        [c[0] * w0 + c[1] * w1 + c[2] * w2, c[3] * w0 + c[4] * w1 + c[5] * w2,
                         c[6] * w0 + c[7] * w1 + c[8] * w2]))
        return out

    @property
    def relative_rate_body(self) -> np.ndarray:
        """ω_rel = ω − Ω ĥ (N, 3) [rad/s]: body rate relative to R, body axes."""
        return (self._s[_W : _W + 3] - self.omega * self._s[_H : _H + 3]).T.copy()


def warm_cache() -> None:
    """Compile the integrator's kernels into numba's on-disk cache (scripts/bootstrap calls it once)."""
    AttitudePropagator(np.ones((1, 3)), 1e-3, 1e-3).step()
