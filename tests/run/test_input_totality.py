"""Every input path is total (issue #14, item 2 and 3): payload caps before decoding, every failure counted with
its reason, out-of-order contact packets, bad stamps before mcap, staleness by receive time.

Regression tests of the crashes found: a 2 KB query nested 1,000 deep (`RecursionError` out of `poll_queries`),
two contact packets out of order (`q[:] = deque(...)`), stamps outside [0, 2^64) ns and JSON nested 1,500 deep
in the recorder (`struct.error`, the open chunk unreadable), one `sat1/state` stamped `sec: 9999999999` after
the ODS died (robot_1 tracked again).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from mcap.reader import make_reader

from services.controller.backends.sim import SimRobot
from services.controller.node import STAMP_AHEAD_TOLERANCE_S, ControllerNode
from services.interfaces import codec
from services.interfaces import messages as m
from services.interfaces.keys import Keys
from services.interfaces.scenario import load_scenario
from services.ods.node import OdsNode
from services.ods.wrench_input import ContactPackets
from services.plan import load_plan
from services.recorder.recorder import RecorderNode
from services.recorder.writer import RecordingWriter
from services.runtime.bus import Latest, LocalBus, Rejections
from services.runtime.clock import SimClock
from services.runtime.zenoh_bus import ZenohBus, ZenohOptions, open_client_session, query
from tests.support import free_port, wait_until

NESTED_1000 = b'{"command":' + b"[" * 1000 + b"]" * 1000 + b"}"  # 2 KB: killed every service with a queryable


def _pose(x: float) -> m.Pose:
    return m.Pose(m.Vector3(x, 0.0, 0.0), m.Quaternion(0.0, 0.0, 0.0, 1.0))


# ---- caps --------------------------------------------------------------------------------------------------------


def test_caps_are_checked_before_decoding() -> None:
    """Truth: the cap definitions — over-size and over-deep payloads are refused without parsing, brackets in
    strings do not count, and every real message of the registry stays well inside both caps."""
    assert len(NESTED_1000) < 2100
    with pytest.raises(RecursionError):  # what the decoder alone does with it (the crash of the issue)
        msgspec.json.decode(NESTED_1000)
    with pytest.raises(codec.PayloadRejected, match="nesting depth 1001 exceeds 32"):
        codec.decode(NESTED_1000, m.OdsControlRequest)
    with pytest.raises(codec.PayloadRejected, match="exceeds 65536"):
        codec.decode(b" " * (codec.MAX_PAYLOAD_BYTES + 1), m.EStop)
    assert codec.nesting_depth(b'{"a": "[[[[[[[[", "b": [[1], {"c": "\\"]]"}]}') == 3
    deep_in_string = b'{"timestamp":{"sec":1,"nsec":2},"engaged":true,"reason":"' + b"[" * 500 + b'"}'
    assert codec.decode(deep_in_string, m.EStop).reason == "[" * 500
    big = m.RobotState(
        timestamp=m.Time(1, 2), robot_id="r" * 64, sat_id="s" * 64, q=[0.1] * 6, dq=[0.1] * 6, q_cmd=[0.1] * 6,
        tcp_base=_pose(1.0), tcp_R=_pose(1.0), tcp_twist_R=m.Twist(m.Vector3(0, 0, 0), m.Vector3(0, 0, 0)),
        mode="tracking", hold_reason="", position_error_m=0.0, rotation_error_rad=0.0, cycle=1, overruns=0,
        target_stamp=m.Time(1, 2),
    )
    data = codec.encode(big)
    assert codec.check_payload(data) == "" and codec.nesting_depth(data) <= 4
    assert codec.decode(data, m.RobotState) == big


@pytest.mark.parametrize(
    ("typ", "payload", "why"),
    [
        (m.GainsRequest, b'{"op":"set","p_trans":1e308}', "<= 10000"),
        (m.GainsRequest, b'{"op":"set","iterations":100000}', "<= 1000"),
        (m.GainsRequest, b'{"op":"set","p_rot":-1}', ">= 0"),
        (m.SensorCommandRequest, b'{"command":"push","magnitude_n":1e6,"duration_s":1}', "<= 200"),
        (m.SensorCommandRequest, b'{"command":"push","magnitude_n":10,"duration_s":1e9}', "<= 10"),
        (m.SensorCommandRequest, b'{"command":"push","direction":[1,0],"magnitude_n":10}', "length >= 3"),
        (m.OdsControlRequest, b'{"command":"jump"}', "Invalid enum value"),
        (m.OdsControlRequest, b'{"command":"load","scenario":"' + b"x" * 300 + b'"}', "length <= 256"),
        (m.EStop, b'{"timestamp":{"sec":-1,"nsec":0},"engaged":true}', ">= 0"),
        (m.EStop, b'{"timestamp":{"sec":18446744073,"nsec":0},"engaged":true}', "<= 18446744072"),
        (m.ContactWrench, b'{"timestamp":{"sec":1,"nsec":0},"sat_id":"s","sensor_id":"f","wrench":{"force":'
         b'{"x":1e400,"y":0,"z":0},"torque":{"x":0,"y":0,"z":0}}}', "Number out of range"),  # Inf
        (m.ContactWrench, b'{"timestamp":{"sec":1,"nsec":0},"sat_id":"s","sensor_id":"f","wrench":{"force":'
         b'{"x":1e300,"y":0,"z":0},"torque":{"x":0,"y":0,"z":0}}}', "<= 1000000000"),
        (m.ContactWrench, b'{"timestamp":{"sec":1,"nsec":0},"sat_id":"s","sensor_id":"f","wrench":{"force":'
         b'{"x":1,"y":0,"z":0},"torque":{"x":0,"y":0,"z":0}},"apply_from_s":0,"apply_for_s":1e9}', "<= 1.0"),
    ],
)
def test_live_values_are_bounded_by_the_message_types(typ: type, payload: bytes, why: str) -> None:
    """Truth: the bounds of the scenario files and of the issue (gains 1e308, 100,000 iterations, 1e6 N pushes
    were accepted live): the message type itself refuses them when decoded."""
    with pytest.raises(msgspec.ValidationError, match=why):
        codec.decode(payload, typ)


def test_every_failure_is_counted_per_key_and_logged_once_per_reason(caplog: pytest.LogCaptureFixture) -> None:
    """Truth: the counting spec — every refused payload counted under its key with the last reason; the log
    names each distinct reason once (not once per payload); the good value survives."""
    rej = Rejections(logging.getLogger("test.rejections"))
    h = Latest(m.EStop)
    h.rejections = rej
    good = codec.encode(m.EStop(timestamp=m.Time(1, 0), engaged=True))
    with caplog.at_level(logging.WARNING, logger="test.rejections"):
        h.offer("emu/estop", good, 1)
        for i in range(50):
            h.offer("emu/estop", b'{"timestamp":{"sec":%d,"nsec":0},"engaged":"yes"}' % i, 2)
        h.offer("emu/estop", NESTED_1000, 3)
        h.offer("emu/other", b"\xff\xfe", 4)
    assert h.rejected == 52 and h.get().msg.engaged is True  # type: ignore[union-attr]
    assert rej.by_key == {"emu/estop": 51, "emu/other": 1} and rej.total == 52
    d = rej.details()
    assert d["rejected"] == 52 and d["rejected:emu/estop"] == 51 and "invalid" in str(d["rejected_last_reason"]).lower()
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 3, lines  # wrong type, too deep, not JSON: three reasons, three lines


# ---- queries -----------------------------------------------------------------------------------------------------


def test_nested_query_is_refused_counted_and_the_loop_goes_on() -> None:
    """Regression: a 2 KB request nested 1,000 deep raised RecursionError out of `poll_queries` (every service
    with a queryable died). Now it gets a typed "not applied" reply, is counted, and the next query is served;
    a handler that raises gets an error reply and does not stop the loop either."""
    port = free_port()
    bus = ZenohBus(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), Keys(), "test", "t", watch_liveliness=False)
    served: list[m.OdsControlRequest] = []

    def handler(req: m.OdsControlRequest) -> m.OdsControlReply:
        if req.command == "stop":
            raise RuntimeError("handler bug")
        served.append(req)
        return m.OdsControlReply(ok=True, state="loaded")

    bus.queryable("emu/ods/control", m.OdsControlRequest, handler,
                  reject=lambda reason: m.OdsControlReply(ok=False, state="loaded", message=reason))
    stop = threading.Event()
    errors: list[BaseException] = []

    def loop() -> None:
        while not stop.is_set():
            try:
                bus.poll_queries()
            except BaseException as err:  # the regression: this escaped
                errors.append(err)
                return
            time.sleep(0.002)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    client = open_client_session(ZenohOptions(listen=(), connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        wait_until(lambda: bool(list(client.get("emu/ods/control", payload=b'{"command":"status"}', timeout=1.0))),
                   10, "queryable reachable")
        replies = list(client.get("emu/ods/control", payload=NESTED_1000, timeout=2.0))
        assert len(replies) == 1 and replies[0].ok is not None
        rep = codec.decode(replies[0].ok.payload.to_bytes(), m.OdsControlReply)
        assert not rep.ok and "nesting depth 1001" in rep.message
        bad = list(client.get("emu/ods/control", payload=b'{"command":"stop"}', timeout=2.0))
        assert len(bad) == 1 and bad[0].err is not None and b"handler bug" in bad[0].err.payload.to_bytes()
        ok = query(client, "emu/ods/control", m.OdsControlRequest(command="start"), m.OdsControlReply, 2.0)
        assert ok[0].ok and served[-1].command == "start"
        assert not errors and th.is_alive()
        assert bus.rejections.by_key == {"emu/ods/control": 1}
        assert "nesting depth 1001" in bus.rejections.last_reason
    finally:
        stop.set()
        th.join(2)
        client.close()
        bus.close()


# ---- contact packets ---------------------------------------------------------------------------------------------


def test_out_of_order_contact_packets_are_applied_in_start_order() -> None:
    """Regression: two packets out of order crashed the ODS (`q[:] = deque(...)`: a deque takes no slice). Truth:
    the spec — each packet applied exactly once, in start order, the total impulse Σ F·Δt unchanged."""
    pk = ContactPackets(1, force_scale=1.0, torque_scale=1.0)
    dt = 0.001
    forces = {0.004: 3.0, 0.002: 2.0, 0.000: 1.0, 0.006: 4.0}
    for t0, f in forces.items():  # reversed, then one in order
        assert pk.add(0, t0, 2 * dt, np.array([f, 0.0, 0.0]), np.zeros(3))
    applied = []
    for k in range(8):
        got = pk.take(0, k * dt, dt)
        assert got is not None
        applied.append(got[0][0])
    assert applied == [1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0]
    assert pk.applied == 4 and not pk.pending()
    assert sum(applied) * dt == pytest.approx(sum(f * 2 * dt for f in forces.values()), rel=1e-12)


def test_ods_takes_out_of_order_packets_without_crashing() -> None:
    """The same, through the ODS node on the in-process bus: running, packets delivered newest first."""
    sc = load_scenario("collision")
    clock = SimClock(0)
    bus = LocalBus(clock)
    keys = Keys()
    ods = OdsNode(bus, keys, load_plan("collision").ods)
    assert ods.control(m.OdsControlRequest(command="start")).ok
    sat = sc.satellite[0]
    w = m.Wrench(m.Vector3(0.5, 0.0, 0.0), m.Vector3(0.0, 0.0, 0.0))
    for t0 in (0.006, 0.004, 0.002, 0.0):
        bus.deliver(keys.sat_wrench(sat.id), m.ContactWrench(
            timestamp=m.Time(0, 0), sat_id=sat.id, sensor_id=sat.sensor, wrench=w, apply_from_s=t0,
            apply_for_s=0.002))
    for k in range(1, 6):
        clock.advance_to(k * 2_000_000)
        ods.tick(clock.now_ns())
    # the four packets cover [0, 8 ms), each applied once in order; then the ODS waits for the next one (the
    # contact goes on, PACKET_WAIT_S) instead of integrating without it
    assert ods.run_state == "running" and ods.packets.applied == 4 and ods.engine.time_s == pytest.approx(0.008)


# ---- recorder ----------------------------------------------------------------------------------------------------


def test_bad_stamps_and_deep_json_never_spoil_the_open_chunk(tmp_path: Path) -> None:
    """Regression: a stamp outside [0, 2^64) ns or JSON nested 1,500 deep killed the recorder (`struct.error`)
    and made 50 of 100 good messages of the open chunk unreadable. Truth: the standard mcap reader — every good
    message reads back with its own times; the bad samples are kept as evidence with valid (clamped) times."""
    w = RecordingWriter(tmp_path / "bad.mcap", frame_transforms=False, chunk_size=10**7, max_chunk_age_s=100.0)
    node = RecorderNode(w, include=["emu/**"], exclude=[])
    t0 = 1_700_000_000 * 10**9
    good = []
    bad = [
        ("emu/estop", b'{"timestamp":{"sec":18446744074,"nsec":0},"engaged":true}', t0),  # stamp beyond 2^64 ns
        ("emu/estop", b'{"timestamp":{"sec":-5,"nsec":0},"engaged":true}', t0),  # before 0
        ("emu/estop", b'{"timestamp":' + b"[" * 1500 + b"]" * 1500 + b"}", t0),  # nested 1,500 deep
        ("emu/estop", b'{"timestamp":{"sec":1,"nsec":0},"engaged":true}', -7),  # a receive time before 0
        ("emu/estop", b'{"timestamp":{"sec":1,"nsec":0},"engaged":true}', 2**64 + 9),  # and beyond 2^64
    ]
    for i in range(100):
        msg = m.EStop(timestamp=m.Time.from_ns(t0 + i * 1000), engaged=bool(i % 2))
        node.on_sample("emu/estop", codec.encode(msg), t0 + i * 1000 + 7)
        good.append((t0 + i * 1000 + 7, t0 + i * 1000))
        if i % 20 == 10:
            node.on_sample(*bad[(i // 20) % len(bad)])
    for b in bad:
        node.on_sample(*b)
    node.tick(t0)
    assert node.errors == 0 and node.written == 110
    w.write_raw("emu/estop", b"{}", t0, publish_time_ns=2**70)  # an explicit publish time out of range too
    node.close()
    with open(tmp_path / "bad.mcap", "rb") as f:
        records = [(msg.log_time, msg.publish_time, msg.data) for _, _, msg in make_reader(f).iter_messages()]
    assert len(records) == 111
    times = [(lt, pt) for lt, pt, data in records if data.startswith(b'{"timestamp":{"sec":1700000000')]
    assert times == good  # all 100 good messages, with their own log and publish times
    assert all(0 <= lt < 2**64 and 0 <= pt < 2**64 for lt, pt, _ in records)
    assert w.clamped_times == 2 * 2 + 1  # the two bad receive times (twice each) and the explicit publish time


# ---- staleness by receive time -----------------------------------------------------------------------------------


class AliveBus(LocalBus):
    """The in-process bus with a liveliness view the test controls (the live bus tracks tokens)."""

    def __init__(self, clock: SimClock) -> None:
        super().__init__(clock)
        self.alive: set[tuple[str, str]] = set()

    def alive_peers(self) -> set[tuple[str, str]]:  # type: ignore[override]
        return set(self.alive)


def _state(sat: str, stamp_ns: int, x: float, run_state: str = "running") -> m.SatelliteState:
    z = m.Vector3(0.0, 0.0, 0.0)
    return m.SatelliteState(
        timestamp=m.Time.from_ns(stamp_ns), sat_id=sat, scenario_time_s=1.0, run_state=run_state,
        pose=m.Pose(m.Vector3(x, 0.0, 0.0), m.Quaternion(0.0, 0.0, 0.0, 1.0)), twist=m.Twist(z, z),
        applied_wrench=m.Wrench(z, z),
    )


def test_far_future_state_from_a_dead_ods_does_not_move_the_robot() -> None:
    """Regression: after the ODS died, one state stamped `sec: 9999999999` made robot_1 track again (5 cm).
    Truth: receive times — a state from a publisher without a liveliness token is ignored and counted; with the
    ODS alive a stamp far ahead of its receipt is refused as implausible; a plausible state is fresh for the stale
    timeout after its *receipt* whatever its stamp says (within the tolerance), then the robot holds."""
    sc = load_scenario("collision")
    clock = SimClock(10**12)
    bus = AliveBus(clock)
    keys = Keys()
    plan = load_plan("collision").controller("robot_1")
    node = ControllerNode(bus, keys, plan, backend_factory=lambda model, q0: SimRobot(model, q0))
    sat = sc.satellite_of_robot("robot_1")
    key = keys.sat_state(sat.id)
    period = round(1e9 / node.rate_hz)
    x0 = sat.position_m[0]

    def run(n: int) -> None:
        for _ in range(n):
            clock.advance_to(clock.now_ns() + period)
            node.tick(clock.now_ns())

    q0 = node.backend.read().q.copy()
    far = 9_999_999_999 * 10**9
    bus.deliver(key, _state(sat.id, far, x0 + 0.05))  # the ODS is dead: no token
    run(50)
    assert node.last_output.mode == "holding"
    assert float(np.max(np.abs(node.backend.read().q - q0))) == 0.0  # not a single joint moved
    assert "publisher not alive" in bus.rejections.last_reason and bus.rejections.total == 1
    bus.alive.add(("ods", "ods"))
    bus.deliver(key, _state(sat.id, far, x0 + 0.05))  # alive, but the stamp is 300 years ahead
    run(50)
    assert node.last_output.mode == "holding" and float(np.max(np.abs(node.backend.read().q - q0))) == 0.0
    assert "after its receipt" in bus.rejections.last_reason and bus.rejections.total == 2
    # a plausible state, stamped a little ahead (clock offset inside the tolerance): tracked ...
    ahead = round(0.8 * STAMP_AHEAD_TOLERANCE_S * 1e9)
    bus.deliver(key, _state(sat.id, clock.now_ns() + ahead, x0))
    run(1)
    assert node.last_output.mode == "tracking"
    # ... and stale once the stale timeout has passed since its receipt (its stamp would say: fresh a bit longer)
    stale_after = plan.control.stale_timeout_s
    run(round(stale_after * node.rate_hz) + 2)
    assert node.last_output.mode == "holding" and node.last_output.hold_reason == "stale_target"
    assert bus.rejections.total == 2


# ---- supervisor --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("reply", "says"),
    [
        (m.OdsControlReply(ok=True, state="paused", pause_reason="supervisor: x"), "scenario paused"),
        (m.OdsControlReply(ok=False, state="loaded", message="not running (state is loaded)"), "scenario not paused"),
        (m.OdsControlReply(ok=False, state="running", message="refused"), "scenario not paused"),
        (None, "scenario not paused"),
    ],
)
def test_supervisor_says_paused_only_when_the_ods_paused(reply: m.OdsControlReply | None, says: str,
                                                         caplog: pytest.LogCaptureFixture) -> None:
    """Truth: the ODS's reply — the supervisor logged "scenario paused" even when the ODS refused."""
    from services.up import Child, Supervisor

    sup = Supervisor.__new__(Supervisor)  # only the reporting path: no processes, no session
    sup.children, sup.scenario_name, sup.endpoint, sup.dashboard_url = [], "collision", "", ""
    sup.ods = lambda *a, **k: reply  # type: ignore[method-assign]
    sup.status_pub = type("P", (), {"put": lambda self, msg: None})()
    with caplog.at_level(logging.INFO, logger="orbitemu"):
        sup.on_child_exit(Child("controller/robot_1", "controller", "robot_1", [], exit_code=1))
    msgs = [r.getMessage() for r in caplog.records]
    assert any(x.startswith(says) for x in msgs) and (says == "scenario paused" or "scenario paused" not in msgs)


# ---- scenario loads ----------------------------------------------------------------------------------------------


def test_scenario_loads_only_from_allowed_folders(tmp_path: Path) -> None:
    """Truth: the allow-list spec — names resolve in scenarios/ (then the extra folders), paths only inside an
    allowed folder; devices, other folders, `..` escapes, symlinks out, non-.toml and oversized files are refused
    before anything is read."""
    from services.interfaces.scenario import SCENARIO_DIR
    from services.scenario_loader import MAX_SCENARIO_BYTES, ScenarioLoader, ScenarioNotAllowedError

    extra = tmp_path / "lab_scenarios"
    extra.mkdir()
    (extra / "mine.toml").write_text((SCENARIO_DIR / "collision.toml").read_text())
    (extra / "huge.toml").write_bytes(b"#" * (MAX_SCENARIO_BYTES + 1))
    (extra / "out.toml").symlink_to("/dev/zero")
    outside = tmp_path / "elsewhere.toml"
    outside.write_text((SCENARIO_DIR / "collision.toml").read_text())
    loader = ScenarioLoader(dirs=[extra])
    assert loader.resolve("collision") == (SCENARIO_DIR / "collision.toml").resolve()
    assert loader.resolve("collision.toml") == loader.resolve(str(SCENARIO_DIR / "collision.toml"))
    assert loader.resolve("mine") == (extra / "mine.toml").resolve()
    assert loader.read("mine").satellite[0].id == load_scenario("collision").satellite[0].id
    for name, why in [
        ("/dev/zero", "outside the allowed folders"),
        (str(outside), "outside the allowed folders"),
        (str(SCENARIO_DIR / ".." / "pyproject.toml"), "outside the allowed folders"),
        (str(extra / "out.toml"), "outside the allowed folders"),  # the symlink resolves to /dev/zero
        (str(extra / "huge.toml"), "more than"),
        (str(SCENARIO_DIR / "README.md"), ".toml file|No such file"),
        ("nope", "not found"),
        ("", "no scenario"),
    ]:
        with pytest.raises(ScenarioNotAllowedError, match=why):
            loader.read(name)
    assert ScenarioLoader(files=[outside]).resolve(str(outside)) == outside.resolve()  # the file it started with


@pytest.mark.live
def test_live_load_of_a_device_is_refused_and_counted(tmp_path: Path) -> None:
    """Regression: `ctl load /dev/zero` was read on the ODS loop thread (blocked it 1.47 s). Now it is refused
    without being opened, counted in the ODS status, and an allowed load still works (read off the loop)."""
    from tests.support import Proc, ZenohTap, orbitemu

    port = free_port()
    ods = Proc(orbitemu("ods", "--scenario", "collision", "--listen", f"tcp/127.0.0.1:{port}"))
    tap = None
    try:
        tap = ZenohTap(f"tcp/127.0.0.1:{port}")
        tap.wait_alive(["ods/ods"], 60)
        bad = tap.query("emu/ods/control", m.OdsControlRequest(command="load", scenario="/dev/zero"), m.OdsControlReply)
        assert not bad.ok and "outside the allowed folders" in bad.message, bad
        good = tap.query("emu/ods/control", m.OdsControlRequest(command="load", scenario="collision"),
                         m.OdsControlReply, timeout_s=10.0)
        assert good.ok and good.state == "loaded" and good.scenario == "collision", good

        def counted() -> bool:
            st = tap.last("emu/status/ods/ods")
            return st is not None and st.details.get("rejected:emu/ods/control") == 1  # type: ignore[attr-defined]

        wait_until(counted, 5, "the refused load counted in the ODS status")
        assert "/dev/zero" in str(tap.last("emu/status/ods/ods").details["rejected_last_reason"])  # type: ignore
    finally:
        if tap is not None:
            tap.close()
        assert ods.stop() in (0, -15), ods.text()[-2000:]


def test_recorder_counts_samples_that_are_not_their_keys_type(tmp_path: Path) -> None:
    """Truth: the key registry's types — the recorder keeps every sample as received (evidence) but counts those
    that do not decode as their key's message type, per key with the reason; oversized ones are not queued."""
    w = RecordingWriter(tmp_path / "m.mcap", frame_transforms=False)
    node = RecorderNode(w, include=["emu/**"], exclude=[])
    node.rejections = Rejections()
    t0 = 1_700_000_000 * 10**9
    node.on_sample("emu/estop", codec.encode(m.EStop(timestamp=m.Time(1, 0), engaged=True)), t0)
    node.on_sample("emu/estop", b'{"engaged": true}', t0 + 1)
    node.on_sample("emu/sat/sat1/state", NESTED_1000, t0 + 2)
    node.on_sample("emu/unknown/key", b"anything", t0 + 3)  # no type in the registry: recorded, not judged
    node.on_sample("emu/estop", b" " * (codec.MAX_PAYLOAD_BYTES + 1), t0 + 4)
    node.tick(t0)
    node.close()
    assert node.written == 4 and node.malformed == 2 and node.oversized == 1
    assert node.rejections.by_key == {"emu/estop": 2, "emu/sat/sat1/state": 1}
    assert "recorded as received" in str(node.rejections.details()["rejected_last_reason"])


def test_reloads_take_the_one_load_path_allowed_files_off_the_loop(tmp_path: Path) -> None:
    """Truth: the allow-list spec and the thread that runs the switch — a reload (`emu/plan/...`) of a device or
    a file outside the allowed folders is refused and counted without being read; an allowed one is read on the
    loader's thread (live: deferred reply) and switched to only when the loop polls, on the loop's thread."""
    from services.reload import PlanServer, serve_plan
    from services.scenario_loader import ScenarioLoader

    outside = tmp_path / "elsewhere.toml"
    outside.write_text((Path(__file__).resolve().parents[2] / "scenarios" / "collision.toml").read_text())
    bus = LocalBus(SimClock(0))
    keys = Keys()
    plan = load_plan("collision")
    ods = OdsNode(bus, keys, plan.ods, loader=ScenarioLoader(lab=plan.lab_name))
    key = keys.plan("ods", "ods")
    for name in ("/dev/zero", str(outside)):
        for op in ("check", "load"):
            rep = bus.query(key, m.PlanRequest(op=op, scenario=name))
            assert isinstance(rep, m.PlanReply) and not rep.ok and "outside the allowed folders" in rep.message
    assert bus.rejections.by_key == {key: 4}
    ctl = ods.control(m.OdsControlRequest(command="load", scenario="/dev/zero"))
    assert isinstance(ctl, m.OdsControlReply) and not ctl.ok and "outside the allowed folders" in ctl.message
    assert bus.rejections.by_key[keys.ods_control] == 1

    # live: the bus defers replies; the read runs on the loader's thread, the switch on the polling thread
    class DeferringBus(LocalBus):
        deferred_replies = True

    dbus = DeferringBus(SimClock(0))
    threads: list[str] = []

    class Node:
        service, ident = "ods", "ods"

        def plan_version(self) -> object:
            return plan.scenario

        def check_reload(self, _plan: object) -> str:
            return ""

        def apply_reload(self, _plan: object) -> str:
            threads.append(threading.current_thread().name)
            return ""

    loader = ScenarioLoader(lab=plan.lab_name)
    server = PlanServer(dbus, loader)
    serve_plan(dbus, keys, Node(), server)  # type: ignore[arg-type]  # a minimal Reloadable
    handler = dbus._handlers[key][1]
    fut = handler(m.PlanRequest(op="load", scenario="collision"))
    assert not isinstance(fut, m.PlanReply)  # deferred
    busy = handler(m.PlanRequest(op="check", scenario="collision"))
    assert isinstance(busy, m.PlanReply) and not busy.ok and "in progress" in busy.message
    wait_until(lambda: server._pending is not None and server._pending[2].done(), 10, "the read off the loop")
    assert not threads  # read, not switched: only the loop switches
    server.poll()
    rep = fut.result(timeout=1)
    assert rep.ok and threads == [threading.current_thread().name]
    server.close()
