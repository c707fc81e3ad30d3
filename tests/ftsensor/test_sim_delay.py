"""`[contact] added_delay_s`: the sim backend's reading is the one felt `delay_s` earlier (the loop delay of a
real cell, a study knob for the contact compensation), linear between the readings around it."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from services.ftsensor.node import SensedWorld, SimBackend
from services.ftsensor.sim_backend import SimSensor, SimSensorParams

IDENTITY = ((1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0))


def world(fx: float) -> SensedWorld:
    """A weightless mockup at the lab origin pushed along x with `fx` [N] (sensor = COM = lab axes)."""
    return SensedWorld(IDENTITY, ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), None, (fx, 0.0, 0.0), (0.0, 0.0, 0.0))


def backend(delay_s: float) -> SimBackend:
    sensor = SimSensor(SimSensorParams(gravity_lab=np.zeros(3)))
    return SimBackend(sensor, pin.SE3.Identity(), pin.SE3.Identity(), delay_s=delay_s)


@pytest.mark.parametrize("delay_s", [0.0, 0.002, 0.005, 0.0123])
def test_reading_is_the_one_felt_delay_earlier(delay_s: float) -> None:
    """A force ramp f(t) = 3 t read every 2 ms comes out as f(t − delay) exactly (linear interpolation of a ramp);
    before a reading that old exists the sample is faulty (a sensor filling its delay line pushes nothing)."""
    b = backend(delay_s)
    period = 0.002
    for k in range(50):
        t = 1.0 + k * period
        raw = b.read(t, world(3.0 * t))
        if t - delay_s < 1.0 - 1e-12:
            assert raw.faulty and math.isnan(raw.force[0])
            continue
        assert not raw.faulty
        assert raw.force[0] == pytest.approx(3.0 * (t - delay_s), abs=1e-9)


def test_time_going_back_starts_a_new_delay_line() -> None:
    """A new run (the clock restarts) never reads the old run's world."""
    b = backend(0.004)
    for k in range(10):
        b.read(5.0 + 0.002 * k, world(100.0))
    first = [b.read(0.002 * k, world(1.0)) for k in range(4)]
    assert [r.faulty for r in first] == [True, True, False, False]
    assert first[2].force[0] == pytest.approx(1.0)


@pytest.mark.parametrize("bad", [-0.001, math.nan, 0.6])
def test_bad_delays_are_refused(bad: float) -> None:
    with pytest.raises(ValueError, match="delay_s"):
        backend(bad)
