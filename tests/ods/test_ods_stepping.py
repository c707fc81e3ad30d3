"""How the live ODS advances scenario time when its ticks come irregularly (event-driven, late or early)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.interfaces import messages as m
from services.interfaces.keys import Keys
from services.ods.node import OdsNode
from services.plan import load_plan
from services.runtime.bus import LocalBus
from services.runtime.clock import SimClock


@pytest.mark.parametrize("in_contact", [False, True])
def test_with_contact_from_the_ods_states_scenario_time_advances_in_whole_ticks(in_contact: bool) -> None:
    """Regression (live: an event-driven tick that came early integrated one 1 ms step of two; the sensors'
    packets after it were 1 ms long, another partition of the contact than `simulate`'s: 0.084 % on the soft
    collision's outcome in one process, part of the 0.2-0.7 % with one process per node). Truth: the spec — with
    contact computed from the ODS's states, every tick ends on the tick grid (so do the states and the packets
    computed from them), scenario time never leads the clock by a tick or more; out of contact it keeps up with
    the clock, in contact it advances one tick per tick."""
    plan = load_plan("collision").ods
    assert plan.lockstep_contact and plan.step_s < 1.0 / plan.loop_hz  # several steps per tick
    keys = Keys()
    clock = SimClock(0)
    bus = LocalBus(clock)
    ods = OdsNode(bus, keys, plan)
    tick_s = 1.0 / plan.loop_hz
    assert ods.control(m.OdsControlRequest(command="start")).ok
    sats = list(ods.engine.ids)
    zero = m.Wrench(m.Vector3(0.0, 0.0, 0.0), m.Vector3(0.0, 0.0, 0.0))
    rng = np.random.default_rng(7)
    t_ns, reached = 0, 0.0
    for _ in range(60):
        t_ns += int(rng.uniform(0.3, 1.7) * tick_s * 1e9)  # early and late ticks, 2 ms apart on average
        clock.advance_to(t_ns)
        if in_contact:  # every satellite's packet for the next tick is in (lockstep)
            for sid in sats:
                bus.deliver(keys.sat_wrench(sid), m.ContactWrench(
                    timestamp=m.Time.from_ns(t_ns), sat_id=sid, sensor_id="s", wrench=zero,
                    apply_from_s=round(ods.engine.time_s / tick_s) * tick_s, apply_for_s=tick_s))
        before = ods.engine.time_s
        ods.tick(clock.now_ns())
        t = ods.engine.time_s
        assert ods.run_state == "running"
        assert math.isclose(t / tick_s, round(t / tick_s), abs_tol=1e-9), t  # on the grid
        assert t < t_ns * 1e-9 + tick_s - 1e-12  # less than a tick ahead of the clock
        if in_contact:
            assert t - before <= tick_s + 1e-12  # one tick at a time
        reached = t
    if not in_contact:  # it kept up with the clock (in contact a late tick slips: caught up after the contact)
        assert reached == pytest.approx(t_ns * 1e-9, abs=2 * tick_s)
