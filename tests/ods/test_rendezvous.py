"""The free-flying chaser (issue 18, rendezvous): thrusters and guidance flown by the ODS, end to end.

Truths: the CW solution written out here, independent of services.core.cw — the state transition and input
matrices of eqs. (1)–(3) as e^{At} of the augmented system [[A, B], [0, 0]] by a scaling-and-squaring Taylor series
in numpy (checked against the classical closed-form Φ(t) typed in below). The ODS node runs on the in-process bus
(its published thrust messages are what is checked); `simulate` and `review` run the shipped scenario with its
robots; one live `up --headless` run.
"""

from __future__ import annotations

import itertools
import math
import time
from pathlib import Path

import numpy as np
import pytest
import viser

from services.interfaces.keys import Keys
from services.interfaces.lab import load_lab
from services.interfaces.messages import (
    OdsControlRequest,
    SatelliteState,
    Thrust,
    Time,
    Vector3,
)
from services.interfaces.scenario import SCENARIO_DIR, Scenario
from services.interfaces.tomlconfig import ConfigError, loads
from services.ods.node import OdsNode
from services.plan import Overrides, RunPlan, compile_plan
from services.runtime.bus import LocalBus
from services.runtime.clock import SimClock
from tests.support import free_port, running_up, wait_until

TEXT = (SCENARIO_DIR / "rendezvous.toml").read_text()
SC = loads(TEXT, Scenario)
OMEGA = 0.05  # the file's [orbit] mean_motion_radps, typed again: the test's truth
CHASER, TARGET = "chaser", "target"
LIMIT_N = 0.1  # the file's max_force_n per axis
BIT_NS = 0.001  # its min_impulse_ns
DEADBAND = 0.0001  # its deadband_mps
MASS = 1.0
PERIOD = 0.1  # 10 Hz guidance
T_TRANSFER = 10.0
HOLD = np.array([-0.35, 0.0, 0.0])
R0 = np.array([-0.40, 0.20, 0.05])  # chaser − target at t = 0 (target at the origin, both at rest)


# ---- the independent CW solution ------------------------------------------------------------------------------


def expm(a: np.ndarray) -> np.ndarray:
    """e^A by scaling and squaring of a 20-term Taylor series (‖A/2^s‖ ≤ 0.5: truncation < 1e-20)."""
    s = max(0, math.ceil(math.log2(max(np.abs(a).sum(axis=1).max(), 1e-300) / 0.5)))
    x = a / 2.0**s
    out, term = np.eye(len(a)), np.eye(len(a))
    for k in range(1, 21):
        term = term @ x / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def cw_system(omega: float) -> np.ndarray:
    """The augmented CW system (9, 9): d/dt [r v a] = [[0 I 0], [K C I], [0 0 0]] [r v a] (eqs. 1–3)."""
    m = np.zeros((9, 9))
    m[0:3, 3:6] = np.eye(3)
    m[3, 0], m[3, 4], m[4, 3], m[5, 2] = 3 * omega**2, 2 * omega, -2 * omega, -(omega**2)
    m[3:6, 6:9] = np.eye(3)
    return m


def phi_gamma(omega: float, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(Φ(t) (6, 6), Γ(t) (6, 3)): free response and response to a constant acceleration held over [0, t]."""
    e = expm(cw_system(omega) * t)
    return e[:6, :6], e[:6, 6:9]


def classical_phi(n: float, t: float) -> np.ndarray:
    """The textbook CW state transition matrix (x radial, y along-track, z normal)."""
    s, c = math.sin(n * t), math.cos(n * t)
    return np.array([
        [4 - 3 * c, 0, 0, s / n, 2 * (1 - c) / n, 0],
        [6 * (s - n * t), 1, 0, -2 * (1 - c) / n, (4 * s - 3 * n * t) / n, 0],
        [0, 0, c, 0, 0, s / n],
        [3 * n * s, 0, 0, c, 2 * s, 0],
        [-6 * n * (1 - c), 0, 0, -2 * s, 4 * c - 3, 0],
        [0, 0, -n * s, 0, 0, c],
    ])


def test_the_independent_cw_solution_is_the_closed_form() -> None:
    for t in (0.1, 3.7, 10.0, 40.0):
        np.testing.assert_allclose(phi_gamma(OMEGA, t)[0], classical_phi(OMEGA, t), rtol=0, atol=1e-12)


def propagate(s0: np.ndarray, thrust: list[Thrust], t_end: float) -> np.ndarray:
    """The relative state at `t_end` from s0 at 0 under the published thrust (each message's force held over its
    period; the target is passive, so the chaser's acceleration is force / mass)."""
    s, t = np.asarray(s0, float), 0.0
    for msg in sorted(thrust, key=lambda x: x.scenario_time_s):
        if msg.scenario_time_s >= t_end - 1e-9:
            break
        assert abs(msg.scenario_time_s - t) < 1e-9  # one message per period, none missing
        phi, gam = phi_gamma(OMEGA, msg.period_s)
        s = phi @ s + gam @ (np.asarray(msg.force.to_list()) / MASS)
        t += msg.period_s
    phi, _ = phi_gamma(OMEGA, t_end - t)
    return phi @ s


# ---- the ODS node on the in-process bus -----------------------------------------------------------------------


def plan_of(text: str) -> RunPlan:
    return compile_plan(loads(text, Scenario, file="rendezvous-variant.toml"), load_lab("default"),
                        Overrides(simulate=True), name="rendezvous")


class OdsRun:
    """The ODS node alone (no robots: a satellite without a live peer), ticked at its 500 Hz on a simulated clock;
    every message it publishes is kept."""

    def __init__(self, text: str, duration_s: float) -> None:
        self.plan = plan_of(text)
        clock = SimClock(0)
        bus = LocalBus(clock)
        self.messages: list[tuple[str, object]] = []
        bus.taps.append(lambda k, m, t: self.messages.append((k, m)))
        node = OdsNode(bus, Keys("emu"), self.plan.ods)
        assert node.control(OdsControlRequest(command="start")).ok  # type: ignore[union-attr]
        period = round(1e9 / self.plan.ods.loop_hz)
        t = 0
        while node.engine.time_s < duration_s - 1e-9:
            t += period
            clock.advance_to(t)
            node.tick(t)
        self.node = node

    def thrust(self) -> list[Thrust]:
        return [m for k, m in self.messages if k == f"emu/sat/{CHASER}/thrust" and isinstance(m, Thrust)]

    def states(self, sat: str) -> list[SatelliteState]:
        return [m for k, m in self.messages if k == f"emu/sat/{sat}/state" and isinstance(m, SatelliteState)
                and m.run_state == "running"]

    def relative_at(self, t_s: float) -> np.ndarray:
        """chaser − target position at scenario time t_s (a published state at that instant)."""
        c = next(m for m in self.states(CHASER) if abs(m.scenario_time_s - t_s) < 1e-9)
        g = next(m for m in self.states(TARGET) if abs(m.scenario_time_s - t_s) < 1e-9)
        return np.array(c.pose.position.to_list()) - np.array(g.pose.position.to_list())


IDEAL = (TEXT.replace("max_force_n = [0.1, 0.1, 0.1]", "max_force_n = [10.0, 10.0, 10.0]")
         .replace("min_impulse_ns = 0.001", "min_impulse_ns = 0.0")
         .replace("deadband_mps = 0.0001", "deadband_mps = 0.0"))


@pytest.fixture(scope="module")
def ideal() -> OdsRun:
    assert IDEAL != TEXT
    return OdsRun(IDEAL, T_TRANSFER + 0.2)


@pytest.fixture(scope="module")
def shipped() -> OdsRun:
    return OdsRun(TEXT, SC.scenario.duration_s)


def test_ideal_thrusters_reach_the_hold_point_within_1_mm_of_the_closed_form(ideal: OdsRun) -> None:
    """Ideal thrusters (no bit, no deadband, 10 N): the published thrust, propagated by the independent CW solution,
    arrives at the hold point at T; the ODS's own states agree with that propagation; the departure burn is the
    closed form's Δv₁ = Φ_rv(T)⁻¹ (r_hold − Φ_rr(T) r₀) − v₀ but spread over one 0.1 s period (the guidance solves
    the finite burn exactly, so the arrival does not suffer the burn's spread)."""
    thrust = ideal.thrust()
    s0 = np.r_[R0, np.zeros(3)]
    predicted = propagate(s0, thrust, T_TRANSFER)
    measured = ideal.relative_at(T_TRANSFER)
    print(f"ideal: |predicted − hold| {np.linalg.norm(predicted[:3] - HOLD):.3g} m, "
          f"|ODS − predicted| {np.linalg.norm(measured - predicted[:3]):.3g} m")
    assert np.linalg.norm(predicted[:3] - HOLD) < 1e-3  # the acceptance bound (measured ~1e-13 m)
    assert np.linalg.norm(measured - predicted[:3]) < 1e-9  # the ODS integrated exactly the published thrust
    arrival = next(m for m in thrust if m.arrival_error is not None).arrival_error
    assert arrival is not None and np.linalg.norm(arrival.to_list()) < 1e-3
    phi = classical_phi(OMEGA, T_TRANSFER)
    dv1 = np.linalg.solve(phi[:3, 3:], HOLD - phi[:3, :3] @ R0)
    burn = [m for m in thrust if m.phase == "transfer"]
    delivered = sum(np.array(m.force.to_list()) for m in burn) * PERIOD / MASS
    assert len(burn) == 1  # one period: 10 N is far above what the burn needs
    # a burn spread over T_g changes Δv by O(Ω T_g) of it (0.5 %): 2 % bound
    np.testing.assert_allclose(delivered, dv1, rtol=0, atol=0.02 * np.linalg.norm(dv1))


def dispersion_bound(t_end_s: float) -> np.ndarray:
    """The arrival error bound per axis when the departure burn ends at t_end_s (the first period that fires
    nothing): that period's solved acceleration a* is not delivered, each axis's impulse |m a*_i T_g| being at most
    max(b/2, m·deadband); the chaser then coasts exactly, so r(T) − r_hold = −[Φ(τ')Γ(T_g)]_r a*,
    τ' = T − t_end − T_g, and |δr_k| ≤ Σ_i |M_ki| · max(b/2, m·db) / (m T_g)."""
    phi_c, _ = phi_gamma(OMEGA, T_TRANSFER - t_end_s - PERIOD)
    _, gam = phi_gamma(OMEGA, PERIOD)
    m = (phi_c @ gam)[:3]
    return np.abs(m).sum(axis=1) * max(BIT_NS / 2, MASS * DEADBAND) / (MASS * PERIOD)


def test_with_the_minimum_impulse_bit_the_arrival_is_within_the_derived_dispersion(shipped: OdsRun) -> None:
    thrust = shipped.thrust()
    t_end = next(m.scenario_time_s for m in thrust if m.phase == "coast")
    bound = dispersion_bound(t_end)
    worst = np.max([dispersion_bound(k * PERIOD) for k in range(round(T_TRANSFER / PERIOD) - 2)], axis=0)
    arrival = next(m.arrival_error for m in thrust if m.arrival_error is not None)
    assert arrival is not None
    err = np.abs(arrival.to_list())
    print(f"bit: arrival error {np.round(err * 1e3, 3)} mm, bound {np.round(bound * 1e3, 3)} mm at burn end "
          f"{t_end:.1f} s, worst over burn ends {np.round(worst * 1e3, 3)} mm")
    assert np.all(err <= bound + 1e-9)
    assert np.linalg.norm(err) > 1e-4  # the bit does disperse the arrival (the check is not trivial)
    # and the ODS's own state at T is where the guidance measured it
    np.testing.assert_allclose(shipped.relative_at(T_TRANSFER) - HOLD, arrival.to_list(), atol=1e-12)


def test_every_published_thrust_is_within_the_limits_in_whole_bits(shipped: OdsRun) -> None:
    thrust = shipped.thrust()
    assert len(thrust) == round(SC.scenario.duration_s / PERIOD)  # one per guidance period
    firing = 0
    for m in thrust:
        fb = np.array(m.force_body.to_list())
        assert np.all(np.abs(fb) <= LIMIT_N), m
        bits = np.abs(fb) * m.period_s / BIT_NS
        assert np.all(np.abs(bits - np.round(bits)) < 1e-6), m  # whole minimum impulse bits
        np.testing.assert_allclose(m.force.to_list(), fb, atol=1e-15)  # the chaser keeps its attitude: body = R
        firing += bool(fb.any())
    assert firing > 10 and max(np.abs(m.force_body.to_list()).max() for m in thrust) == pytest.approx(LIMIT_N)
    # the applied wrench in the states is the thrust (the only force on the chaser)
    by_t = sorted(thrust, key=lambda x: x.scenario_time_s)
    for st in shipped.states(CHASER)[::50]:
        k = int((st.scenario_time_s - 1e-9) // PERIOD)  # the period the last step belonged to
        if 0 <= k < len(by_t):
            np.testing.assert_allclose(st.applied_wrench.force.to_list(), by_t[k].force.to_list(), atol=1e-15)


def test_the_guidance_runs_its_phases_in_order_to_the_standoff(shipped: OdsRun) -> None:
    phases = [m.phase for m in shipped.thrust()]
    seen = [p for i, p in enumerate(phases) if i == 0 or phases[i - 1] != p]
    assert seen == ["transfer", "coast", "hold", "approach", "standoff"]
    first = {p: next(m.scenario_time_s for m in shipped.thrust() if m.phase == p) for p in seen}
    assert first["hold"] == pytest.approx(T_TRANSFER) and first["approach"] == pytest.approx(T_TRANSFER + 4.0)
    last = shipped.relative_at(SC.scenario.duration_s)
    # at the stand-off 0.25 m below the target on R-bar, held within a few mm by whole bits
    assert np.linalg.norm(last - np.array([-0.25, 0.0, 0.0])) < 0.005
    # the approach is a straight line along R-bar: off the axis by at most the hold's residue
    approach = [shipped.relative_at(m.scenario_time_s) for m in shipped.thrust() if m.phase == "approach"]
    lateral = max(float(np.hypot(r[1], r[2])) for r in approach)
    assert lateral < 0.005, lateral
    xs = [r[0] for r in approach]
    assert all(b >= a - 1e-3 for a, b in itertools.pairwise(xs))  # closing monotonically (upwards, +x)


def test_a_v_bar_approach_flies_the_same_phases_along_y() -> None:
    """The V-bar variant (hold point 0.35 m behind the target on the along-track axis, a natural CW equilibrium):
    the same phase order, a straight line along y to the stand-off 0.25 m behind it."""
    text = (TEXT.replace("hold_point_m = [-0.35, 0.0, 0.0]", "hold_point_m = [0.0, -0.35, 0.0]")
            .replace('approach = "r_bar"', 'approach = "v_bar"'))
    run = OdsRun(text, SC.scenario.duration_s)
    phases = [m.phase for m in run.thrust()]
    assert [p for i, p in enumerate(phases) if i == 0 or phases[i - 1] != p] == [
        "transfer", "coast", "hold", "approach", "standoff"]
    approach = [run.relative_at(m.scenario_time_s) for m in run.thrust() if m.phase == "approach"]
    assert max(float(np.hypot(r[0], r[2])) for r in approach) < 0.005  # on the V-bar line
    assert np.linalg.norm(run.relative_at(SC.scenario.duration_s) - np.array([0.0, -0.25, 0.0])) < 0.005
    assert all(np.all(np.abs(m.force_body.to_list()) <= LIMIT_N) for m in run.thrust())


def test_the_whole_run_stays_inside_the_robots_workspace(shipped: OdsRun) -> None:
    """Every published pose of both satellites, in its robot's base frame, is inside that robot's workspace box
    (the controllers' safety limit; their reach with IK is checked in `simulate`, below)."""
    plan = shipped.plan
    for sat in (CHASER, TARGET):
        robot = next(s.robot for s in plan.ods.satellites if s.id == sat)
        cp = plan.controller(robot)
        lo, hi = np.array(cp.control.workspace_min_m), np.array(cp.control.workspace_max_m)
        for st in shipped.states(sat):
            p = cp.base_T_R.act(np.array(st.pose.position.to_list()))
            assert np.all(p > lo) and np.all(p < hi), (sat, st.scenario_time_s, p)


# ---- validation -----------------------------------------------------------------------------------------------

BAD = [
    ("missing max_force_n", "max_force_n = [0.1, 0.1, 0.1]", "", "satellite[1].thrusters.max_force_n",
     "required key is missing"),
    ("negative force", "max_force_n = [0.1, 0.1, 0.1]", "max_force_n = [0.1, -0.1, 0.1]",
     "satellite[1].thrusters.max_force_n[1]", "> 0"),
    ("two axes", "max_force_n = [0.1, 0.1, 0.1]", "max_force_n = [0.1, 0.1]",
     "satellite[1].thrusters.max_force_n", "length 3"),
    ("unknown thruster key", "deadband_mps = 0.0001", "deadband_mps = 0.0001\nisp_s = 220.0",
     "satellite[1].thrusters.isp_s", "unknown key"),
    ("negative bit", "min_impulse_ns = 0.001", "min_impulse_ns = -0.001",
     "satellite[1].thrusters.min_impulse_ns", ">= 0"),
    ("bit larger than a period", "min_impulse_ns = 0.001", "min_impulse_ns = 0.02",
     "satellite[1].thrusters.min_impulse_ns", "more than axis x can give"),
    ("thrusters without guidance", "[satellite.guidance]", "[satellite.ignored]",
     "satellite[1].ignored", "unknown key"),
    ("unknown target", 'target = "target"', 'target = "nobody"', "satellite[1].guidance.target",
     "is not another [[satellite]] id"),
    ("hold point off the axis", "hold_point_m = [-0.35, 0.0, 0.0]", "hold_point_m = [-0.35, 0.1, 0.0]",
     "satellite[1].guidance.hold_point_m", "on the target's x (R-bar)"),
    ("stand-off touching", "standoff_m = 0.25", "standoff_m = 0.15", "satellite[1].guidance.standoff_m",
     "would make the mockups touch"),
    ("transfer off the guidance grid", "transfer_time_s = 10.0", "transfer_time_s = 10.05",
     "satellite[1].guidance.transfer_time_s", "whole number"),
    ("singular transfer", "mean_motion_radps = 0.05", "mean_motion_radps = 0.15707963267948966",
     "satellite[1].guidance.transfer_time_s", "no two-impulse transfer"),
    ("guidance rate off the step grid", "rate_hz = 10.0", "rate_hz = 3.0", "satellite[1].guidance.rate_hz",
     "whole number of ODS steps"),
    ("bad approach", 'approach = "r_bar"', 'approach = "z_bar"', "satellite[1].guidance.approach",
     "allowed: 'r_bar', 'v_bar'"),
    ("orbit too fast", "mean_motion_radps = 0.05", "mean_motion_radps = 0.5", "orbit.mean_motion_radps", "<= 0.2"),
]


@pytest.mark.parametrize(("case", "old", "new", "key", "reason"), BAD, ids=[c[0] for c in BAD])
def test_bad_thruster_and_guidance_tables_fail_naming_the_key(case: str, old: str, new: str, key: str,
                                                             reason: str) -> None:
    assert old in TEXT
    text = TEXT.replace(old, new, 1)
    if case == "singular transfer":  # T = 20 s = π/Ω: the out-of-plane axis cannot be targeted
        text = text.replace("transfer_time_s = 10.0", "transfer_time_s = 20.0")
    if case == "thrusters without guidance":
        text = TEXT[:TEXT.index("[satellite.guidance]")] + TEXT[TEXT.index("[[robot]]"):]
        key, reason = "satellite[1].thrusters", "without a [satellite.guidance]"
    with pytest.raises(ConfigError) as exc:
        loads(text, Scenario, file="bad.toml")
    assert exc.value.key == key, str(exc.value)
    assert reason in exc.value.reason, str(exc.value)


def test_the_run_plan_carries_the_chaser() -> None:
    """The decisions are the plan's: the thruster model and guidance on the chaser's SatellitePlan (its period on the
    ODS step grid, Ω of the compressed orbit), the pairing in OdsPlan.chasers, the thrust display in the
    dashboard's plan; the ODS builds its force source from that alone."""
    plan = plan_of(TEXT)
    ods = plan.ods
    assert ods.omega_radps == OMEGA and ods.chasers == [(1, 0)]
    sp = ods.satellites[1]
    assert sp.thrusters is not None and sp.thrusters.max_force_n == (LIMIT_N,) * 3
    assert sp.thrusters.min_impulse_ns == BIT_NS and sp.thrusters.deadband_mps == DEADBAND
    assert sp.guidance is not None and sp.guidance_target == TARGET
    assert sp.guidance.period_s == pytest.approx(PERIOD) and sp.guidance.omega_radps == OMEGA
    assert sp.guidance.hold_point_m == tuple(HOLD) and sp.guidance.axis == "r_bar"
    assert ods.satellites[0].guidance is None and plan.dashboard.thrusters == (CHASER,)
    from services.ods.forces import ThrusterSource, external_forces

    forces = external_forces(ods)
    assert isinstance(forces.thrusters, ThrusterSource) and forces.thrusters in forces.sources
    assert forces.thrusters.chasers[0][3] == 100  # ODS steps per guidance period


def test_time_scale_with_thrusters_is_refused_naming_the_key() -> None:
    text = TEXT.replace("publish_hz = 100.0", "publish_hz = 100.0\ntime_scale = 10.0")
    with pytest.raises(ConfigError) as exc:
        compile_plan(loads(text, Scenario), load_lab("default"), name="rendezvous")
    assert exc.value.key == "ods.time_scale" and "satellite[1].thrusters" in exc.value.reason


# ---- simulate, record, review; the dashboard ------------------------------------------------------------------


@pytest.fixture(scope="module")
def reviewed(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict, Path]:
    from services.recorder.review import review
    from services.sim import simulate

    out = tmp_path_factory.mktemp("rdv") / "rendezvous.mcap"
    summary = simulate("rendezvous", None, out)
    return summary, review(out, out.with_name("review"), quiet=True), out


def test_simulate_records_the_thrust_and_review_shows_it(reviewed: tuple[dict, dict, Path]) -> None:
    summary, rev, _ = reviewed
    assert rev["channels"]["emu/sat/chaser/thrust"] == 300
    assert any(f.endswith("thrust.png") for f in rev["figures"]) and Path(rev["figures"][-1]).stat().st_size > 1e4
    flat = rev["flat"]
    assert flat["thrust.chaser.max_force_x_n"] <= LIMIT_N and flat["thrust.chaser.dv_used_mps"] > 0.05
    assert 1e-4 < flat["thrust.chaser.hold_point_error_m"] < 0.01
    sim = summary["metrics"]["thrust"]["chaser"]  # type: ignore[index]
    assert sim["phases"] == ["transfer", "coast", "hold", "approach", "standoff"]
    for k, (r, s) in {k: (v["review"], v["simulate"]) for k, v in rev["simulate_comparison"].items()}.items():
        if k.startswith("thrust."):
            assert r == pytest.approx(s, rel=1e-9), k


def test_the_recorded_run_resimulates_exactly(reviewed: tuple[dict, dict, Path]) -> None:
    """`replay --resimulate`: the engine and the same force sources, the guidance flying again from the
    re-simulated states, give the recorded states exactly (the thrust is a function of the states alone)."""
    from services.recorder.reading import load_recording
    from services.recorder.replay import resimulate

    dev = resimulate(load_recording(reviewed[2]))
    for sat in (CHASER, TARGET):
        assert dev[sat].samples > 1000 and dev[sat].pos_max_m < 1e-12, dev[sat]


def test_the_robots_follow_the_whole_rendezvous(reviewed: tuple[dict, dict, Path]) -> None:
    """The robots' reach, by IK tracking in `simulate`: neither held (workspace, joint limit, solver fault) and
    each mockup followed its satellite to within 1 mm all the way (measured 0.11 mm for the chaser)."""
    summary = reviewed[0]
    met = summary["metrics"]
    assert met["holds"] == []  # type: ignore[index]
    for sat in (CHASER, TARGET):
        assert met["tracking"][sat]["position_tracking_m"]["max"] < 1e-3  # type: ignore[index]


def test_the_dashboard_shows_the_thrust() -> None:
    from dashboard.app import Dashboard, Options
    from services.runtime.zenoh_bus import ZenohBus, ZenohOptions

    keys = Keys("emu")
    port = free_port()
    bus = ZenohBus(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), keys, "dashboard", "dashboard")
    pub_bus = ZenohBus(ZenohOptions(listen=(), connect=(f"tcp/127.0.0.1:{port}",)), keys, "test", "pub",
                       watch_liveliness=False)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    app = None
    try:
        app = Dashboard(server, bus, keys, "rendezvous", "", Options(host="127.0.0.1", env_map=False))
        assert app.plan.thrusters == (CHASER,) and CHASER in app.thrust_md
        v = Vector3(0.0, 0.05, 0.0)
        msg = Thrust(timestamp=Time.from_ns(1), sat_id=CHASER, target_id=TARGET, scenario_time_s=12.3,
                     period_s=0.1, phase="hold", force=Vector3(0.1, 0.0, -0.01), force_body=Vector3(0.1, 0.0, -0.01),
                     commanded_impulse=v, delta_v_used_mps=0.0765, reference_error=Vector3(0.003, 0.0, 0.004),
                     arrival_error=Vector3(0.0, 0.0, 0.0039))
        pub = pub_bus.publisher(keys.sat_thrust(CHASER))

        def shown() -> bool:
            pub.put(msg)
            app.step(send_plots=False, housekeeping=True)
            return "**hold**" in app.thrust_md[CHASER].content

        wait_until(shown, 20, "the dashboard to show the chaser's thrust")
        text = app.thrust_md[CHASER].content
        assert "F = (+0.100, +0.000, -0.010) N" in text and "Δv used 0.0765" in text and "error 5.0 mm" in text
        assert "hold-point error 3.90 mm" in text
        frame = app._scene_frame(time.monotonic())
        assert frame.arrows is not None
        i = app.layout.sat_index(CHASER)
        seg = frame.arrows[0][i]
        length = float(np.linalg.norm(seg[1] - seg[0]))
        assert length == pytest.approx(np.linalg.norm([0.1, 0.0, -0.01]) * 1.0, rel=1e-5)  # 1 m per N
    finally:
        if app is not None:
            app.close()
        server.stop()
        pub_bus.close()
        bus.close()


# ---- live -----------------------------------------------------------------------------------------------------


@pytest.mark.live
def test_live_rendezvous_flies_its_phases_within_the_limits(tmp_path: Path) -> None:
    """`up rendezvous --headless --record` end to end: the ODS publishes the thrust, within its limits, through every
    phase to the stand-off; the chaser's motion follows its thrust; the recorder keeps the thrust and review plots
    it. Asserted only what load cannot change: message content and the phase order (no timing)."""
    from services.recorder.review import review

    path = tmp_path / "live_rendezvous.mcap"
    with running_up("rendezvous", "--record", str(path)) as (_, tap, _ep):
        tap.start()
        wait_until(lambda: (m := tap.last(f"emu/sat/{CHASER}/thrust")) is not None and m.phase == "standoff", 240,
                   "the chaser to reach its stand-off")
        thrust = [m for _, m in tap.of(f"emu/sat/{CHASER}/thrust")]
        chaser = [m for _, m in tap.of(f"emu/sat/{CHASER}/state") if m.run_state == "running"]
        robots = [m for _, m in tap.of("emu/robot/robot_2/state")]
    assert thrust and all(isinstance(m, Thrust) for m in thrust)
    for m in thrust:
        assert np.all(np.abs(m.force_body.to_list()) <= LIMIT_N)
    phases = [m.phase for m in thrust]
    seen = [p for i, p in enumerate(phases) if i == 0 or phases[i - 1] != p]
    assert seen == ["transfer", "coast", "hold", "approach", "standoff"], seen
    # the departure burn: the chaser starts at rest, so its first velocity after the burn points along the
    # impulse it received (x up, y back, z in: from (-0.40, 0.20, 0.05) towards the hold point (-0.35, 0, 0))
    burn = sum(np.array(m.force.to_list()) for m in thrust if m.phase == "transfer") * PERIOD / MASS
    coast = next(m for m in chaser if 0.5 < m.scenario_time_s < 1.0)
    v = np.array(coast.twist.linear.to_list())
    assert np.sign(burn).tolist() == [1.0, -1.0, -1.0]
    assert float(v @ burn) > 0.9 * np.linalg.norm(v) * np.linalg.norm(burn)  # CW has barely turned it (0.5 s)
    arrival = next(m.arrival_error for m in thrust if m.arrival_error is not None)
    assert arrival is not None and np.linalg.norm(arrival.to_list()) < 0.01  # the shipped bound: 4.7 mm per axis
    # the floor robot carried the chaser: tracking; on a saturated machine a controller may hold on a stale target
    # (its safety rule, > 100 ms without a state): allowed, as in the docking live test
    running = [r for r in robots if r.timestamp.to_s() >= chaser[0].timestamp.to_s()]
    holds = {r.hold_reason for r in running if r.mode != "tracking"}
    assert sum(r.mode == "tracking" for r in running) >= 100 and holds <= {"stale_target"}, holds
    rev = review(path, tmp_path / "review", quiet=True)  # the recorder stopped with `up`: a complete file
    assert rev["channels"][f"emu/sat/{CHASER}/thrust"] >= 0.9 * len(thrust)  # as many as the tap (DROP streams)
    assert rev["metrics"]["thrust"][CHASER]["phases"] == seen
    assert any(f.endswith("thrust.png") for f in rev["figures"])
    assert rev["flat"][f"thrust.{CHASER}.max_force_x_n"] <= LIMIT_N
