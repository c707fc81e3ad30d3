"""`orbitemu up collision --headless --one-process`: every node in ONE `orbitemu host` process, end to end.

The physics outcome the per-process live test checks (tests/run/test_live_up.py, its helpers reused): Newton's third
law across the two sensors, momentum conserved through the impact, the restitution of the scenario; the e-stop
through `orbitemu ctl` (a real process, over Zenoh) holds both robots and freezes the ODS; the queryables answer
from the outside; and the supervisor runs exactly one child for the five nodes. Only what a loaded 2-core machine
cannot break is asserted: no tracking error or deadline bound (timing is `bench/live_cpu.py`'s subject).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from services.interfaces.messages import GainsReply, GainsRequest, PlanReply, PlanRequest, RobotState
from services.runtime.fair_share import nice_permitted
from services.up import NICE_ONE_PROCESS
from tests.run.test_fair_share import slice_of
from tests.run.test_live_up import COLLISION_SERVICES, assert_equal_and_opposite, scenario_time, velocity_at
from tests.support import child_pids, running_up, wait_until

pytestmark = pytest.mark.live
ROOT = Path(__file__).resolve().parents[2]


def children_of(pid: int) -> list[int]:
    """The pids whose parent is `pid` (from /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:  # ended meanwhile
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            out.append(int(d.name))
    return out


def ctl(endpoint: str, *args: str) -> subprocess.CompletedProcess[str]:
    """`orbitemu ctl ARGS --connect ENDPOINT` as its own process."""
    return subprocess.run([sys.executable, "-m", "services.cli", "ctl", *args, "--connect", endpoint],
                          capture_output=True, text=True, timeout=60, cwd=str(ROOT))


def holding_on_estop(tap: object, since_ns: int) -> bool:
    """Both robots published a hold with reason e-stop after `since_ns`."""
    for rid in ("robot_1", "robot_2"):
        msgs = [m for _, m in tap.of(f"emu/robot/{rid}/state", since_ns)]  # type: ignore[attr-defined]
        if not any(isinstance(m, RobotState) and m.mode == "holding" and m.hold_reason == "estop" for m in msgs):
            return False
    return True


def test_one_process_collision_physics_estop_queries_and_process_count() -> None:
    run_s = 8.0
    with running_up("collision", "--one-process") as (up, tap, endpoint):
        tap.wait_alive(COLLISION_SERVICES)
        # one process for the five nodes: the supervisor's only child, declaring all five tokens
        pids = child_pids(up)
        assert list(pids) == ["host"], pids
        assert children_of(up.proc.pid) == [pids["host"]], children_of(up.proc.pid)
        argv = Path(f"/proc/{pids['host']}/cmdline").read_bytes().split(b"\0")
        assert b"host" in argv and b"--one-process" not in argv, argv
        # `up --nice auto`: the host's every thread at -10 where this user may (root in CI), the kernel's own slice
        host = pids["host"]
        nices = {int(Path(f"/proc/{host}/task/{t}/stat").read_text().rsplit(")", 1)[1].split()[16])
                 for t in os.listdir(f"/proc/{host}/task")}
        assert nices == {NICE_ONE_PROCESS if nice_permitted(NICE_ONE_PROCESS) else 0}, nices
        assert slice_of(host) == slice_of(os.getpid())  # the kernel's own slice: --slice-us is opt-in
        # the queryables answer from outside the process: each node's plan, a controller's gains
        for name in COLLISION_SERVICES:
            service, ident = name.split("/")
            plan = tap.query(tap.keys.plan(service, ident), PlanRequest(op="status"), PlanReply, timeout_s=10)
            assert plan.ok and plan.scenario, (name, plan)
        gains = tap.query(tap.keys.robot_gains("robot_1"), GainsRequest(), GainsReply, timeout_s=10)
        assert gains.ok, gains

        reply = tap.start()
        assert reply.ok and reply.state == "running", reply
        wait_until(lambda: scenario_time(tap, "sat1") >= run_s, 120, f"scenario time {run_s} s")
        msgs = tap.snapshot()

        # e-stop from `orbitemu ctl`: both robots hold on it, the ODS freezes and refuses to resume
        t_cmd = time.time_ns()
        done = ctl(endpoint, "estop", "--reason", "test")
        assert done.returncode == 0, done.stdout + done.stderr
        wait_until(lambda: holding_on_estop(tap, t_cmd), 10, "both robots holding on the e-stop")
        wait_until(lambda: tap.ods("status").state == "paused", 10, "the ODS paused by the e-stop")
        refused = tap.ods("resume")
        assert not refused.ok and "e-stop is engaged" in refused.message, refused
        done = ctl(endpoint, "release")
        assert done.returncode == 0, done.stdout + done.stderr
        wait_until(lambda: "e-stop released" in tap.ods("status").pause_reason, 10, "the release at the ODS")

    states = {s: [(t, m) for k, m, t in msgs if k == f"emu/sat/{s}/state"] for s in ("sat1", "sat2")}
    assert_equal_and_opposite(msgs)  # Newton's third law across the two sensor nodes
    v1 = {t: velocity_at(states["sat1"], t) for t in (1.0, 7.0)}
    v2 = {t: velocity_at(states["sat2"], t) for t in (1.0, 7.0)}
    dp1 = v1[7.0] - v1[1.0]
    assert np.linalg.norm(dp1) > 0.04, dp1  # m(1+e)v_rel/2 = 0.048 N·s on 1 kg (the impact happened)
    assert np.linalg.norm((v1[7.0] + v2[7.0]) - (v1[1.0] + v2[1.0])) <= 0.03 * np.linalg.norm(dp1)
    e = -(v1[7.0] - v2[7.0])[0] / (v1[1.0] - v2[1.0])[0]
    assert abs(e - 0.2) <= 0.05, e  # the scenario's restitution, the per-process test's tolerance
