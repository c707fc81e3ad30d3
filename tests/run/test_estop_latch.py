"""A controller (re)started while the lab's e-stop is engaged comes up latched (services/estop_latch.py).

Real Zenoh sessions over loopback: an ODS node hears an e-stop from a one-shot publisher that is gone again (as
`orbitemu ctl estop`); a controller started afterwards never received that message, asks the running nodes on
`emu/estop/latched` and holds with reason "estop" from its first cycle; after the release a newly started one does
not latch. Truth: the controller core's own hold reason (the e-stop check comes before any target is looked at).
"""

from __future__ import annotations

import threading
import time

import pytest

from services.controller.backends.sim import SimRobot
from services.controller.node import ControllerNode
from services.estop_latch import FUTURE_TOLERANCE_S, believable, newest, recall_estop, serve_estop_latch
from services.interfaces.keys import Keys
from services.interfaces.messages import EStop, Time
from services.ods.node import OdsNode
from services.plan import load_plan
from services.runtime.zenoh_bus import ZenohBus, ZenohOptions
from tests.support import free_port, wait_until

pytestmark = pytest.mark.live


def _one_shot(port: int, keys: Keys, engaged: bool, stamp_ns: int) -> None:
    """Publish an e-stop (or release) from a session of its own until the ODS has it, then close (as ctl)."""
    bus = ZenohBus(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)), keys, "ctl", "ctl", watch_liveliness=False,
                   announce=False)
    try:
        pub = bus.publisher(keys.estop)
        wait_until(lambda: pub.matching, 10.0, "the ODS's e-stop subscription")
        for _ in range(3):
            pub.put(EStop(timestamp=Time.from_ns(stamp_ns), engaged=engaged, source="test", reason="late joiner"))
            time.sleep(0.05)
    finally:
        bus.close()


def test_a_controller_started_during_an_estop_comes_up_latched() -> None:
    plan = load_plan("collision")
    keys = Keys()
    port = free_port()
    ods_bus = ZenohBus(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), keys, "ods", "ods", watch_liveliness=False)
    stop = threading.Event()
    buses: list[ZenohBus] = []

    def serve() -> None:  # the ODS's node thread: answers its queryables
        while not stop.is_set():
            ods_bus.poll_queries()
            time.sleep(0.002)

    server = threading.Thread(target=serve, daemon=True)
    try:
        ods = OdsNode(ods_bus, keys, plan.ods)
        server.start()
        t0 = time.time_ns()
        _one_shot(port, keys, True, t0)
        wait_until(lambda: (ods.last_estop() or EStop(Time(0, 0), False)).engaged, 10.0, "the ODS heard the e-stop")

        def controller() -> ControllerNode:
            bus = ZenohBus(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)), keys, "controller", "robot_1",
                           watch_liveliness=False)
            buses.append(bus)
            node = ControllerNode(bus, keys, plan.controller("robot_1"), lambda model, q0: SimRobot(model, q0))
            node.recall_estop(recall_estop(bus, keys, timeout_s=5.0))
            node.tick(time.time_ns())
            return node

        late = controller()
        assert late.last_output is not None and late.last_output.hold_reason == "estop", late.last_output
        assert late.last_estop() is not None and late.last_estop().engaged  # type: ignore[union-attr]

        _one_shot(port, keys, False, t0 + 1_000_000)
        wait_until(lambda: not ods.last_estop().engaged, 10.0, "the ODS heard the release")  # type: ignore[union-attr]
        after = controller()
        assert after.last_output is not None and after.last_output.hold_reason != "estop", after.last_output
    finally:
        stop.set()
        if server.is_alive():
            server.join(5.0)
        for b in buses:
            b.close()
        ods_bus.close()


def test_the_newest_message_decides() -> None:
    """A peer that missed the release answers with the older engage: the release, newer, decides."""
    engage = EStop(timestamp=Time.from_ns(1_000), engaged=True)
    release = EStop(timestamp=Time.from_ns(2_000), engaged=False)
    assert newest(engage, None, release) is release
    assert newest(None, None) is None


def _recall_between(ods_last: EStop, ctl_last: EStop, first: str) -> EStop | None:
    """A starting node's recall from two running peers (ODS, controller robot_1) answering `ods_last` and
    `ctl_last` over real Zenoh sessions; `first` ("ods" / "controller") answers first, the other only after it has
    replied, and 50 ms later."""
    keys = Keys()
    port = free_port()
    stop = threading.Event()
    ods = ZenohBus(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), keys, "ods", "ods", watch_liveliness=False)
    ctl = ZenohBus(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)), keys, "controller", "robot_1",
                   watch_liveliness=False)
    serve_estop_latch(ods, keys, "ods", "ods", lambda: ods_last)
    serve_estop_latch(ctl, keys, "controller", "robot_1", lambda: ctl_last)
    for b in (ods, ctl):
        b.announce()
    one, other = (ods, ctl) if first == "ods" else (ctl, ods)

    def serve() -> None:  # the nodes' threads
        answered_at = 0.0
        while not stop.is_set():
            if not answered_at and one.poll_queries():
                answered_at = time.monotonic()
            if answered_at and time.monotonic() - answered_at > 0.05:
                other.poll_queries()
            time.sleep(0.002)

    server = threading.Thread(target=serve, daemon=True)
    asker = ZenohBus(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)), keys, "controller", "robot_2")
    try:
        server.start()
        wait_until(lambda: {("ods", "ods"), ("controller", "robot_1")} <= asker.alive_peers(), 10.0,
                   "both peers' tokens")
        return recall_estop(asker, keys, timeout_s=3.0)
    finally:
        stop.set()
        server.join(5.0)
        for b in (asker, ods, ctl):
            b.close()


@pytest.mark.parametrize("first", ["newer", "older"])
@pytest.mark.parametrize("newer_at", ["ods", "controller"])
@pytest.mark.parametrize("newest_engaged", [True, False])
def test_every_peers_answer_reaches_the_recall(newest_engaged: bool, newer_at: str, first: str) -> None:
    """Two running nodes disagree (one missed the last e-stop message): both answers arrive and the newer decides,
    an engage or a release, whichever node holds it and whichever answers first. They reply on the same key:
    Zenoh's default consolidation kept one reply of the two (the later one, measured), so with the newer answer
    first the older message decided."""
    now = time.time_ns()
    older = EStop(timestamp=Time.from_ns(now - 2_000_000), engaged=not newest_engaged, source="test")
    newer = EStop(timestamp=Time.from_ns(now - 1_000_000), engaged=newest_engaged, source="test")
    at = {"ods": newer, "controller": older} if newer_at == "ods" else {"ods": older, "controller": newer}
    first_node = newer_at if first == "newer" else ("controller" if newer_at == "ods" else "ods")
    assert _recall_between(at["ods"], at["controller"], first_node) == newer


def test_a_release_dated_in_the_future_does_not_unlatch_a_restarted_node() -> None:
    """A controller answering a release stamped an hour ahead (a wrong clock, or a forged answer) while the ODS
    holds the engage: the restarting node comes up latched."""
    now = time.time_ns()
    engaged = EStop(timestamp=Time.from_ns(now - 1_000_000), engaged=True, source="ctl")
    forged = EStop(timestamp=Time.from_ns(now + 3_600 * 10**9), engaged=False, source="forged")
    for first in ("ods", "controller"):
        assert _recall_between(engaged, forged, first) == engaged


def test_an_answer_stamped_in_the_future_is_not_believed() -> None:
    """A release dated past the clock (a wrong clock, or a forged answer) would win every later recall: ignored."""
    now = 10_000_000_000
    engaged = EStop(timestamp=Time.from_ns(now - 1_000_000), engaged=True)
    forged = EStop(timestamp=Time.from_ns(now + int(3 * FUTURE_TOLERANCE_S * 1e9)), engaged=False)
    near = EStop(timestamp=Time.from_ns(now + int(0.5 * FUTURE_TOLERANCE_S * 1e9)), engaged=False)
    assert believable(engaged, now) and believable(near, now) and not believable(forged, now)
    assert not believable(None, now)
    assert newest(*(m for m in (engaged, forged) if believable(m, now))) is engaged
