"""Predicted feed-forward vs today's extrapolation (issue 17): isochronous tracking on smooth paths with the sim robot.

    .venv/bin/python bench/feedforward.py            # the acceptance table (≈ 1 min of CPU)
    .venv/bin/python bench/feedforward.py --timing   # also: ControllerCore.update cost, feed-forward off vs on

Paths (services.controller.reference_paths, 50 Hz waypoints with velocity and acceleration, 8 s, eased in and
out): `lissajous` and `circle` at peak 0.25 m/s and 0.5 rad/s. The sim robot's servo lag is the nominal servoJ
(lookahead 0.1 s, gain 300) or changed by ±30 % (lookahead and 1/gain both scaled). Feed-forward variants:
- `extrapolate`: today's default, constant-velocity extrapolation by age + 0.1073 s (a constant tuned to the sim);
- `predicted, nominal id`: the predicted feed-forward with the model identified on the *nominal* robot (for the
  ±30 % robots: without re-identification, the wrong lag);
- `predicted, re-identified`: the model `orbitemu identify` finds on this robot.
Errors: actual TCP against the path at the same time, every 2 ms cycle over the path and 0.5 s after it.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.controller import reference_paths as rp
from services.controller.backends.sim import SimRobot, SimRobotParams
from services.controller.core import ControllerCore, ControllerParams, Target, make_solver
from services.controller.identify import identify
from services.controller.track import read_trajectory, simulate_tracking
from services.controller.ur10e import build_ur10e
from services.core.feedforward import ServoModel

LAGS = {"-30 %": 0.7, "nominal": 1.0, "+30 %": 1.3}


def sim_params(scale: float) -> SimRobotParams:
    """The sim robot with its servo lag (lookahead and 1/gain) scaled by `scale`."""
    return SimRobotParams(lookahead_time_s=0.1 * scale, gain=300.0 / scale)


def run(path_name: str, servo: ServoModel | None, robot_params: SimRobotParams, settle_s: float = 0.5,
        tmp: Path | None = None) -> dict[str, float]:
    """Track one path; the error statistics and the joint-limit use."""
    model = build_ur10e()
    path = rp.make_path(path_name, model)
    tmp = tmp or Path(tempfile.mkdtemp())
    traj = read_trajectory(rp.write_csv(path, tmp / f"{path_name}.csv"))
    params = ControllerParams() if servo is None else ControllerParams(servo_model=servo)
    core = ControllerCore(model, make_solver("vfdm", model), params)
    robot = SimRobot(model, traj.q0, robot_params)
    log = simulate_tracking(traj, core, robot, path.duration_s + settle_s)
    pe, re = log.position_error_m, log.rotation_error_rad
    ddq = np.diff(log.dq_cmd, axis=0) / core.params.cycle_s
    return {
        "pos_rms_mm": 1e3 * float(np.sqrt(np.mean(pe**2))), "pos_max_mm": 1e3 * float(pe.max()),
        "rot_rms_deg": float(np.degrees(np.sqrt(np.mean(re**2)))), "rot_max_deg": float(np.degrees(re.max())),
        "speed_frac": float(np.max(np.abs(log.dq_cmd) / model.dq_max_rad_s)),
        "accel_frac": float(np.max(np.abs(ddq) / model.ddq_max_rad_s2)),
        "holds": float(sum(m != "tracking" for m in log.mode)), "stop": float(log.protective_stop),
    }


def identified(scale: float) -> ServoModel:
    """`orbitemu identify`'s model on the sim robot with lag scale `scale` (the library call the CLI makes)."""
    model = build_ur10e()
    return identify(SimRobot(model, rp.Q_REGULAR, sim_params(scale)), model).model


def table() -> list[str]:
    """The acceptance table (markdown rows)."""
    ids = {k: identified(s) for k, s in LAGS.items()}
    rows = ["| path | sim servo lag | feed-forward | model (lag_s, lag2_s2) | pos RMS / max [mm] | rot RMS / max [°] "
            "| peak joint speed / set-point accel (× limit) |", "|---|---|---|---|---|---|---|"]
    tmp = Path(tempfile.mkdtemp())
    for name in rp.PATHS:
        for lag, scale in LAGS.items():
            variants = [("extrapolate (0.1073 s)", None), ("predicted, nominal id", ids["nominal"])]
            if lag != "nominal":
                variants.append(("predicted, re-identified", ids[lag]))
            for label, servo in variants:
                r = run(name, servo, sim_params(scale), tmp=tmp)
                mdl = "—" if servo is None else f"{servo.lag_s:.4f} s, {servo.lag2_s2:.2e} s²"
                stop = ", PROTECTIVE STOP" if r["stop"] else ""
                rows.append(f"| {name} | {lag} | {label} | {mdl} | {r['pos_rms_mm']:.3f} / {r['pos_max_mm']:.3f} | "
                            f"{r['rot_rms_deg']:.3f} / {r['rot_max_deg']:.3f} | {r['speed_frac']:.2f} / "
                            f"{r['accel_frac']:.2f}{stop} |")
                print(rows[-1], flush=True)
    return rows


def timing(cycles: int = 3000) -> str:
    """Median and p99 of ControllerCore.update [µs], extrapolation vs predicted, interleaved in one loop; wall
    time and the thread's CPU time (on a shared machine the wall time includes preemption)."""
    model = build_ur10e()
    path = rp.make_path("lissajous", model)
    servo = identified(1.0)
    cores = {"off": ControllerCore(model, make_solver("vfdm", model), ControllerParams()),
             "on": ControllerCore(model, make_solver("vfdm", model), ControllerParams(servo_model=servo))}
    robots = {k: SimRobot(model, rp.Q_REGULAR, SimRobotParams()) for k in cores}
    times: dict[str, list[float]] = {k: [] for k in cores}
    cpu: dict[str, list[float]] = {k: [] for k in cores}
    dt = 0.002
    for k in range(cycles):
        now = 1.0 + k * dt
        ti = round(now / 0.02) * 0.02
        if ti > now:
            ti -= 0.02
        M, v, w, a, al = path.at(ti)
        target = Target(ti, M, v, w, a, al)
        for key in (("off", "on") if k % 2 == 0 else ("on", "off")):
            meas = robots[key].read()
            c0 = time.thread_time_ns()
            t0 = time.perf_counter()
            out = cores[key].update(now, meas.q, target, False, dq_measured=meas.dq)
            times[key].append(time.perf_counter() - t0)
            cpu[key].append((time.thread_time_ns() - c0) * 1e-9)
            robots[key].send(out.q_cmd, out.dq_cmd, dt)
    cmed = {k: 1e6 * float(np.median(v[200:])) for k, v in cpu.items()}
    med = {k: 1e6 * float(np.median(v[200:])) for k, v in times.items()}
    p99 = {k: 1e6 * float(np.percentile(v[200:], 99)) for k, v in times.items()}
    return (f"ControllerCore.update, {cycles - 200} cycles each, interleaved: feed-forward off median "
            f"{med['off']:.1f} µs "
            f"(p99 {p99['off']:.1f}), on median {med['on']:.1f} µs (p99 {p99['on']:.1f}); added "
            f"{med['on'] - med['off']:.1f} µs median; thread CPU time (not counting preemption): off median "
            f"{cmed['off']:.1f} µs, on {cmed['on']:.1f} µs, added {cmed['on'] - cmed['off']:.1f} µs")


def main(argv: list[str] | None = None) -> int:
    """Print the table (and the timing with --timing)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--timing", action="store_true", help="also time ControllerCore.update, off vs on")
    p.add_argument("--timing-only", action="store_true", help="only the timing")
    args = p.parse_args(argv)
    if not args.timing_only:
        table()
    if args.timing or args.timing_only:
        print(timing())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
