"""Docking with capture (issue 18): port geometry, the momentum-conserving merge, the stack engine, and the two
scenarios (`docking`: capture; `docking_miss`: too fast, bounces) in `simulate` and live.

Truths: pinocchio's own spatial-inertia algebra (combined mass, COM and inertia of two bodies), linear and
angular momentum computed here from the members' states just before and just after the merge at the same
instant, rigid-body kinematics (members keep their relative pose), the CW closed form for the system's COM
(internal forces — contact, latch — never move it: eqs. 1–3 are linear), the scenario's restitution for the
bounce, Newton's laws for a push on the stack.
"""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from services.core.attitude import quaternion_to_matrix
from services.core.cw import cw_stm
from services.core.docking import BodyState, Envelope, Port, check_ports, merge
from services.core.orbit import mean_motion
from services.interfaces.messages import RobotState, SatelliteState
from services.interfaces.scenario import load_scenario
from services.ods.docking_engine import DockingEngine
from services.plan import Overrides, load_plan
from services.recorder.metrics import compute_metrics
from services.sim import Simulation
from tests.support import running_up, wait_until

RNG = np.random.default_rng(18)


def random_body(rng: np.random.Generator) -> BodyState:
    q = rng.normal(size=4)
    rot = quaternion_to_matrix(q / np.linalg.norm(q))
    return BodyState(rng.normal(scale=0.3, size=3), rng.normal(scale=0.05, size=3), rot,
                     rng.normal(scale=0.02, size=3), float(rng.uniform(0.5, 5.0)),
                     np.diag(rng.uniform(0.002, 0.05, size=3)))


def p_total(bodies: list[BodyState]) -> np.ndarray:
    return sum(b.mass * b.velocity for b in bodies)  # type: ignore[return-value]


def l_total(bodies: list[BodyState]) -> np.ndarray:
    """Angular momentum about the origin of R: Σ R I Rᵀ ω + r × m v."""
    return sum(b.rotation @ b.inertia_body @ b.rotation.T @ b.rate_R + np.cross(b.position, b.mass * b.velocity)
               for b in bodies)  # type: ignore[return-value]


# ---- the pure core ----------------------------------------------------------------------------------------------


def test_merge_matches_pinocchio_and_conserves_momentum() -> None:
    for _ in range(20):
        a, b = random_body(RNG), random_body(RNG)
        st = merge(a, b)
        ia = pin.Inertia(a.mass, a.position, a.rotation @ a.inertia_body @ a.rotation.T)
        ib = pin.Inertia(b.mass, b.position, b.rotation @ b.inertia_body @ b.rotation.T)
        both = ia + ib
        assert st.mass == pytest.approx(both.mass, rel=1e-15)
        np.testing.assert_allclose(st.position, both.lever, atol=1e-15)
        np.testing.assert_allclose(st.rotation @ np.diag(st.principal_inertia) @ st.rotation.T, both.inertia,
                                   atol=1e-15)
        assert np.linalg.det(st.rotation) == pytest.approx(1.0, abs=1e-12)
        # the members on the stack at the merge instant are the bodies themselves
        after = []
        for k, body in enumerate((a, b)):
            p, v, rot = st.member(k, st.position, st.velocity, st.rotation, st.rate_R)
            np.testing.assert_allclose(p, body.position, atol=1e-14)
            np.testing.assert_allclose(rot, body.rotation, atol=1e-14)
            after.append(BodyState(p, v, rot, st.rate_R, body.mass, body.inertia_body))
        for f in (p_total, l_total):
            before_v, after_v = f([a, b]), f(after)
            assert np.linalg.norm(after_v - before_v) <= 1e-12 * np.linalg.norm(before_v)


def test_port_check_geometry() -> None:
    env = Envelope(0.001, 0.03, 0.005, 0.035)
    eye = np.eye(3)
    a = BodyState(np.array([0.1, 0.0, 0.0]), np.array([-0.01, 0, 0]), eye, np.zeros(3), 1.0, np.eye(3))
    b = BodyState(np.array([-0.1005, 0.003, 0.0]), np.array([0.01, 0, 0]), eye, np.array([0, 0, 0.1]), 1.0,
                  np.eye(3))
    pa, pb = Port(np.array([-0.1, 0, 0]), np.array([-1.0, 0, 0])), Port(np.array([0.1, 0, 0]), np.array([1.0, 0, 0]))
    chk = check_ports(a, pa, b, pb, env)
    assert chk.gap_m == pytest.approx(0.0005, abs=1e-15)
    assert chk.lateral_m == pytest.approx(0.003, abs=1e-15)
    assert chk.angle_rad == 0.0
    # b's port point moves with b's spin: v = v_b + ω × (0.1, 0, 0) = (0.01, 0.01, 0); relative to a's (-0.01, 0, 0)
    assert chk.relative_speed_mps == pytest.approx(math.hypot(0.02, 0.01), rel=1e-12)
    assert chk.inside
    tilt = quaternion_to_matrix(np.array([0, 0, math.sin(0.025), math.cos(0.025)]))  # 0.05 rad about z
    b2 = BodyState(b.position, b.velocity, tilt, np.zeros(3), 1.0, np.eye(3))
    chk2 = check_ports(a, pa, b2, pb, env)
    assert chk2.angle_rad == pytest.approx(0.05, abs=1e-9)
    # the tilt also swings b's port point 0.1 m × sin 0.05 = 5 mm sideways: 8 mm > 5 mm
    assert chk2.lateral_m == pytest.approx(0.003 + 0.1 * math.sin(0.05), abs=1e-12)
    assert chk2.failed == ("lateral misalignment", "angle")


# ---- the engine ------------------------------------------------------------------------------------------------


def docking_engine(name: str = "docking") -> tuple[DockingEngine, float]:
    ods = load_plan(name, overrides=Overrides(simulate=True)).ods  # the ODS's engine choice: the plan's
    assert ods.engine == "docking" and ods.omega_radps == mean_motion(load_scenario(name).orbit.altitude_m)
    return DockingEngine(ods.specs, ods.omega_radps, ods.step_s, ods.dock_pairs), ods.omega_radps


def run_to_capture(eng: DockingEngine) -> None:
    z = np.zeros((2, 3))
    for _ in range(20000):
        eng.step(z, z)
        if eng.stack is not None:
            return
    raise AssertionError("no capture")


def test_internal_contact_cancels_and_a_push_moves_the_stack() -> None:
    """After capture, equal and opposite forces at a common contact point (the mockups pressing on each other)
    leave the stack's motion as without them (to round-off); a push on one member changes the stack's linear
    momentum by F·dt and its angular momentum about the COM by (r − c) × F·dt."""
    e1, _ = docking_engine()
    e2, _ = docking_engine()
    run_to_capture(e1)
    run_to_capture(e2)
    f = np.array([-2.0, 0.7, 0.3])
    force = np.array([f, -f])
    z = np.zeros((2, 3))
    for _ in range(200):
        rows = e1.rows()  # the contact point between the faces, on the turning stack
        contact = (np.asarray(rows[0][0]) + np.asarray(rows[1][0])) / 2 + np.array([0.0, 0.03, 0.01])
        torque = np.array([np.cross(contact - rows[0][0], f), np.cross(contact - rows[1][0], -f)])
        e1.step(force, torque)
        e2.step(z, z)
    for r1, r2 in zip(e1.rows(), e2.rows(), strict=True):
        for x1, x2 in zip(r1, r2, strict=True):
            np.testing.assert_allclose(x1, x2, atol=1e-13)
    # a push of 0.5 N on sat1 along y for one step
    before = [e2.body(0), e2.body(1)]
    c = e2.stack.position if e2.stack else None
    assert c is not None
    c_now = (before[0].mass * before[0].position + before[1].mass * before[1].position) / 2.0
    push = np.array([[0.0, 0.5, 0.0], [0.0, 0.0, 0.0]])
    dt = e2.step_s
    e2.step(push, z)
    after = [e2.body(0), e2.body(1)]
    dp = p_total(after) - p_total(before)
    # plus CW's own terms over the step (Coriolis 2Ω·ẏ·dt·M ≈ 5e-10 here), far below F·dt = 5e-4
    np.testing.assert_allclose(dp, push[0] * dt, atol=2e-9)
    arm = before[0].position - c_now
    dl = l_total(after) - l_total(before)  # about the origin: Δ(c × P) + Δ L_c; c moves by v dt + ½ a dt²
    expected = np.cross(arm, push[0]) * dt + np.cross(c_now, push[0]) * dt
    assert np.linalg.norm(dl - expected) < 1e-3 * np.linalg.norm(expected) + 1e-12


# ---- the scenarios in simulate ------------------------------------------------------------------------------


def simulate(name: str, duration_s: float) -> Simulation:
    sim = Simulation.of(name, keep_messages=True)
    sim.run(duration_s)
    sim.close()
    return sim


@pytest.fixture(scope="module")
def docking() -> Simulation:
    return simulate("docking", 6.5)


@pytest.fixture(scope="module")
def docking_miss() -> Simulation:
    return simulate("docking_miss", 4.0)


def states(sim: Simulation, sat: str) -> list[SatelliteState]:
    return [m for k, m, _ in sim.messages if k == f"emu/sat/{sat}/state" and m.run_state == "running"]


def test_docking_captures_with_momentum_conserved_at_the_merge(docking: Simulation) -> None:
    eng = docking.ods.engine
    assert isinstance(eng, DockingEngine)
    (ev,) = eng.events
    assert ev.captured and ev.after is not None and ev.ids == ("sat1", "sat2")
    assert ev.check.relative_speed_mps == pytest.approx(0.02, rel=1e-3)
    p0, p1 = p_total(list(ev.before)), p_total(list(ev.after))
    l0, l1 = l_total(list(ev.before)), l_total(list(ev.after))
    scale_p = sum(b.mass * np.linalg.norm(b.velocity) for b in ev.before)  # the momenta are opposite: P ≈ 0
    assert np.linalg.norm(p1 - p0) <= 1e-9 * scale_p, (p0, p1)
    assert np.linalg.norm(l1 - l0) <= 1e-9 * np.linalg.norm(l0), (l0, l1)
    assert np.linalg.norm(l0) > 1e-6  # the 2 mm offset gives the stack a spin: the angular check is not trivial


def rel_pose(a: SatelliteState, b: SatelliteState) -> tuple[np.ndarray, np.ndarray]:
    """Pose of b in a's body frame: (position, rotation)."""
    qa, qb = a.pose.orientation, b.pose.orientation
    ra = quaternion_to_matrix(np.array([qa.x, qa.y, qa.z, qa.w]))
    rb = quaternion_to_matrix(np.array([qb.x, qb.y, qb.z, qb.w]))
    pa, pb = a.pose.position, b.pose.position
    return ra.T @ (np.array([pb.x, pb.y, pb.z]) - np.array([pa.x, pa.y, pa.z])), ra.T @ rb


def test_the_stack_moves_rigidly_and_the_robots_follow(docking: Simulation) -> None:
    s1, s2 = states(docking, "sat1"), states(docking, "sat2")
    by_t = {m.scenario_time_s: m for m in s2}
    pairs = [(a, by_t[a.scenario_time_s]) for a in s1 if a.docked_with == "sat2" and a.scenario_time_s in by_t]
    assert len(pairs) > 200 and all(b.docked_with == "sat1" for _, b in pairs)
    p0, r0 = rel_pose(*pairs[0])
    for a, b in pairs:
        p, r = rel_pose(a, b)
        assert np.linalg.norm(p - p0) < 1e-9 and np.abs(r - r0).max() < 1e-9
    # the stack turns (the off-centre capture's spin): the members' poses do change in R
    qa, qz = pairs[0][0].pose.orientation, pairs[-1][0].pose.orientation
    assert abs(qa.z - qz.z) > 1e-5
    # 1 mm between the faces at the latch: the boxes never touched, no contact force at all
    assert all(m.applied_wrench.force.x == 0.0 for m in s1)
    tracking = compute_metrics(docking.messages).tracking
    for sat in ("sat1", "sat2"):
        assert tracking[sat].position_tracking_m.max < 1e-3  # mm-level VFDM tracking, as in the collision
    robots = [m for k, m, _ in docking.messages if k == "emu/robot/robot_1/state" and isinstance(m, RobotState)]
    assert robots[-1].mode == "tracking"


def com_cw_error(sim: Simulation) -> float:
    """Largest distance of the two satellites' COM from the CW closed form of its initial state."""
    sc = load_scenario(sim.plan.scenario.name)  # the file as written (the test's truth)
    omega = mean_motion(sc.orbit.altitude_m)
    m = np.array([s.mass_kg for s in sc.satellite])
    s0 = sum(mi * np.r_[s.position_m, s.velocity_mps] for mi, s in zip(m, sc.satellite, strict=True)) / m.sum()
    s1, s2 = states(sim, "sat1"), states(sim, "sat2")
    by_t = {x.scenario_time_s: x for x in s2}
    worst = 0.0
    for a in s1[::10]:
        b = by_t.get(a.scenario_time_s)
        if b is None:
            continue
        pa, pb = a.pose.position, b.pose.position
        com = (m[0] * np.array([pa.x, pa.y, pa.z]) + m[1] * np.array([pb.x, pb.y, pb.z])) / m.sum()
        worst = max(worst, float(np.linalg.norm(com - (cw_stm(omega, a.scenario_time_s) @ s0)[:3])))
    return worst


def test_the_common_com_follows_cw_through_approach_and_capture(docking: Simulation) -> None:
    """Internal forces never move the COM (eqs. 1–3 are linear): through approach and capture to round-off (the
    latch closes 1 mm before the faces touch: no contact force; the merge conserves momentum)."""
    assert com_cw_error(docking) < 1e-12


def dp_figure(total_p: object, col: object) -> float:
    """|ΔP| across a collision (50 ms margins) [kg m/s]."""
    return float(np.linalg.norm(total_p(col.t_end_s + 0.05) - total_p(col.t_start_s - 0.05)))  # type: ignore


def test_bounce_conserves_momentum_to_the_sensors_agreement(docking_miss: Simulation) -> None:
    """Across the bounce the total momentum changes only by the two sensors' disagreement: each side's emulated
    contact wrench passes through its own sensor's noise (0.01 N) and 0.05 N deadband, which cut the force's tails
    differently. Measured 0.35 % of the contact impulse (seed 0); bound 1 %."""
    sc = load_scenario(docking_miss.plan.scenario.name)
    met = compute_metrics(docking_miss.messages, expected_restitution=sc.contact.restitution)
    (col,) = met.collisions
    impulse = max(i.impulse_norm_ns for i in met.impacts)

    origin = min(m.timestamp.to_s() for k, m, _ in docking_miss.messages if isinstance(m, SatelliteState))

    def total_p(t: float) -> np.ndarray:  # t on the metrics' time axis (from the first satellite state)
        out = np.zeros(3)
        for sat, spec in zip(("sat1", "sat2"), sc.satellite, strict=True):
            m = min(states(docking_miss, sat), key=lambda x: abs(x.timestamp.to_s() - origin - t))
            out += spec.mass_kg * np.array([m.twist.linear.x, m.twist.linear.y, m.twist.linear.z])
        return out

    print(f"momentum change across the bounce: {dp_figure(total_p, col):.3g} kg m/s, impulse {impulse:.4g} N s")
    dp = float(np.linalg.norm(total_p(col.t_end_s + 0.05) - total_p(col.t_start_s - 0.05)))
    assert dp <= 0.01 * impulse, (dp, impulse)


def test_docking_miss_bounces_with_the_contact_restitution(docking_miss: Simulation) -> None:
    eng = docking_miss.ods.engine
    assert isinstance(eng, DockingEngine)
    (ev,) = eng.events
    assert not ev.captured and ev.reasons == ("relative speed",)
    assert ev.check.relative_speed_mps == pytest.approx(0.08, rel=1e-3)
    assert eng.stack is None
    assert all(not m.docked_with for m in states(docking_miss, "sat1"))
    sc = load_scenario(docking_miss.plan.scenario.name)
    (col,) = compute_metrics(docking_miss.messages, expected_restitution=sc.contact.restitution).collisions
    assert col.restitution == pytest.approx(sc.contact.restitution, abs=0.02)
    a, b = states(docking_miss, "sat1")[-1], states(docking_miss, "sat2")[-1]
    assert a.twist.linear.x > 0 > b.twist.linear.x  # flying apart


# ---- live -----------------------------------------------------------------------------------------------------


@pytest.mark.live
def test_live_docking_captures_and_the_stack_is_rigid() -> None:
    # One process (`up --one-process`): the subject is the capture and the robots on the stack. With a process per
    # node the five 500 Hz loops need more than the two cores of a small machine (measured on a quiet one: ODS
    # 1.4 ms and controllers 3.6 ms mean tick, a third of the slots skipped, the robots held on stale targets);
    # one process does the same nodes' work for about a third of the CPU (docs/benchmarks.md). The bounce below
    # runs a process per node.
    with running_up("docking", "--one-process") as (_, tap, _ep):
        tap.start()
        wait_until(lambda: (m := tap.last("emu/sat/sat1/state")) is not None and m.docked_with == "sat2"
                   and m.scenario_time_s > 5.6, 180, "the capture and 1 s of stack")
        s1 = [m for _, m in tap.of("emu/sat/sat1/state") if m.run_state == "running"]
        s2 = {m.scenario_time_s: m for _, m in tap.of("emu/sat/sat2/state") if m.run_state == "running"}
        robots = [m for _, m in tap.of("emu/robot/robot_2/state")]
    pairs = [(a, s2[a.scenario_time_s]) for a in s1 if a.docked_with and a.scenario_time_s in s2]
    assert len(pairs) > 50
    p0, r0 = rel_pose(*pairs[0])
    for a, b in pairs:
        p, r = rel_pose(a, b)
        assert np.linalg.norm(p - p0) < 1e-9 and np.abs(r - r0).max() < 1e-9
    t_cap = pairs[0][0].timestamp.to_s()
    after = [r for r in robots if r.timestamp.to_s() > t_cap]
    holds = sorted({r.hold_reason for r in after if r.mode != "tracking"})
    tracking = [r for r in after if r.mode == "tracking"]
    # the robot follows its mockup on the stack; on a saturated machine (six live suites on 2 cores) the
    # controllers may hold on a stale target (their safety rule, > 100 ms without a state): allowed, reported
    assert len(tracking) >= 50 and set(holds) <= {"stale_target"}, (len(tracking), len(after), holds)
    assert max(r.position_error_m for r in tracking) < 5e-3


@pytest.mark.live
def test_live_docking_miss_bounces_off() -> None:
    with running_up("docking_miss") as (_, tap, _ep):
        tap.start()
        wait_until(lambda: (m := tap.last("emu/sat/sat1/state")) is not None and m.scenario_time_s > 3.2, 180,
                   "the bounce and 0.7 s of separation")
        s1 = [m for _, m in tap.of("emu/sat/sat1/state") if m.run_state == "running"]
        s2 = [m for _, m in tap.of("emu/sat/sat2/state") if m.run_state == "running"]
    assert not any(m.docked_with for m in s1 + s2)  # the envelope refused the latch
    v_rel_before = s1[0].twist.linear.x - s2[0].twist.linear.x
    v_rel_after = s1[-1].twist.linear.x - s2[-1].twist.linear.x
    assert v_rel_before < 0 < v_rel_after  # they met and fly apart
    # The restitution itself is asserted in simulate (test_docking_miss_bounces_with_the_contact_restitution) and,
    # for the same contact, live in test_live_up's collision test; on a saturated machine a live contact can see
    # late sensor packets (the ODS's known limit, docs/architecture.md), so it is reported here, not bounded.
    print(f"live docking_miss restitution {-v_rel_after / v_rel_before:.3f}")
