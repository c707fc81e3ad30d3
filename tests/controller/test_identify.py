"""`orbitemu identify`: the excitation's safety bounds, the ur_rtde backend against tests/fakes/fake_rtde.py, the lab
file written in place, the CLI's errors.

Truths: the fake robot follows each servoJ target at once and is read before the next send, so the joints read
lag the set-points by exactly one period: q(t) = q_set(t − T) ⇒ q_set = q + T·q̇ + ½T²·q̈, i.e. a₁ = T = 2 ms,
a₂ = T²/2 = 2e-6 s² (Taylor series; the chirp's third derivative leaves ~1e-7 s); forward kinematics for the TCP
bound; the lab loader for the written file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.controller import identify as idm
from services.controller.backends.ur_rtde import UrRtdeParams, UrRtdeRobot
from services.controller.reference_paths import Q_REGULAR
from services.controller.ur10e import build_ur10e
from services.interfaces.lab import load_lab
from tests.fakes import fake_rtde

ROOT = Path(__file__).resolve().parents[2]
MODEL = build_ur10e()


def test_excitation_is_small_and_within_limits() -> None:
    """Every set-point within half the joint speed/acceleration limits, the TCP within the bound, start = end."""
    p = idm.ExcitationParams(duration_s=3.0, ramp_s=0.5, tcp_mm=3.0)
    q, peak = idm.excitation(MODEL, Q_REGULAR, p)
    v = np.diff(q, axis=0) / p.period_s
    a = np.diff(v, axis=0) / p.period_s
    assert np.all(np.abs(v) <= 0.5 * MODEL.dq_max_rad_s) and np.all(np.abs(a) <= 0.5 * MODEL.ddq_max_rad_s2)
    p0 = MODEL.tcp_pose(Q_REGULAR).translation
    worst = max(np.linalg.norm(MODEL.tcp_pose(x).translation - p0) for x in q[::5])
    assert worst <= 3.0e-3 * 1.05 and peak == pytest.approx(1e3 * worst, rel=0.05)
    assert np.allclose(q[0], Q_REGULAR) and np.allclose(q[-1], Q_REGULAR, atol=1e-12)
    with pytest.raises(ValueError, match="tcp_mm"):
        idm.ExcitationParams(tcp_mm=50.0)


def test_identify_through_ur_rtde_on_the_fake() -> None:
    """servoJ with the lab's lookahead/gain, paced by initPeriod/waitPeriod, one per period; a fake whose set-points
    are reached at once gives a₁ = one period exactly (the joints read before each send are the previous set-point).

    The in-process fake's robot time advances only when a test advances it, not with the wall clock as a real
    controller's data stream does; the backend judges a stuck stream
    (`stale_data`) on the clock it is given, so it gets the robot's: on the wall clock any pause of the test
    process longer than `stale_after_s` (20 ms, e.g. the excitation being computed) read as a stuck stream."""
    ctrl = fake_rtde.FakeUrController(q=list(Q_REGULAR), dynamics=False)  # set-points reached at once
    fake_rtde.CONTROLLERS["ur-id"] = ctrl
    try:
        robot = UrRtdeRobot(UrRtdeParams(host="ur-id", lookahead_time_s=0.05, gain=500.0, pace_with_robot=True),
                            fake_rtde.RTDEControlInterface, fake_rtde.RTDEReceiveInterface,
                            clock=lambda: ctrl.time_s)
        p = idm.ExcitationParams(duration_s=2.0, ramp_s=0.5)
        ident = idm.identify(robot, MODEL, p)
        robot.close()
    finally:
        fake_rtde.CONTROLLERS.clear()
    assert ident.model.lag_s == pytest.approx(0.002, abs=2e-5)
    assert ident.model.lag2_s2 == pytest.approx(2e-6, abs=2e-6)
    servo = [c for c in ctrl.calls if c[0] == "servoJ"]
    assert len(servo) == round(2.0 / 0.002) + 1 and all(c[4:] == (0.002, 0.05, 500.0) for c in servo)
    names = [c[0] for c in ctrl.calls]
    assert names.count("initPeriod") == names.count("waitPeriod") == len(servo)
    assert ("servoStop", 10.0) in ctrl.calls  # held after the excitation


def test_identify_aborts_on_a_protective_stop() -> None:
    """A protective stop mid-excitation: RuntimeError, the backend holds, nothing fitted."""

    class Stopping(idm.RobotBackend):
        def __init__(self) -> None:
            self.k, self.held = 0, False

        def read(self):  # type: ignore[no-untyped-def]
            from services.controller.backends.base import RobotMeasurement

            self.k += 1
            return RobotMeasurement(q=Q_REGULAR.copy(), dq=np.zeros(6), tcp_force=None,
                                    protective_stop=self.k > 50, message="joint 2 torque")

        def send(self, q_set, dq_set, period_s) -> None:  # type: ignore[no-untyped-def]
            pass

        def hold(self) -> None:
            self.held = True

        def close(self) -> None:
            pass

    r = Stopping()
    with pytest.raises(RuntimeError, match="protective stop"):
        idm.identify(r, MODEL, idm.ExcitationParams(duration_s=1.0, ramp_s=0.3))
    assert r.held


def test_cli_writes_the_lab_file_in_place(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """`orbitemu identify --robot robot_2 --lab FILE`: the servo line lands in robot_2's table (comments and
    other lines kept), a second run replaces it, robot_1 untouched; unknown robot / lab: exit 2."""
    lab = tmp_path / "lab.toml"
    original = (ROOT / "deploy/labs/default.toml").read_text()
    lab.write_text(original)
    args = ["--robot", "robot_2", "--lab", str(lab), "--duration-s", "1.5"]
    assert idm.main(args) == 0
    first = load_lab(lab)
    assert first.robot_by_id("robot_1").servo is None
    s = first.robot_by_id("robot_2").servo
    assert s is not None and s.backend == "sim" and s.lag_s == pytest.approx(0.1038, abs=1.5e-3)
    assert idm.main([*args, "--sim-lookahead-s", "0.13", "--sim-gain", "230.77"]) == 0
    text = lab.read_text()
    assert text.count("servo = {") == 1
    assert load_lab(lab).robot_by_id("robot_2").servo.lag_s == pytest.approx(0.1348, abs=1.5e-3)  # type: ignore[union-attr]
    kept = [ln for ln in original.splitlines()]
    assert [ln for ln in text.splitlines() if not ln.startswith("servo = ")] == kept
    assert "lag_s" in capsys.readouterr().out
    assert idm.main(["--robot", "nope", "--lab", str(lab)]) == 2
    assert idm.main(["--robot", "robot_1", "--lab", str(tmp_path / "missing.toml")]) == 2
    assert idm.main([*args, "--dry-run", "--sim-lookahead-s", "0.07"]) == 0
    assert load_lab(lab).robot_by_id("robot_2").servo.lag_s == pytest.approx(0.1348, abs=1.5e-3)  # type: ignore[union-attr]
