"""Tests for services.core.contact: separating-axis test, Hunt–Crossley restitution, the pair model."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from services.core.contact import (
    Box,
    ContactModel,
    ContactParams,
    box_box_contact,
    hunt_crossley_force,
    hunt_crossley_u0,
    lankarani_nikravesh_chi,
    restitution_from_u0,
)

UNIT = np.ones(3)
S2 = math.sqrt(2.0) / 2.0


def rot(axis: str, angle: float) -> np.ndarray:
    v = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[axis]
    return pin.exp3(np.array(v, dtype=float) * angle)


def box(R: np.ndarray, p, size=UNIT) -> Box:
    return Box(pin.SE3(R, np.asarray(p, dtype=float)), np.asarray(size, dtype=float))


# ---------------------------------------------------------------------------------------------------- SAT
def test_sat_axis_aligned_face_overlap() -> None:
    """Truth: hand-computed overlap of two unit cubes offset by (0.9, 0.1, 0): depth 0.1 along +x, point at
    the centre of the overlap region (0.45, 0.05, 0)."""
    c = box_box_contact(box(np.eye(3), [0, 0, 0]), box(np.eye(3), [0.9, 0.1, 0]))
    assert c is not None
    np.testing.assert_allclose(c.normal, [1, 0, 0], atol=1e-12)
    assert c.depth == pytest.approx(0.1)
    np.testing.assert_allclose(c.point, [0.45, 0.05, 0.0], atol=1e-12)
    assert c.axis_kind == "face_a"


def test_sat_separated_and_touching_are_none() -> None:
    """Truth: boxes 1 mm apart, and exactly touching (zero depth), do not penetrate."""
    assert box_box_contact(box(np.eye(3), [0, 0, 0]), box(np.eye(3), [1.001, 0, 0])) is None
    assert box_box_contact(box(np.eye(3), [0, 0, 0]), box(np.eye(3), [0, 1.0, 0])) is None
    # separated only along an edge-edge axis (face axes all overlap)
    a = box(rot("z", math.pi / 4), [0, 0, 0])
    b = box(rot("y", math.pi / 4), [2 * S2 + 0.01, 0, 0])
    assert box_box_contact(a, b) is None


def test_sat_rotated_edge_into_face() -> None:
    """Truth: B (unit cube turned 45° about z) pushes its z-edge 0.05 m into A's +x face: normal +x, depth
    0.05, point midway between the face (x = 0.5) and the edge (x = 0.45), centred on the edge: (0.475, 0,
    0)."""
    a = box(np.eye(3), [0, 0, 0])
    b = box(rot("z", math.pi / 4), [0.5 + S2 - 0.05, 0, 0])
    c = box_box_contact(a, b)
    assert c is not None
    np.testing.assert_allclose(c.normal, [1, 0, 0], atol=1e-9)
    assert c.depth == pytest.approx(0.05, abs=1e-12)
    np.testing.assert_allclose(c.point, [0.475, 0, 0], atol=1e-9)
    # swapped roles: normal flips, same depth and point (face of B this time)
    c2 = box_box_contact(b, a)
    assert c2 is not None
    np.testing.assert_allclose(c2.normal, [-1, 0, 0], atol=1e-9)
    assert c2.depth == pytest.approx(0.05, abs=1e-12)
    np.testing.assert_allclose(c2.point, [0.475, 0, 0], atol=1e-9)


def test_sat_edge_edge() -> None:
    """Truth: A turned 45° about z shows a z-edge at x = √2/2; B turned 45° about y shows a y-edge at
    x = c_B − √2/2. Crossing edges 0.04 m deep: edge axis z × y ∥ x, depth 0.04, point (√2/2 − 0.02, 0, 0)."""
    a = box(rot("z", math.pi / 4), [0, 0, 0])
    b = box(rot("y", math.pi / 4), [2 * S2 - 0.04, 0, 0])
    c = box_box_contact(a, b)
    assert c is not None
    assert c.axis_kind == "edge"
    np.testing.assert_allclose(c.normal, [1, 0, 0], atol=1e-9)
    assert c.depth == pytest.approx(0.04, abs=1e-12)
    np.testing.assert_allclose(c.point, [S2 - 0.02, 0, 0], atol=1e-9)


def test_sat_coincident_and_contained_no_nan() -> None:
    """Truth: coincident cubes (parallel edges, zero cross products) give a finite depth of one full size;
    a small box inside a big one gives the distance to push it out of the nearest face."""
    c = box_box_contact(box(np.eye(3), [0, 0, 0]), box(np.eye(3), [0, 0, 0]))
    assert c is not None and np.all(np.isfinite(c.normal)) and np.all(np.isfinite(c.point))
    assert c.depth == pytest.approx(1.0)
    big = box(np.eye(3), [0, 0, 0], [2, 2, 2])
    small = box(np.eye(3), [0.5, 0, 0], [0.2, 0.2, 0.2])
    c = box_box_contact(big, small)
    assert c is not None
    np.testing.assert_allclose(c.normal, [1, 0, 0], atol=1e-12)
    assert c.depth == pytest.approx(1.0 - 0.5 + 0.1)


def test_sat_depth_is_minimal_separating_translation() -> None:
    """Truth: for random rotated overlapping boxes, translating B by the reported depth along the normal (plus
    1e-7 m) separates them and translating by 0.999·depth does not (definition of penetration depth along n);
    swapping A and B flips the normal and keeps the depth."""
    rng = np.random.default_rng(7)
    n_checked = 0
    for _ in range(200):
        Ra, Rb = pin.exp3(rng.normal(size=3)), pin.exp3(rng.normal(size=3))
        sa, sb = rng.uniform(0.1, 0.4, 3), rng.uniform(0.1, 0.4, 3)
        pb = rng.uniform(-0.3, 0.3, 3)
        a, b = box(Ra, [0, 0, 0], sa), box(Rb, pb, sb)
        c = box_box_contact(a, b)
        if c is None:
            continue
        n_checked += 1
        moved = box(Rb, pb + (c.depth + 1e-7) * c.normal, sb)
        assert box_box_contact(a, moved) is None
        almost = box(Rb, pb + 0.999 * c.depth * c.normal, sb)
        assert box_box_contact(a, almost) is not None
        c2 = box_box_contact(b, a)
        assert c2 is not None
        assert c2.depth == pytest.approx(c.depth, rel=1e-9)
        np.testing.assert_allclose(c2.normal, -c.normal, atol=1e-9)
    assert n_checked > 50


# ------------------------------------------------------------------------------------------------ χ solver
REFERENCE_PAIRS = [(0.1665, 0.9), (0.6348, 0.7), (1.4328, 0.5), (3.0871, 0.3), (9.998, 0.1)]


@pytest.mark.parametrize(("u0", "e"), REFERENCE_PAIRS)
def test_chi_solver_reference_pairs(u0: float, e: float) -> None:
    """Truth: docs/physics.md reference pairs (χ·v_in → e) of the exact Hunt–Crossley restitution relation."""
    assert hunt_crossley_u0(e) == pytest.approx(u0, rel=5e-4)
    assert restitution_from_u0(u0) == pytest.approx(e, abs=5e-5)
    u = hunt_crossley_u0(e)
    assert u - math.log1p(u) == pytest.approx(-e * u - math.log1p(-e * u), abs=1e-10)


def test_lankarani_nikravesh_is_wrong_at_low_restitution() -> None:
    """Truth: docs/physics.md — asked for e = 0.1, Lankarani–Nikravesh's χ gives e ≈ 0.665 in the exact
    relation."""
    v = 0.1
    chi = lankarani_nikravesh_chi(0.1, v)
    e_ln = restitution_from_u0(chi * v)
    assert e_ln == pytest.approx(0.665, abs=0.005)
    assert abs(e_ln - 0.1) > 0.5
    # and by simulation
    assert _head_on_restitution(v, e_requested=0.1, chi_override=chi) == pytest.approx(0.665, abs=0.02)


def test_force_law_clipped_and_continuous() -> None:
    """Truth: F = kδⁿ(1 + χδ̇): zero at δ = 0 whatever δ̇ (continuous at touch), never negative (no pull)."""
    assert hunt_crossley_force(0.0, 1.0, 1e3, 1.0, 10.0) == 0.0
    assert hunt_crossley_force(1e-3, -1.0, 1e3, 1.0, 10.0) == 0.0
    assert hunt_crossley_force(1e-3, 0.05, 1e3, 1.5, 10.0) == pytest.approx(1e3 * 1e-3**1.5 * 1.5)


# ------------------------------------------------------------------------------------------------ dynamics
def _head_on_restitution(
    v_rel: float,
    e_requested: float,
    chi_override: float | None = None,
    dt: float = 1e-4,
    record: list | None = None,
) -> float:
    """Integrate a head-on collision of two 1 kg 0.2 × 0.2 × 0.1 m boxes along x (semi-implicit Euler, fine
    step); return the measured restitution (separation speed / approach speed)."""
    size = np.array([0.2, 0.2, 0.1])
    model = ContactModel(size, size, ContactParams(stiffness=1e3, exponent=1.0, restitution=e_requested))
    m = 1.0
    xa, xb = 0.0, 0.2 + 0.0005
    va, vb = 0.5 * v_rel, -0.5 * v_rel
    touched = False
    for _ in range(200_000):
        Ta = pin.SE3(np.eye(3), np.array([xa, 0, 0]))
        Tb = pin.SE3(np.eye(3), np.array([xb, 0, 0]))
        if chi_override is not None and model.in_contact:
            model._chi = chi_override  # white-box: replace χ after the latch (test of the LN map only)
        w = model.step(Ta, (np.array([va, 0, 0]), np.zeros(3)), Tb, (np.array([vb, 0, 0]), np.zeros(3)), dt)
        if record is not None:
            record.append((w, xa, xb, va, vb))
        va += w.force_a[0] / m * dt
        vb += w.force_b[0] / m * dt
        xa += va * dt
        xb += vb * dt
        touched = touched or model.in_contact
        if touched and not model.in_contact and w.contact is None:
            return (vb - va) / v_rel
    raise AssertionError("collision did not end")


@pytest.mark.parametrize("v_rel", [0.02, 0.1, 0.2])
def test_measured_restitution(v_rel: float) -> None:
    """Truth: the requested e (±0.02), measured from a head-on 1 kg vs 1 kg box collision integrated with a
    0.1 ms step at impact speeds 0.02, 0.1 and 0.2 m/s (the exact relation makes e independent of speed)."""
    for e in (0.2, 0.5):
        assert _head_on_restitution(v_rel, e) == pytest.approx(e, abs=0.02)


def test_no_force_at_separation_and_momentum_equals_impulse() -> None:
    """Truth: Hunt–Crossley has no pull (force on B never points towards A) and its force vanishes with δ; the
    momentum each body gains equals the impulse of the force pair, equal and opposite (Newton's third law)."""
    rec: list = []
    v_rel = 0.1
    e = _head_on_restitution(v_rel, 0.2, record=rec)
    assert e == pytest.approx(0.2, abs=0.02)
    forces_b = np.array([r[0].force_b[0] for r in rec])
    assert np.all(forces_b >= 0.0)
    peak = forces_b.max()
    assert 1.0 < peak < 5.0  # ~2 N for the sponge at 0.1 m/s (docs/physics.md)
    in_contact = np.nonzero(forces_b > 0.0)[0]
    last = in_contact[-1]
    assert forces_b[last] < 0.02 * peak  # the force fades to zero as the boxes separate
    assert forces_b[last + 1 :].max(initial=0.0) == 0.0
    impulse_a = sum(r[0].impulse_a for r in rec)
    impulse_b = sum(r[0].force_b * 1e-4 for r in rec)
    va0, vb0 = rec[0][3], rec[0][4]
    w_last, _, _, va_end, vb_end = rec[-1]
    va_end += w_last.force_a[0] * 1e-4
    vb_end += w_last.force_b[0] * 1e-4
    assert 1.0 * (va_end - va0) == pytest.approx(impulse_a[0], rel=1e-9)
    assert 1.0 * (vb_end - vb0) == pytest.approx(impulse_b[0], rel=1e-9)
    np.testing.assert_allclose(impulse_a, -impulse_b, atol=1e-15)
    # contact duration resolved by ≥ 20 sub-steps
    assert len(in_contact) >= 20


def test_pair_wrench_balance_for_offset_rotated_contact() -> None:
    """Truth: equal and opposite forces, and zero total moment about the world origin
    (c_A × f_A + τ_A + c_B × f_B + τ_B = 0) for an off-centre contact between rotated, spinning boxes."""
    size_a, size_b = np.array([0.2, 0.2, 0.1]), np.array([0.3, 0.1, 0.2])
    model = ContactModel(size_a, size_b, ContactParams())
    Ta = pin.SE3(pin.exp3(np.array([0.1, 0.2, 0.3])), np.array([0.01, 0.02, -0.01]))
    Tb = pin.SE3(pin.exp3(np.array([-0.3, 0.1, 0.5])), np.array([0.24, 0.07, 0.03]))
    assert box_box_contact(Box(Ta, size_a), Box(Tb, size_b)) is not None
    w = model.step(Ta, (np.array([0.05, 0, 0]), np.array([0, 0, 0.2])), Tb, (np.zeros(3), np.zeros(3)), 2e-3)
    assert np.linalg.norm(w.force_a) > 0
    np.testing.assert_allclose(w.force_a, -w.force_b, atol=1e-14)
    # instantaneous (dt = 0) moment balance about the origin, at the given poses
    model.reset()
    w0 = model.step(Ta, (np.array([0.05, 0, 0]), np.zeros(3)), Tb, (np.zeros(3), np.zeros(3)), 0.0)
    total = np.cross(Ta.translation, w0.force_a) + w0.torque_a
    total += np.cross(Tb.translation, w0.force_b) + w0.torque_b
    np.testing.assert_allclose(total, 0.0, atol=1e-12)


def test_substeps_resolve_contact_at_sensor_rate() -> None:
    """Truth: ContactParams.max_substep_s — a 2 ms outer step (500 Hz) is split into ≥ 2 sub-steps, so an
    80 ms sponge contact spans ≥ 20 of them; a 20 ms call is split into 20."""
    model = ContactModel(UNIT, UNIT, ContactParams(max_substep_s=1e-3))
    assert model.n_substeps(2e-3) == 2
    assert model.n_substeps(20e-3) == 20
    assert model.n_substeps(0.0) == 1
