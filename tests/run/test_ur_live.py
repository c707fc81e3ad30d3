"""The UR hardware path live: `orbitemu up` with robot backend `ur_rtde` and sensor backend `ur`, every service its
own process over real Zenoh sessions on loopback, talking RTDE to a fake UR10e (tests/fakes/fake_rtde.py) served
in real time (500 Hz, SCHED_FIFO where permitted) by its own process over a loopback socket, selected in the
services with ORBITEMU_RTDE_MODULE=tests.fakes.fake_rtde; the test acts on it through its admin link.

Truths: the fake's own impulse integral (its clock) against m·Δv of the ODS's satellite; the fake's own DH
kinematics for the initial pose; the robot's modes as the fake sets them.
"""
from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from services.controller.backends.rtde_module import RTDE_MODULE_ENV
from services.interfaces.lab import load_lab
from services.interfaces.messages import EStop, OdsControlReply, RobotState, SatelliteState, Time
from services.interfaces.scenario import load_scenario
from services.runtime.zenoh_bus import QueryError
from tests.fakes import fake_rtde
from tests.ftsensor.test_ur_hardware_path import q_at
from tests.support import Proc, running_up, wait_until

pytestmark = pytest.mark.live

LAB = load_lab("default")


def _t(name: str, T: object) -> str:
    p, q = T.position_m, T.orientation_xyzw  # type: ignore[attr-defined]
    return f"{name} = {{ position_m = {list(p)}, orientation_xyzw = {list(q)} }}"


def write_files(tmp: Path, host: str) -> Path:
    """A one-robot lab whose robot_1 is the fake at `host` (every transform copied from deploy/labs/default.toml)
    and a free-floating scenario on it: ur_rtde robot, ur sensor, satellite initialised from the TCP."""
    r, s = LAB.robot_by_id("robot_1"), LAB.sensor_by_id("ft_1")
    lab = "\n".join([
        "[lab]", 'name = "fake UR"', f"gravity_mps2 = {LAB.lab.gravity_mps2}", "[frames]",
        _t("lab_T_R", LAB.frames.lab_T_R), "[[robot]]", 'id = "robot_1"', _t("base_in_lab", r.base_in_lab),
        _t("flange_T_sensor", r.flange_T_sensor), _t("sensor_T_com", r.sensor_T_com),
        f"payload_mass_kg = {r.payload_mass_kg}", f"payload_com_m = {list(r.payload_com_m)}",
        f"q_seed_rad = {list(r.q_seed_rad)}",
        # generous staleness: this 2-core machine is shared; a late fake clock must not look like a stuck robot
        # and a starved controller process must not trip the robot's RTDE watchdog (the default 10 Hz is for labs)
        f'ur_rtde = {{ host = "{host}", servo_lookahead_s = 0.1, servo_gain = 300.0, stale_after_s = 0.25, '
        'watchdog_hz = 1.0 }',
        "[[sensor]]", f'id = "{s.id}"', 'robot = "robot_1"', 'ur_source = "tcp"', "ur_stale_after_s = 0.25", ""])
    (tmp / "lab.toml").write_text(lab)
    sc = "\n".join([
        f'lab = "{tmp / "lab.toml"}"', "[scenario]", 'name = "ur_live"', "duration_s = 600.0",
        "[[satellite]]", 'id = "sat1"', "mass_kg = 1.0", "size_m = [0.2, 0.2, 0.1]", 'robot = "robot_1"',
        'sensor = "ft_1"', 'initial_pose = "robot_tcp"', "[[robot]]", 'id = "robot_1"', 'backend = "ur_rtde"',
        "[[sensor]]", 'id = "ft_1"', 'backend = "ur"', ""])
    path = tmp / "ur_live.toml"
    path.write_text(sc)
    load_scenario(path)  # valid
    return path


PER_NODE_REASON = (
    "one process per node on 2 cores: the ODS, the controller, the sensor and the fake UR need ~215 % of the two"
    " cores (measured: 55, 60, 40, 43 % plus the supervisor), all at SCHED_FIFO, the sensor lowest; it skipped"
    " 419-855 of 1,250-2,700 cycles, its samples came up to 0.25 s apart (beyond the ODS's hold), and m·Δv/impulse"
    " was 0.48-1.10 over 11 runs (0.99-1.00 in 3)")


@pytest.mark.parametrize("mode", [
    pytest.param("one-process", id="one-process"),
    pytest.param("per-node", id="per-node", marks=pytest.mark.unverified(reason=PER_NODE_REASON)),
])
def test_live_ur_push_initial_pose_and_protective_stop(tmp_path, monkeypatch, mode: str) -> None:
    """Live: (1) the satellite starts at the fake's TCP mapped into R (0.1 mm / 0.1 mrad); (2) a 0.2 N push of
    0.5 s on the fake's TCP (base x) changes the satellite's velocity along R_R_base·impulse (the impulse the fake
    delivered on its own clock) by impulse/mass within 2 % (issue 16's acceptance); (3) a protective stop holds
    the controller (mode reported by name), pauses the ODS, and only release + resume bring tracking back.
    `one-process`: the ODS, the controller and the sensor in one `orbitemu host` process (`up --one-process`, the
    demo's configuration); `per-node`: one process each (held out on 2 cores, PER_NODE_REASON)."""
    q0 = q_at("robot_1", (0.0, 0.03, 0.0))
    robot = Proc([sys.executable, "-m", "tests.fakes.fake_rtde", "--robot", "robot_1", "--q", *map(str, q0)])
    admin = None
    try:
        host = robot.wait_line(r"fake-ur listening (\S+)", 60).group(1)
        fake = admin = fake_rtde.FakeUrAdmin(host)
        scenario = write_files(tmp_path, host)
        monkeypatch.setenv(RTDE_MODULE_ENV, "tests.fakes.fake_rtde")
        # SCHED_FIFO where permitted (CI runs as root; the lab's systemd units do the same): on this shared 2-core
        # machine a starved sensor process misses RTDE packages, and the impulse in them is lost at the source
        extra = ["--one-process"] if mode == "one-process" else []
        with running_up(str(scenario), "--rt-priority", "auto", *extra) as (up, tap, _ep), \
                _dump_on_failure(up, robot):
            rs, sk, wk = "emu/robot/robot_1/state", "emu/sat/sat1/state", "emu/sat/sat1/wrench"
            wait_until(lambda: (m := tap.last(wk)) is not None and not m.faulty, 60, "a good wrench (tare done)")
            tcp0 = np.array(fake.state()["tcp_pose_matrix"])
            replies: list[str] = []
            try:
                wait_until(lambda: (r := _ods(tap, "start")).ok or replies.append(r.message), 30, "start")
            except AssertionError:
                raise AssertionError(f"start refused: {replies[-1:]}, robot {_robot_modes(tap)}") from None
            wait_until(lambda: any(m.run_state == "running" for _, m in tap.of(sk)), 10, "running states")
            st0 = next(m for _, m in tap.of(sk) if m.run_state == "running")
            truth = LAB.base_T_R("robot_1").inverse() * pin.SE3(tcp0[:3, :3], tcp0[:3, 3])
            p = st0.pose.position
            np.testing.assert_allclose([p.x, p.y, p.z], truth.translation, atol=1e-4)
            o = st0.pose.orientation
            R_ods = pin.Quaternion(o.w, o.x, o.y, o.z).matrix()
            assert np.linalg.norm(pin.log3(R_ods.T @ truth.rotation)) <= 1e-4
            time.sleep(0.3)
            v0 = _velocity(tap.last(sk))
            imp0 = np.array(fake.state()["impulse"][:3])
            fake.push([0.2, 0.0, 0.0, 0.0, 0.0, 0.0], 0.5)
            t_end = fake.state()["time_s"] + 0.5
            wait_until(lambda: fake.state()["time_s"] > t_end + 0.3, 20, "the push to end on the fake's clock")
            t_mark = time.time_ns()
            wait_until(lambda: tap.of(sk, since_ns=t_mark), 5, "a state after the push")
            impulse_b = np.array(fake.state()["impulse"][:3]) - imp0
            last = tap.last(sk)
            assert last.run_state == "running", (last.run_state, _robot_modes(tap))
            dv = _velocity(last) - v0
            expected = LAB.base_T_R("robot_1").inverse().rotation @ impulse_b / 1.0
            assert np.linalg.norm(impulse_b) == pytest.approx(0.1, rel=0.02)
            good = [(m.timestamp.to_s(), m.wrench.force) for _, m in tap.of(wk) if not m.faulty]
            seen = sum(np.linalg.norm([f.x, f.y, f.z]) * 0.002 for _, f in good)  # one sample per 2 ms period
            # Direction exact; magnitude within the acceptance's 2 %. Measured in one process: 0.996-0.998 in 4
            # runs (the ODS holds each wrench until the next: a sample the loop skips costs nothing while the push
            # stays on). One process per node on 2 cores: 0.48-1.10 (PER_NODE_REASON)
            ratio = float(np.dot(dv, expected) / np.dot(expected, expected))
            print(f"live push: impulse {np.linalg.norm(impulse_b):.4f} N·s, m·Δv/impulse = {ratio:.3f}")
            assert np.linalg.norm(np.cross(dv, expected)) <= 0.01 * np.linalg.norm(dv) * np.linalg.norm(expected)
            assert abs(ratio - 1.0) <= 0.02, (
                dv, expected, f"sensor published {seen:.4f} N·s as good (as far as this tap saw)",
                _loops(tap))

            t_stop = time.time_ns()
            fake.protective_stop()
            wait_until(lambda: any(m.robot_mode == "protective_stop" for _, m in tap.of(rs, t_stop)), 5,
                       "the controller to report the protective stop")
            wait_until(lambda: (m := tap.last(sk)) is not None and m.run_state == "paused", 5, "the ODS to pause")
            states = [m for _, m in tap.of(rs, t_stop)]
            first = next(i for i, m in enumerate(states) if m.robot_mode != "normal")
            assert all(m.hold_reason == "robot_mode" for m in states[first:]), {m.hold_reason for m in states}
            assert not _ods(tap, "resume").ok
            fake.release()
            pub = tap.session.declare_publisher(tap.keys.estop)

            def released() -> bool:
                """The release put again until the controller took it: a put from a just-declared publisher can
                go out before the publisher knows the controller's subscription (a busy machine), and is lost."""
                pub.put(_encode(EStop(timestamp=Time.from_ns(time.time_ns()), engaged=False, source="test")))
                return (m := tap.last(rs)) is not None and m.hold_reason == "paused"

            try:
                wait_until(released, 10, "the controller to accept the release", poll_s=0.25)
            except AssertionError as err:
                raise AssertionError(f"{err}: robot {_robot_modes(tap)}, last state {tap.last(rs)}") from None
            assert _ods(tap, "resume").ok
            wait_until(lambda: (m := tap.last(rs)) is not None and m.mode == "tracking", 10, "tracking again")
            assert "RTDE interfaces from tests.fakes.fake_rtde" in up.text()
    finally:
        if admin is not None:
            admin.close()
        robot.stop()


def _ods(tap: object, command: str) -> OdsControlReply:
    """An ODS command; a reply lost on this shared, overloaded machine counts as a refusal (the callers retry)."""
    try:
        return tap.ods(command, timeout_s=5.0)  # type: ignore[attr-defined]
    except QueryError as err:
        return OdsControlReply(ok=False, state="?", message=str(err))


@contextlib.contextmanager
def _dump_on_failure(up: Proc, robot: Proc) -> Iterator[None]:
    """On a failure, print what the services and the fake robot logged (pytest shows it with the failure)."""
    try:
        yield
    except BaseException:
        print("---- services ----\n" + up.text()[-20000:] + "\n---- fake robot ----\n" + robot.text()[-3000:])
        raise


def _loops(tap: object) -> dict[str, object]:
    """The services' loop statistics (a starved loop skips periods: the sensor then misses RTDE packages)."""
    out = {}
    for key in ("emu/status/ftsensor/ft_1", "emu/status/ods/ods", "emu/status/controller/robot_1"):
        m = tap.last(key)  # type: ignore[attr-defined]
        if m is not None:
            out[key] = (m.deadline_misses, m.details.get("loop_skipped"), m.cycles,
                        {k: v for k, v in m.details.items() if "reject" in k or "stale" in k})
    return out


def _encode(msg: object) -> bytes:
    from services.interfaces import codec

    return codec.encode(msg)  # type: ignore[arg-type]


def _velocity(m: SatelliteState) -> np.ndarray:
    v = m.twist.linear
    return np.array([v.x, v.y, v.z])


def _robot_modes(tap: object) -> list[tuple[str, str]]:
    return sorted({(m.robot_mode, m.hold_reason) for _, m in tap.of("emu/robot/robot_1/state")  # type: ignore
                   if isinstance(m, RobotState)})
