"""Gravity-gradient stabilisation and `[ods] time_scale` (issue 18): scenarios/gravity_gradient.toml.

Truths: the exact period of planar pitch libration. For a pure pitch θ about the orbit normal (x radial, y
along-track, z orbit normal, principal axes), eqs. (4)–(6) reduce to I_z θ̈ = −3Ω²(I_y − I_x) sin θ cos θ, i.e.
φ = 2θ is a pendulum: φ̈ = −ω_p² sin φ with ω_p = Ω√(3(I_y − I_x)/I_z) (the linearised theory), whose exact
period is 4K(sin²(φ₀/2))/ω_p (complete elliptic integral K). The scenario's inertias put ω_p within 0.19 % of
the dumbbell value √3·Ω. Live: the time-scaled ODS advances k scenario seconds per wall second, and its states
at equal scenario times are those of `simulate` (the same fixed steps, no force: to the message's rounding).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.special import ellipk

from services.core.orbit import mean_motion
from services.interfaces.lab import load_lab
from services.interfaces.messages import RobotState, SatelliteState
from services.interfaces.scenario import load_scenario
from services.interfaces.tomlconfig import ConfigError, loads
from services.ods.engine import OdsEngine
from services.plan import Overrides, compile_plan, load_plan
from services.sim import Simulation
from services.sweep_grid import base_document, set_key, to_toml
from tests.support import running_up, wait_until

SC = load_scenario("gravity_gradient")
PLAN = load_plan("gravity_gradient", overrides=Overrides(simulate=True))
OMEGA = mean_motion(SC.orbit.altitude_m)
IX, IY, IZ = SC.satellite[0].inertia_kgm2  # type: ignore[misc]
OMEGA_P = OMEGA * math.sqrt(3 * (IY - IX) / IZ)
THETA0 = 2 * math.atan2(SC.satellite[0].orientation_xyzw[2], SC.satellite[0].orientation_xyzw[3])


def pitch(q: np.ndarray) -> np.ndarray:
    """Pitch about R z of quaternions (N, 4) x, y, z, w that rotate about z only."""
    return 2 * np.arctan2(q[:, 2], q[:, 3])


def down_crossings(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Times where x crosses zero downwards (linear interpolation)."""
    i = np.nonzero((x[:-1] > 0) & (x[1:] <= 0))[0]
    return t[i] + (t[i + 1] - t[i]) * x[i] / (x[i] - x[i + 1])


def test_scenario_is_the_dumbbell_limit_and_lagrange_stable() -> None:
    assert IZ > IY > IX  # pitch axis largest, yaw (radial) smallest: the Lagrange-stable region
    assert abs(OMEGA_P / (math.sqrt(3) * OMEGA) - 1) < 2e-3
    assert math.degrees(THETA0) == pytest.approx(5.0, abs=1e-9)
    assert SC.ods.time_scale == 100.0


def test_libration_period_over_one_orbit_matches_theory() -> None:
    """One orbit of the scenario's satellite (engine at 0.1 s steps: RK4's error at ω·dt ≈ 2e-4 is ~1e-15):
    the period between down-crossings equals the pendulum's exact period to 1e-5 and the linearised one within
    1 % (the 5° amplitude lengthens it by 0.19 %)."""
    dt = 0.1
    eng = OdsEngine(PLAN.ods.specs, OMEGA, dt)
    n = round(2 * math.pi / OMEGA / dt)
    zeros = np.zeros((1, 3))
    q = np.empty((n + 1, 4))
    q[0] = eng.snapshot().orientation_xyzw[0]
    for k in range(n):
        eng.step(zeros, zeros)
        q[k + 1] = eng.rows()[0][2]
    t = np.arange(n + 1) * dt
    th = pitch(q)
    assert np.max(np.abs(q[:, :2])) == 0.0  # pure pitch stays pure pitch (no roll or yaw, exactly)
    assert np.max(np.abs(th)) == pytest.approx(THETA0, rel=1e-6)  # a conservative libration: amplitude kept
    c = down_crossings(t, th)
    assert len(c) == 2, c
    period = float(c[1] - c[0])
    exact = 4 * ellipk(math.sin(THETA0) ** 2) / OMEGA_P  # φ₀ = 2θ₀, m = sin²(φ₀/2)
    linear = 2 * math.pi / OMEGA_P
    assert abs(period / exact - 1) < 1e-5, (period, exact)
    assert abs(period / linear - 1) < 0.01, (period, linear)
    assert abs(period / (2 * math.pi / (math.sqrt(3) * OMEGA)) - 1) < 0.01


def test_simulate_runs_the_scenario_time_scaled_and_the_robot_follows() -> None:
    """`simulate` through the whole stack: 600 scenario s in 6 s of clock; every state equals the engine's at the
    same scenario time; the robot's TCP follows the librating mockup."""
    sim = Simulation(PLAN, keep_messages=True)
    sim.run(600.0 / SC.ods.time_scale)
    sim.close()
    states = [(t, m) for k, m, t in sim.messages if k == "emu/sat/sat1/state" and m.run_state == "running"]
    assert states[-1][1].scenario_time_s == pytest.approx(600.0, abs=1.0)
    ref = reference_pitch(SC.ods.step_s, 600.0)
    for _, m in states[::50]:
        k = round(m.scenario_time_s / SC.ods.step_s)
        got = 2 * math.atan2(m.pose.orientation.z, m.pose.orientation.w)
        assert abs(got - ref[k]) < 1e-14, (m.scenario_time_s, got, ref[k])  # the message's rounding only
        assert m.time_scale == 100.0
    # slope: 100 scenario s per clock s
    (ta, a), (tb, b) = states[10], states[-1]
    assert (b.scenario_time_s - a.scenario_time_s) / ((tb - ta) * 1e-9) == pytest.approx(100.0, rel=1e-3)
    robot = [m for k, m, _ in sim.messages if k == "emu/robot/robot_1/state"]
    assert robot and all(r.mode == "tracking" for r in robot[-100:])
    # the VFDM's lag behind a turning target at the paper's gains: measured 2.2 mrad at the peak rate 16 mrad/s
    # (100x the libration's 0.16 mrad/s); 0.3 deg leaves room and would still catch a robot that does not follow
    assert max(r.rotation_error_rad for r in robot[-1000:]) < 5e-3


_REF: dict[tuple[float, float], np.ndarray] = {}


def reference_pitch(step_s: float, until_s: float) -> np.ndarray:
    """Pitch after k engine steps, k = 0 … until/step (the ODS's own fixed steps)."""
    key = (step_s, until_s)
    if key not in _REF:
        eng = OdsEngine(PLAN.ods.specs, OMEGA, step_s)
        zeros = np.zeros((1, 3))
        out = [THETA0]
        q = eng.rows()[0][2]
        out[0] = 2 * math.atan2(q[2], q[3])
        for _ in range(round(until_s / step_s) + 200):
            eng.step(zeros, zeros)
            q = eng.rows()[0][2]
            out.append(2 * math.atan2(q[2], q[3]))
        _REF[key] = np.array(out)
    return _REF[key]


def plan_of(text: str, file: str) -> object:
    """The run plan of a scenario text: the time-scale refusal is the plan's decision (`compile_plan`)."""
    sc = loads(text, type(SC), file)
    return compile_plan(sc, load_lab(sc.lab), Overrides(simulate=True), scenario_path=Path(file))


@pytest.mark.parametrize(("key", "value", "why"), [
    ("satellite[0].sensor", "ft_1", "satellite[0].sensor = 'ft_1'"),
    ("satellite[0].push", [{"t_s": 1.0, "duration_s": 0.1, "force_n": [0.1, 0.0, 0.0]}], "satellite[0].push"),
])
def test_time_scale_with_forces_is_refused_naming_the_key(key: str, value: object, why: str) -> None:
    path, doc = base_document("gravity_gradient")
    set_key(doc, key, value)
    if key.endswith("sensor"):
        doc["sensor"] = [{"id": "ft_1", "backend": "sim"}]
    with pytest.raises(ConfigError) as err:
        plan_of(to_toml(doc), str(path))
    assert err.value.key == "ods.time_scale", str(err.value)
    assert why in err.value.reason and "contact-free" in err.value.reason
    # the collision scenario with a time scale: refused the same way
    cpath, cdoc = base_document("collision")
    set_key(cdoc, "ods.time_scale", 10.0)
    with pytest.raises(ConfigError, match=r"ods\.time_scale: 10 is only for contact-free scenarios"):
        plan_of(to_toml(cdoc), str(cpath))


def test_time_scale_needing_too_many_steps_per_tick_is_refused() -> None:
    path, doc = base_document("gravity_gradient")
    set_key(doc, "ods.step_s", 0.001)
    set_key(doc, "ods.loop_hz", 500.0)
    with pytest.raises(ConfigError) as err:
        loads(to_toml(doc), type(SC), str(path))
    assert err.value.key == "ods.time_scale" and "steps per tick, at most 100" in err.value.reason


@pytest.mark.live
def test_live_time_scaled_run_is_the_simulated_motion_at_k_times_speed() -> None:
    """`up gravity_gradient --headless`: real processes over Zenoh. The states' scenario time advances 100 s per
    wall second (±5 %: the live clock's ticks jitter, the slope over ≥ 3 s does not), each state's pitch equals
    the engine's after the same number of steps (to 1e-14 rad, the message's rounding: no force, the same
    steps), and the robot tracks."""
    with running_up("gravity_gradient") as (up, tap, _):
        del up
        tap.start()
        t0 = time.monotonic()
        wait_until(lambda: (m := tap.last("emu/sat/sat1/state")) is not None and m.scenario_time_s > 350.0,
                   60, "350 scenario seconds")
        wall = time.monotonic() - t0
        states = [m for _, m in tap.of("emu/sat/sat1/state") if isinstance(m, SatelliteState)
                  and m.run_state == "running"]
        robot = [m for _, m in tap.of("emu/robot/robot_1/state") if isinstance(m, RobotState)]
    assert wall < 30
    a, b = states[5], states[-1]
    slope = (b.scenario_time_s - a.scenario_time_s) / (b.timestamp.to_s() - a.timestamp.to_s())
    assert slope == pytest.approx(100.0, rel=0.05), slope
    ref = reference_pitch(SC.ods.step_s, 400.0)
    for m in states:
        k = round(m.scenario_time_s / SC.ods.step_s)
        assert abs(2 * math.atan2(m.pose.orientation.z, m.pose.orientation.w) - ref[k]) < 1e-14
    assert abs(2 * math.atan2(b.pose.orientation.z, b.pose.orientation.w) - THETA0) > 1e-3  # it moved
    assert robot and robot[-1].mode == "tracking", robot[-1] if robot else None
    assert max(r.rotation_error_rad for r in robot[-200:]) < 1e-2  # simulate: 2.2 mrad; live adds its lag
