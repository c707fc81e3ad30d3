"""Export the ODS trajectories of both paper scenarios (from `orbitemu simulate`) as `orbitemu track` CSVs in the
carrying robot's base frame, for bench/ik_compare.py (--traj). The initial joints ('# q0:' header) reach the first
pose with the benchmark's tool, from the lab file's seed.

Usage: .venv/bin/python bench/export_ods_trajectories.py [--out bench/data]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from services.controller.node import initial_joints
from services.controller.ur10e import build_ur10e
from services.interfaces.convert import pose_se3, vec
from services.interfaces.lab import load_lab
from services.interfaces.scenario import load_scenario
from services.sim import Simulation

TOOL_BENCH_M = 0.1  # bench/ik_compare.py's tool: mockup COM 0.1 m ahead of the flange


def main() -> int:
    """Write one CSV per (scenario, satellite)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="bench/data")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import pinocchio as pin

    tool = pin.SE3(np.eye(3), np.array([0.0, 0.0, TOOL_BENCH_M]))
    model = build_ur10e(tool)
    for name in ("free_floating", "collision"):
        sc = load_scenario(name)
        lab = load_lab(sc.lab)
        sim = Simulation.of(name, keep_messages=True)
        sim.run(sc.scenario.duration_s)
        sim.close()
        for sat in sc.satellite:
            base_T_R = lab.base_T_R(sat.robot)
            rows = []
            for k, m, _t in sim.messages:
                if k == f"emu/sat/{sat.id}/state" and m.run_state == "running":
                    T = base_T_R * pose_se3(m.pose)
                    # the bench tool is a pure offset: keep the flange orientation of the lab mounting
                    q = pin.Quaternion(T.rotation @ lab.flange_T_com(sat.robot).rotation.T).coeffs()
                    v = base_T_R.rotation @ vec(m.twist.linear)
                    w = base_T_R.rotation @ vec(m.twist.angular)
                    rows.append([m.scenario_time_s, *T.translation, *q, *v, *w])
            a = np.array(rows)
            first = pin.SE3(pin.Quaternion(a[0, 4:8]).matrix(), a[0, 1:4])
            q0 = initial_joints(model, first, np.asarray(lab.robot_by_id(sat.robot).q_seed_rad))
            path = out / f"ods_{name}_{sat.id}.csv"
            with path.open("w") as f:
                f.write(f"# ODS trajectory of {sat.id} in {name} (orbitemu simulate), base frame of {sat.robot}\n")
                f.write("# q0: " + ",".join(f"{x:.9f}" for x in q0) + "\n")
                f.write("t,x,y,z,qx,qy,qz,qw,vx,vy,vz,wx,wy,wz\n")
                for r in a:
                    f.write(",".join(f"{x:.9g}" for x in r) + "\n")
            print(f"{path}: {len(a)} waypoints over {a[-1, 0] - a[0, 0]:.1f} s, "
                  f"peak speed {np.max(np.linalg.norm(a[:, 8:11], axis=1)):.3f} m/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
