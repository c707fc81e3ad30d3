"""The `controller` service in its own process over a real Zenoh session (issue 4).

The test plays the ODS (it publishes the satellite's state) and the operator (e-stop, gains). Truth: the
satellite pose itself, mapped into R by the lab calibration — the robot's actual TCP in R must follow it.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from services.core.frames import se3
from services.interfaces import codec
from services.interfaces.convert import pose_msg, twist_msg, vec, wrench_msg
from services.interfaces.messages import EStop, GainsReply, GainsRequest, RobotState, SatelliteState, Time
from tests.support import Proc, ZenohTap, free_port, orbitemu, wait_until

pytestmark = pytest.mark.live


class FakeOds:
    """Publishes sat1's state at 100 Hz on a straight line p(t) = p0 + v·t (R frame) until told otherwise."""

    def __init__(self, tap: ZenohTap) -> None:
        # an ODS is alive while it publishes (the controller ignores states from a publisher that is not)
        self.token = tap.session.liveliness().declare_token("emu/alive/ods/ods")
        self.pub = tap.session.declare_publisher("emu/sat/sat1/state")
        self.p0 = np.array([0.2, 0.0, 0.0])
        self.v = np.zeros(3)
        self.t0 = time.time()
        self.offset = np.zeros(3)
        self.running = True
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def pose_at(self, t: float) -> np.ndarray:
        return self.p0 + self.offset + self.v * (t - self.t0)

    def _run(self) -> None:
        while not self.stop.is_set():
            if self.running:
                now = time.time_ns()
                p = self.pose_at(now * 1e-9)
                self.pub.put(codec.encode(SatelliteState(
                    timestamp=Time.from_ns(now), sat_id="sat1", scenario_time_s=now * 1e-9 - self.t0,
                    run_state="running", pose=pose_msg(se3(p)), twist=twist_msg(self.v, np.zeros(3)),
                    applied_wrench=wrench_msg(np.zeros(3), np.zeros(3)))))
            self.stop.wait(0.01)


def tcp_error(tap: ZenohTap, fake: FakeOds, since_ns: int) -> list[float]:
    """|actual TCP in R − satellite pose at the same instant| for robot states after `since_ns`."""
    out = []
    for _, m in tap.of("emu/robot/robot_1/state", since_ns):
        assert isinstance(m, RobotState)
        out.append(float(np.linalg.norm(vec(m.tcp_R.position) - fake.pose_at(m.timestamp.to_s()))))
    return out


def last_state(tap: ZenohTap) -> RobotState:
    m = tap.last("emu/robot/robot_1/state")
    assert isinstance(m, RobotState)
    return m


def test_controller_service_tracks_holds_and_takes_gains() -> None:
    """Tracks a moving target (< 2 mm), holds on a stale target, on a workspace violation and on e-stop
    (latched until released), and applies new gains through the queryable."""
    port = free_port()
    ctl = Proc(orbitemu("controller", "--scenario", "collision", "--id", "robot_1",
                        "--listen", f"tcp/127.0.0.1:{port}"))
    tap = fake = None
    try:
        tap = ZenohTap(f"tcp/127.0.0.1:{port}")
        tap.wait_alive(["controller/robot_1"], 60)
        wait_until(lambda: tap.last("emu/robot/robot_1/state"), 10, "robot state")
        assert last_state(tap).hold_reason == "no_target"
        fake = FakeOds(tap)
        wait_until(lambda: last_state(tap).mode == "tracking", 5, "tracking a target")
        # a moving target, 0.05 m/s along R y
        fake.offset = fake.p0 * 0.0
        fake.t0 = time.time()
        fake.v = np.array([0.0, 0.05, 0.0])
        t_move = time.time_ns()
        wait_until(lambda: len(tap.of("emu/robot/robot_1/state", t_move + int(1.0e9))) > 200, 10, "1 s of tracking")
        err = tcp_error(tap, fake, t_move + int(0.6e9))  # after the start transient (feed-forward settles)
        assert len(err) > 100 and max(err) < 0.004 and float(np.sqrt(np.mean(np.square(err)))) < 0.002, max(err)
        # stale target: the ODS goes quiet -> hold within stale_timeout (0.1 s) + one cycle
        fake.running = False
        t_quiet = time.time_ns()
        wait_until(lambda: last_state(tap).hold_reason == "stale_target", 2, "stale_target hold")
        first = min(t for t, m in tap.of("emu/robot/robot_1/state", t_quiet) if m.hold_reason == "stale_target")
        assert first - t_quiet < 0.3e9
        # back, then out of the workspace box (2 m away): the "safety limit stop", reported as such
        fake.v = np.zeros(3)
        fake.p0 = fake.pose_at(time.time())
        fake.t0 = time.time()
        fake.running = True
        wait_until(lambda: last_state(tap).mode == "tracking", 5, "tracking again")
        fake.offset = np.array([0.0, 0.0, 2.0])
        wait_until(lambda: last_state(tap).hold_reason == "workspace_limit", 2, "workspace_limit hold")
        fake.offset = np.zeros(3)
        wait_until(lambda: last_state(tap).mode == "tracking", 5, "tracking after the violation")
        # e-stop: latched, even with a valid target; released -> tracking
        estop = tap.session.declare_publisher("emu/estop")
        estop.put(codec.encode(EStop(timestamp=Time.from_ns(time.time_ns()), engaged=True, source="test")))
        t_e = time.time_ns()
        wait_until(lambda: last_state(tap).hold_reason == "estop", 1, "estop hold")
        first = min(t for t, m in tap.of("emu/robot/robot_1/state", t_e) if m.hold_reason == "estop")
        assert first - t_e < 0.5e9
        time.sleep(0.2)  # held while the target keeps coming
        assert last_state(tap).hold_reason == "estop"
        estop.put(codec.encode(EStop(timestamp=Time.from_ns(time.time_ns()), engaged=False, source="test")))
        wait_until(lambda: last_state(tap).mode == "tracking", 5, "tracking after release")
        # gains through the queryable
        got = tap.query("emu/robot/robot_1/gains", GainsRequest(op="get"), GainsReply)
        assert got.ok and got.gains is not None and got.gains.p_trans == 10.0 and got.gains.p_rot == 1.0
        new = tap.query("emu/robot/robot_1/gains", GainsRequest(op="set", p_trans=20.0, iterations=5), GainsReply)
        assert new.ok and new.gains.p_trans == 20.0 and new.gains.iterations == 5 and new.gains.p_rot == 1.0
        back = tap.query("emu/robot/robot_1/gains", GainsRequest(op="get"), GainsReply)
        assert back.gains == new.gains
        bad = tap.query("emu/robot/robot_1/gains", GainsRequest(op="set", p_trans=-1.0), GainsReply)
        assert not bad.ok and back.gains == tap.query("emu/robot/robot_1/gains", GainsRequest(), GainsReply).gains
        assert all(np.all(np.isfinite(m.q_cmd)) for _, m in tap.of("emu/robot/robot_1/state"))
    finally:
        if fake is not None:
            fake.stop.set()
            fake.thread.join(timeout=5.0)  # its last put must not race the session's close
        if tap is not None:
            tap.close()
        assert ctl.stop() == 0, ctl.text()[-2000:]
