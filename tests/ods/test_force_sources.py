"""The ODS's external forces as typed force sources (`services.ods.forces`), shared by `OdsNode` and
`replay --resimulate`.

Truths: the sum of the sources is the wrench the ODS integrates (eq. 1: Δv = ∫F dt / m for a free body);
re-simulating a recorded collision with the same sources and the recorded contact packets reproduces the
recorded satellite trajectories (the same floating-point operations in the same order: to 1e-9 m, measured
4e-15 m), and leaving the packets out does not (negative control).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from services.core.push import Push
from services.interfaces import messages as m
from services.ods.forces import ExternalForces, ForceSource, external_forces
from services.plan import load_plan
from services.recorder.reading import load_recording
from services.recorder.replay import resimulate
from services.sim import simulate


def test_sources_sum_in_order_and_route_by_kind() -> None:
    """Held wrench (scaled, stale → 0), scripted pushes (mean over the step) and packets (once) add up."""
    plan = load_plan("collision").ods
    forces = external_forces(plan)
    f, t = np.zeros((2, 3)), np.zeros((2, 3))
    assert forces.route(0, 0.0, np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 2.0]), False, None, 0.0) == "held"
    assert forces.route(1, 0.0, np.array([0.0, 3.0, 0.0]), np.zeros(3), False, 0.0, 0.002) == "packet"
    assert forces.route(1, 0.0, np.array([0.0, 9.0, 0.0]), np.zeros(3), True, 0.002, 0.002) == "faulty_packet"
    forces.sample(0.001)
    assert forces.step(0.0, 0.001, f, t)  # a packet contributed
    np.testing.assert_array_equal(f, [[1.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    np.testing.assert_allclose(t[0], [0.0, 0.0, 2.0 * plan.torque_scale], rtol=1e-15)  # the paper's 1/2000
    assert forces.step(0.001, 0.001, f, t)  # the packet's second millisecond
    assert not forces.step(0.002, 0.001, f, t)  # consumed: nothing but the held wrench
    np.testing.assert_array_equal(f[1], 0.0)
    forces.sample(1.0)  # past the staleness timeout: the held wrench counts as zero
    forces.step(0.003, 0.001, f, t)
    np.testing.assert_array_equal(f, 0.0)


def test_a_new_source_is_one_class() -> None:
    """A thruster-like source added to the list is integrated like the others: Δv = F·T/m in the engine."""
    from services.ods.engine import OdsEngine

    class ConstantThrust(ForceSource):
        name = "thrust"

        def add(self, t0_s: float, step_s: float, force: np.ndarray, torque: np.ndarray) -> bool:
            force[0, 1] += 0.2 if t0_s < 0.5 else 0.0
            return True

    plan = load_plan("free_floating").ods
    base = external_forces(plan)
    forces = ExternalForces([*base.sources, ConstantThrust()], base.held, base.packets)
    engine = OdsEngine(plan.specs, 0.0, plan.step_s)  # ω = 0: a free body, Δv exact
    f, t = np.zeros((1, 3)), np.zeros((1, 3))
    for k in range(1000):
        forces.step(k * plan.step_s, plan.step_s, f, t)
        engine.step(f, t)
    mass = plan.satellites[0].spec.mass_kg
    np.testing.assert_allclose(engine.snapshot().velocity[0], [0.0, 0.2 * 0.5 / mass, 0.0], rtol=1e-9, atol=1e-15)


def test_scripted_pushes_are_one_type_everywhere() -> None:
    """The scenario's push, the ODS's and the sensor's are the same `services.core.push.Push`."""
    from services.ftsensor import sim_backend
    from services.interfaces import scenario
    from services.ods import wrench_input

    assert scenario.Push is wrench_input.Push is sim_backend.Push is Push
    plan = load_plan("free_floating")
    assert all(isinstance(p, Push) for p in plan.sensor("ft_1").pushes)


@pytest.fixture(scope="module")
def collision_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`orbitemu simulate collision` for 3 s (the contact starts at ≈ 2.4 s and lasts ≈ 0.1 s)."""
    out = tmp_path_factory.mktemp("resim") / "collision.mcap"
    simulate("collision", 3.0, out, writer_process=False)
    return out


def test_resimulate_reproduces_a_recorded_collision(collision_recording: Path) -> None:
    """`replay --resimulate` of a recorded collision: the recorded trajectories to 1e-9 m (measured ~4e-15 m:
    the same sources in the same order, fed the same messages)."""
    rec = load_recording(collision_recording)
    dev = resimulate(rec)
    assert set(dev) == {"sat1", "sat2"}
    for d in dev.values():
        assert d.samples >= 1000, d
        assert d.pos_max_m <= 1e-9, d
        assert d.vel_max_mps <= 1e-9, d
    # negative control: without the contact packets (what resimulate used to do) the satellites pass through
    # each other, centimetres off by the end
    chans = {k: (dataclasses.replace(c, messages=[x for x in c.messages if x.apply_from_s is None],
                                     log_ns=np.array([ln for x, ln in zip(c.messages, c.log_ns, strict=True)
                                                      if x.apply_from_s is None], dtype=np.int64))
                 if c.typ is m.ContactWrench else c) for k, c in rec.channels.items()}
    bad = resimulate(dataclasses.replace(rec, channels=chans))
    assert max(d.pos_max_m for d in bad.values()) > 1e-3, bad
