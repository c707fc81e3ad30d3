"""The measured contact shaped to the scenario's restitution (`[contact] compensation`, issue 17 item 3), end to end
in `simulate`: the collision with the contact on the simulated robots' *actual* poses — what a real cell's F/T
sensors measure, lagging the ODS by servoJ's ≈ 0.1 s — and an added loop delay on the sensor readings.

Truth: the restitution the recording shows (separation / approach speed of the pair along the contact normal,
`orbitemu review`'s metric) against the scenario's e, and the pair's momentum across the impact. The full matrix
(e 0.2/0.5/0.8 × delay 0/5/10/20 ms, with and without) is `bench/contact_delay.py`; docs/ftsensor.md has its table.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.interfaces.lab import load_lab
from services.plan import Overrides, compile_plan
from services.recorder.metrics import compute_metrics
from services.sim import Simulation
from services.sweep_grid import Point, base_document, point_scenario

DURATION_S = 4.5  # the impact is at ≈ 3.0 s and lasts ≈ 70 ms; the pair has separated well before 4.5 s


def run(e: float, delay_s: float, compensation: str) -> tuple[Simulation, object]:
    settings = (("contact.restitution", e), ("contact.pose_source", "actual"),
                ("contact.compensation", compensation), ("contact.added_delay_s", delay_s))
    _, doc = base_document("collision")
    _, sc = point_scenario(doc, Point(0, settings, 0), "collision")
    sim = Simulation(compile_plan(sc, load_lab(sc.lab), Overrides(simulate=True), name="collision"),
                     keep_messages=True)
    sim.run(DURATION_S)
    sim.close()
    return sim, compute_metrics(sim.messages)


def velocity_at(sim: Simulation, sat: str, t_s: float) -> np.ndarray:
    """The ODS velocity of `sat` in the state nearest `t_s` in the metrics' time base (seconds since the first
    satellite state's stamp, services.recorder.metrics)."""
    states = [m for k, m, _ in sim.messages if k.startswith("emu/sat/") and k.endswith("/state")]
    t0 = min(m.timestamp.to_ns() for m in states)  # type: ignore[attr-defined]
    m = min((m for m in states if m.sat_id == sat),  # type: ignore[attr-defined]
            key=lambda m: abs((m.timestamp.to_ns() - t0) * 1e-9 - t_s))  # type: ignore[attr-defined]
    return np.array([m.twist.linear.x, m.twist.linear.y, m.twist.linear.z])  # type: ignore[attr-defined]


def test_delayed_measured_contact_comes_out_with_the_scenarios_restitution() -> None:
    """e = 0.5 with 10 ms of added delay: within ±0.05 of 0.5 shaped (the issue's bound; the bench measures
    ≤ 0.01), far above 1 without (the lag's energy gain); the pair's momentum changes by < 1 % of the impulse
    exchanged (the two sensors compute equal and opposite forces from the same actual poses, both scaled alike)."""
    sim, m = run(0.5, 0.010, "restitution")
    assert len(m.collisions) == 1, m.collisions  # type: ignore[attr-defined]
    c = m.collisions[0]  # type: ignore[attr-defined]
    assert c.restitution == pytest.approx(0.5, abs=0.05)
    masses = {s.id: s.spec.mass_kg for s in sim.plan.ods.satellites}
    dp = {s: masses[s] * (velocity_at(sim, s, c.t_end_s + 0.05) - velocity_at(sim, s, c.t_start_s - 0.05))
          for s in (c.sat_a, c.sat_b)}
    assert np.linalg.norm(dp[c.sat_a] + dp[c.sat_b]) <= 0.01 * np.linalg.norm(dp[c.sat_a])
    sh = sim.ods.forces.held.shapers
    assert len(sh) == 1 and sh[0].contacts == 1 and sh[0].cut == 1 and sh[0].shortfalls == 0
    _, _, status = sim.ods.status()
    assert status["shaped_contacts_sat1_sat2"] == 1 and status["shaped_restitution_sat1_sat2"] == pytest.approx(
        0.5, abs=0.01)

    _, raw = run(0.5, 0.010, "none")
    assert raw.collisions and raw.collisions[0].restitution > 1.0  # type: ignore[attr-defined]


def test_a_docked_pair_is_never_shaped() -> None:
    """Latched members press on each other for good (the stack's internal preload): their measured wrenches pass
    as they are — shaping them would leave the pair "in contact" and ignore every wrench on the stack. Free, the
    same wrenches pushing the separating pair apart with nothing absorbed first are cut to zero."""
    from services.core.restitution_shaping import PairShaper, ShapingParams
    from services.ods.forces import ExternalForces, HeldContactWrench
    from services.ods.wrench_input import WrenchInput

    def applied(partner: str) -> np.ndarray:
        held = HeldContactWrench(WrenchInput(2, 1.0, 1.0, 1.0), [PairShaper(0, 1, 1.0, 1.0, ShapingParams(0.5))])
        forces = ExternalForces([held], held, None, None)  # type: ignore[arg-type]
        # separating along x: 1 at −0.01 m/s, 2 at +0.01 m/s; the pair pushed apart by ±2 N (returns energy)
        forces.bind_state(lambda: [([0.0] * 3, [-0.01, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.0] * 3),
                                   ([0.3, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.0] * 3)])
        forces.docked_with = lambda i: partner
        held.force[:] = [[-2.0, 0.0, 0.0], [2.0, 0.0, 0.0]]
        f, t = np.zeros((2, 3)), np.zeros((2, 3))
        held.add(0.0, 0.001, f, t)
        return f

    np.testing.assert_array_equal(applied("sat2"), [[-2.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    np.testing.assert_array_equal(applied(""), np.zeros((2, 3)))
