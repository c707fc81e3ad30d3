"""ur_rtde backend tests against the fake in tests/fakes/fake_rtde.py, and the fake and backend against the real
ur-rtde wheel's API.

Independent truths: the installed ur-rtde wheel's pybind11 signatures (method names, parameter names and counts
from each method's ``__doc__``), UR's servoj argument order (q, speed, acceleration, time, lookahead_time, gain),
UR's numbering of safety and robot modes, and the closed form of the fake's servo law on a ramp (lag = lookahead).
"""
from __future__ import annotations

import inspect
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import rtde_control  # a dev extra (pyproject [project.optional-dependencies] dev): imported, never skipped
import rtde_receive

from services.controller.backends import rtde_module, ur_rtde
from services.controller.backends.ur_rtde import UrRtdeParams, UrRtdeRobot, robot_mode_name
from tests.fakes import fake_rtde

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def ctrl():
    c = fake_rtde.FakeUrController(dynamics=False)
    fake_rtde.CONTROLLERS["ur-left"] = c
    yield c
    fake_rtde.CONTROLLERS.clear()


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _robot(clock: Clock | None = None, **kw) -> UrRtdeRobot:
    # a still clock unless the test moves it: in-process robot time advances only when the test says so
    return UrRtdeRobot(UrRtdeParams(host="ur-left", **kw), fake_rtde.RTDEControlInterface,
                       fake_rtde.RTDEReceiveInterface, clock=clock or Clock())


def test_connect_sets_watchdog_and_reads(ctrl) -> None:
    """Construction connects both interfaces at 500 Hz; the watchdog is armed with the first set-point (nobody
    kicks it before the loop runs); read maps the getters."""
    ctrl.tcp_force = [1.0, 2.0, 3.0, 0.1, 0.2, 0.3]
    r = _robot(watchdog_min_frequency_hz=20.0)
    assert ("control.__init__", "ur-left", 500.0) in ctrl.calls and ctrl.watchdog_min_frequency is None
    r.send(np.array(ctrl.q), np.zeros(6), 0.002)
    assert ctrl.watchdog_min_frequency == 20.0 and ctrl.watchdog_kicks == 1
    m = r.read()
    np.testing.assert_allclose(m.q, ctrl.q)
    np.testing.assert_allclose(m.tcp_force, [1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    assert not m.protective_stop and m.robot_mode == "normal"


def test_send_uses_servoj_with_config_and_kicks_watchdog(ctrl) -> None:
    """send → servoJ(q, speed, acc, period, lookahead, gain) with the configured values; watchdog kicked."""
    r = _robot(lookahead_time_s=0.05, gain=500.0, pace_with_robot=True)
    q = np.array([0.1, -1.5, 1.4, -1.6, -1.5, 0.2])
    r.send(q, np.zeros(6), 0.002)
    servo = [c for c in ctrl.calls if c[0] == "servoJ"][-1]
    assert servo[1] == pytest.approx(list(q)) and servo[4:] == (0.002, 0.05, 500.0)
    assert ctrl.watchdog_kicks == 1
    names = [c[0] for c in ctrl.calls]
    assert names.index("initPeriod") < names.index("servoJ") < names.index("waitPeriod")
    np.testing.assert_allclose(r.read().q, q)  # dynamics off: reached at once


def test_hold_is_one_servostop_and_close_idempotent(ctrl) -> None:
    """hold → servoStop(a) once per hold (not every cycle); close → servoStop, stopScript, disconnect, once."""
    r = _robot(servo_stop_deceleration_rad_s2=4.0)
    r.send(np.array(ctrl.q), np.zeros(6), 0.002)
    r.hold()
    r.hold()
    assert [c for c in ctrl.calls if c[0] == "servoStop"] == [("servoStop", 4.0)]
    r.close()
    r.close()
    names = [c[0] for c in ctrl.calls]
    assert names.count("stopScript") == 1 and "control.disconnect" in names and "receive.disconnect" in names
    with pytest.raises(RuntimeError, match="closed"):
        r.send(np.zeros(6), np.zeros(6), 0.002)


@pytest.mark.parametrize(("enter", "mode"), [
    (lambda c: c.protective_stop(), "protective_stop"),
    (lambda c: c.emergency_stop(), "robot_emergency_stop"),
    (lambda c: c.reduced_mode(), "reduced"),
])
def test_modes_reported_by_name_and_recovery(ctrl, enter, mode) -> None:
    """Each safety mode is reported by UR's name; servoJ is rejected (checked) during stops; after the operator's
    release `recover` restarts the script and the robot is normal again."""
    r = _robot()
    enter(ctrl)
    m = r.read()
    assert m.robot_mode == mode and m.protective_stop and m.message == mode
    r.send(np.array(ctrl.q), np.zeros(6), 0.002)
    if mode != "reduced":  # the script stopped: the robot rejects the set-point, the backend notices
        assert r.rejected_commands == 1
    ok, why = r.recover()
    assert not ok and why in (mode, "command_rejected")  # not released yet
    ctrl.release()
    ok, why = r.recover()
    assert ok and why == "normal", why
    assert r.read().robot_mode == "normal"


def test_mode_names_follow_ur_numbering() -> None:
    """UR's RTDE numbering: safety 1 normal, 2 reduced, 3 protective stop, 5 safeguard, 7 robot e-stop, 9 fault;
    robot mode 7 running, 3 power off; program-running bit."""
    assert robot_mode_name(1, 7, True) == "normal"
    assert robot_mode_name(3, 7, True) == "protective_stop"
    assert robot_mode_name(5, 7, True) == "safeguard_stop"
    assert robot_mode_name(7, 3, False) == "robot_emergency_stop"
    assert robot_mode_name(9, 7, True) == "fault"
    assert robot_mode_name(1, 3, False) == "power_off"
    assert robot_mode_name(1, 7, False) == "program_stopped"
    assert robot_mode_name(42, 7, True) == "safety_mode_42"


def test_stale_timestamp_is_a_mode(ctrl) -> None:
    """A data package whose timestamp does not advance for longer than stale_after_s is `stale_data`."""
    clock = Clock()
    r = _robot(clock=clock, stale_after_s=0.02)
    ctrl.advance(0.002)
    assert r.read().robot_mode == "normal"
    ctrl.freeze_timestamp = True
    for _ in range(5):  # 10 ms: within the bound
        ctrl.advance(0.002)
        clock.t += 0.002
        assert r.read().robot_mode == "normal"
    clock.t += 0.02
    assert r.read().robot_mode == "stale_data"
    ctrl.freeze_timestamp = False
    ctrl.advance(0.002)
    assert r.read().robot_mode == "normal"


def test_connection_loss_and_paced_reconnect(ctrl) -> None:
    """A dropped link reads as `connection_lost` at once; reconnect is tried at most once per interval and
    succeeds once the link is back."""
    clock = Clock()
    r = _robot(clock=clock, reconnect_attempts=2, reconnect_interval_s=1.0)
    ctrl.drop_connection()
    m = r.read()
    assert m.robot_mode == "connection_lost" and m.protective_stop
    n_attempts = sum(c[0].endswith("reconnect") for c in ctrl.calls)
    r.read()
    assert sum(c[0].endswith("reconnect") for c in ctrl.calls) == n_attempts  # paced: not every cycle
    ctrl.restore_connection()
    clock.t += 1.1
    assert r.read().robot_mode == "normal" and r.reconnects >= 1


def test_rejected_servoj_holds_until_recover(ctrl) -> None:
    """A servoJ returning False (the script did not take it) is reported as `command_rejected` until recover."""
    r = _robot()
    ctrl.program_running = False
    r.send(np.array(ctrl.q), np.zeros(6), 0.002)
    assert r.read().robot_mode in ("program_stopped", "command_rejected")
    ctrl.program_running = True
    assert r.read().robot_mode == "command_rejected"
    assert r.recover() == (True, "normal")


def test_unreachable_robot_clear_error(ctrl) -> None:
    """Constructor RuntimeError from ur_rtde → ConnectionError naming the host."""
    ctrl.reachable = False
    with pytest.raises(ConnectionError, match="ur-left"):
        _robot()


def test_invalid_config_and_setpoints(ctrl) -> None:
    """servoj ranges checked at configuration; non-finite set-points refused."""
    with pytest.raises(ValueError, match="lookahead"):
        UrRtdeParams(host="x", lookahead_time_s=0.5)
    with pytest.raises(ValueError, match="gain"):
        UrRtdeParams(host="x", gain=50.0)
    with pytest.raises(ValueError, match="finite"):
        _robot().send(np.full(6, np.nan), np.zeros(6), 0.002)


def test_missing_ur_rtde_clear_error(monkeypatch) -> None:
    """Without the package, creating the backend with default factories raises ImportError with the pip hint."""
    monkeypatch.delenv(rtde_module.RTDE_MODULE_ENV, raising=False)
    monkeypatch.setitem(sys.modules, "rtde_control", None)
    with pytest.raises(ImportError, match="pip install ur-rtde"):
        ur_rtde.UrRtdeRobot(UrRtdeParams(host="x"))


def test_module_selection_never_falls_back(monkeypatch) -> None:
    """ORBITEMU_RTDE_MODULE selects exactly the named module; a wrong name is an error, not the real package."""
    monkeypatch.setenv(rtde_module.RTDE_MODULE_ENV, "tests.fakes.fake_rtde")
    c, r, name = rtde_module.rtde_classes()
    assert c is fake_rtde.RTDEControlInterface and r is fake_rtde.RTDEReceiveInterface and name.endswith("fake_rtde")
    monkeypatch.setenv(rtde_module.RTDE_MODULE_ENV, "tests.fakes.no_such_module")
    with pytest.raises(ImportError, match="no_such_module"):
        rtde_module.rtde_classes()
    monkeypatch.setenv(rtde_module.RTDE_MODULE_ENV, "json")
    with pytest.raises(ImportError, match="RTDEControlInterface"):
        rtde_module.rtde_classes()
    monkeypatch.delenv(rtde_module.RTDE_MODULE_ENV)
    c, r, name = rtde_module.rtde_classes()
    assert c is rtde_control.RTDEControlInterface and name == "ur-rtde"


# ---- the fake's servo dynamics against closed forms --------------------------------------------------------------
@pytest.mark.parametrize(("law", "lag"), [("velocity", 0.1 + 1 / 300.0), ("acceleration", 0.1)])
def test_fake_servo_ramp_lag(law, lag) -> None:
    """On a joint ramp at v (below the limits) the law settles at dq = v: velocity law dq = gain·(q_t − q − T·dq) ⇒
    q_t − q = (T + 1/gain)·v; acceleration law ddq = 0 ⇒ q_t − q = T·v. Tolerance one servo period (2 ms): the
    target steps once per period, so measured against the newest target the lag is short by up to one period."""
    c = fake_rtde.FakeUrController(q=[0.0] * 6, servo_law=law)
    v, T = 0.3, 0.1
    for k in range(1, 1501):  # 3 s
        c.servo([v * k * 0.002] + [0.0] * 5, 0.002, T, 300.0)
        c.advance(0.002)
    measured = (v * 1500 * 0.002 - c.q[0]) / v
    assert abs(measured - lag) <= 0.002, measured
    # the velocity law reacts within a period (gain/(1 + gain·T)·2 ms ≈ 2 % of the step): ±1.5 % at a period's end
    assert c.qd[0] == pytest.approx(v, rel=0.015)


def test_fake_servo_speed_limit_and_stops() -> None:
    """A far target is approached at the joint's speed limit (UR10e base 120 °/s); a protective stop brakes the
    arm to rest and servoJ is rejected until release + reupload."""
    c = fake_rtde.FakeUrController(q=[0.0] * 6)
    for _ in range(500):
        assert c.servo([2.0] + [0.0] * 5, 0.002, 0.1, 300.0)
        c.advance(0.002)
    assert max(abs(c.qd[0]), 0.0) <= np.radians(120.0) + 1e-9
    c.servo([-2.0] + [0.0] * 5, 0.002, 0.1, 300.0)
    c.protective_stop()
    c.advance(0.5)
    assert c.qd == [0.0] * 6
    assert not c.servo([0.0] * 6, 0.002, 0.1, 300.0)
    c.release()
    assert not c.servo([0.0] * 6, 0.002, 0.1, 300.0)  # script still stopped
    assert c.reupload() and c.servo(list(c.q), 0.002, 0.1, 300.0)


def test_fake_kinematics_agree_with_pinocchio_model() -> None:
    """The fake's own DH forward kinematics and the controller's pinocchio model give the same flange pose."""
    import pinocchio as pin

    from services.controller.ur10e import build_ur10e

    m = build_ur10e(pin.SE3.Identity())
    q = np.array([0.3, -1.2, 1.1, -0.4, 0.7, 0.2])
    T = fake_rtde.flange_pose(q)
    M = m.tcp_pose(q)
    np.testing.assert_allclose(T[:3, 3], M.translation, atol=1e-9)
    np.testing.assert_allclose(T[:3, :3], M.rotation, atol=1e-9)
    r = fake_rtde.rotvec_of_matrix(T[:3, :3])
    np.testing.assert_allclose(fake_rtde.matrix_of_rotvec(r), T[:3, :3], atol=1e-9)


# ---- the API of the real wheel --------------------------------------------------------------------------------
def _real_params(fn: object) -> list[str]:
    """Parameter names (without self) from a pybind11 docstring's first signature line."""
    doc = (fn.__doc__ or "").strip().splitlines()
    line = next(x for x in doc if "(" in x)
    inside = line.split("(", 1)[1].rsplit(")", 1)[0]
    names = [p.split(":")[0].strip() for p in re.split(r",\s*(?![^\[]*\])", inside) if p.strip()]
    return names[1:]


def _called_methods(path: Path, attr: str) -> set[str]:
    return set(re.findall(rf"self\.{attr}\.(\w+)\(", path.read_text()))


def test_fake_matches_real_api() -> None:
    """Every public method of the fake exists on the real class with the same parameter count, and the same
    names where pybind11 names them (not argN)."""
    pairs = [(fake_rtde.RTDEControlInterface, rtde_control.RTDEControlInterface),
             (fake_rtde.RTDEReceiveInterface, rtde_receive.RTDEReceiveInterface)]
    for fake, real in pairs:
        for name, fn in inspect.getmembers(fake, inspect.isfunction):
            if name.startswith("_") and name != "__init__":
                continue
            assert hasattr(real, name), name
            real_names = _real_params(getattr(real, name))
            fake_names = list(inspect.signature(fn).parameters)[1:]
            assert len(real_names) == len(fake_names), (name, real_names, fake_names)
            for rn, fn_ in zip(real_names, fake_names, strict=True):
                assert re.fullmatch(r"arg\d+", rn) or rn == fn_, (name, real_names, fake_names)


def test_backends_call_only_real_api() -> None:
    """Every method the robot and sensor backends call on the interfaces exists on the real classes (and in the
    fake), with servoJ's six arguments in UR's order."""
    files = [ROOT / "services/controller/backends/ur_rtde.py", ROOT / "services/ftsensor/ur_backend.py"]
    called_c = set().union(*(_called_methods(f, "_rtde_c") for f in files if f.exists()))
    called_r = set().union(*(_called_methods(f, "_rtde_r") for f in files if f.exists()))
    assert {"servoJ", "servoStop", "kickWatchdog", "reuploadScript"} <= called_c
    assert {"getActualQ", "getSafetyMode", "getRobotMode", "getRobotStatus", "getTimestamp"} <= called_r
    for names, real, fake in ((called_c, rtde_control.RTDEControlInterface, fake_rtde.RTDEControlInterface),
                              (called_r, rtde_receive.RTDEReceiveInterface, fake_rtde.RTDEReceiveInterface)):
        for n in names:
            assert hasattr(real, n), f"{n} is not in ur-rtde's {real.__name__}"
            assert hasattr(fake, n), f"{n} is missing from the fake {fake.__name__}"
    assert len(_real_params(rtde_control.RTDEControlInterface.servoJ)) == 6
    assert "-> bool" in rtde_control.RTDEControlInterface.servoJ.__doc__.splitlines()[0]
    assert "-> bool" in rtde_control.RTDEControlInterface.servoStop.__doc__.splitlines()[0]
