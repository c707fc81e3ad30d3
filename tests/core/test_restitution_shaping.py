"""Restitution shaping of a measured contact (services/core/restitution_shaping.py) against closed forms.

Two point masses on a line meet through a linear spring contact whose force is computed from their positions
`delay` seconds ago, as a real cell's sensors measure the contact between robots that lag the ODS. Integrated
exactly per step (force held over the step), the truth is the relative velocity before and after the contact:
- delayed and unshaped, the contact returns more energy than it absorbed (e > 1: the lag's negative damping);
- shaped, the pair leaves at e × its approach speed, the absorbed work is ½ μ v_in² (μ the reduced mass), and
  the momentum of the pair is unchanged (both wrenches scaled alike).
"""

from __future__ import annotations

import math
from collections import deque

import pytest

from services.core.restitution_shaping import PairShaper, ShapingParams

M1, M2 = 2.0, 3.0
MU = M1 * M2 / (M1 + M2)
V_IN = 0.08  # [m/s] sat2 approaching sat1 at rest
K = 1.0e3  # [N/m] the pad's stiffness
DT = 1.0e-4  # [s] integration step


def collide(shaper: PairShaper | None, delay_s: float, t_end: float = 1.5,
            force_law: str = "spring") -> tuple[float, float, float, float]:
    """Integrate the pair; returns (v1, v2) before, (v1, v2) after [m/s]. The gap is x2 − x1 (touch at 0)."""
    x1, x2, v1, v2 = 0.0, 0.01, 0.0, -V_IN
    past: deque[tuple[float, float]] = deque()  # (t, gap) for the delayed measurement
    t = 0.0
    while t < t_end:
        past.append((t, x2 - x1))
        while len(past) > 1 and past[1][0] <= t - delay_s + 1e-12:
            past.popleft()
        gap = past[0][1]
        f = K * max(0.0, -gap)  # on sat2 along +x; sat1 gets −f
        if force_law == "plastic" and v2 - v1 > 0.0:
            f = 0.0  # a perfectly plastic pad: no force once the pair separates
        s = 1.0
        if shaper is not None:
            s = shaper.scale(DT, (-f, 0.0, 0.0), (0.0, 0.0, 0.0), (f, 0.0, 0.0), (0.0, 0.0, 0.0),
                             (v1, 0.0, 0.0), (0.0, 0.0, 0.0), (v2, 0.0, 0.0), (0.0, 0.0, 0.0))
        a1, a2 = -s * f / M1, s * f / M2
        x1 += v1 * DT + 0.5 * a1 * DT * DT
        x2 += v2 * DT + 0.5 * a2 * DT * DT
        v1 += a1 * DT
        v2 += a2 * DT
        t += DT
    return 0.0, -V_IN, v1, v2


def shaper(e: float) -> PairShaper:
    return PairShaper(0, 1, M1, M2, ShapingParams(restitution=e, threshold_n=0.05, release_s=0.02))


def test_delayed_contact_unshaped_gains_energy() -> None:
    """The lag of the measured poses adds energy: e > 1 for a spring that alone would give e = 1."""
    _, _, v1, v2 = collide(None, delay_s=0.010)
    assert (v2 - v1) / V_IN > 1.2


@pytest.mark.parametrize("e", [0.2, 0.5, 0.8])
@pytest.mark.parametrize("delay_s", [0.0, 0.005, 0.020, 0.100])
def test_shaped_contact_leaves_at_e_times_the_approach_speed(e: float, delay_s: float) -> None:
    """Whatever the lag: separation speed = e × approach speed; momentum unchanged; absorbed work = ½ μ v_in².

    Tolerances: the work of each step is booked exactly (constant force over the step), the only error is the
    quadratic term of the one fractional step (≤ |F|² Δt² / 2m, ≈ 1e-8 J against ½ μ v² ≈ 8e-3 J) and the step in
    which the relative velocity crosses zero (its work split by sign, ≈ F Δv Δt): 1e-3 relative covers both."""
    sh = shaper(e)
    _, _, v1, v2 = collide(sh, delay_s)
    assert (v2 - v1) / V_IN == pytest.approx(e, rel=1e-3)
    assert M1 * v1 + M2 * v2 == pytest.approx(-M2 * V_IN, rel=1e-12)
    assert sh.absorbed_j == pytest.approx(0.5 * MU * V_IN**2, rel=1e-3)
    assert sh.contacts == 1 and sh.cut == 1 and sh.shortfalls == 0
    assert sh.last_restitution == pytest.approx(e, rel=1e-3)
    assert sh.phase == "free"  # the contact ended (both forces below the threshold for release_s)


def test_energy_the_force_never_returns_is_a_shortfall() -> None:
    """A plastic pad returns nothing: the shaping cannot give energy back, and says so."""
    sh = shaper(0.5)
    _, _, v1, v2 = collide(sh, 0.0, force_law="plastic")
    assert abs(v2 - v1) < 0.01 * V_IN
    assert sh.shortfalls == 1 and sh.cut == 0
    assert sh.last_restitution is not None and sh.last_restitution < 0.01


def test_a_push_on_one_satellite_passes_unshaped() -> None:
    """Only a contact between the two (both forces above the threshold, opposed) is shaped: a push on one is not."""
    sh = shaper(0.2)
    for _ in range(100):
        s = sh.scale(DT, (5.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                     (0.1, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        assert s == 1.0
    # both pushed the same way (e.g. a stack pushed by hand): not a contact between them either
    s = sh.scale(DT, (5.0, 0.0, 0.0), (0.0, 0.0, 0.0), (4.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                 (0.1, 0.0, 0.0), (0.0, 0.0, 0.0), (0.1, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert s == 1.0 and sh.contacts == 0


def test_reset_forgets_the_contact_in_progress() -> None:
    sh = shaper(0.5)
    sh.scale(DT, (-2.0, 0.0, 0.0), (0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.0, 0.0, 0.0),
             (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (-0.05, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert sh.engaged and sh.contacts == 1
    sh.reset()
    assert not sh.engaged and sh.absorbed_j == 0.0


@pytest.mark.parametrize("kw, msg", [
    ({"restitution": 0.0}, "restitution"), ({"restitution": 1.5}, "restitution"),
    ({"restitution": math.nan}, "restitution"), ({"restitution": 0.5, "threshold_n": 0.0}, "threshold_n"),
    ({"restitution": 0.5, "release_s": -1.0}, "release_s"), ({"restitution": 0.5, "min_opposition": 2.0},
                                                              "min_opposition"),
])
def test_bad_parameters_are_refused(kw: dict, msg: str) -> None:
    with pytest.raises(ValueError, match=msg):
        ShapingParams(**kw)


def test_bad_pairs_are_refused() -> None:
    with pytest.raises(ValueError, match="two different"):
        PairShaper(1, 1, 1.0, 1.0, ShapingParams(0.5))
    with pytest.raises(ValueError, match="masses"):
        PairShaper(0, 1, 0.0, 1.0, ShapingParams(0.5))
