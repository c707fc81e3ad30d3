"""A recorded run starts only once the recorder hears every service of the scenario (`OdsNode.recorder_gaps`).

Zenoh's links between processes that start together can take seconds to form on a loaded machine: a recorder was
measured alive while it had received nothing of the ODS 2 s into the run. Truth: the recorder's own status
(`sources`, the services whose status it received in the last 2 s) and the ODS's refusals, on an in-process bus
whose liveliness says every service is alive (as a live bus would)."""

from __future__ import annotations

from services.interfaces.keys import Keys
from services.interfaces.messages import OdsControlRequest, ServiceStatus, Time
from services.ods.node import RECORDER_STATUS_FRESH_S, OdsNode
from services.plan import Overrides, load_plan
from services.runtime.bus import LocalBus
from services.runtime.clock import SimClock

KEYS = Keys("emu")


class AliveBus(LocalBus):
    """An in-process bus that tracks liveliness like the live one: everyone in `alive`."""

    def __init__(self, clock: SimClock, alive: set[tuple[str, str]]) -> None:
        super().__init__(clock)
        self.alive = alive

    def alive_peers(self) -> set[tuple[str, str]] | None:
        return set(self.alive)


def _recorder_status(bus: LocalBus, sources: str) -> None:
    bus.publisher(KEYS.status("recorder", "recorder")).put(ServiceStatus(
        timestamp=Time.from_ns(bus.clock.now_ns()), service="recorder", id="recorder", state="recording",
        details={"sources": sources}))


def test_a_recorded_run_starts_only_when_the_recorder_hears_every_service() -> None:
    plan = load_plan("collision", overrides=Overrides(require_recorder=True))
    clock = SimClock(0)
    peers = {*plan.ods.peers, ("recorder", "recorder"), ("ods", "ods")}
    bus = AliveBus(clock, peers)
    node = OdsNode(bus, KEYS, plan.ods)
    every = ",".join([*sorted(f"{s}/{i}" for s, i in plan.ods.peers), "ods/ods"])

    reply = node.control(OdsControlRequest(command="start"))
    assert not reply.ok and "recorder/recorder (no recent status)" in reply.message
    _recorder_status(bus, "ftsensor/ft_1,ftsensor/ft_2")  # the sensors' links formed first
    reply = node.control(OdsControlRequest(command="start"))
    assert not reply.ok and node.run_state == "loaded"
    assert "ods/ods" in reply.message and "controller/robot_1" in reply.message and "ft_1" not in reply.message
    _recorder_status(bus, every)
    clock.advance_to(round((RECORDER_STATUS_FRESH_S + 0.1) * 1e9))  # ... but that status is too old now
    assert "no recent status" in node.control(OdsControlRequest(command="start")).message
    _recorder_status(bus, every)
    assert node.control(OdsControlRequest(command="start")).ok and node.run_state == "running"


def test_an_unrecorded_run_and_simulate_are_not_gated() -> None:
    plan = load_plan("collision")
    clock = SimClock(0)
    live = OdsNode(AliveBus(clock, {*plan.ods.peers, ("ods", "ods")}), KEYS, plan.ods)
    assert live.recorder_gaps() == [] and live.control(OdsControlRequest(command="start")).ok
    recorded = load_plan("collision", overrides=Overrides(require_recorder=True))
    in_process = OdsNode(LocalBus(SimClock(0)), KEYS, recorded.ods)  # no liveliness: `simulate`
    assert in_process.recorder_gaps() == []
