"""Wrench inputs: zero-order hold with staleness, rejection counts, scaling, exact push impulses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.ods.wrench_input import Push, PushSchedule, WrenchInput

F = np.array([1.0, -2.0, 0.5])
T = np.array([0.01, 0.02, -0.03])


def test_hold_and_staleness() -> None:
    """Truth: the spec — zero-order hold until older than the timeout, then zero and reported stale."""
    w = WrenchInput(2, staleness_timeout_s=0.0625, force_scale=1.0, torque_scale=1.0)  # dyadic: exact ages
    f, t = w.current(0.0)
    assert np.all(f == 0.0) and np.all(t == 0.0) and w.stale.all()  # nothing received yet
    assert w.submit(0, 1.00, F, T)
    f, t = w.current(1.03125)
    np.testing.assert_array_equal(f[0], F)
    np.testing.assert_array_equal(t[0], T)
    np.testing.assert_array_equal(f[1], 0.0)
    assert w.stale.tolist() == [False, True]
    f, t = w.current(1.0625)  # exactly the timeout old: still held
    np.testing.assert_array_equal(f[0], F)
    f, t = w.current(1.0626)
    assert np.all(f == 0.0) and np.all(t == 0.0)
    assert w.stale.tolist() == [True, True]
    assert w.stale_counts.tolist() == [2, 4]
    assert w.submit(0, 1.07, 2 * F, T)  # a fresh one revives it
    np.testing.assert_array_equal(w.current(1.08)[0][0], 2 * F)


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        ((0, 1.0, np.array([np.nan, 0, 0]), T, False), "non_finite"),
        ((0, 1.0, F, np.array([0, np.inf, 0]), False), "non_finite"),
        ((0, math.nan, F, T, False), "non_finite"),
        ((0, 1.0, F, T, True), "faulty"),
        ((5, 1.0, F, T, False), "bad_index"),
        ((0, 1.0, np.zeros(2), T, False), "bad_shape"),
        ((0, 0.5, F, T, False), "out_of_order"),
    ],
)
def test_rejections_are_counted_and_keep_the_held_wrench(args: tuple, reason: str) -> None:
    """Truth: the spec — non-finite, faulty-flagged, malformed, out-of-order wrenches are refused and counted."""
    w = WrenchInput(1, 0.1, 1.0, 1.0)
    assert w.submit(0, 0.9, F, T)
    assert not w.submit(*args)
    assert w.rejected[reason] == 1
    assert sum(w.rejected.values()) == 1
    np.testing.assert_array_equal(w.current(0.95)[0][0], F)


def test_scaling_applied_on_output() -> None:
    """Truth: the paper's torque scaling (1/2000) and a force scale, applied once, as configured."""
    w = WrenchInput(1, 0.1, force_scale=0.5, torque_scale=1 / 2000)
    w.submit(0, 0.0, F, T)
    f, t = w.current(0.0)
    np.testing.assert_array_equal(f[0], 0.5 * F)
    np.testing.assert_allclose(t[0], T / 2000, rtol=1e-15)
    with pytest.raises(ValueError, match="staleness_timeout_s"):
        WrenchInput(1, 0.0, 1.0, 1.0)


def test_push_impulse_exact_with_misaligned_boundaries() -> None:
    """Truth: impulse = F·duration (and T·duration) whatever the step alignment; zero outside the push."""
    force, torque = np.array([0.0, 0.5, 0.1]), np.array([0.0, 0.0, 2e-3])
    pushes = PushSchedule([[Push(0.20037, 0.4999, force, torque)], [], [Push(0.1, 0.3, force, 0 * torque),
                                                                         Push(0.2, 0.3, force, 0 * torque)]])
    dt = 1e-3
    impulse = np.zeros((3, 6))
    for k in range(1000):
        f, t = pushes.mean_wrench(k * dt, (k + 1) * dt)
        impulse += np.hstack([f, t]) * dt
    np.testing.assert_allclose(impulse[0], np.r_[force, torque] * 0.4999, rtol=1e-12)
    np.testing.assert_array_equal(impulse[1], 0.0)
    np.testing.assert_allclose(impulse[2, :3], force * 0.6, rtol=1e-12)  # overlapping pushes add
    f, _ = pushes.mean_wrench(0.2003, 0.2004)  # 0.3 of this step is pushed
    np.testing.assert_allclose(f[0], 0.3 * force, rtol=1e-9)
    f, _ = pushes.mean_wrench(0.0, 0.05)
    assert np.all(f == 0.0)
    assert pushes.active(0.25).tolist() == [True, False, True]
    # one big interval covering everything gets the same impulse
    f, t = pushes.mean_wrench(0.0, 1.0)
    np.testing.assert_allclose(f[0] * 1.0, force * 0.4999, rtol=1e-14)


def test_bad_push_rejected() -> None:
    """Truth: pushes need a positive duration and finite 3-vectors."""
    with pytest.raises(ValueError, match="bad push"):
        PushSchedule([[Push(0.0, -1.0, F, T)]])
    with pytest.raises(ValueError, match="t1_s > t0_s"):
        PushSchedule([[]]).mean_wrench(1.0, 1.0)


def test_late_packets_with_only_a_rounding_residue_do_not_shift_the_contact() -> None:
    """Regression (live, one process per node: 0.25-0.72 % on the e-stop test's outcome): the ODS ran two ticks
    before the first packets came; they carried only the gravity compensation's rounding residue (≈ 1e-21 N, the
    deadband off) and, taken as force, shifted every later packet — the contact's included — by those ticks.
    Truth: the spec — a late packet that carries nothing is dropped, the contact's packets are applied on time,
    and a late packet that does carry force is still applied exactly once (shifted), never dropped."""
    from services.ods.wrench_input import ContactPackets

    dt = 0.001
    pk = ContactPackets(1, force_scale=1.0, torque_scale=1.0)
    residue = np.array([2.4e-21, -1e-26, 0.0])
    pk.add(0, 0.000, 2 * dt, residue, np.zeros(3))  # late: the ODS is at 4 ms already
    pk.add(0, 0.002, 2 * dt, residue, np.array([0.0, 3e-22, 0.0]))
    pk.add(0, 0.004, 2 * dt, np.array([0.0045, 0.0, 0.0]), np.zeros(3))  # the first touch, on time
    got = [pk.take(0, t0, dt) for t0 in (0.004, 0.005)]
    assert [g[0][0] for g in got if g is not None] == [0.0045, 0.0045]
    assert pk.skipped == 2 and pk.applied == 1 and not pk.pending()
    # a late packet with a force of physical size (1 mN) is applied, shifted, not dropped
    pk2 = ContactPackets(1, force_scale=1.0, torque_scale=1.0)
    pk2.add(0, 0.000, 2 * dt, np.array([1e-3, 0.0, 0.0]), np.zeros(3))
    got2 = [pk2.take(0, t0, dt) for t0 in (0.004, 0.005)]
    assert [g[0][0] for g in got2 if g is not None] == [1e-3, 1e-3] and pk2.skipped == 0 and pk2.applied == 1


def test_a_packet_is_counted_late_once_and_only_when_it_was() -> None:
    """Regression: the status's `contact_packets_late` counted the second 1 ms step of every on-time 2 ms packet
    (measured live: 886 "late" of 890 packets, none of them late). Truth: the spec — a packet is late when its
    first step comes a step or more after its start; counted once, however many steps it spans."""
    from services.ods.wrench_input import ContactPackets

    dt = 0.001
    pk = ContactPackets(1, force_scale=1.0, torque_scale=1.0)
    for k in range(3):  # on time: [0, 2), [2, 4), [4, 6) ms, taken from their start
        pk.add(0, 2 * k * dt, 2 * dt, np.array([1.0, 0.0, 0.0]), np.zeros(3))
    assert all(pk.take(0, k * dt, dt) is not None for k in range(6))
    assert pk.applied == 3 and pk.late == 0
    pk.add(0, 0.006, 2 * dt, np.array([1.0, 0.0, 0.0]), np.zeros(3))  # arrives when the ODS is at 9 ms
    assert all(pk.take(0, t0, dt) is not None for t0 in (0.009, 0.010))
    assert pk.applied == 4 and pk.late == 1


def test_an_empty_packet_taken_on_time_is_applied_whole_not_dropped_halfway() -> None:
    """Regression: "wholly in the past" was judged from the start plus what was left of a packet, so every empty
    on-time 2 ms packet was dropped after its first 1 ms step and counted skipped, not applied (the status's
    `contact_packets` showed 890 of the 2,250 packets of a run). Truth: the spec — a packet taken from its start
    is applied exactly once, over its whole interval, whatever its force."""
    from services.ods.wrench_input import ContactPackets

    dt = 0.001
    pk = ContactPackets(1, force_scale=1.0, torque_scale=1.0)
    for k in range(3):
        pk.add(0, 2 * k * dt, 2 * dt, np.zeros(3), np.zeros(3))
    got = [pk.take(0, k * dt, dt) for k in range(6)]
    assert all(g is not None and not g[0].any() for g in got)
    assert pk.applied == 3 and pk.skipped == 0 and pk.late == 0 and not pk.pending()


def test_duplicates_are_recognised_over_the_last_seen_starts_and_only_those() -> None:
    """Spec: a packet whose interval start was among the last `SEEN` starts is a duplicate (applied once, never
    twice); an older start is forgotten, so memory stays bounded. (The starts are kept in a set beside their
    arrival order: the membership test in the 512-deep deque alone cost 14 µs, several times per period.)"""
    from services.ods.wrench_input import ContactPackets

    dt = 0.001
    pk = ContactPackets(2, force_scale=1.0, torque_scale=1.0)
    f, z = np.array([1.0, 0.0, 0.0]), np.zeros(3)
    n = ContactPackets.SEEN
    assert all(pk.add(0, 2 * k * dt, 2 * dt, f, z) for k in range(n))
    assert not pk.add(0, 0.0, 2 * dt, f, z) and not pk.add(0, 2 * (n - 1) * dt, 2 * dt, f, z)
    assert pk.duplicates == 2
    assert pk.add(1, 0.0, 2 * dt, f, z)  # per satellite: the other one's starts are its own
    assert pk.add(0, 2 * n * dt, 2 * dt, f, z)  # one more start: the oldest (0) is forgotten ...
    assert pk.add(0, 0.0, 2 * dt, f, z) and pk.duplicates == 2  # ... and accepted again (forgetting 2 ms)
    assert not pk.add(0, 4 * dt, 2 * dt, f, z) and pk.duplicates == 3  # 4 ms, still among the last SEEN
    assert not pk.add(0, 0.0, 2 * dt, f, z) and pk.duplicates == 4  # and 0 again, just seen
    pk.clear()
    assert pk.add(0, 2 * dt, 2 * dt, f, z)  # clear forgets every start
