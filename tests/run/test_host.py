"""`orbitemu host`'s parts: the in-process delivery of `HostBus` over a real Zenoh session, the phase order and
accounting of `PhasedLoop`, the node selection."""

from __future__ import annotations

import threading
import time

import pytest
import zenoh

from services.host import Selection
from services.interfaces import codec
from services.interfaces.keys import Keys
from services.interfaces.messages import EStop, Time
from services.runtime.host_bus import HostBus
from services.runtime.phased_loop import PhasedEntry, PhasedLoop
from services.runtime.zenoh_bus import ZenohOptions, open_client_session
from tests.support import free_port, wait_until

CHILDREN = [("ods", "ods"), ("controller", "robot_1"), ("ftsensor", "ft_1"), ("controller", "robot_2"),
            ("ftsensor", "ft_2")]


def test_selection_orders_by_phase_and_refuses_unknown_nodes() -> None:
    """Sensors, then the ODS, then the controllers (a period's data flow); --only by kind or by id."""
    assert Selection().pick(CHILDREN) == [("ftsensor", "ft_1"), ("ftsensor", "ft_2"), ("ods", "ods"),
                                          ("controller", "robot_1"), ("controller", "robot_2")]
    assert Selection(("controller", "ftsensor/ft_2")).pick(CHILDREN) == [
        ("ftsensor", "ft_2"), ("controller", "robot_1"), ("controller", "robot_2")]
    with pytest.raises(ValueError, match="service must be one of"):
        Selection(("recorder",)).pick(CHILDREN)
    with pytest.raises(ValueError, match="no controller 'robot_9'"):
        Selection(("controller/robot_9",)).pick(CHILDREN)


@pytest.mark.live
def test_host_bus_delivers_in_process_once_and_to_other_processes() -> None:
    """A node's publication reaches the process's own subscription at once (the typed object, on the publishing
    thread) and never a second time through Zenoh; another session receives it once; what another session
    publishes reaches the host's subscription."""
    port = free_port()
    keys = Keys("t1host")
    bus = HostBus(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), keys)
    other = open_client_session(ZenohOptions(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        got_remote: list[bytes] = []
        other.declare_subscriber(keys.estop, lambda s: got_remote.append(s.payload.to_bytes()))
        held = bus.latest(keys.estop, EStop)
        pub = bus.publisher(keys.estop)
        wait_until(lambda: pub.remote.matching, 10, "the other session's subscriber seen")
        msg = EStop(timestamp=Time.from_ns(time.time_ns()), engaged=True, source="test")
        pub.put(msg)
        rec = held.get()
        assert rec is not None and rec.msg is msg and held.count == 1  # synchronous, no serialisation
        wait_until(lambda: len(got_remote) == 1, 10, "the other process's copy")
        assert codec.decode(got_remote[0], EStop) == msg
        time.sleep(0.3)  # a duplicate through Zenoh's local path would have arrived by now
        assert held.count == 1 and len(got_remote) == 1
        # from another process into the host
        remote_pub = other.declare_publisher(keys.estop, congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: remote_pub.matching_status.matching, 10, "the host's subscriber seen")  # type: ignore
        released = EStop(timestamp=Time.from_ns(time.time_ns()), engaged=False, source="other")
        remote_pub.put(codec.encode(released))
        wait_until(lambda: held.count == 2, 10, "the other process's message at the host")
        assert held.get().msg == released  # type: ignore[union-attr]
        # every node's token, none for the host itself
        bus.announce_node("controller", "r1")
        bus.announce_node("ftsensor", "s1")
        wait_until(lambda: {("controller", "r1"), ("ftsensor", "s1")} <= bus.alive_peers(), 10, "the tokens")
        assert ("host", "host") not in bus.alive_peers()
    finally:
        other.close()
        bus.close()


def test_phased_loop_ticks_in_phase_order_and_early_when_ready() -> None:
    """Three nodes at 500 Hz on phases 0, 0.8, 1.6 ms: the slots ticked increase strictly (each period sensor → ODS
    → controller, as `simulate` orders them); a node whose data is ready ticks before its slot (`triggered`, no
    lateness from it); every node ran about once per period (≥ a third of the periods on a loaded machine)."""
    order: list[tuple[int, int, str]] = []  # (period index, slot, node)
    entries: list[PhasedEntry] = []

    def ticker(name: str):  # type: ignore[no-untyped-def]
        def tick(_now: int) -> None:
            e = next(x for x in entries if x.name == name)
            order.append(((e.next_ns - e.phase_ns) // period, e.next_ns, name))
        return tick

    period = 2_000_000
    entries += [PhasedEntry("sensor", ticker("sensor"), period, 0),
                PhasedEntry("ods", ticker("ods"), period, 800_000, ready=lambda _p: True),
                PhasedEntry("controller", ticker("controller"), period, 1_600_000)]
    loop = PhasedLoop(entries)
    stop = threading.Event()
    th = threading.Thread(target=loop.run, args=(stop,))
    th.start()
    time.sleep(0.4)
    stop.set()
    th.join(5)
    slots = [s for _, s, _ in order]
    assert slots == sorted(slots) and len(set(slots)) == len(slots)
    for e in entries:
        assert e.stats.cycles >= 0.4 * 500 / 3, (e.name, e.stats.cycles)
        assert e.stats.rate_hz == pytest.approx(500.0)
    ods = entries[1].stats
    assert ods.triggered >= ods.cycles - 1  # ready at once: ticked as soon as its period's turn came
    assert entries[0].stats.triggered == entries[2].stats.triggered == 0
    # a period that ticked all three did so in phase order
    by_period: dict[int, list[str]] = {}
    for k, _, name in order:
        by_period.setdefault(k, []).append(name)
    full = [names for names in by_period.values() if len(names) == 3]
    assert full and all(names == ["sensor", "ods", "controller"] for names in full)


@pytest.mark.live
def test_drained_subscriptions_wait_in_zenoh_until_the_loop_drains_them() -> None:
    """`drained=True`: a sample waits in Zenoh's ring until `drain` (no Python thread took it); a latest-value
    subscription keeps only the newest, an inbox up to its depth; a wake source (`wake_on`) is delivered at once by
    a callback again and sets the loop's event."""
    port = free_port()
    keys = Keys("t2drain")
    bus = HostBus(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), keys, drained=True)
    other = open_client_session(ZenohOptions(listen=("tcp/127.0.0.1:0",), connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        latest = bus.latest(keys.estop, EStop)
        inbox = bus.inbox(keys.status("x", "y"), EStop, maxlen=2)
        woken = bus.latest(keys.ods_control, EStop)
        wake = threading.Event()
        bus.wake_on(woken, wake)
        pubs = {k: other.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in (keys.estop, keys.status("x", "y"), keys.ods_control)}
        wait_until(lambda: all(p.matching_status.matching for p in pubs.values()), 10, "matching")  # type: ignore
        msgs = [EStop(timestamp=Time.from_ns(time.time_ns() + i), engaged=bool(i % 2), source=f"m{i}")
                for i in range(3)]
        for m in msgs:
            pubs[keys.estop].put(codec.encode(m))
            pubs[keys.status("x", "y")].put(codec.encode(m))
        pubs[keys.ods_control].put(codec.encode(msgs[0]))
        wait_until(wake.is_set, 10, "the wake source's callback")
        assert woken.count == 1
        time.sleep(0.3)  # everything has arrived by now, and waits
        assert latest.get() is None and inbox.get() is None
        assert bus.drain() == 1 + 2  # the ring of the latest value holds one, the inbox's two
        assert latest.get().msg == msgs[2]  # type: ignore[union-attr]
        assert [r.msg for r in inbox.drain()] == msgs[1:]
        assert bus.drain() == 0
    finally:
        other.close()
        bus.close()
