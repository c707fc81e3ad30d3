"""Predicted feed-forward for isochronous tracking: what the controller commands so the mockup is where the
satellite is *now*, despite the servo lag and the VFDM's own convergence (issue 17; pure, no I/O, no clock).

Three pieces, each from a model, none tuned to a simulator:

1. **Prediction** of the target at the control instant from the newest state and its derivatives (the ODS
   publishes its acceleration under the current wrench; `orbitemu track` takes it from the trajectory):
   p̂ = p + v·h + ½a·h², v̂ = v + a·h, R̂ = exp3(ω·h + ½α·h²)·R, ω̂ = ω + α·h, h = the state's age. Exact for a
   constant acceleration; what it cannot know is a wrench that has not happened yet (a contact starting after
   the state was computed): that shows up at the next state, one ODS period later.
2. **Servo inverse.** Each joint of a position-servoed arm follows its set-point through a low-pass filter.
   The identified model (`ServoModel`, `orbitemu identify`) is the second-order one
   q_set = q + a₁·q̇ + a₂·q̈  (transfer function q/q_set = 1/(1 + a₁s + a₂s²); a₁ is the ramp-following lag).
   Commanding q_set from the predicted motion makes the servo's output the prediction itself. The controller
   applies it in Cartesian space, p_cmd = p̂ + a₁·v̂ + a₂·â and R_cmd = exp3(a₁·ω̂ + a₂·α̂)·R̂ (the joint map's
   curvature enters at a₂·J̇q̇: ≈ 0.03 mm at 0.25 m/s on a UR10e, neglected). With a₂ = ½a₁² this is "the pose
   at t + a₁"; the servo's true a₂ (≈ τ/gain) differs from ½a₁² by ≈ 5 ms², i.e. 3 mm at 0.6 m/s².
3. **VFDM convergence.** The paper's VFDM starts every cycle from the measured joints and, per internal step,
   closes the fraction c = ½·s·K_P·dt² of the error (Eqs. 11–13, decoupled unit-mass task space, Eq. 12); after
   N steps the fraction ρ = (1 − c)^N is left. Table 1's rotation gain leaves ρ_rot = 0.36 — the set-point then
   trails the command by 0.36 of the servo lag offset, i.e. 1° at 0.5 rad/s. The controller hands the VFDM the
   error scaled by 1/(1 − ρ) (per part, translation and rotation), so the solver lands on the command; with
   ρ ≈ 0 (Table 1's translation: 1e-15) nothing changes. Only where ρ is a contraction (|ρ| ≤ `MAX_RESIDUAL`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import pinocchio as pin

from services.core.vfdm_kernel import log3

#: Largest per-cycle residual fraction the convergence feed-forward compensates (above: gain ≤ 10, slow
#: solver settings such as cartesian_controllers' dt = 0.02 s — scaling would only amplify noise).
MAX_RESIDUAL = 0.9
#: Bounds of an identified servo model [s], [s²] (UR servoJ: lookahead 0.03–0.2 s, gain 100–2000).
MAX_LAG_S = 0.5
MAX_LAG2_S2 = 0.1


@dataclass(frozen=True)
class ServoModel:
    """The joint servo's lag model q_set = q + lag_s·q̇ + lag2_s2·q̈ (module docstring, item 2).

    Attributes:
        lag_s: a₁, the ramp-following lag [s] (sim robot, servoJ lookahead 0.1 s and gain 300: ≈ 0.102 s).
        lag2_s2: a₂, the second-order coefficient [s²] (two first-order stages τ₁, τ₂: τ₁·τ₂).
    """

    lag_s: float
    lag2_s2: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lag_s) and 0.0 <= self.lag_s <= MAX_LAG_S):
            raise ValueError(f"ServoModel.lag_s must be in [0, {MAX_LAG_S}] s, got {self.lag_s!r}")
        if not (math.isfinite(self.lag2_s2) and -MAX_LAG2_S2 <= self.lag2_s2 <= MAX_LAG2_S2):
            raise ValueError(f"ServoModel.lag2_s2 must be in [-{MAX_LAG2_S2}, {MAX_LAG2_S2}] s², got {self.lag2_s2!r}")


def residual_fraction(gain: float, error_scale: float, internal_dt_s: float, iterations: int) -> float:
    """ρ = (1 − ½·s·K_P·dt²)^N: the fraction of an error the paper-variant VFDM leaves after one cycle (signed)."""
    c = 0.5 * error_scale * gain * internal_dt_s * internal_dt_s
    return (1.0 - c) ** int(iterations)


def convergence_gain(rho: float) -> float:
    """1/(1 − ρ) where |ρ| ≤ `MAX_RESIDUAL` (the solver then lands on the scaled error's target), else 1."""
    if not math.isfinite(rho) or abs(rho) > MAX_RESIDUAL:
        return 1.0
    return 1.0 / (1.0 - rho)


def predict(
    p: np.ndarray, R: np.ndarray, v: np.ndarray, w: np.ndarray, a: np.ndarray, alpha: np.ndarray, h: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(p̂, R̂, v̂, ω̂) `h` seconds after a state (position, rotation, linear/angular velocity and acceleration,
    base axes) at constant acceleration (module docstring, item 1)."""
    hh = 0.5 * h * h
    return p + v * h + a * hh, pin.exp3(w * h + alpha * hh) @ R, v + a * h, w + alpha * h


def servo_command(
    p: np.ndarray, R: np.ndarray, v: np.ndarray, w: np.ndarray, a: np.ndarray, alpha: np.ndarray, servo: ServoModel
) -> pin.SE3:
    """The pose to command so the servo's output is (p, R) moving with (v, ω, a, α): p + a₁v + a₂a and
    exp3(a₁ω + a₂α)·R (module docstring, item 2)."""
    a1, a2 = servo.lag_s, servo.lag2_s2
    return pin.SE3(pin.exp3(w * a1 + alpha * a2) @ R, p + v * a1 + a * a2)


def convergence_target(
    cmd: pin.SE3, p_meas: np.ndarray, R_meas: np.ndarray, k_trans: float, k_rot: float
) -> pin.SE3:
    """The target handed to the VFDM so it lands on `cmd` from the measured TCP (p_meas, R_meas): each part of
    the error scaled by its convergence gain (module docstring, item 3)."""
    p = p_meas + k_trans * (cmd.translation - p_meas) if k_trans != 1.0 else cmd.translation
    if k_rot == 1.0:
        return pin.SE3(cmd.rotation, p)
    return pin.SE3(pin.exp3(k_rot * pin.log3(cmd.rotation @ R_meas.T)) @ R_meas, p)


# ---------------------------------------------------------------------------------------------------------------
# Compiled form (the 500 Hz path): the same formulas in one call, no temporaries
# ---------------------------------------------------------------------------------------------------------------

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def _exp3(r0, r1, r2, out):  # type: ignore[no-untyped-def]
    """Rodrigues' formula: the rotation of the rotation vector (r0, r1, r2) into out (3×3)."""
    th2 = r0 * r0 + r1 * r1 + r2 * r2
    if th2 < 1e-16:  # series: sin θ/θ ≈ 1 − θ²/6, (1 − cos θ)/θ² ≈ ½ − θ²/24
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    out[0, 0] = 1.0 - b * (r1 * r1 + r2 * r2)
    out[1, 1] = 1.0 - b * (r0 * r0 + r2 * r2)
    out[2, 2] = 1.0 - b * (r0 * r0 + r1 * r1)
    out[0, 1] = b * r0 * r1 - a * r2
    out[1, 0] = b * r0 * r1 + a * r2
    out[0, 2] = b * r0 * r2 + a * r1
    out[2, 0] = b * r0 * r2 - a * r1
    out[1, 2] = b * r1 * r2 - a * r0
    out[2, 1] = b * r1 * r2 + a * r0


@_jit
def _matmul3(A, B, out):  # type: ignore[no-untyped-def]
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]


@_jit
def command_kernel(p, R, v, w, a, al, h, a1, a2, conv, R_meas, p_meas, k_t, k_r,  # type: ignore[no-untyped-def]
                   cmd_R, cmd_p, goal_R, goal_p, v_out, w_out, tmp, tmp2, e):
    """Items 1–3 of the module docstring in one call: prediction by `h`, servo inverse (a1, a2) → cmd; with
    `conv` the convergence target from the measured TCP (R_meas, p_meas) with gains k_t, k_r → goal (else
    goal = cmd). Predicted velocities into v_out, w_out. `tmp`, `tmp2` (3×3) and `e` (3) are work arrays."""
    hh = 0.5 * h * h
    for i in range(3):
        v_out[i] = v[i] + a[i] * h
        w_out[i] = w[i] + al[i] * h
    _exp3(w[0] * h + al[0] * hh, w[1] * h + al[1] * hh, w[2] * h + al[2] * hh, tmp)
    _matmul3(tmp, R, tmp2)  # R̂
    _exp3(w_out[0] * a1 + al[0] * a2, w_out[1] * a1 + al[1] * a2, w_out[2] * a1 + al[2] * a2, tmp)
    _matmul3(tmp, tmp2, cmd_R)
    for i in range(3):
        cmd_p[i] = p[i] + v[i] * h + a[i] * hh + v_out[i] * a1 + a[i] * a2
    if not conv:
        for i in range(3):
            goal_p[i] = cmd_p[i]
            for j in range(3):
                goal_R[i, j] = cmd_R[i, j]
        return
    for i in range(3):
        goal_p[i] = p_meas[i] + k_t * (cmd_p[i] - p_meas[i]) if k_t != 1.0 else cmd_p[i]
    if k_r == 1.0:
        for i in range(3):
            for j in range(3):
                goal_R[i, j] = cmd_R[i, j]
        return
    for i in range(3):  # cmd_R · R_measᵀ
        for j in range(3):
            tmp[i, j] = cmd_R[i, 0] * R_meas[j, 0] + cmd_R[i, 1] * R_meas[j, 1] + cmd_R[i, 2] * R_meas[j, 2]
    log3(tmp, e)
    _exp3(k_r * e[0], k_r * e[1], k_r * e[2], tmp2)
    _matmul3(tmp2, R_meas, goal_R)


class CommandKernel:
    """`command_kernel` with its work arrays (one per controller; results are overwritten by the next call)."""

    def __init__(self) -> None:
        self.cmd_R, self.cmd_p = np.empty((3, 3)), np.empty(3)
        self.goal_R, self.goal_p = np.empty((3, 3)), np.empty(3)
        self.v, self.w = np.empty(3), np.empty(3)
        self._tmp, self._tmp2, self._e = np.empty((3, 3)), np.empty((3, 3)), np.empty(3)
        z3, eye = np.zeros(3), np.eye(3)
        self(z3, eye, z3, z3, z3, z3, 0.0, 0.1, 0.0, True, eye, z3, 1.0, 1.5)  # compile / load the cache now

    def __call__(self, p: np.ndarray, R: np.ndarray, v: np.ndarray, w: np.ndarray, a: np.ndarray, al: np.ndarray,
                 h: float, a1: float, a2: float, conv: bool, R_meas: np.ndarray, p_meas: np.ndarray, k_t: float,
                 k_r: float) -> None:
        command_kernel(p, R, v, w, a, al, float(h), float(a1), float(a2), bool(conv), R_meas, p_meas, float(k_t),
                       float(k_r), self.cmd_R, self.cmd_p, self.goal_R, self.goal_p, self.v, self.w, self._tmp,
                       self._tmp2, self._e)
