"""`orbitemu identify --robot R`: identify a robot's servo lag model and write it into the lab file.

The controller's predicted feed-forward (services.core.feedforward) inverts the joint servo's lag model
q_set = q + a₁·q̇ + a₂·q̈  (q/q_set = 1/(1 + a₁s + a₂s²); a₁ the ramp-following lag, a₂ the second-order term).
Both coefficients enter linearly, so they are fitted by least squares from an excitation:

1. **Excitation** (`excitation`): from the robot's current joints, every joint follows a windowed chirp
   δ(t) = A·w(t)·sin(φ(t) + θⱼ), 0.2 → 3 Hz over `duration_s`, w a raised-cosine window over the first and last
   `ramp_s` (starts and ends at rest, on the start pose). Amplitudes are chosen so the TCP moves at most
   `tcp_mm` (checked by forward kinematics on the whole excitation) and every joint stays within
   `limit_fraction` of its speed and acceleration limits (checked on the sampled set-points); 3 Hz covers the
   servo's corner (1/(2π·0.1 s) ≈ 1.6 Hz) so a₂ is observable.
2. **Drive** (`drive`): each period read the robot, then send the next set-point through the robot backend —
   the sim robot or `ur_rtde` (servoJ, paced by the robot's clock). A protective stop, a non-finite reading or
   a joint more than `abort_rad` away from its set-point aborts: the backend holds and nothing is written.
3. **Fit** (`fit`): measured q (read before each send, as the controller reads it), q̇ and q̈ by central
   differences; y = q_set − q against [q̇, q̈] over every joint (the window's ends dropped); RMS residual
   reported. The identified model is exactly the one the controller inverts, with the same sampling.

The result goes into the lab file as `servo = { lag_s = …, lag2_s2 = …, backend = …, identified_utc = …,
fit_rms_rad = … }` inside the robot's `[[robot]]` table (the rest of the file is kept as written).
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.controller.backends.base import RobotBackend
from services.controller.ur10e import Ur10eModel, build_ur10e
from services.core.feedforward import ServoModel
from services.interfaces.lab import Lab, load_lab, resolve_lab_path
from services.interfaces.tomlconfig import ConfigError


@dataclass(frozen=True)
class ExcitationParams:
    """The identification excitation (module docstring, item 1)."""

    duration_s: float = 8.0
    ramp_s: float = 1.0
    f_start_hz: float = 0.2
    f_end_hz: float = 3.0
    tcp_mm: float = 4.0
    limit_fraction: float = 0.5
    abort_rad: float = 0.05
    period_s: float = 0.002

    def __post_init__(self) -> None:
        if not (0.5 <= self.duration_s <= 60.0 and 0.0 < self.ramp_s <= self.duration_s / 3):
            raise ValueError("duration_s must be in [0.5, 60] s and ramp_s in (0, duration_s/3]")
        if not (0.0 < self.f_start_hz < self.f_end_hz <= 10.0):
            raise ValueError("need 0 < f_start_hz < f_end_hz <= 10 Hz")
        if not (0.0 < self.tcp_mm <= 10.0):
            raise ValueError("tcp_mm must be in (0, 10] mm: a small, safe excitation")
        if not (0.0 < self.limit_fraction <= 1.0 and self.abort_rad > 0.0 and 0.0 < self.period_s <= 0.02):
            raise ValueError("limit_fraction in (0, 1], abort_rad > 0, period_s in (0, 0.02] s")


@dataclass(frozen=True)
class Identified:
    """An identification's result: the pooled model, per-joint coefficients, fit quality and the data size."""

    model: ServoModel
    per_joint: tuple[tuple[float, float], ...]
    fit_rms_rad: float
    samples: int
    peak_tcp_mm: float


def excitation(model: Ur10eModel, q0: np.ndarray, p: ExcitationParams) -> tuple[np.ndarray, float]:
    """Set-points (n, 6) [rad] of the excitation from `q0`, and the TCP's largest displacement [mm]; raises
    ValueError if it would exceed the TCP bound or the joint speed/acceleration fraction."""
    n = round(p.duration_s / p.period_s) + 1
    t = np.arange(n) * p.period_s
    k = (p.f_end_hz - p.f_start_hz) / p.duration_s
    phase = 2 * np.pi * (p.f_start_hz * t + 0.5 * k * t * t)
    w = np.ones(n)
    up = t < p.ramp_s
    down = t > p.duration_s - p.ramp_s
    w[up] = 0.5 - 0.5 * np.cos(np.pi * t[up] / p.ramp_s)
    w[down] = 0.5 - 0.5 * np.cos(np.pi * (p.duration_s - t[down]) / p.ramp_s)
    theta = np.arange(6) * (2 * np.pi / 6)
    shape = w[:, None] * np.sin(phase[:, None] + theta[None, :])  # unit amplitude per joint
    # TCP lever of each joint (m/rad) at q0: amplitude so that the sum of the joints' contributions ≤ tcp_mm
    import pinocchio as pin

    J = pin.computeFrameJacobian(model.model, model.model.createData(), np.asarray(q0, float), model.tcp_frame_id,
                                 pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    lever = np.linalg.norm(J[:3], axis=0)
    amp = (p.tcp_mm * 1e-3 / 6.0) / np.maximum(lever, 0.05)
    dq_max = np.asarray(model.dq_max_rad_s, float) * p.limit_fraction
    ddq_max = np.asarray(model.ddq_max_rad_s2, float) * p.limit_fraction
    wmax = 2 * np.pi * p.f_end_hz
    amp = np.minimum(amp, np.minimum(dq_max / (1.5 * wmax), ddq_max / (1.5 * wmax * wmax)))
    q_set = q0[None, :] + shape * amp[None, :]
    v = np.diff(q_set, axis=0) / p.period_s
    a = np.diff(v, axis=0) / p.period_s
    if np.any(np.abs(v) > dq_max) or np.any(np.abs(a) > ddq_max):
        raise ValueError("excitation exceeds the joint speed/acceleration fraction (lower f_end_hz)")
    p0 = model.tcp_pose(q0).translation
    peak = max(float(np.linalg.norm(model.tcp_pose(q).translation - p0)) for q in q_set[:: max(1, n // 400)])
    if peak * 1e3 > p.tcp_mm * 1.05:
        raise ValueError(f"excitation would move the TCP {peak * 1e3:.2f} mm (> {p.tcp_mm} mm)")
    return q_set, peak * 1e3


def drive(backend: RobotBackend, q_set: np.ndarray, p: ExcitationParams,
          pace: Callable[[float], None] | None = None) -> np.ndarray:
    """Send the set-points one per period; returns the joints read before each send (n, 6). `pace(period)` waits
    for the next period (None: the backend paces itself, e.g. the sim robot's simulated time or servoJ's
    initPeriod/waitPeriod). Aborts (hold, RuntimeError) on a protective stop, a bad reading or a joint more than
    `abort_rad` from its last set-point."""
    n = q_set.shape[0]
    meas = np.empty_like(q_set)
    zero = np.zeros(q_set.shape[1])
    prev = q_set[0]
    for k in range(n):
        m = backend.read()
        q = np.asarray(m.q, dtype=float)
        if m.protective_stop or q.shape != prev.shape or not np.all(np.isfinite(q)) \
                or float(np.max(np.abs(q - prev))) > p.abort_rad:
            backend.hold()
            why = "protective stop" if m.protective_stop else f"joints {np.round(q, 4).tolist()} off the excitation"
            raise RuntimeError(f"identification aborted at sample {k} of {n}: {why} {m.message}".strip())
        meas[k] = q
        backend.send(q_set[k], zero, p.period_s)
        prev = q_set[k]
        if pace is not None:
            pace(p.period_s)
    backend.hold()
    return meas


def fit(q_set: np.ndarray, q_meas: np.ndarray, p: ExcitationParams) -> Identified:
    """Least-squares a₁, a₂ of q_set − q = a₁q̇ + a₂q̈ (module docstring, item 3), pooled and per joint."""
    dt = p.period_s
    skip = max(2, round(0.25 * p.ramp_s / dt))
    q = q_meas
    qd = (q[2:] - q[:-2]) / (2 * dt)
    qdd = (q[2:] - 2 * q[1:-1] + q[:-2]) / (dt * dt)
    y = (q_set[1:-1] - q[1:-1])[skip:-skip]
    qd, qdd = qd[skip:-skip], qdd[skip:-skip]
    X = np.column_stack([qd.reshape(-1), qdd.reshape(-1)])
    coef, *_ = np.linalg.lstsq(X, y.reshape(-1), rcond=None)
    res = y.reshape(-1) - X @ coef
    per = []
    for j in range(q.shape[1]):
        cj, *_ = np.linalg.lstsq(np.column_stack([qd[:, j], qdd[:, j]]), y[:, j], rcond=None)
        per.append((float(cj[0]), float(cj[1])))
    a1, a2 = float(coef[0]), float(coef[1])
    return Identified(ServoModel(a1, a2), tuple(per), float(np.sqrt(np.mean(res * res))), int(y.size), 0.0)


def identify(backend: RobotBackend, model: Ur10eModel, p: ExcitationParams | None = None,
             pace: Callable[[float], None] | None = None) -> Identified:
    """Excite from the robot's current joints, drive, fit (module docstring)."""
    p = p or ExcitationParams()
    q0 = np.asarray(backend.read().q, dtype=float)
    q_set, peak = excitation(model, q0, p)
    meas = drive(backend, q_set, p, pace)
    out = fit(q_set, meas, p)
    return Identified(out.model, out.per_joint, out.fit_rms_rad, out.samples, peak)


# ---------------------------------------------------------------------------------------------------------------
# The lab file
# ---------------------------------------------------------------------------------------------------------------


def servo_line(ident: Identified, backend: str, when: datetime.datetime | None = None) -> str:
    """The `servo = {...}` line for the lab file."""
    stamp = (when or datetime.datetime.now(datetime.UTC)).strftime("%Y-%m-%dT%H:%M:%SZ")
    m = ident.model
    return (f'servo = {{ lag_s = {m.lag_s:.6g}, lag2_s2 = {m.lag2_s2:.6g}, backend = "{backend}", '
            f'identified_utc = "{stamp}", fit_rms_rad = {ident.fit_rms_rad:.3g} }}')


def write_servo(lab_path: Path, robot_id: str, line: str) -> None:
    """Put `line` into the `[[robot]]` table whose id is `robot_id` (replacing an earlier `servo = ...` line),
    keep every other line as written, check the result loads, then replace the file atomically."""
    lines = lab_path.read_text().splitlines()
    start = end = None
    for i, ln in enumerate(lines):
        s = ln.strip()
        if s.startswith("["):
            if start is not None and end is None:
                end = i
            if s == "[[robot]]":
                for ln2 in lines[i + 1:]:
                    s2 = ln2.strip()
                    if s2.startswith("["):
                        break
                    if s2.replace(" ", "").startswith("id=") and s2.split("=", 1)[1].strip().strip('"\'') == robot_id:
                        start = i
                        break
    if start is None:
        raise KeyError(f"{lab_path}: no [[robot]] with id = {robot_id!r}")
    end = len(lines) if end is None else end
    body = [i for i in range(start + 1, end) if lines[i].strip() and not lines[i].strip().startswith("#")]
    old = [i for i in body if lines[i].replace(" ", "").startswith("servo=")]
    if old:
        lines[old[0]] = line
    else:
        lines.insert((body[-1] if body else start) + 1, line)
    text = "\n".join(lines) + "\n"
    tmp = lab_path.with_name(f".{lab_path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    try:
        lab = load_lab(tmp)
        if lab.robot_by_id(robot_id).servo is None:
            raise ValueError("the servo line did not land in the robot's table")
        os.replace(tmp, lab_path)
    finally:
        if tmp.exists():
            tmp.unlink()


# ---------------------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------------------


def _sim_backend(model: Ur10eModel, lab: Lab, robot_id: str, lookahead: float | None, gain: float | None
                 ) -> RobotBackend:
    from services.controller.backends.sim import SimRobot, SimRobotParams

    cfg = lab.robot_by_id(robot_id)
    params = SimRobotParams(lookahead_time_s=lookahead if lookahead is not None else cfg.ur_rtde.servo_lookahead_s,
                            gain=gain if gain is not None else cfg.ur_rtde.servo_gain)
    return SimRobot(model, np.asarray(cfg.q_seed_rad, float), params)


def _rtde_backend(lab: Lab, robot_id: str) -> RobotBackend:
    from services.controller.backends.ur_rtde import UrRtdeParams, UrRtdeRobot

    cfg = lab.robot_by_id(robot_id).ur_rtde
    return UrRtdeRobot(UrRtdeParams(host=cfg.host, frequency_hz=cfg.frequency_hz,
                                    lookahead_time_s=cfg.servo_lookahead_s, gain=cfg.servo_gain,
                                    watchdog_min_frequency_hz=cfg.watchdog_hz, pace_with_robot=True))


def main(argv: list[str] | None = None, backend_override: RobotBackend | None = None) -> int:
    """`orbitemu identify --robot R [--lab LAB] [--backend sim|ur_rtde] [--dry-run] ...`; 0 ok, 1 aborted, 2 bad
    input. `backend_override`: a ready backend (tests: the ur_rtde backend on the fake)."""
    p = argparse.ArgumentParser(prog="orbitemu identify", description=__doc__.split("\n\n")[0])
    p.add_argument("--robot", required=True, help="robot id in the lab file")
    p.add_argument("--lab", default="default", help="lab file (path or name under deploy/labs/; default: default)")
    p.add_argument("--backend", choices=["sim", "ur_rtde"], default="sim", help="robot backend (default sim)")
    p.add_argument("--duration-s", type=float, default=ExcitationParams.duration_s,
                   help="excitation length [s] (eased in and out over min(1 s, a quarter of it))")
    p.add_argument("--tcp-mm", type=float, default=ExcitationParams.tcp_mm, help="largest TCP motion [mm]")
    p.add_argument("--f-end-hz", type=float, default=ExcitationParams.f_end_hz, help="chirp end frequency [Hz]")
    p.add_argument("--sim-lookahead-s", type=float, default=None,
                   help="sim backend: servoJ lookahead of the simulated robot (default: the lab's ur_rtde value)")
    p.add_argument("--sim-gain", type=float, default=None,
                   help="sim backend: servoJ gain of the simulated robot (default: the lab's ur_rtde value)")
    p.add_argument("--dry-run", action="store_true", help="identify and print, do not write the lab file")
    args = p.parse_args(argv)
    try:
        lab_path = resolve_lab_path(args.lab)
        lab = load_lab(lab_path)
        lab.robot_by_id(args.robot)
        ex = ExcitationParams(duration_s=args.duration_s, ramp_s=min(ExcitationParams.ramp_s, args.duration_s / 4),
                              tcp_mm=args.tcp_mm, f_end_hz=args.f_end_hz)
    except (FileNotFoundError, ConfigError, KeyError, ValueError) as err:
        print(f"orbitemu identify: {err}", file=sys.stderr)
        return 2
    model = build_ur10e(lab.flange_T_com(args.robot))
    try:
        if backend_override is not None:
            backend = backend_override
        elif args.backend == "sim":
            backend = _sim_backend(model, lab, args.robot, args.sim_lookahead_s, args.sim_gain)
        else:
            backend = _rtde_backend(lab, args.robot)
    except (ConnectionError, ImportError, ValueError) as err:
        print(f"orbitemu identify: {err}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    try:
        ident = identify(backend, model, ex)
    except (RuntimeError, ValueError) as err:
        print(f"orbitemu identify: {err}", file=sys.stderr)
        return 1
    finally:
        backend.close()
    m = ident.model
    print(f"{args.robot} ({args.backend}): lag_s = {m.lag_s:.5f} s, lag2_s2 = {m.lag2_s2:.3e} s², fit RMS "
          f"{ident.fit_rms_rad:.2e} rad over {ident.samples} samples, TCP moved ≤ {ident.peak_tcp_mm:.2f} mm, "
          f"{time.monotonic() - t0:.1f} s")
    for j, (a1, a2) in enumerate(ident.per_joint):
        print(f"  joint {j + 1}: lag_s {a1:.5f}, lag2_s2 {a2:.3e}")
    if not math.isfinite(m.lag_s):
        return 1
    if args.dry_run:
        return 0
    try:
        write_servo(lab_path, args.robot, servo_line(ident, args.backend))
    except (OSError, KeyError, ValueError, ConfigError) as err:
        print(f"orbitemu identify: cannot write {lab_path}: {err}", file=sys.stderr)
        return 1
    print(f"written into {lab_path} ([[robot]] id = {args.robot!r}: servo = ...)")
    return 0
