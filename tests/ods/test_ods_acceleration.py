"""The accelerations the ODS publishes (services/ods/acceleration.py) and the controller's use of the lab's servo model.

Truths: central differences of the ODS engine's own trajectory (exact CW discretisation, RK4 attitude) under a
constant wrench — the linear acceleration must equal them to the differences' truncation error, the angular
one (a mean over the last interval) to the change of the acceleration over that interval.
"""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from services.controller.core import ControllerParams
from services.core.attitude import box_inertia
from services.core.orbit import mean_motion
from services.interfaces.lab import ServoLag
from services.ods.acceleration import AccelerationEstimator
from services.ods.engine import OdsEngine, SatelliteSpec


def _engine(step: float) -> OdsEngine:
    spec = SatelliteSpec("s", 4.0, box_inertia(4.0, np.array([0.1, 0.1, 0.45])), np.array([0.1, -0.2, 0.05]),
                         np.array([0.01, 0.02, -0.005]), np.array([0.0, 0.0, 0.0, 1.0]), np.array([0.05, -0.1, 0.2]))
    return OdsEngine([spec], mean_motion(400e3) * 50, step)  # a fast orbit so the CW terms show


def test_linear_and_angular_accelerations_match_the_trajectory() -> None:
    """F = (0.2, −0.1, 0.3) N on 4 kg, torque held: published a = CW(x, v) + F/m equals the central difference of
    the engine's velocities (1e-9: h²·jerk); α (mean over the last 2 ms) equals the central difference of the
    rate to 2 %·|α| (its change over one interval)."""
    step = 0.001
    eng = _engine(step)
    est = AccelerationEstimator(1, eng.omega)
    F, T = np.array([[0.2, -0.1, 0.3]]), np.array([[0.0, 0.001, 0.0]])
    rows, lin, ang = [], [], []
    for _ in range(40):
        (p, v, _q, w), = eng.rows()
        la, aa = est.update(eng.time_s, [p], [v], [w], (F / 4.0).tolist())
        rows.append((np.array(v), np.array(w)))
        lin.append(la[0])
        ang.append(aa[0])
        for _ in range(2):  # a publication every 2 steps
            eng.step(F, T)
    h = 2 * step
    for k in range(5, 35):
        dv = (rows[k + 1][0] - rows[k - 1][0]) / (2 * h)
        assert np.allclose(lin[k], dv, atol=1e-9)
        dw = (rows[k + 1][1] - rows[k - 1][1]) / (2 * h)
        assert np.allclose(ang[k], dw, atol=0.02 * np.linalg.norm(dw) + 1e-9)
    # the clock stands still (paused): the angular estimate keeps its last value; a reset (time back): zero
    (p, v, _q, w), = eng.rows()
    _, a_same = est.update(eng.time_s, [p], [v], [w], (F / 4.0).tolist())
    _, a_again = est.update(eng.time_s, [p], [v], [w], (F / 4.0).tolist())
    assert a_same == a_again
    _, a_reset = est.update(0.0, [p], [v], [w], (F / 4.0).tolist())
    assert not np.any(a_reset)
    # the linear terms are cw_rhs's
    from services.core.cw import cw_rhs

    a_ref = cw_rhs(np.array([[*p, *v]]), F / 4.0, eng.omega)[0, 3:6]
    assert np.allclose(est.update(eng.time_s, [p], [v], [w], (F / 4.0).tolist())[0][0], a_ref, rtol=1e-15,
                       atol=1e-18)


def test_the_plan_uses_the_servo_model_only_from_its_backend_kind() -> None:
    """A model identified on the sim drives the sim robot's predicted feed-forward; on another backend kind it is
    not used (the extrapolation stays); no model: unchanged. The run plan makes this decision for every entry
    point (services.plan), so it is checked on the compiled controller plan."""
    from services.interfaces.lab import load_lab
    from services.interfaces.scenario import load_scenario
    from services.plan import compile_plan

    sc, lab = load_scenario("collision"), load_lab("default")

    def with_servo(servo: ServoLag | None) -> ControllerParams:
        robots = [msgspec.structs.replace(r, servo=servo) if r.id == "robot_1" else r for r in lab.robot]
        return compile_plan(sc, msgspec.structs.replace(lab, robot=robots)).controllers["robot_1"].control

    on_sim = with_servo(ServoLag(lag_s=0.1038, lag2_s2=3.86e-4, backend="sim")).servo_model
    assert on_sim is not None and on_sim.lag_s == pytest.approx(0.1038) and on_sim.lag2_s2 == pytest.approx(3.86e-4)
    assert with_servo(ServoLag(lag_s=0.1038, backend="ur_rtde")).servo_model is None
    assert with_servo(None) == compile_plan(sc, lab).controllers["robot_1"].control
    assert with_servo(None).servo_model is None
