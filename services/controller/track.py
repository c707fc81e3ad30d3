"""``orbitemu track TRAJECTORY.csv --solver vfdm|pinv|dls|transpose --out RESULT.csv``: offline tracking with the sim.

Input CSV (base frame): columns ``t,x,y,z,qx,qy,qz,qw`` [s, m, quaternion xyzw]; optional ``vx,vy,vz,wx,wy,wz``
[m/s, rad/s, base axes] (else velocities are finite differences of the waypoints); optional ``ax,ay,az,alx,aly,alz``
[m/s², rad/s², base axes] for the predicted feed-forward (else zero). Initial joints from ``--q0`` or a
header comment ``# q0: a,b,c,d,e,f`` [rad]. Waypoints are sample-and-hold targets (as the ODS publishes them); the
controller extrapolates them with their velocity (latency feed-forward) and drives the simulated UR10e at 500 Hz.

Output CSV, one row per control cycle: time, mode, hold reason, commanded and actual joints, commanded and actual
TCP pose, the reference pose (trajectory interpolated at that time) and the position/rotation error of the actual
TCP against it.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from services.controller.backends.sim import SimRobot, SimRobotParams
from services.controller.core import ControllerCore, ControllerParams, Target, make_solver
from services.controller.ur10e import Ur10eModel, build_ur10e
from services.core.feedforward import ServoModel
from services.interfaces.lab import load_lab

REQUIRED_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
VELOCITY_COLUMNS = ("vx", "vy", "vz", "wx", "wy", "wz")
ACCELERATION_COLUMNS = ("ax", "ay", "az", "alx", "aly", "alz")
SOLVERS = ("vfdm", "pinv", "dls", "transpose")


class TrajectoryError(ValueError):
    """A malformed trajectory file (message names the file, line and problem)."""


@dataclass(frozen=True)
class Trajectory:
    """Sampled TCP trajectory in the base frame.

    Attributes:
        t_s: waypoint times [s], strictly increasing, shape (n,).
        poses: base_T_tcp per waypoint.
        linear_velocity: [m/s], shape (n, 3).
        angular_velocity: [rad/s] in base axes, shape (n, 3).
        q0: initial joints from the header comment, or None.
    """

    t_s: np.ndarray
    poses: list[pin.SE3]
    linear_velocity: np.ndarray
    angular_velocity: np.ndarray
    q0: np.ndarray | None = None
    linear_acceleration: np.ndarray | None = None
    angular_acceleration: np.ndarray | None = None

    def waypoint_index(self, t: float) -> int:
        """Index of the latest waypoint with time ≤ t (0 before the first)."""
        return max(0, int(np.searchsorted(self.t_s, t, side="right")) - 1)

    def reference(self, t: float) -> pin.SE3:
        """Trajectory interpolated at t (position linear, rotation geodesic)."""
        i = self.waypoint_index(t)
        if i >= len(self.t_s) - 1:
            return self.poses[-1]
        s = (t - self.t_s[i]) / (self.t_s[i + 1] - self.t_s[i])
        s = min(max(s, 0.0), 1.0)
        a, b = self.poses[i], self.poses[i + 1]
        R = a.rotation @ pin.exp3(s * pin.log3(a.rotation.T @ b.rotation))
        return pin.SE3(R, (1 - s) * a.translation + s * b.translation)


def parse_q(text: str, what: str) -> np.ndarray:
    """Six comma-separated floats [rad]."""
    try:
        q = np.array([float(v) for v in text.replace(" ", "").split(",") if v != ""])
    except ValueError as exc:
        raise TrajectoryError(f"{what}: expected 6 comma-separated numbers [rad], got {text!r}") from exc
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        raise TrajectoryError(f"{what}: expected 6 finite joint angles [rad], got {text!r}")
    return q


def read_trajectory(path: Path) -> Trajectory:
    """Read and validate a trajectory CSV (see module docstring)."""
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise TrajectoryError(f"{path}: cannot read: {exc}") from exc
    q0 = None
    body: list[tuple[int, str]] = []
    for n, line in enumerate(lines, start=1):
        s = line.strip()
        if s.startswith("#"):
            c = s.lstrip("#").strip()
            if c.lower().startswith("q0"):
                q0 = parse_q(c[2:].lstrip(" :="), f"{path}:{n} header q0")
        elif s:
            body.append((n, s))
    if not body:
        raise TrajectoryError(f"{path}: empty file (need a header {','.join(REQUIRED_COLUMNS)} and rows)")
    header = [h.strip() for h in body[0][1].split(",")]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise TrajectoryError(f"{path}:{body[0][0]}: missing column(s) {missing}; need {list(REQUIRED_COLUMNS)}")
    has_vel = all(c in header for c in VELOCITY_COLUMNS)
    idx = {c: header.index(c) for c in header}
    rows = []
    for n, s in body[1:]:
        fields = next(csv.reader([s]))
        if len(fields) != len(header):
            raise TrajectoryError(f"{path}:{n}: {len(fields)} fields, header has {len(header)}")
        try:
            rows.append([float(f) for f in fields])
        except ValueError as exc:
            raise TrajectoryError(f"{path}:{n}: not a number: {exc}") from exc
        if not all(math.isfinite(v) for v in rows[-1]):
            raise TrajectoryError(f"{path}:{n}: non-finite value")
    if len(rows) < 1:
        raise TrajectoryError(f"{path}: no waypoints")
    data = np.array(rows)
    t = data[:, idx["t"]]
    if np.any(np.diff(t) <= 0):
        bad = int(np.argmax(np.diff(t) <= 0)) + 1
        raise TrajectoryError(f"{path}: times must strictly increase (row {bad + 1} of the data)")
    poses = []
    for k, r in enumerate(data):
        quat = np.array([r[idx["qx"]], r[idx["qy"]], r[idx["qz"]], r[idx["qw"]]])
        norm = float(np.linalg.norm(quat))
        if abs(norm - 1.0) > 1e-3:
            raise TrajectoryError(f"{path}: quaternion of data row {k + 1} has norm {norm:.6f} (must be unit, xyzw)")
        R = pin.Quaternion(quat / norm).toRotationMatrix()
        poses.append(pin.SE3(R, np.array([r[idx["x"]], r[idx["y"]], r[idx["z"]]])))
    if has_vel:
        lin = data[:, [idx[c] for c in VELOCITY_COLUMNS[:3]]]
        ang = data[:, [idx[c] for c in VELOCITY_COLUMNS[3:]]]
    else:
        lin, ang = np.zeros((len(t), 3)), np.zeros((len(t), 3))
        for k in range(len(t) - 1):
            dt = t[k + 1] - t[k]
            lin[k] = (poses[k + 1].translation - poses[k].translation) / dt
            ang[k] = pin.log3(poses[k + 1].rotation @ poses[k].rotation.T) / dt
        if len(t) > 1:
            lin[-1], ang[-1] = 0.0, 0.0  # the trajectory ends: hold the last pose
    acc_lin = acc_ang = None
    if all(c in header for c in ACCELERATION_COLUMNS):
        acc_lin = data[:, [idx[c] for c in ACCELERATION_COLUMNS[:3]]]
        acc_ang = data[:, [idx[c] for c in ACCELERATION_COLUMNS[3:]]]
    return Trajectory(t, poses, lin, ang, q0, acc_lin, acc_ang)


@dataclass(frozen=True)
class TrackingLog:
    """Per-cycle arrays of a tracking run (shapes (n, ...)); joints [rad], poses xyz+xyzw."""

    t_s: np.ndarray
    mode: list[str]
    hold_reason: list[str]
    q_cmd: np.ndarray
    q_act: np.ndarray
    dq_cmd: np.ndarray
    tcp_cmd: np.ndarray
    tcp_act: np.ndarray
    reference: np.ndarray
    position_error_m: np.ndarray
    rotation_error_rad: np.ndarray
    limited: np.ndarray
    solve_time_s: np.ndarray
    protective_stop: bool


def simulate_tracking(
    traj: Trajectory,
    core: ControllerCore,
    robot: SimRobot,
    duration_s: float,
    use_velocity: bool = True,
    clock: object | None = None,
) -> TrackingLog:
    """Run ``core`` against ``robot`` at the core's cycle over [traj.t_s[0], traj.t_s[0] + duration_s].

    ``clock`` (optional, e.g. ``time.perf_counter``) times each ``core.update`` for the benchmark.
    """
    model = core.model
    dt = core.params.cycle_s
    n = round(duration_s / dt)
    t0 = float(traj.t_s[0])
    rows: dict[str, list] = {k: [] for k in TrackingLog.__dataclass_fields__ if k != "protective_stop"}
    for k in range(n):
        now = t0 + k * dt
        i = traj.waypoint_index(now)
        v = traj.linear_velocity[i] if use_velocity else np.zeros(3)
        w = traj.angular_velocity[i] if use_velocity else np.zeros(3)
        a = traj.linear_acceleration[i] if use_velocity and traj.linear_acceleration is not None else None
        al = traj.angular_acceleration[i] if use_velocity and traj.angular_acceleration is not None else None
        target = Target(float(traj.t_s[i]), traj.poses[i], v, w, a, al)
        meas = robot.read()
        start = clock() if callable(clock) else 0.0
        out = core.update(now, meas.q, target, estop=False, protective_stop=meas.protective_stop, dq_measured=meas.dq)
        rows["solve_time_s"].append((clock() - start) if callable(clock) else 0.0)
        robot.send(out.q_cmd, out.dq_cmd, dt)
        q_act = robot.read().q
        act = model.tcp_pose(q_act)
        ref = traj.reference(now + dt)
        rows["t_s"].append(now + dt)
        rows["mode"].append(out.mode)
        rows["hold_reason"].append(out.hold_reason)
        rows["q_cmd"].append(out.q_cmd)
        rows["q_act"].append(q_act)
        rows["dq_cmd"].append(out.dq_cmd)
        rows["tcp_cmd"].append(pin.SE3ToXYZQUAT(model.tcp_pose(out.q_cmd)))
        rows["tcp_act"].append(pin.SE3ToXYZQUAT(act))
        rows["reference"].append(pin.SE3ToXYZQUAT(ref))
        rows["position_error_m"].append(float(np.linalg.norm(ref.translation - act.translation)))
        rows["rotation_error_rad"].append(float(np.linalg.norm(pin.log3(ref.rotation @ act.rotation.T))))
        rows["limited"].append(out.limited)
    arrays = {k: (v if k in ("mode", "hold_reason") else np.array(v)) for k, v in rows.items()}
    return TrackingLog(**arrays, protective_stop=robot.read().protective_stop)  # type: ignore[arg-type]  # columns by name


def write_log(log: TrackingLog, path: Path) -> None:
    """Write a :class:`TrackingLog` as CSV (one row per cycle)."""
    pose_cols = ["x", "y", "z", "qx", "qy", "qz", "qw"]
    header = ["t", "mode", "hold_reason"]
    header += [f"q_cmd{i + 1}" for i in range(6)] + [f"q_act{i + 1}" for i in range(6)]
    header += [f"cmd_{c}" for c in pose_cols] + [f"act_{c}" for c in pose_cols] + [f"ref_{c}" for c in pose_cols]
    header += ["position_error_m", "rotation_error_rad"]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for k in range(len(log.t_s)):
            w.writerow(
                [f"{log.t_s[k]:.6f}", log.mode[k], log.hold_reason[k]]
                + [f"{v:.9f}" for v in (*log.q_cmd[k], *log.q_act[k])]
                + [f"{v:.9f}" for v in (*log.tcp_cmd[k], *log.tcp_act[k], *log.reference[k])]
                + [f"{log.position_error_m[k]:.9f}", f"{log.rotation_error_rad[k]:.9f}"]
            )


def parse_tool(text: str) -> pin.SE3:
    """``x,y,z,qx,qy,qz,qw`` → flange_T_tcp."""
    try:
        v = np.array([float(s) for s in text.split(",")])
    except ValueError as exc:
        raise TrajectoryError(f"--tool: expected x,y,z,qx,qy,qz,qw, got {text!r}") from exc
    if v.shape != (7,):
        raise TrajectoryError(f"--tool: expected 7 numbers x,y,z,qx,qy,qz,qw, got {text!r}")
    v[3:] /= np.linalg.norm(v[3:])
    return pin.XYZQUATToSE3(v)


def build_parser() -> argparse.ArgumentParser:
    """The ``orbitemu track`` argument parser."""
    p = argparse.ArgumentParser(
        prog="orbitemu track",
        description="Track a sampled TCP trajectory (base frame) with the simulated UR10e at 500 Hz.",
    )
    p.add_argument("trajectory", type=Path, help="CSV with columns t,x,y,z,qx,qy,qz,qw [s, m, xyzw]")
    p.add_argument("--solver", choices=SOLVERS, default="vfdm", help="IK solver (default vfdm)")
    p.add_argument("--out", type=Path, required=True, help="result CSV (one row per control cycle)")
    p.add_argument("--q0", help="initial joints a,b,c,d,e,f [rad] (else the '# q0:' header comment)")
    p.add_argument("--tool", help="flange_T_tcp as x,y,z,qx,qy,qz,qw (default identity)")
    p.add_argument("--settle-s", type=float, default=0.5, help="extra time after the last waypoint [s]")
    p.add_argument("--feedforward-s", type=float, default=None, help="latency feed-forward horizon [s]")
    p.add_argument("--no-velocity", action="store_true", help="ignore waypoint velocities (no extrapolation)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--servo-model", metavar="LAG_S[,LAG2_S2]",
                   help="predicted feed-forward with this servo lag model (services.core.feedforward)")
    p.add_argument("--lab", help="lab file: with --robot, the predicted feed-forward with the robot's identified "
                                 "servo model ([robot.servo], `orbitemu identify`) and its servoJ settings for the sim")
    p.add_argument("--robot", help="robot id in --lab")
    p.add_argument("--sim-lookahead-s", type=float, default=None,
                   help="servoJ lookahead of the simulated robot [s] (default: --lab's, else 0.1)")
    p.add_argument("--sim-gain", type=float, default=None,
                   help="servoJ gain of the simulated robot (default: --lab's, else 300)")
    return p


def servo_options(args: argparse.Namespace) -> tuple[ServoModel | None, SimRobotParams]:
    """The servo model for the predicted feed-forward and the sim robot's parameters from the options."""
    servo = None
    look, gain = SimRobotParams.lookahead_time_s, SimRobotParams.gain
    if args.lab or args.robot:
        if not (args.lab and args.robot):
            raise TrajectoryError("--lab and --robot go together")
        try:
            cfg = load_lab(args.lab).robot_by_id(args.robot)
        except (FileNotFoundError, KeyError, ValueError) as exc:
            raise TrajectoryError(f"--lab {args.lab}: {exc}") from exc
        look, gain = cfg.ur_rtde.servo_lookahead_s, cfg.ur_rtde.servo_gain
        if cfg.servo is None:
            raise TrajectoryError(f"--lab {args.lab}: robot {args.robot!r} has no identified servo model "
                                  f"(run: orbitemu identify --robot {args.robot} --lab {args.lab})")
        servo = ServoModel(cfg.servo.lag_s, cfg.servo.lag2_s2)
    if args.servo_model:
        try:
            vals = [float(v) for v in args.servo_model.split(",")]
            servo = ServoModel(*vals) if 1 <= len(vals) <= 2 else None
        except (TypeError, ValueError) as exc:
            raise TrajectoryError(f"--servo-model: {exc}") from exc
        if servo is None:
            raise TrajectoryError("--servo-model: expected LAG_S or LAG_S,LAG2_S2")
    try:
        sim = SimRobotParams(lookahead_time_s=args.sim_lookahead_s if args.sim_lookahead_s is not None else look,
                             gain=args.sim_gain if args.sim_gain is not None else gain)
    except ValueError as exc:
        raise TrajectoryError(str(exc)) from exc
    if not (sim.lookahead_time_s > 0.0 and sim.gain > 0.0):
        raise TrajectoryError("--sim-lookahead-s and --sim-gain must be > 0")
    return servo, sim


def track_main(argv: list[str] | None = None) -> int:
    """Entry point of ``orbitemu track``; returns the process exit code (0 ok, 2 bad input, 1 protective stop)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        traj = read_trajectory(args.trajectory)
        if args.q0 is not None:
            q0 = parse_q(args.q0, "--q0")
        elif traj.q0 is not None:
            q0 = traj.q0
        else:
            raise TrajectoryError(f"{args.trajectory}: no initial joints: pass --q0 or a '# q0: ...' header line")
        tool = parse_tool(args.tool) if args.tool else None
        servo, sim_params = servo_options(args)
    except TrajectoryError as exc:
        parser.exit(2, f"orbitemu track: error: {exc}\n")
    if args.out.exists() and not args.force:
        parser.exit(2, f"orbitemu track: error: {args.out} exists (use --force to overwrite)\n")
    model: Ur10eModel = build_ur10e(tool)
    params = ControllerParams() if args.feedforward_s is None else ControllerParams(feedforward_s=args.feedforward_s)
    if servo is not None:
        params = dataclasses.replace(params, servo_model=servo)
    core = ControllerCore(model, make_solver(args.solver, model), params)
    robot = SimRobot(model, q0, sim_params)
    duration = float(traj.t_s[-1] - traj.t_s[0]) + args.settle_s
    log = simulate_tracking(traj, core, robot, duration, use_velocity=not args.no_velocity)
    write_log(log, args.out)
    rms = float(np.sqrt(np.mean(np.square(log.position_error_m))))
    print(
        f"{args.solver}: {len(log.t_s)} cycles, position error RMS {rms * 1e3:.3f} mm, "
        f"max {log.position_error_m.max() * 1e3:.3f} mm, "
        f"rotation RMS {np.rad2deg(np.sqrt(np.mean(np.square(log.rotation_error_rad)))):.3f} deg, "
        f"max {np.rad2deg(log.rotation_error_rad.max()):.3f} deg"
        + (", PROTECTIVE STOP" if log.protective_stop else "")
        + f" -> {args.out}"
    )
    return 1 if log.protective_stop else 0


if __name__ == "__main__":
    raise SystemExit(track_main())
