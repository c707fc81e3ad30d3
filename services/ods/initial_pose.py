"""Satellites initialised from the mockups (paper §4: "the initial conditions of the mockups (robot's TCP position
and orientation) to assign the initial state of the satellites").

A satellite with ``initial_pose = "robot_tcp"`` starts where its robot's actual TCP is: the pose the controller
reports in ``RobotState.tcp_R`` (the measured joints through the robot model and the lab calibration,
R_T_lab · lab_T_base · base_T_tcp). The ODS takes it at start, and only if every such robot reported recently, is in
normal mode, and its TCP lies inside the robot's workspace box; otherwise the start is refused naming each
problem. Velocities stay those of the scenario file.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from services.interfaces.messages import RobotState

if TYPE_CHECKING:
    from services.plan import OdsPlan

#: A robot state older than this cannot give an initial pose [s] (the controller publishes at 500 Hz).
MAX_STATE_AGE_S = 0.5


def tcp_pose_R(state: RobotState) -> tuple[np.ndarray, np.ndarray]:
    """(position [m], unit quaternion x, y, z, w) of the TCP in R from a robot state."""
    p, o = state.tcp_R.position, state.tcp_R.orientation
    q = np.array([o.x, o.y, o.z, o.w], float)
    return np.array([p.x, p.y, p.z], float), q / np.linalg.norm(q)


def take_initial_poses(
    plan: OdsPlan, states: Mapping[str, tuple[RobotState, float] | None]
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], list[str]]:
    """Initial poses in R per satellite from the robots' states ``{robot: (state, age_s) or None}``, and the
    problems that forbid a start (each naming the robot)."""
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    problems: list[str] = []
    boxes = {s.id: s.workspace_m for s in plan.satellites}
    for sat_id, robot_id in plan.robot_tcp_satellites:
        entry = states.get(robot_id)
        if entry is None:
            problems.append(f"{robot_id}: no robot state (is its controller running?)")
            continue
        st, age = entry
        if age > MAX_STATE_AGE_S:
            problems.append(f"{robot_id}: robot state {age:.2f} s old (> {MAX_STATE_AGE_S} s)")
            continue
        if st.robot_mode != "normal":
            problems.append(f"{robot_id}: robot mode {st.robot_mode}")
            continue
        box = boxes[sat_id]
        if box is None:  # the plan gives every satellite with a robot its box
            problems.append(f"{robot_id}: no workspace box in the plan")
            continue
        lo_m, hi_m = box
        b = st.tcp_base.position
        p_base = (b.x, b.y, b.z)
        if not all(math.isfinite(v) for v in p_base) or any(
                v < lo or v > hi for v, lo, hi in zip(p_base, lo_m, hi_m, strict=True)):
            problems.append(f"{robot_id}: TCP at {[round(v, 4) for v in p_base]} m (base frame) is outside the "
                            f"workspace box {list(lo_m)}..{list(hi_m)}")
            continue
        pos, quat = tcp_pose_R(st)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
            problems.append(f"{robot_id}: non-finite TCP pose")
            continue
        poses[sat_id] = (pos, quat)
    return poses, problems
