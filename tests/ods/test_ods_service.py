"""The `ods` service in its own process over a real Zenoh session (issue 3).

The test plays the peers: it declares the controller's and sensor's liveliness tokens, publishes contact
wrenches, and checks the published states against impulse / mass, the staleness timeout, fault rejection and
the pause on a lost peer.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from services.core.cw import cw_stm
from services.core.orbit import mean_motion
from services.interfaces import codec
from services.interfaces.convert import wrench_msg
from services.interfaces.messages import ContactWrench, OdsControlReply, OdsControlRequest, SatelliteState, Time
from tests.support import Proc, ZenohTap, free_port, orbitemu, wait_until

pytestmark = pytest.mark.live

SCENARIO = """
[scenario]
name = "ods_service_test"
[ods]
publish_hz = 100.0
force_scale = 1.0
torque_scale = 0.0005
wrench_timeout_s = 0.05
[[satellite]]
id = "s1"
mass_kg = 2.0
position_m = [0.1, 0.0, 0.0]
robot = "r_t"
sensor = "ft_t"
[[satellite]]
id = "free"
position_m = [0.0, 1.0, 0.0]
[[satellite.push]]
t_s = 0.2
duration_s = 0.3
force_n = [0.0, 0.0, 0.5]
[[robot]]
id = "r_t"
[[sensor]]
id = "ft_t"
backend = "can"
"""


def xv(m: SatelliteState) -> np.ndarray:
    p, v = m.pose.position, m.twist.linear
    return np.array([p.x, p.y, p.z, v.x, v.y, v.z])


def test_ods_service_control_wrenches_and_peers(tmp_path: Path) -> None:
    """load/start/pause/reset through the queryable; a wrench held for a known time gives Δv = F·t/m; stale,
    faulty and non-finite wrenches do not push; a lost peer pauses the scenario, resume needs it back."""
    sc = tmp_path / "ods_service_test.toml"
    sc.write_text(SCENARIO)
    port = free_port()
    ods = Proc(orbitemu("ods", "--scenario", str(sc), "--listen", f"tcp/127.0.0.1:{port}"))
    tap = None
    tokens: list[zenoh.LivelinessToken] = []
    try:
        tap = ZenohTap(f"tcp/127.0.0.1:{port}")
        tap.wait_alive(["ods/ods"], 60)
        wait_until(lambda: tap.last("emu/sat/s1/state"), 10, "published states while loaded")
        # start is refused while the peers it needs are missing
        reply = tap.ods("start")
        assert not reply.ok and "controller/r_t" in reply.message and "ftsensor/ft_t" in reply.message, reply
        bad = tap.query("emu/ods/control", OdsControlRequest(command="jump"), OdsControlReply)
        assert not bad.ok and "allowed" in bad.message
        tokens = [tap.session.liveliness().declare_token("emu/alive/controller/r_t"),
                  tap.session.liveliness().declare_token("emu/alive/ftsensor/ft_t")]
        wait_until(lambda: tap.ods("start").ok, 10, "start accepted once the peers are alive")
        pub = tap.session.declare_publisher("emu/sat/s1/wrench")
        # a faulty wrench and a non-finite one must not move the satellite
        for faulty, f in ((True, [5.0, 0, 0]), (False, [float("nan"), 0, 0])):
            pub.put(codec.encode(ContactWrench(timestamp=Time.from_ns(time.time_ns()), sat_id="s1", sensor_id="ft_t",
                                               wrench=wrench_msg(np.array(f), np.zeros(3)), faulty=faulty)))
        # a 1 N force along y, streamed at 500 Hz for 0.4 s
        force = np.array([0.0, 1.0, 0.0])
        t_first = time.time_ns()
        n_sent = 0
        while time.time_ns() - t_first < 0.4e9:
            n_sent += 1
            now = time.time_ns()
            pub.put(codec.encode(ContactWrench(timestamp=Time.from_ns(now), sat_id="s1", sensor_id="ft_t",
                                               wrench=wrench_msg(force, np.zeros(3)), source_stamp=Time.from_ns(now))))
            time.sleep(0.002)
        t_last = time.time_ns()
        # after the stream stops the wrench goes stale (0.05 s) and the velocity stays constant
        wait_until(lambda: any(m.wrench_stale for _, m in tap.of("emu/sat/s1/state", t_last + int(0.1e9))), 5,
                   "the wrench reported stale")
        wait_until(lambda: len(tap.of("emu/sat/s1/state", t_last + int(0.15e9))) > 20, 5, "states after the stream")
        settled = [m for _, m in tap.of("emu/sat/s1/state", t_last + int(0.15e9))]
        a, b = settled[0], settled[-1]
        # no force while stale: from a to b the state follows the closed-form CW solution exactly
        predicted = cw_stm(mean_motion(800e3), b.scenario_time_s - a.scenario_time_s) @ xv(a)
        assert np.allclose(predicted, xv(b), atol=1e-9), predicted - xv(b)
        # Δv = F·(hold time)/m: the hold time is the stream length plus up to the staleness timeout (50 ms),
        # measured by the receive clock; the faulty 5 N and the NaN x-force were not applied (the x velocity is
        # only the CW Coriolis coupling 2Ω·ẏ·t ≲ 5e-4 m/s, a 5 N sample would add 5e-3 m/s)
        dv = xv(a)[4]
        assert 1.0 * 0.4 / 2.0 * 0.95 <= dv <= 1.0 * (0.4 + 0.05 + 0.02) / 2.0, (dv, n_sent)
        assert abs(xv(a)[3]) < 1e-3, xv(a)
        # the satellite without a sensor got its scripted push from the ODS itself: Δv_z = 0.5·0.3/1
        free = tap.last("emu/sat/free/state")
        # (exact impulse; the CW restoring term −Ω²z adds only ~1e-8 m/s over these 0.6 s)
        assert free is not None and abs(free.twist.linear.z - 0.15) < 1e-7, (free.twist, free.scenario_time_s)
        # pause / resume / reset
        assert tap.ods("pause").state == "paused"
        t_paused = tap.ods("status").scenario_time_s
        time.sleep(0.2)
        assert tap.ods("status").scenario_time_s == t_paused
        assert tap.ods("resume").state == "running"
        # a peer disappears: the ODS pauses by itself and refuses to resume without it
        tokens.pop().undeclare()
        wait_until(lambda: tap.ods("status").state == "paused", 3, "pause on a lost peer")
        assert "ftsensor/ft_t" in tap.ods("status").pause_reason
        assert not tap.ods("resume").ok
        reset = tap.ods("reset")
        assert reset.ok and reset.state == "loaded" and reset.scenario_time_s == 0.0
        wait_until(lambda: (m := tap.last("emu/sat/s1/state")) is not None and m.run_state == "loaded"
                   and abs(m.twist.linear.y) < 1e-12, 5, "initial state after reset")
    finally:
        for t in tokens:
            t.undeclare()
        if tap is not None:
            tap.close()
        assert ods.stop() == 0, ods.text()[-2000:]
    assert "stopped" in ods.text()


def test_ods_service_rejects_a_bad_scenario(tmp_path: Path) -> None:
    """A bad scenario stops the service at start with the file, the key and what is allowed."""
    bad = tmp_path / "bad.toml"
    bad.write_text('[[satellite]]\nid = "a"\nmass_kg = -1.0\n')
    p = Proc(orbitemu("ods", "--scenario", str(bad)))
    assert p.proc.wait(timeout=60) == 2
    assert "satellite[0].mass_kg" in p.text() and "bad.toml" in p.text(), p.text()
