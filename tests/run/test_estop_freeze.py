"""E-stop = freeze (issue 14, item 1), in `simulate`: the same nodes as live, deterministic.

An e-stop (or an operator pause) during the collision's contact stops the scenario clock within one ODS tick; the
release re-arms without moving anything; the resume first re-converges every robot at the bounded speed onto its
paused satellite and only then runs the scenario on; the outcome is the uninterrupted run's.

Truth: the uninterrupted run of the same scenario and seed. The scenario is the collision with the sensors' noise
switched off: the noise is drawn once per sensor sample, a pause adds samples (the sensors keep reading while the
scenario stands still), so with noise the interrupted run would see another noise sequence, and the noise alone moves
a final velocity by 1–3 % between seeds (measured over seeds 0–3: 0.00748–0.00770 m/s). Without noise the contact
packets, and so the final velocities, are the same numbers to round-off (bound 1e-9 relative).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from services.controller.reconverge import Reconvergence
from services.interfaces.messages import RobotState, SatelliteState
from services.interfaces.scenario import SCENARIO_DIR
from services.sim import Simulation

#: Scenario time inside the collision's contact (first touch 2.502 s, separation 2.546 s in this scenario).
T_IN_CONTACT_S = 2.52
T_END_S = 3.5


def quiet_collision(tmp: Path) -> str:
    """The shipped collision scenario with the sensors' noise off (see the module docstring)."""
    text = (SCENARIO_DIR / "collision.toml").read_text()
    for sensor in ("ft_1", "ft_2"):
        head = f'[[sensor]]\nid = "{sensor}"\nbackend = "sim"\n'
        assert head in text
        text = text.replace(head, head + "[sensor.sim]\nnoise_force_n = 0.0\nnoise_torque_nm = 0.0\n")
    path = tmp / "collision_quiet.toml"
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def scenario_path(tmp_path_factory: pytest.TempPathFactory) -> str:
    return quiet_collision(tmp_path_factory.mktemp("estop"))


def make(path: str) -> Simulation:
    return Simulation.of(path, keep_messages=True)


@pytest.fixture(scope="module")
def reference(scenario_path: str) -> Simulation:
    sim = make(scenario_path)
    sim.run(T_END_S)
    sim.close()
    return sim


def velocity_x(sim: Simulation, sat: str, t_scn: float) -> float:
    for k, m, _ in sim.messages:
        if k == f"emu/sat/{sat}/state" and m.run_state == "running" and m.scenario_time_s >= t_scn - 1e-12:
            return float(m.twist.linear.x)
    raise AssertionError(f"no running state of {sat} at {t_scn}")


def restitution(sim: Simulation) -> float:
    return -(velocity_x(sim, "sat1", T_END_S - 0.1) - velocity_x(sim, "sat2", T_END_S - 0.1)) / (
        velocity_x(sim, "sat1", 1.0) - velocity_x(sim, "sat2", 1.0))


def robot_states(sim: Simulation, since: int) -> list[RobotState]:
    return [m for _, m, _ in sim.messages[since:] if isinstance(m, RobotState)]


def tcp_speed(m: RobotState) -> float:
    v = m.tcp_twist_R.linear
    return math.sqrt(v.x * v.x + v.y * v.y + v.z * v.z)


@pytest.mark.parametrize("kind", ["estop", "pause"])
def test_a_stop_in_contact_freezes_and_resumes_to_the_uninterrupted_outcome(
    kind: str, scenario_path: str, reference: Simulation
) -> None:
    """E-stop (or operator pause) at 2.52 s, mid-contact, held 1 s — twice the sensors' contact hold timeout, the
    case that ended in a kick — then release (e-stop), resume: the scenario stood still from the tick after the
    command, nothing moved after the release, the robots re-converged no faster than the limit, and the final
    velocities and the restitution are the uninterrupted run's."""
    sim = make(scenario_path)
    tick_s = sim.ods.steps_per_tick * sim.plan.ods.step_s
    limit = min(cp.control.reconverge_speed_mps for cp in sim.plan.controllers.values())
    sim.advance(round(0.5e9))
    assert sim.control("start").ok
    sim.advance_to_scenario_time(T_IN_CONTACT_S)
    assert any(sim.ods._in_contact), "not in contact: the test would prove nothing"
    t_cmd = sim.ods.engine.time_s
    if kind == "estop":
        sim.estop(True, "test")
    else:
        assert sim.control("pause").ok
    sim.advance(sim.clock.now_ns() + round(0.004e9))  # two ODS ticks
    t_frozen = sim.ods.engine.time_s
    assert sim.ods.run_state == "paused" and sim.ods.pause_reason == ("e-stop" if kind == "estop" else "operator")
    assert t_frozen - t_cmd <= tick_s + 1e-12, (t_cmd, t_frozen)  # within one tick of the command
    sim.advance(sim.clock.now_ns() + round(1.0e9))
    assert sim.ods.engine.time_s == t_frozen  # the scenario clock stood still
    if kind == "estop":
        assert {(m.mode, m.hold_reason) for m in robot_states(sim, len(sim.messages) - 20)} == {("holding", "estop")}
        refused = sim.control("resume")
        assert not refused.ok and "e-stop is engaged" in refused.message
        sim.estop(False)
        mark = len(sim.messages)
        sim.advance(sim.clock.now_ns() + round(0.3e9))
        # released: re-armed, but nothing moves until the operator resumes
        assert sim.ods.run_state == "paused" and "resume" in sim.ods.pause_reason
        held = robot_states(sim, mark)[10:]  # after the release reached every node
        assert {(m.mode, m.hold_reason) for m in held} == {("holding", "paused")}
        for robot in ("robot_1", "robot_2"):  # set-points constant; the servo settles below 1e-6 rad (the
            q_cmd = np.array([m.q_cmd for m in held if m.robot_id == robot])  # "no motion" bound of issue 14)
            q = np.array([m.q for m in held if m.robot_id == robot])
            assert np.abs(q_cmd - q_cmd[0]).max() == 0.0 and np.abs(q - q[0]).max() < 1e-6, robot
    mark = len(sim.messages)
    reply = sim.control("resume")
    assert reply.ok and reply.state == "resuming", reply
    for _ in range(500):
        if sim.ods.run_state == "running":
            break
        sim.advance(sim.clock.now_ns() + round(0.01e9))
    assert sim.ods.run_state == "running"
    resuming = [m for _, m, _ in sim.messages[mark:] if isinstance(m, SatelliteState) and m.run_state != "running"]
    assert resuming and {m.scenario_time_s for m in resuming} == {t_frozen}  # it stood still until it ran on
    converging = robot_states(sim, mark)
    assert {m.hold_reason for m in converging if m.mode == "converging"} >= {"converged"}
    fastest = max(tcp_speed(m) for m in converging)
    assert fastest <= limit, (fastest, limit)
    sim.advance_to_scenario_time(T_END_S)
    sim.close()
    for sat in ("sat1", "sat2"):
        v, v_ref = velocity_x(sim, sat, T_END_S - 0.1), velocity_x(reference, sat, T_END_S - 0.1)
        assert abs(v - v_ref) <= 1e-9 * abs(v_ref), (sat, v, v_ref)
    e, e_ref = restitution(sim), restitution(reference)
    assert abs(e - e_ref) <= 1e-9 and abs(e_ref - (sim.plan.expected_restitution or 0.0)) < 0.02, (e, e_ref)


def test_start_is_refused_while_the_estop_is_engaged(scenario_path: str) -> None:
    """An e-stop before the start: start refused with the reason; after the release it starts."""
    sim = make(scenario_path)
    sim.estop(True)
    sim.advance(round(0.1e9))
    reply = sim.control("start")
    assert not reply.ok and "e-stop" in reply.message
    sim.estop(False)
    sim.advance(sim.clock.now_ns() + round(0.01e9))
    assert sim.control("start").ok
    sim.close()


def test_reset_during_contact_then_start_runs_the_scenario_again(scenario_path: str, reference: Simulation) -> None:
    """The operator sequence that crashed the ODS (2 of 2 live): reset during the contact, then start. Contact
    packets of the old run still arrive after the reset (the sensors repeat their last one); the new run must
    neither crash nor use them: it is the uninterrupted run again."""
    sim = make(scenario_path)
    sim.advance(round(0.5e9))
    assert sim.control("start").ok
    sim.advance_to_scenario_time(T_IN_CONTACT_S)
    assert sim.control("reset").ok
    sim.advance(sim.clock.now_ns() + round(0.2e9))
    assert sim.control("start").ok
    sim.advance_to_scenario_time(T_END_S)
    sim.close()
    assert sim.ods.run_state == "running"
    for sat in ("sat1", "sat2"):
        v, v_ref = velocity_x(sim, sat, T_END_S - 0.1), velocity_x(reference, sat, T_END_S - 0.1)
        assert abs(v - v_ref) <= 1e-9 * abs(v_ref), (sat, v, v_ref)


def test_reconvergence_reference_is_bounded_and_ends_at_the_goal() -> None:
    """Per 2 ms step the reference moves ≤ speed·dt and turns ≤ rate·dt, and it stops exactly at the goal; its
    duration is the slower of distance/speed and angle/rate plus the acceleration time (trapezoidal profile)."""
    rng = np.random.default_rng(3)
    dt = 0.002
    for _ in range(20):
        start = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3) * 0.3)
        goal = pin.SE3(pin.exp3(rng.normal(size=3) * 0.05) @ start.rotation, start.translation + rng.normal(size=3)
                       * 0.02)
        speed, rate = 0.02, 0.2
        rc = Reconvergence(start, goal, speed, rate, accel_time_s=0.25)
        prev, steps = rc.pose(), 0
        while not rc.done:
            cur = rc.step(dt)
            steps += 1
            assert np.linalg.norm(cur.translation - prev.translation) <= speed * dt * (1 + 1e-9)
            assert np.linalg.norm(pin.log3(cur.rotation @ prev.rotation.T)) <= rate * dt * (1 + 1e-9)
            prev = cur
            assert steps < 100_000
        assert np.allclose(rc.pose().homogeneous, goal.homogeneous, atol=1e-12)
        duration = max(rc.distance_m / speed, rc.angle_rad / rate)
        assert duration <= steps * dt <= duration + 0.25 + 2 * dt, (steps * dt, duration)
    same = Reconvergence(goal, goal, 0.02, 0.2)
    assert same.done and np.allclose(same.step(dt).homogeneous, goal.homogeneous)


def test_the_sensor_keeps_the_running_state_over_the_paused_one() -> None:
    """A paused state with the same scenario time as a running one not yet paired must not replace it: the
    packet of that interval is the one the ODS needs to resume (it would wait for it, then pause again)."""
    from services.core.contact import ContactParams
    from services.ftsensor.emulated_contact import StateContact
    from services.interfaces.messages import Pose, Quaternion, Time, Twist, Vector3, Wrench

    def state(sat: str, x: float, v: float, run_state: str) -> SatelliteState:
        z = Vector3(0.0, 0.0, 0.0)
        return SatelliteState(timestamp=Time.from_ns(1), sat_id=sat, scenario_time_s=2.5, run_state=run_state,
                              pose=Pose(position=Vector3(x, 0.0, 0.0), orientation=Quaternion(0.0, 0.0, 0.0, 1.0)),
                              twist=Twist(linear=Vector3(v, 0.0, 0.0), angular=z),
                              applied_wrench=Wrench(force=z, torque=z))

    size = np.array([0.2, 0.2, 0.1])
    sc = StateContact("sat1", size, "sat2", size, ContactParams(stiffness=1e3, exponent=1.0, restitution=0.2),
                      lead_s=0.002, hold_s=0.002)
    assert sc.offer([state("sat1", 0.0995, -0.04, "running"), state("sat1", 0.0995, -0.04, "paused")], [],
                    pin.SE3.Identity()) == []
    stepped = sc.offer([], [state("sat2", -0.0995, 0.04, "running")], pin.SE3.Identity())
    assert len(stepped) == 1 and stepped[0][4] and stepped[0][0][0] > 0.0, stepped  # engaged, pushing sat1 to +x


def test_the_dashboard_names_the_freeze_state() -> None:
    """Latched → released, awaiting resume → re-converging (with the robots already there) → nothing."""
    from dashboard.mapping import freeze_summary
    from services.interfaces.messages import Pose, Quaternion, Time, Twist, Vector3

    def robot(mode: str, reason: str) -> RobotState:
        z = Vector3(0.0, 0.0, 0.0)
        pose = Pose(position=z, orientation=Quaternion(0.0, 0.0, 0.0, 1.0))
        return RobotState(timestamp=Time.from_ns(1), robot_id="r", sat_id="s", q=[0.0] * 6, dq=[0.0] * 6,
                          q_cmd=[0.0] * 6, tcp_base=pose, tcp_R=pose, tcp_twist_R=Twist(linear=z, angular=z),
                          mode=mode, hold_reason=reason, position_error_m=0.0, rotation_error_rad=0.0, cycle=0,
                          overruns=0)

    assert "e-stop latched" in freeze_summary(True, "paused", "e-stop", [])
    assert "awaiting resume" in freeze_summary(False, "paused", "e-stop released: resume to continue", [])
    text = freeze_summary(False, "resuming", "re-converging the robots",
                          [robot("converging", "converged"), robot("converging", "reconverging")])
    assert "re-converging" in text and "1/2" in text
    assert freeze_summary(False, "running", "", [robot("tracking", "")]) == ""
    assert freeze_summary(False, "paused", "operator", []) == ""
