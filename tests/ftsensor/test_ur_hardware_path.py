"""The paper's own hardware path, in one process against fake UR10e controllers (tests/fakes/ur_rig.py): the UR's
built-in F/T sensor (backend `ur`), satellites initialised from the robots' TCPs, robot modes, the operator's
approach, bad RTDE input, and the collision scenario's tracking through `ur_rtde` vs the sim robot.

Independent truths: the fake's own DH kinematics and frame conventions (UR: TCP wrench in base axes about the TCP,
raw wrench in flange axes with the payload's weight, rotation vectors), pinocchio's SE3 algebra for the expected
frame changes, impulse = Δ(m·v), and the sim robot's tracking numbers for the same scenario.
"""
from __future__ import annotations

import msgspec
import numpy as np
import pinocchio as pin
import pytest

from services.controller.approach import plan_approach
from services.controller.node import initial_joints
from services.controller.ur10e import build_ur10e
from services.core.frames import se3
from services.ftsensor.ur_backend import UrFtBackend, UrFtParams, rotation_of_rotvec, tcp_wrench_to_sensor
from services.interfaces.lab import load_lab
from services.interfaces.messages import (
    ApproachReply,
    ApproachRequest,
    EStop,
    RobotState,
    SatelliteState,
    Time,
)
from services.interfaces.scenario import Scenario, load_scenario
from services.plan import Overrides, compile_plan
from services.recorder.metrics import compute_metrics
from services.sim import Simulation
from tests.fakes import fake_rtde
from tests.fakes.ur_rig import UrRig, fake_for

LAB = load_lab("default")


def ur_scenario(name: str = "free_floating", initial_pose: str = "file", velocity: tuple = (0.0, 0.0, 0.0),
                sensors: str = "ur", **safety: object) -> Scenario:
    """A shipped scenario on UR backends: robots over ur_rtde, sensors `ur` (or as shipped), no scripted pushes."""
    sc = load_scenario(name)
    sats = [msgspec.structs.replace(s, push=[], initial_pose=initial_pose,
                                    **({"velocity_mps": velocity} if name == "free_floating" else {}))
            for s in sc.satellite]
    robots = [msgspec.structs.replace(r, backend="ur_rtde", safety=msgspec.structs.replace(r.safety, **safety))
              for r in sc.robot]
    sens = [msgspec.structs.replace(s, backend=sensors) if sensors != "as_shipped" else s for s in sc.sensor]
    return msgspec.structs.replace(sc, satellite=sats, robot=robots, sensor=sens)


def q_at(robot_id: str, position_R, orientation_xyzw=(0.0, 0.0, 0.0, 1.0)) -> np.ndarray:
    """Joints that put the robot's TCP (the mockup COM) at a pose in R."""
    model = build_ur10e(LAB.flange_T_com(robot_id))
    target = LAB.base_T_R(robot_id) * se3(position_R, orientation_xyzw)
    return initial_joints(model, target, np.asarray(LAB.robot_by_id(robot_id).q_seed_rad, float))


def rig_for(scenario: Scenario, offsets: dict[str, np.ndarray] | None = None, dynamics: bool = True,
            source: str = "tcp") -> UrRig:
    fakes = {}
    for sat in scenario.satellite:
        p = np.asarray(sat.position_m, float) + (offsets or {}).get(sat.id, np.zeros(3))
        fakes[sat.robot] = fake_for(LAB, sat.robot, q_at(sat.robot, p, sat.orientation_xyzw), dynamics)
    return UrRig(scenario, LAB, fakes, source=source)


@pytest.fixture
def rigs():
    made: list[UrRig] = []
    yield made
    for r in made:
        r.close()
    fake_rtde.CONTROLLERS.clear()


def last(rig: UrRig, key: str) -> msgspec.Struct:
    return rig.of(key)[-1]


def R_T_base(robot_id: str) -> pin.SE3:
    return LAB.base_T_R(robot_id).inverse()


# ---- the built-in sensor: frame conventions converted once --------------------------------------------------------
@pytest.mark.parametrize("source", ["tcp", "raw"])
def test_tcp_wrench_reaches_the_ods_in_R_at_the_com(rigs, source) -> None:
    """A wrench on the fake's TCP (base axes, about the TCP) arrives as the contact wrench at the COM in R:
    f_R = R_R_base f_base, τ_R = R_R_base τ_base (the TCP is the COM). "raw": the flange reading with the payload's
    weight, compensated by the processing with the lab's payload. Tolerance 1e-6: both chains are exact maths."""
    rig = rig_for(ur_scenario(), source=source)
    rigs.append(rig)
    rig.advance_s(0.5)  # tare (100 samples) done
    f_b, t_b = np.array([1.5, -0.7, 2.0]), np.array([0.12, 0.05, -0.3])
    rig.fakes["robot_1"].tcp_force = [*f_b, *t_b]
    rig.advance_s(0.02)
    w = last(rig, "emu/sat/sat1/wrench")
    assert not w.faulty, w.fault
    R = R_T_base("robot_1").rotation
    np.testing.assert_allclose([w.wrench.force.x, w.wrench.force.y, w.wrench.force.z], R @ f_b, atol=1e-6)
    np.testing.assert_allclose([w.wrench.torque.x, w.wrench.torque.y, w.wrench.torque.z], R @ t_b, atol=1e-6)


def test_tcp_conversion_matches_pinocchio() -> None:
    """The boundary conversion (base axes about the TCP → sensor axes about the sensor origin) equals pinocchio's
    adjoint of the same wrench: sensor_T_com.act(Force) after rotating base → COM axes."""
    rng = np.random.default_rng(3)
    sensor_T_com = LAB.robot_by_id("robot_1").sensor_T_com.se3()
    for _ in range(20):
        r = rng.normal(size=3)
        base_R_tcp = pin.exp3(r)
        f_b, t_b = rng.normal(size=3), rng.normal(size=3)
        f, t = tcp_wrench_to_sensor(tuple(f_b), tuple(t_b), tuple(base_R_tcp.reshape(9)),
                                    (tuple(sensor_T_com.rotation.reshape(9)), tuple(sensor_T_com.translation)))
        F = sensor_T_com.act(pin.Force(base_R_tcp.T @ f_b, base_R_tcp.T @ t_b))
        np.testing.assert_allclose(f, F.linear, atol=1e-12)
        np.testing.assert_allclose(t, F.angular, atol=1e-12)
        np.testing.assert_allclose(np.reshape(rotation_of_rotvec(tuple(r)), (3, 3)), base_R_tcp, atol=1e-12)


def test_push_on_the_fake_moves_the_satellite_by_impulse_over_mass(rigs) -> None:
    """A push injected as a TCP wrench on the fake (0.5 N for 0.2 s along base x) changes the satellite's
    velocity by impulse/mass (R axes), within 2 %: the sampled impulse is off by at most one 2 ms sample (1 %)."""
    sc = ur_scenario()
    rig = rig_for(sc)
    rigs.append(rig)
    rig.advance_s(0.5)
    assert rig.control("start").ok
    rig.advance_s(0.2)
    fake = rig.fakes["robot_1"]
    imp0 = np.array(fake.impulse[:3])
    fake.push([0.5, 0.0, 0.0, 0.0, 0.0, 0.0], 0.2)
    rig.advance_s(0.6)
    impulse_b = np.array(fake.impulse[:3]) - imp0
    st = last(rig, "emu/sat/sat1/state")
    v = np.array([st.twist.linear.x, st.twist.linear.y, st.twist.linear.z])
    expected = R_T_base("robot_1").rotation @ impulse_b / sc.satellite[0].mass_kg
    assert np.linalg.norm(impulse_b) == pytest.approx(0.1, rel=0.011)
    assert np.linalg.norm(v - expected) <= 0.02 * np.linalg.norm(expected), (v, expected)


# ---- bad input --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", ["nan", "stale", "range", "connection"])
def test_bad_rtde_wrench_is_faulty_and_never_good_at_the_ods(rigs, bad) -> None:
    """A NaN wrench, a timestamp that stops advancing (> 5 ms), a value beyond the 100 N range, or a lost link:
    the wrench is marked faulty (a lost link within one period) and the ODS applies nothing."""
    rig = rig_for(ur_scenario())
    rigs.append(rig)
    rig.advance_s(0.5)
    assert rig.control("start").ok
    rig.advance_s(0.1)
    fake = rig.fakes["robot_1"]
    n0 = len(rig.of("emu/sat/sat1/wrench"))
    if bad == "nan":
        fake.tcp_force = [float("nan"), 1.0, 0.0, 0.0, 0.0, 0.0]
    elif bad == "stale":  # a stuck stream repeating a 3 N package: good for ≤ 5 ms, faulty after
        fake.tcp_force = [3.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        rig.advance_s(0.02)
        n0 = len(rig.of("emu/sat/sat1/wrench"))
        fake.freeze_timestamp = True
    elif bad == "range":
        fake.tcp_force = [150.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    else:
        fake.tcp_force = [3.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        fake.drop_connection()
    t_bad = rig.now_s()
    rig.advance_s(0.002)
    first = rig.of("emu/sat/sat1/wrench")[n0]
    if bad in ("nan", "range", "connection"):  # within one period
        assert first.faulty, first
    rig.advance_s(0.2)  # past the ODS's 50 ms hold of the last good wrench
    after = rig.of("emu/sat/sat1/wrench")[n0 + (3 if bad == "stale" else 0):]
    assert after and all(w.faulty for w in after), [w.fault for w in after if not w.faulty][:3]
    assert all(w.wrench.force.x == 0.0 for w in after)
    # after the ODS's 50 ms hold of the last good wrench, nothing is applied: the satellite's velocity stays put
    # (the stale and lost-link cases also pause the scenario: the robot backend sees the same RTDE fault)
    late = [m for m in rig.of("emu/sat/sat1/state") if m.timestamp.to_s() > t_bad + 0.06]
    applied = [m.applied_wrench.force for m in late if m.run_state == "running"]
    assert all(abs(f.x) + abs(f.y) + abs(f.z) == 0.0 for f in applied), applied[-1]
    v = [(m.twist.linear.x, m.twist.linear.y, m.twist.linear.z) for m in late]
    np.testing.assert_allclose(v[-1], v[0], atol=1e-12)
    reasons = {w.fault for w in after}
    want = {"nan": "non-finite", "stale": "stale", "range": "range", "connection": "connection"}[bad]
    assert any(want in r for r in reasons), reasons


# ---- satellites initialised from the mockups ---------------------------------------------------------------------
def test_satellite_starts_at_its_robots_tcp_and_the_robot_does_not_move(rigs) -> None:
    """The robot's TCP 5 cm from the file's pose: the ODS's initial state is the TCP pose mapped into R (from the
    fake's own DH kinematics: R_T_lab · lab_T_base · base_T_tcp) to 0.1 mm / 0.1 mrad, and the arm does not move
    at load or start (TCP within 0.1 mm over 1 s)."""
    offset = np.array([0.0, 0.05, 0.0])
    rig = rig_for(ur_scenario(initial_pose="robot_tcp"), offsets={"sat1": offset})
    rigs.append(rig)
    fake = rig.fakes["robot_1"]
    tcp0 = fake.tcp_pose_matrix()
    rig.advance_s(0.5)
    r = rig.control("start")
    assert r.ok, r.message
    snap = rig.ods.engine.snapshot()
    truth = R_T_base("robot_1") * pin.SE3(tcp0[:3, :3], tcp0[:3, 3])
    np.testing.assert_allclose(snap.position[0], truth.translation, atol=1e-4)
    q = snap.orientation_xyzw[0]
    R_ods = pin.Quaternion(q[3], q[0], q[1], q[2]).matrix()
    assert np.linalg.norm(pin.log3(R_ods.T @ truth.rotation)) <= 1e-4
    assert np.linalg.norm(snap.position[0] - np.asarray(rig.scenario.satellite[0].position_m)) > 0.049
    rig.advance_s(1.0)
    moved = fake.tcp_pose_matrix()
    assert np.linalg.norm(moved[:3, 3] - tcp0[:3, 3]) <= 1e-4
    assert last(rig, "emu/robot/robot_1/state").mode == "tracking"


def test_start_refused_without_robot_or_outside_workspace(rigs) -> None:
    """No robot state yet, or a TCP outside the robot's workspace box: the start is refused naming the robot."""
    sc = ur_scenario(initial_pose="robot_tcp", workspace_max_m=(1.3, 1.3, 0.2))
    rig = rig_for(sc)
    rigs.append(rig)
    r = rig.control("start")
    assert not r.ok and "robot_1" in r.message and "no robot state" in r.message
    rig.advance_s(0.3)
    r = rig.control("start")
    assert not r.ok and "robot_1" in r.message and "workspace" in r.message, r.message


# ---- robot modes -------------------------------------------------------------------------------------------------
MODES = {
    "protective_stop": (lambda f: f.protective_stop(), lambda f: f.release(), "protective_stop"),
    "emergency_stop": (lambda f: f.emergency_stop(), lambda f: f.release(), "robot_emergency_stop"),
    "reduced": (lambda f: f.reduced_mode(True), lambda f: f.reduced_mode(False), "reduced"),
    "connection_loss": (lambda f: f.drop_connection(), lambda f: f.restore_connection(), "connection_lost"),
}


def release(rig: UrRig) -> None:
    """The operator's release (what `orbitemu ctl release` publishes)."""
    rig.bus.publisher(rig.keys.estop).put(EStop(timestamp=Time.from_ns(rig.clock.now_ns()), engaged=False,
                                                source="test"))


@pytest.mark.parametrize("which", list(MODES))
def test_robot_mode_holds_pauses_and_waits_for_release(rigs, which) -> None:
    """During a running scenario (the satellite drifting at 2 cm/s): the controller holds within one cycle and
    reports the mode by name, the ODS pauses, nothing moves (arm braked to rest, scenario clock still) and resume is
    refused until the robot is back to normal and the operator released; then it re-converges and tracks."""
    enter, leave, name = MODES[which]
    rig = rig_for(ur_scenario(velocity=(0.0, 0.02, 0.0)))
    rigs.append(rig)
    fake = rig.fakes["robot_1"]
    rig.advance_s(0.5)
    assert rig.control("start").ok
    rig.advance_s(0.5)
    assert last(rig, "emu/robot/robot_1/state").mode == "tracking"
    n0 = len(rig.of("emu/robot/robot_1/state"))
    enter(fake)
    rig.advance_s(0.002)
    st = rig.of("emu/robot/robot_1/state")[n0]
    assert st.hold_reason == "robot_mode" and st.robot_mode == name, (st.hold_reason, st.robot_mode)
    rig.advance_s(0.01)
    assert rig.ods.run_state == "paused" and name.split("_")[0] in rig.ods.pause_reason, rig.ods.pause_reason
    rig.advance_s(0.5)  # braked to rest
    q_stop, t_scn = list(fake.q), rig.ods.engine.time_s
    assert not rig.control("resume").ok
    release(rig)  # released too early: the robot is still not normal
    rig.advance_s(0.3)
    assert last(rig, "emu/robot/robot_1/state").hold_reason == "robot_mode"
    leave(fake)
    rig.advance_s(1.2)  # a lost link is retried once a second
    assert last(rig, "emu/robot/robot_1/state").hold_reason == "robot_mode"  # latched until released
    assert not rig.control("resume").ok
    np.testing.assert_allclose(fake.q, q_stop, atol=1e-9)
    assert rig.ods.engine.time_s == t_scn
    release(rig)
    rig.advance_s(0.05)
    st = last(rig, "emu/robot/robot_1/state")
    assert st.robot_mode == "normal" and st.hold_reason == "paused", (st.robot_mode, st.hold_reason)
    np.testing.assert_allclose(fake.q, q_stop, atol=1e-9)
    r = rig.control("resume")
    assert r.ok, r.message
    rig.advance_s(1.5)
    st = last(rig, "emu/robot/robot_1/state")
    assert st.mode == "tracking" and st.position_error_m < 0.003, (st.mode, st.hold_reason, st.position_error_m)


# ---- the operator's approach -------------------------------------------------------------------------------------
def test_real_arm_waits_for_the_approach_command_then_approaches_slowly(rigs) -> None:
    """An arm 8 cm from its start pose does not move at load; start is refused; the operator's approach moves it
    there along the checked joint path at ≤ 10 % of the joint speed limits; abort stops it; then it tracks."""
    rig = rig_for(ur_scenario(), offsets={"sat1": np.array([0.0, 0.08, 0.0])})
    rigs.append(rig)
    fake = rig.fakes["robot_1"]
    q0 = list(fake.q)
    rig.advance_s(0.5)
    st = last(rig, "emu/robot/robot_1/state")
    assert st.hold_reason == "approach_required", st.hold_reason
    np.testing.assert_allclose(fake.q, q0, atol=1e-9)
    r = rig.control("start")
    assert not r.ok and "robot_1" in r.message and "approach" in r.message, r.message
    ctl = rig.controllers["robot_1"]
    rep = ctl.approach_query(ApproachRequest(op="start"))
    assert isinstance(rep, ApproachReply) and rep.ok and rep.state == "approaching", rep.message
    assert 0.07 < rep.distance_m < 0.09 and rep.duration_s > 0.5
    rig.advance_s(rep.duration_s * 0.3)
    assert ctl.approach_query(ApproachRequest(op="abort")).state == "aborted"
    q_ab = list(fake.q)
    rig.advance_s(0.3)
    assert np.max(np.abs(np.array(fake.q) - q_ab)) < 0.01  # braked within the set-point deceleration
    rep = ctl.approach_query(ApproachRequest(op="start"))
    assert rep.ok, rep.message
    speeds = []
    for _ in range(int(rep.duration_s / 0.02) + 40):
        rig.advance_s(0.02)
        speeds.append(np.abs(fake.qd) / np.array(fake_rtde.UR10E_SPEED_LIMITS))
    assert max(float(np.max(s)) for s in speeds) <= 0.105
    rig.advance_s(0.5)
    st = last(rig, "emu/robot/robot_1/state")
    assert st.mode == "tracking" and st.position_error_m < 0.003, (st.hold_reason, st.position_error_m)
    assert rig.control("start").ok


def test_approach_path_checked_against_the_workspace_box() -> None:
    """A joint path whose TCP leaves the box is refused before anything moves, naming where."""
    model = build_ur10e(LAB.flange_T_com("robot_1"))
    q0 = q_at("robot_1", (0.0, 0.0, 0.0))
    q1 = q_at("robot_1", (0.0, 0.3, 0.0))
    plan_approach(model, q0, q1, 0.1, (-1.3, -1.3, -0.5), (1.3, 1.3, 1.5))
    p0 = model.tcp_pose(q0).translation
    with pytest.raises(ValueError, match="workspace box"):
        plan_approach(model, q0, q1, 0.1, tuple(p0 - 0.05), tuple(p0 + 0.05))


# ---- tracking through ur_rtde vs the sim robot --------------------------------------------------------------------
DURATION_S = 4.0


def test_collision_tracking_through_ur_rtde_agrees_with_the_sim_robot(rigs) -> None:
    """The collision scenario (4 s: approach, contact at ≈ 2.5 s, separation) with the fake's servo dynamics through
    the ur_rtde backend: the isochronous tracking error (RMS and max, per satellite) within 10 % of the sim robot's.
    Measured (docs/controller.md): 0.258 vs 0.274 mm RMS, 1.52 vs 1.61 mm max (sat1) over 6 s."""
    sc_sim = load_scenario("collision")
    sim = Simulation(compile_plan(sc_sim, LAB, Overrides(simulate=True)), keep_messages=True)
    sim.run(DURATION_S)
    ref = compute_metrics(sim.messages).tracking
    sim.close()
    rig = rig_for(ur_scenario("collision", sensors="as_shipped"))
    rigs.append(rig)
    rig.advance_s(0.5)
    assert rig.control("start").ok
    rig.advance_s(DURATION_S)
    got = compute_metrics(rig.messages).tracking
    for sat in ("sat1", "sat2"):
        a, b = got[sat].position_m, ref[sat].position_m
        print(sat, "ur_rtde rms/max [mm]", a.rms * 1e3, a.max * 1e3, "sim", b.rms * 1e3, b.max * 1e3)
        assert a.rms == pytest.approx(b.rms, rel=0.10), (sat, a, b)
        assert a.max == pytest.approx(b.max, rel=0.10), (sat, a, b)


def test_robot_state_message_round_trip() -> None:
    """The new RobotState fields and the approach messages encode and decode."""
    from services.interfaces import codec

    for msg in (ApproachRequest(op="start", speed_fraction=0.2),
                ApproachReply(ok=True, state="approaching", progress=0.5, duration_s=2.0, distance_m=0.08)):
        assert codec.decode(codec.encode(msg), type(msg)) == msg
    assert "robot_mode" in RobotState.__struct_fields__ and "approach_progress" in RobotState.__struct_fields__
    assert SatelliteState.__struct_fields__


def test_ur_sensor_refuses_a_wrong_robot_payload() -> None:
    """Source "tcp": the robot compensates its own payload setting; one that differs from the lab's identified
    payload is refused at connect with both numbers."""
    fake = fake_for(LAB, "robot_1", q_at("robot_1", (0.0, 0.0, 0.0)))
    fake.payload_mass_kg = 0.2
    fake_rtde.CONTROLLERS["ur-x"] = fake
    try:
        with pytest.raises(ValueError, match=r"1\.200 kg"):
            UrFtBackend(UrFtParams(host="ur-x", payload_mass_kg=1.2), ((1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0), (0, 0, 0)),
                        ((1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0), (0, 0, 0)), fake_rtde.RTDEReceiveInterface)
    finally:
        fake_rtde.CONTROLLERS.clear()


def test_dashboard_shows_the_approach_and_the_robot_mode() -> None:
    """The dashboard's approach panel text: progress while approaching, the request while away, the mode by name."""
    from dashboard.app import approach_text

    assert "approaching" in approach_text(msgspec.structs.replace(_state(), hold_reason="approaching"))
    assert "42%" in approach_text(msgspec.structs.replace(_state(), hold_reason="approaching", approach_progress=0.42))
    assert "away from the start pose" in approach_text(msgspec.structs.replace(_state(),
                                                                               hold_reason="approach_required"))
    text = approach_text(msgspec.structs.replace(_state(), hold_reason="robot_mode", robot_mode="protective_stop"))
    assert "protective_stop" in text and "release" in text
    assert approach_text(None) == "Arm: —"


def _state() -> RobotState:
    from services.interfaces.messages import Pose, Quaternion, Twist, Vector3

    z = Vector3(0.0, 0.0, 0.0)
    pose = Pose(position=z, orientation=Quaternion(0.0, 0.0, 0.0, 1.0))
    return RobotState(timestamp=Time(sec=0, nsec=0), robot_id="robot_1", sat_id="sat1", q=[0.0] * 6, dq=[0.0] * 6,
                      q_cmd=[0.0] * 6, tcp_base=pose, tcp_R=pose, tcp_twist_R=Twist(linear=z, angular=z),
                      mode="holding", hold_reason="", position_error_m=0.0, rotation_error_rad=0.0, cycle=0,
                      overruns=0)
