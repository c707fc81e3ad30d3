"""Clohessy–Wiltshire translation (paper eqs. 1–3), solved exactly.

State per satellite: [x y z ẋ ẏ ż] in the rotating frame R (x radial away from Earth, y along-track,
z orbit normal) [m, m/s]; input: acceleration a = F/m in R axes [m/s²].

The CW system is linear with constant coefficients, so a force held constant over a step has an exact
discretisation

    s_{k+1} = Φ(Δt) s_k + Γ(Δt) a_k,   Φ(t) = e^{At},   Γ(t) = ∫₀ᵗ e^{Aσ} dσ · B,

with Φ the classical closed-form state-transition matrix and Γ its integral (closed form below).
This is exact (to round-off) for any Δt, better than any Runge–Kutta scheme for piecewise-constant
forces. The closed forms are written with θ = ΩΔt and the entire functions sin θ/θ, (1−cos θ)/θ²,
(θ−sin θ)/θ³ so they are accurate for tiny θ (θ ≈ 1e-6 at a 1 ms step) and valid for Ω = 0.
Steps are taken in increment form, s ← s + [Φ − I | Γ][s; a], so the ~1e-12 diagonal parts of Φ(1 ms)
keep full precision over millions of steps (docs/ods.md: 2e-11 m after a 6e6-step orbit).
"""

from __future__ import annotations

import math

import numpy as np

_SERIES_LIMIT = 0.5
"""|θ| below which (θ − sin θ)/θ³ is summed as its Taylor series (direct formula cancels) [rad]."""


def _sinc(theta: float) -> float:
    """sin θ / θ, = 1 at θ = 0."""
    return 1.0 if theta == 0.0 else math.sin(theta) / theta


def _versine_ratio(theta: float) -> float:
    """(1 − cos θ)/θ², computed as ½ (sin(θ/2)/(θ/2))² without cancellation."""
    return 0.5 * _sinc(0.5 * theta) ** 2


def _sine_defect_ratio(theta: float) -> float:
    """(θ − sin θ)/θ³; Taylor series to θ¹⁴ for |θ| < 0.5 (truncation < 1e-21)."""
    if abs(theta) < _SERIES_LIMIT:
        t2 = theta * theta
        total = 0.0
        # Σ (−1)^k θ^{2k} / (2k+3)!, k = 7..0, Horner form
        for k in range(7, -1, -1):
            total = total * t2 + (-1.0) ** k / math.factorial(2 * k + 3)
        return total
    return (theta - math.sin(theta)) / theta**3


def _check(omega: float, t: float) -> None:
    if not (math.isfinite(omega) and math.isfinite(t)):
        raise ValueError(f"omega [rad/s] and t [s] must be finite, got {omega!r}, {t!r}")
    if omega < 0.0:
        raise ValueError(f"omega must be >= 0 rad/s, got {omega!r}")


def cw_stm_increment(omega: float, t: float) -> np.ndarray:
    """Φ(t) − I (6, 6), with the small diagonal terms (1 − cos Ωt) computed without cancellation.

    Stepping s ← s + (Φ − I)s keeps the full precision of these ~1e-12 terms at a 1 ms step; storing
    Φ itself would round 1 + 1.5e-12 to ~1e-4 relative and bias a 6e6-step orbit by ~1e-8 m.
    """
    _check(omega, t)
    th = omega * t
    sn = _sinc(th)
    c1 = _versine_ratio(th)
    omc = th * th * c1  # 1 − cos θ, accurate
    s1 = t * sn  # sin(Ωt)/Ω
    omc_n = t * th * c1  # (1 − cos)/Ω
    s3 = _sine_defect_ratio(th)  # (θ − sin)/θ³
    return np.array(
        [
            [3.0 * omc, 0.0, 0.0, s1, 2.0 * omc_n, 0.0],
            [-6.0 * th**3 * s3, 0.0, 0.0, -2.0 * omc_n, t * (4.0 * sn - 3.0), 0.0],
            [0.0, 0.0, -omc, 0.0, 0.0, s1],
            [3.0 * omega * th * sn, 0.0, 0.0, -omc, 2.0 * th * sn, 0.0],
            [-6.0 * omega * th * th * c1, 0.0, 0.0, -2.0 * th * sn, -4.0 * omc, 0.0],
            [0.0, 0.0, -omega * th * sn, 0.0, 0.0, -omc],
        ]
    )


def cw_stm(omega: float, t: float) -> np.ndarray:
    """Closed-form CW state-transition matrix Φ(t) (6, 6) for state [x y z ẋ ẏ ż] (eqs. 1–3, F = 0).

    omega: mean motion Ω [rad/s] (0 gives the free particle); t: elapsed time [s].
    """
    return np.eye(6) + cw_stm_increment(omega, t)


def cw_input_matrix(omega: float, t: float) -> np.ndarray:
    """Γ(t) = ∫₀ᵗ Φ(σ) dσ · B (6, 3): response at t to a unit acceleration [m/s²] held over [0, t].

    Exact discretisation of eqs. (1)–(3) with constant F/m: s(t) = Φ(t) s(0) + Γ(t) F/m.
    """
    _check(omega, t)
    th = omega * t
    sn = _sinc(th)
    c1 = _versine_ratio(th)
    s3 = _sine_defect_ratio(th)
    t2 = t * t
    return np.array(
        [
            [t2 * c1, 2.0 * t2 * th * s3, 0.0],
            [-2.0 * t2 * th * s3, t2 * (4.0 * c1 - 1.5), 0.0],
            [0.0, 0.0, t2 * c1],
            [t * sn, 2.0 * t * th * c1, 0.0],
            [-2.0 * t * th * c1, t * (4.0 * sn - 3.0), 0.0],
            [0.0, 0.0, t * sn],
        ]
    )


def cw_rhs(states: np.ndarray, accel: np.ndarray, omega: float) -> np.ndarray:
    """Time derivative of [x y z ẋ ẏ ż] (..., 6) under eqs. (1)–(3) with accel = F/m (..., 3) [m/s²]."""
    s = np.asarray(states, dtype=float)
    a = np.asarray(accel, dtype=float)
    x, z, vx, vy = s[..., 0], s[..., 2], s[..., 3], s[..., 4]
    out = np.empty(np.broadcast_shapes(s.shape, (*a.shape[:-1], 6)))
    out[..., 0:3] = s[..., 3:6]
    out[..., 3] = 3.0 * omega**2 * x + 2.0 * omega * vy + a[..., 0]  # eq. (1)
    out[..., 4] = -2.0 * omega * vx + a[..., 1]  # eq. (2)
    out[..., 5] = -(omega**2) * z + a[..., 2]  # eq. (3)
    return out


def jacobi_integral(states: np.ndarray, omega: float) -> np.ndarray:
    """ẋ²+ẏ²+ż² − 3Ω²x² + Ω²z² [m²/s²] (...,): conserved by force-free CW motion (docs/physics.md)."""
    s = np.asarray(states, dtype=float)
    v2 = np.sum(s[..., 3:6] ** 2, axis=-1)
    return v2 - 3.0 * omega**2 * s[..., 0] ** 2 + omega**2 * s[..., 2] ** 2


class CWStepKernel:
    """out ← state + D · [state; accel] for N satellites, D = [Φ − I | Γ] sparse (6, 9): gather–multiply–reduce.

    Increment form: only the small change is formed by products, so Φ's near-unit diagonal loses nothing.
    Works on transposed, component-major buffers (source (9, N) = [state; accel], out (6, N)) so every
    numpy call sees contiguous memory. Each output is the same fixed-order sum for every satellite, so a
    batch of N gives bit-for-bit the results of N single runs (no BLAS, whose kernels vary with N).
    """

    TERMS = 5  # max structural non-zeros in a row of [Φ − I | Γ]

    def __init__(self, increment: np.ndarray, n: int) -> None:
        cols = np.zeros((self.TERMS, 6), dtype=np.intp)
        coef = np.zeros((self.TERMS, 6))
        for i, pattern in enumerate(_STRUCTURE):
            for t, j in enumerate(pattern):
                cols[t, i] = j
                coef[t, i] = increment[i, j]
        sats = np.arange(n, dtype=np.intp)
        self.index = (cols[:, :, None] * n + sats[None, None, :]).reshape(-1)
        self.coef = np.repeat(coef.reshape(-1), n)
        self.terms = np.empty(self.coef.size)
        self.terms3 = self.terms.reshape(self.TERMS, 6, n)
        self.delta = np.empty((6, n))

    def apply(self, source_flat: np.ndarray, state: np.ndarray, out: np.ndarray) -> None:
        """out (6, N) ← the stepped state.

        source_flat: the C-contiguous (9, N) source [state; accel], flattened; state: its first 6 rows
        (a view, passed in to avoid re-slicing every step); out may be `state` (in place).
        """
        source_flat.take(self.index, out=self.terms, mode="wrap")
        np.multiply(self.terms, self.coef, out=self.terms)
        np.add.reduce(self.terms3, axis=0, out=self.delta)
        np.add(state, self.delta, out=out)


# Column indices (into [x y z ẋ ẏ ż aₓ a_y a_z]) of the structurally non-zero entries of each row of
# [Φ − I | Γ]; the same for every Ω and Δt.
_STRUCTURE: tuple[tuple[int, ...], ...] = (
    (0, 3, 4, 6, 7),
    (0, 3, 4, 6, 7),
    (2, 5, 8),
    (0, 3, 4, 6, 7),
    (0, 3, 4, 6, 7),
    (2, 5, 8),
)


class CWPropagator:
    """Exact CW propagation of N satellites by a fixed step (precomputed Φ(Δt), Γ(Δt)), eqs. (1)–(3).

    `step` is bit-for-bit independent of how many satellites are batched together.
    """

    def __init__(self, omega: float, dt: float) -> None:
        """omega: mean motion Ω [rad/s] (≥ 0); dt: fixed step [s] (> 0)."""
        _check(omega, dt)
        if dt <= 0.0:
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        self.omega = float(omega)
        self.dt = float(dt)
        self._phi = cw_stm(omega, dt)
        self._gamma = cw_input_matrix(omega, dt)
        self._matrix = np.hstack([cw_stm_increment(omega, dt), self._gamma])
        self._kernels: dict[int, CWStepKernel] = {}

    @property
    def phi(self) -> np.ndarray:
        """Φ(dt) (6, 6), a copy."""
        return self._phi.copy()

    @property
    def gamma(self) -> np.ndarray:
        """Γ(dt) (6, 3), a copy."""
        return self._gamma.copy()

    def step(self, states: np.ndarray, accel: np.ndarray) -> np.ndarray:
        """States (N, 6) [m, m/s] after one step dt with accel (N, 3) [m/s²] held constant (exact)."""
        s = np.asarray(states, dtype=float)
        a = np.asarray(accel, dtype=float)
        n = _check_batch(s, a)
        if n not in self._kernels:
            self._kernels[n] = CWStepKernel(self._matrix, n)
        return _apply(self._kernels[n], s, a)

    def propagate(self, states: np.ndarray, accel: np.ndarray, dt: float) -> np.ndarray:
        """States (N, 6) after an arbitrary interval dt [s] ≥ 0 with accel (N, 3) held constant (exact)."""
        if dt == self.dt:
            return self.step(states, accel)
        s = np.asarray(states, dtype=float)
        a = np.asarray(accel, dtype=float)
        n = _check_batch(s, a)
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt must be finite and >= 0 s, got {dt!r}")
        matrix = np.hstack([cw_stm_increment(self.omega, dt), cw_input_matrix(self.omega, dt)])
        return _apply(CWStepKernel(matrix, n), s, a)

    def kernel(self, n_sats: int) -> CWStepKernel:
        """The preallocated in-place kernel for `n_sats` (for allocation-free loops such as the ODS engine).

        kernel.apply(source.reshape(-1), source[:6], out) with source (9, N) = [x y z ẋ ẏ ż aₓ a_y a_z]
        rows and out (6, N); out may be source[:6].
        """
        return CWStepKernel(self._matrix, n_sats)


def _apply(kernel: CWStepKernel, states: np.ndarray, accel: np.ndarray) -> np.ndarray:
    source = np.concatenate([states.T, accel.T])
    out = np.empty((6, states.shape[0]))
    kernel.apply(source.reshape(-1), source[:6], out)
    return out.T.copy()


def _check_batch(states: np.ndarray, accel: np.ndarray) -> int:
    if states.ndim != 2 or states.shape[1] != 6:
        raise ValueError(f"states must have shape (N, 6), got {states.shape}")
    if accel.shape != (states.shape[0], 3):
        raise ValueError(f"accel must have shape ({states.shape[0]}, 3), got {accel.shape}")
    return states.shape[0]
