"""The run plan (`services.plan`): every cross-block decision in one place, checked end to end.

The decision with the most consequence is who applies a scripted push. Truth: a push of impulse J on a free
satellite of mass m changes its velocity by J/m (Newton), whatever way the run is wired — applied once. A
double count (the ODS adding it *and* a simulated sensor feeling it) gives 2·J/m; a missing one 0.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from services.interfaces.keys import Keys
from services.interfaces.lab import LAB_DIR
from services.interfaces.messages import OdsControlRequest, SatelliteState
from services.ods.node import OdsNode
from services.plan import Overrides, load_plan
from services.runtime.bus import LocalBus
from services.runtime.clock import SimClock
from services.sim import Simulation

MASS_KG = 4.0
PUSH_T_S, PUSH_DUR_S = 1.0, 0.2
PUSH_F = (0.0, 2.0, 0.0)  # J = 0.4 N·s → Δv = 0.1 m/s along y
#: 1 %: the issue's bound. The measured path adds sensor noise (0.01 N per axis at 500 Hz: over the 0.2 s push
#: σ ≈ 0.01·√100·0.002 = 2e-4 N·s, 0.05 % of J), the tare residual (≈ 1e-3 N · 0.2 s, 0.05 %) and, over CAN, the
#: counts quantisation (≈ 0.01 N, 0.5 % worst case, averaging out); a double count would be off by 100 %.
TOL = 0.01

SCENARIO = """
lab = "default"
[scenario]
name = "push_once"
[ods]
publish_hz = 100.0
[[satellite]]
id = "sat1"
mass_kg = {mass}
robot = "robot_1"
sensor = "ft_1"
[[satellite.push]]
t_s = {t}
duration_s = {d}
force_n = [{fx}, {fy}, {fz}]
[[robot]]
id = "robot_1"
[[sensor]]
id = "ft_1"
backend = "{backend}"
"""


def write_scenario(tmp: Path, backend: str) -> Path:
    """A one-satellite scenario with one push and a sensor of the given backend, in the default lab with CAN
    reply timeouts of 0.5 s: the device emulator is a thread of this process, and on a loaded 2-core machine its
    replies can take longer than the real device's 10 ms (a timeout would fault samples, not double a push)."""
    lab = tmp / "lab_slow_can.toml"
    text = (LAB_DIR / "default.toml").read_text()
    lab.write_text(re.sub(r'(?m)^(can_channel = .*)$', r"\1\ncan_timeout_s = 0.5", text))
    p = tmp / f"push_once_{backend}.toml"
    p.write_text(SCENARIO.format(mass=MASS_KG, t=PUSH_T_S, d=PUSH_DUR_S, fx=PUSH_F[0], fy=PUSH_F[1], fz=PUSH_F[2],
                                 backend=backend).replace('lab = "default"', f'lab = "{lab}"'))
    return p


def expected_dv() -> np.ndarray:
    return np.asarray(PUSH_F) * PUSH_DUR_S / MASS_KG


def velocity_at(states: list[SatelliteState], t_scn: float) -> np.ndarray:
    for m in states:
        if m.run_state == "running" and m.scenario_time_s >= t_scn:
            v = m.twist.linear
            return np.array([v.x, v.y, v.z])
    raise AssertionError(f"no running state at t={t_scn}")


def assert_applied_once(states: list[SatelliteState]) -> None:
    dv = velocity_at(states, PUSH_T_S + PUSH_DUR_S + 0.1) - velocity_at(states, PUSH_T_S - 0.1)
    exp = expected_dv()
    assert np.linalg.norm(dv - exp) <= TOL * np.linalg.norm(exp), (dv, exp)


# ---- the decisions, as compiled ------------------------------------------------------------------------------


def test_who_applies_the_push_is_decided_once(tmp_path: Path) -> None:
    """A `can` sensor: live on real CAN nobody feels the scripted push, so the ODS applies it; under simulate
    (the sensor becomes simulated) or on the CAN device emulator (fed by the simulated physics) the sensor feels
    it and the ODS does not. A sim sensor always feels it. The two blocks' plans always agree."""
    can = write_scenario(tmp_path, "can")
    sim = write_scenario(tmp_path, "sim")
    ur = write_scenario(tmp_path, "ur")
    cases = {
        ("can", "live"): (load_plan(can), "ods"),
        ("can", "simulate"): (load_plan(can, overrides=Overrides(simulate=True)), "sensor"),
        ("can", "emulator"): (load_plan(can, overrides=Overrides(sensor_backend={"ft_1": "can_emulator"})), "sensor"),
        ("sim", "live"): (load_plan(sim), "sensor"),
        ("sim", "forced can"): (load_plan(sim, overrides=Overrides(sensor_backend={"ft_1": "can"})), "ods"),
        # the UR10e's built-in sensor feels only the real world: the ODS applies the scripted push
        ("ur", "live"): (load_plan(ur), "ods"),
        ("ur", "simulate"): (load_plan(ur, overrides=Overrides(simulate=True)), "sensor"),
        ("sim", "forced ur"): (load_plan(sim, overrides=Overrides(sensor_backend={"ft_1": "ur"})), "ods"),
    }
    for case, (plan, applier) in cases.items():
        sat = plan.ods.satellites[0]
        assert sat.push_applier == applier, case
        ods_pushes, sensor_pushes = plan.ods.direct_pushes[0], plan.sensor("ft_1").pushes
        assert len(ods_pushes) + len(sensor_pushes) == 1, case  # exactly one block has it
        assert (len(sensor_pushes) == 1) == (applier == "sensor"), case
    assert cases[("can", "simulate")][0].sensor("ft_1").backend == "sim"
    assert cases[("can", "live")][0].sensor("ft_1").backend == "can"
    assert cases[("ur", "simulate")][0].sensor("ft_1").backend == "sim"
    assert cases[("ur", "live")][0].sensor("ft_1").backend == "ur"


def test_ur_sensor_initial_pose_and_approach_flow_through_the_plan(tmp_path: Path) -> None:
    """Backend `ur` (source tcp): the robot already removed the payload's weight, so the processing removes it no
    second time, and the sensor plan carries the robot's RTDE link; `initial_pose`, the robot's backend and box
    reach the ODS plan (a real arm is watched, a simulated one only when it gives an initial pose);
    `approach_speed_fraction` reaches the controller and the dashboard."""
    text = write_scenario(tmp_path, "ur").read_text()
    text = text.replace('sensor = "ft_1"\n', 'sensor = "ft_1"\ninitial_pose = "robot_tcp"\n', 1)
    text = text.replace('id = "robot_1"\n', 'id = "robot_1"\nbackend = "ur_rtde"\napproach_speed_fraction = 0.25\n', 1)
    path = tmp_path / "ur_tcp.toml"
    path.write_text(text)
    live, simulated = load_plan(path), load_plan(path, overrides=Overrides(simulate=True))
    sp = live.sensor("ft_1")
    assert sp.backend == "ur" and sp.processing.payload_mass_kg == 0.0
    assert sp.ur_rtde is not None and sp.ur_rtde == live.controller("robot_1").ur_rtde
    assert sp.payload_mass_kg > 0.0  # the lab's identified payload, which the robot's own setting must match
    assert simulated.sensor("ft_1").processing.payload_mass_kg == sp.payload_mass_kg  # a sim sensor compensates
    assert simulated.sensor("ft_1").ur_rtde is None
    for plan, backend in ((live, "ur_rtde"), (simulated, "sim")):
        sat = plan.ods.satellites[0]
        assert (sat.initial_pose, sat.robot_backend) == ("robot_tcp", backend)
        assert sat.workspace_m == (plan.controller("robot_1").control.workspace_min_m,
                                   plan.controller("robot_1").control.workspace_max_m)
        assert plan.ods.robot_tcp_satellites == [("sat1", "robot_1")]
        assert plan.ods.watched_robots == ["robot_1"]
        assert plan.controller("robot_1").approach_speed_fraction == 0.25
        assert plan.dashboard.robots[0].backend == backend
        assert plan.dashboard.robots[0].approach_speed_fraction == 0.25
    plain = load_plan(write_scenario(tmp_path, "sim"), overrides=Overrides(simulate=True))
    assert plain.ods.watched_robots == []  # a simulated robot giving no initial pose: no robot states decoded
    assert plain.controller("robot_1").approach_speed_fraction == 0.1


def test_defaults_come_from_the_cores() -> None:
    """A key the file leaves out takes the default of the core type that uses it (one definition)."""
    from services.controller.core import ControllerParams
    from services.core.contact import ContactParams
    from services.core.ik import IKGains

    plan = load_plan("free_floating")
    cp = plan.controller("robot_1")
    d = ControllerParams()
    assert (cp.control.workspace_min_m, cp.control.workspace_max_m) == (d.workspace_min_m, d.workspace_max_m)
    assert cp.control.feedforward_s == d.feedforward_s and cp.control.stale_timeout_s == d.stale_timeout_s
    assert cp.solver.gains == IKGains()
    assert plan.sensor("ft_1").contact.params == ContactParams()  # free_floating has no [contact]
    # what a file says wins over the core default
    assert load_plan("collision").sensor("ft_1").contact.params.max_substep_s == 0.0005


def test_estop_fields_reach_the_block_plans(tmp_path: Path) -> None:
    """The re-convergence bounds: absent = `ControllerParams`' default, written = the file's value, both in
    `ControllerPlan.control`; a recorded run (`Overrides.require_recorder`) reaches `OdsPlan`; the lockstep
    catch-up cap follows `[contact] pose_source` with two sensed satellites."""
    from services.controller.core import ControllerParams
    from services.interfaces.scenario import SCENARIO_DIR

    d = ControllerParams()
    cp = load_plan("collision").controller("robot_1").control
    assert (cp.reconverge_speed_mps, cp.reconverge_rate_radps, cp.reconverge_tolerance_m,
            cp.reconverge_tolerance_rad) == (d.reconverge_speed_mps, d.reconverge_rate_radps,
                                            d.reconverge_tolerance_m, d.reconverge_tolerance_rad)
    text = (SCENARIO_DIR / "collision.toml").read_text()
    head = '[[robot]]\nid = "robot_1"\nbackend = "sim"\n'
    assert head in text
    text = text.replace(head, head + "[robot.safety]\nreconverge_speed_mps = 0.05\nreconverge_tolerance_m = 0.002\n")
    path = tmp_path / "collision_fast_reconverge.toml"
    path.write_text(text)
    plan = load_plan(path)
    c1, c2 = plan.controller("robot_1").control, plan.controller("robot_2").control
    assert (c1.reconverge_speed_mps, c1.reconverge_tolerance_m) == (0.05, 0.002)
    assert c1.reconverge_rate_radps == d.reconverge_rate_radps
    assert c2.reconverge_speed_mps == d.reconverge_speed_mps
    assert not plan.ods.require_recorder
    assert load_plan("collision", overrides=Overrides(require_recorder=True)).ods.require_recorder
    assert load_plan("collision").ods.lockstep_contact == (plan.sensors["ft_1"].contact.pose_source == "ods")


def test_scenario_version_changes_with_content(tmp_path: Path) -> None:
    """The content hash identifies what a service runs: same file → same hash, another push → another hash."""
    a = load_plan(write_scenario(tmp_path, "sim")).scenario
    b = load_plan(write_scenario(tmp_path, "sim")).scenario
    assert a == b and len(a.content_hash) == 12
    p = tmp_path / "push_once_sim.toml"
    p.write_text(p.read_text().replace("t_s = 1.0", "t_s = 1.5"))
    assert load_plan(p).scenario.content_hash != a.content_hash


# ---- end to end: exactly once ----------------------------------------------------------------------------------


def _simulated_states(plan: object, run_s: float) -> list[SatelliteState]:
    sim = Simulation(plan, keep_messages=True)  # type: ignore[arg-type]
    try:
        sim.run(run_s)
    finally:
        sim.close()
    return [m for k, m, _ in sim.messages if k == "emu/sat/sat1/state"]  # type: ignore[misc]


def test_can_sensor_under_simulate_applies_the_push_once(tmp_path: Path) -> None:
    """`simulate` of a scenario with a `can` sensor: the sensor is simulated, feels the push; Δv = J/m."""
    plan = load_plan(write_scenario(tmp_path, "can"), overrides=Overrides(simulate=True))
    assert_applied_once(_simulated_states(plan, PUSH_T_S + PUSH_DUR_S + 0.3))


def test_can_emulator_applies_the_push_once(tmp_path: Path) -> None:
    """The sensor on the ATI Net CAN device emulator (real CAN frames over python-can's virtual bus): the emulated
    transducer feels the push, the ODS does not add it; Δv = J/m."""
    pytest.importorskip("can")
    plan = load_plan(write_scenario(tmp_path, "can"), overrides=Overrides(sensor_backend={"ft_1": "can_emulator"}))
    assert plan.sensor("ft_1").backend == "can_emulator" and plan.controller("robot_1").backend == "sim"
    assert_applied_once(_simulated_states(plan, PUSH_T_S + PUSH_DUR_S + 0.3))


def test_real_can_sensor_push_is_applied_by_the_ods(tmp_path: Path) -> None:
    """Live on real CAN hardware nothing feels a scripted push: the ODS applies it itself. The ODS alone, fed
    no measured wrench, gives exactly Δv = J/m (the push is averaged over its steps: exact impulse)."""
    plan = load_plan(write_scenario(tmp_path, "can")).ods
    clock = SimClock(0)
    bus = LocalBus(clock)
    node = OdsNode(bus, Keys("emu"), plan)
    states: list[SatelliteState] = []
    bus.taps.append(lambda k, m, t: states.append(m) if k == "emu/sat/sat1/state" else None)  # type: ignore[arg-type]
    assert node.control(OdsControlRequest(command="start")).ok
    period = round(1e9 / plan.loop_hz)
    for k in range(1, round((PUSH_T_S + PUSH_DUR_S + 0.3) * plan.loop_hz)):
        clock.advance_to(k * period)
        node.tick(k * period)
    dv = velocity_at(states, PUSH_T_S + PUSH_DUR_S + 0.1) - velocity_at(states, PUSH_T_S - 0.1)
    # CW coupling over 0.4 s changes it by ω·Δv·t ≈ 1e-3 · 0.1 · 0.4 = 4e-5 m/s: 4e-4 relative
    np.testing.assert_allclose(dv, expected_dv(), atol=1e-3 * np.linalg.norm(expected_dv()))


@pytest.mark.live
def test_live_sim_sensor_applies_the_push_once(tmp_path: Path) -> None:
    """`orbitemu up` of a scenario with a sim sensor: real processes over Zenoh on loopback; the sensor process
    feels the push, the ODS process does not add it; Δv = J/m."""
    from tests.support import running_up, wait_until

    path = write_scenario(tmp_path, "sim")
    with running_up(str(path)) as (_up, tap, _ep):
        tap.wait_alive(["ods/ods", "controller/robot_1", "ftsensor/ft_1"])
        assert tap.start().ok

        def t_scn() -> float:
            m = tap.last("emu/sat/sat1/state")
            return m.scenario_time_s if m is not None else -1.0

        wait_until(lambda: t_scn() >= PUSH_T_S + PUSH_DUR_S + 0.2, 60, "past the push")
        msgs = tap.snapshot()
    assert_applied_once([m for k, m, _ in msgs if k == "emu/sat/sat1/state"])


def test_docking_ports_time_scale_and_the_engine_are_plan_decisions() -> None:
    """The ops scenario fields reach the ODS only through its plan: each satellite's docking port (the file's
    numbers), the pair's envelope (the stricter limits of both ports), the engine choice, and `[ods]
    time_scale`; the ODS node builds the engine the plan names."""
    from services.interfaces.scenario import load_scenario
    from services.ods.docking_engine import DockingEngine
    from services.ods.engine import OdsEngine

    sc = load_scenario("docking")
    plan = load_plan("docking", overrides=Overrides(simulate=True))
    for sat, s in zip(plan.ods.satellites, sc.satellite, strict=True):
        assert s.docking is not None and sat.docking is not None
        np.testing.assert_array_equal(sat.docking.port.position_body, s.docking.port_position_m)
        np.testing.assert_array_equal(sat.docking.port.axis_body, s.docking.port_axis)
        assert sat.docking.envelope.max_relative_speed_mps == s.docking.max_relative_speed_mps
    (pair,) = plan.ods.dock_pairs
    a, b = (s.docking for s in sc.satellite)
    assert a is not None and b is not None
    assert (pair.i, pair.j) == (0, 1) and pair.latch == (a.latch or b.latch)
    assert pair.envelope.max_lateral_m == min(a.max_lateral_m, b.max_lateral_m)
    assert pair.envelope.capture_distance_m == max(a.capture_distance_m, b.capture_distance_m)
    assert plan.ods.engine == "docking" and plan.ods.time_scale == 1.0
    clock = SimClock(0)
    assert isinstance(OdsNode(LocalBus(clock), Keys("emu"), plan.ods).engine, DockingEngine)

    gg = load_plan("gravity_gradient", overrides=Overrides(simulate=True))
    assert gg.ods.engine == "free" and gg.ods.dock_pairs == () and gg.ods.time_scale == 100.0
    assert type(OdsNode(LocalBus(SimClock(0)), Keys("emu"), gg.ods).engine) is OdsEngine
