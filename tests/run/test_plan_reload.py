"""Loading another scenario reloads every service, or none (`services.reload`), driven by the dashboard's Load.

Live: `orbitemu up collision --headless --no-start` (real processes, real Zenoh sessions over loopback) and the
dashboard's own `Dashboard` object on that bus (the Load button's handler, without a browser). Truth: each
service's own answer on `emu/plan/{service}/{id}` names the scenario and the content hash of its run plan,
compared with the hash `load_plan` computes from the file.
"""

from __future__ import annotations

import pytest

from services.interfaces.keys import Keys
from services.interfaces.messages import PlanReply, PlanRequest, RobotState, SatelliteState
from services.plan import load_plan
from tests.support import free_port, running_up, wait_until

SERVICES = ["ods/ods", "controller/robot_1", "controller/robot_2", "ftsensor/ft_1", "ftsensor/ft_2"]


def versions(tap: object) -> dict[str, tuple[str, str]]:
    """service/id → (scenario, hash), as each service answers."""
    out = {}
    for name in SERVICES:
        service, ident = name.split("/")
        r = tap.query(Keys().plan(service, ident), PlanRequest(op="status"), PlanReply,  # type: ignore[attr-defined]
                      timeout_s=30.0)
        out[name] = (r.scenario, r.scenario_hash)
    return out


class _InProcess:
    """`load_everywhere`'s query interface over the simulation's in-process bus (queries are direct calls)."""

    def __init__(self, sim: object) -> None:
        self.sim = sim

    def query(self, key: str, req: object, reply_type: object, timeout_s: float) -> list[object]:
        return [self.sim.bus.query(key, req)]  # type: ignore[attr-defined]


def test_load_everywhere_in_process_switches_all_or_none() -> None:
    """The same nodes in one process: idle → every node switches (the robot and sensor the new scenario does not
    use say so and hold / fall silent, and the ODS stops reading their satellite); running → refused by the ODS and
    the tracking controller, nobody switches; the run goes on."""
    from services.reload import load_everywhere
    from services.sim import Simulation

    sim = Simulation.of("collision")
    peers = [tuple(n.split("/")) for n in SERVICES]
    q = _InProcess(sim)
    free = load_plan("free_floating").scenario
    try:
        sim.advance(round(0.3e9))
        res = load_everywhere(q, sim.keys, peers, "free_floating")  # type: ignore[arg-type]
        assert res.ok, res.message
        assert {(r.service, r.id, r.scenario, r.scenario_hash) for r in res.replies} == {
            (*n.split("/"), "free_floating", free.content_hash) for n in SERVICES}
        assert "not used" in next(r.message for r in res.replies if r.id == "robot_2")
        sim.advance(round(1.0e9))
        assert sim.control("start").ok
        sim.advance(round(1.5e9))  # robot_2 and ft_2 are idle; sat2's old wrenches are not read
        assert sim.controllers["robot_2"].status()[0] == "holding"
        assert sim.controllers["robot_1"].status()[0] == "tracking"
        res = load_everywhere(q, sim.keys, peers, "collision")  # type: ignore[arg-type]
        assert not res.ok and "nothing loaded" in res.message and "robot_1 is tracking" in res.message, res.message
        assert sim.ods.plan.scenario == free and sim.ods.run_state == "running"
    finally:
        sim.close()


@pytest.mark.live
def test_dashboard_load_reloads_every_service_or_refuses_while_tracking() -> None:
    """Idle (scenario loaded, robots at rest): Load free_floating → every service reports free_floating with the
    file's content hash (the robot and sensor it does not use included, holding / silent), and the ODS runs it.
    Running (a robot tracking): Load collision → refused with the reason, and every service still reports
    free_floating."""
    import viser

    from dashboard.app import Dashboard, Options
    from services.runtime.zenoh_bus import ZenohBus, ZenohOptions

    collision, free = load_plan("collision").scenario, load_plan("free_floating").scenario
    assert collision.content_hash != free.content_hash
    with running_up("collision") as (_up, tap, endpoint):
        tap.wait_alive(SERVICES)
        assert versions(tap) == {n: ("collision", collision.content_hash) for n in SERVICES}
        keys = Keys()
        bus = ZenohBus(ZenohOptions(listen=("tcp/127.0.0.1:0",), connect=(endpoint,)), keys, "dashboard", "dashboard")
        server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
        app = None
        try:
            app = Dashboard(server, bus, keys, "collision", "", Options(env_map=False, query_timeout_s=30.0))
            wait_until(lambda: {tuple(n.split("/")) for n in SERVICES} <= bus.alive_peers(), 60,
                       f"the services seen by the dashboard's bus (seen: {sorted(bus.alive_peers())})")
            # idle: load into every service
            text = app.load_scenario("free_floating")
            assert text.startswith("OK"), text
            v = versions(tap)
            assert v == {n: ("free_floating", free.content_hash) for n in SERVICES}, v
            assert app.versions == {n: f"free_floating@{free.content_hash}" for n in SERVICES}, app.versions
            assert tap.ods("status").scenario == "free_floating"
            # the new scenario runs: robot_1 tracks sat1 of free_floating
            assert tap.start().ok
            wait_until(lambda: isinstance(m := tap.last("emu/robot/robot_1/state"), RobotState)
                       and m.mode == "tracking" and isinstance(s := tap.last("emu/sat/sat1/state"), SatelliteState)
                       and s.run_state == "running", 30, "robot_1 tracking the running scenario")
            # while a robot tracks: refused, with the reason, nothing changed
            text = app.load_scenario("collision")
            assert text.startswith("FAILED") and "nothing loaded" in text, text
            assert "running" in text or "tracking" in text, text
            assert versions(tap) == {n: ("free_floating", free.content_hash) for n in SERVICES}
            assert tap.ods("status").state == "running"
        finally:
            if app is not None:
                app.close()
            server.stop()
            bus.close()
