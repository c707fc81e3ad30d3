"""The mcap writer (services.recorder.writer) and reader (services.recorder.reading).

Truth: the independent `mcap` Python reader (summary, schemas, channels, messages), the JSON Schemas exported
from the message definitions (validated with `jsonschema` when installed, else a minimal validator of the
subset msgspec emits), and the messages that were written.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import msgspec
import pytest
from mcap.reader import make_reader

from services.interfaces import codec
from services.interfaces import messages as m
from services.recorder.reading import load_recording
from services.recorder.writer import RecordingWriter, attachments_for, recording_parts

ROOT = Path(__file__).resolve().parents[2]
T0 = 1_800_000_000_000_000_000


def _validate(instance: Any, schema: dict[str, Any]) -> None:
    try:
        import jsonschema
    except ImportError:
        _mini_validate(instance, schema, schema)
    else:
        jsonschema.validate(instance, schema)


def _mini_validate(x: Any, node: dict[str, Any], root: dict[str, Any]) -> None:
    """The subset of JSON Schema msgspec produces: type, properties, required, items, $ref, anyOf,
    additionalProperties."""
    if "$ref" in node:
        ref = node["$ref"]
        target = root if ref == "#" else root["$defs"][ref.rsplit("/", 1)[-1]]
        _mini_validate(x, target, root)
        return
    if "anyOf" in node:
        errors = []
        for alt in node["anyOf"]:
            try:
                _mini_validate(x, alt, root)
                return
            except AssertionError as e:
                errors.append(str(e))
        raise AssertionError(f"no anyOf alternative matched {x!r}: {errors}")
    t = node.get("type")
    checks = {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}
    if t == "integer":
        assert isinstance(x, int) and not isinstance(x, bool), x
    elif t == "number":
        assert isinstance(x, int | float) and not isinstance(x, bool), x
    elif t is not None:
        assert isinstance(x, checks[t]), (x, t)
    if t == "object":
        for k in node.get("required", []):
            assert k in x, f"missing required {k}"
        for k, v in x.items():
            if k in node.get("properties", {}):
                _mini_validate(v, node["properties"][k], root)
            elif isinstance(node.get("additionalProperties"), dict):
                _mini_validate(v, node["additionalProperties"], root)
    if t == "array":
        for v in x:
            _mini_validate(v, node.get("items", {}), root)


def _pose(x: float) -> m.Pose:
    return m.Pose(m.Vector3(x, 0.1, 0.2), m.Quaternion(0.0, 0.0, 0.0, 1.0))


def sample_messages(i: int) -> list[tuple[str, msgspec.Struct]]:
    """One message of every published type on its key, stamped T0 + i·10 ms."""
    t = m.Time.from_ns(T0 + i * 10_000_000)
    w = m.Wrench(m.Vector3(0.1 * i, 0, 0), m.ZERO3)
    tw = m.Twist(m.Vector3(0.01, 0, 0), m.ZERO3)
    return [
        ("emu/sat/sat1/state", m.SatelliteState(t, "sat1", i * 0.01, "running", _pose(0.001 * i), tw, w)),
        ("emu/sat/sat1/wrench", m.ContactWrench(t, "sat1", "ft_1", w, source_stamp=t)),
        ("emu/ft/ft_1/raw", m.RawWrench(t, "ft_1", "sim", w, status=["ok"])),
        ("emu/robot/robot_1/state", m.RobotState(t, "robot_1", "sat1", [0.0] * 6, [0.0] * 6, [0.0] * 6, _pose(0.0),
                                                 _pose(0.001 * i + 0.002), tw, "tracking", "", 0.002, 0.0, i, 0,
                                                 target_stamp=t, latency_s=0.004)),
        ("emu/robot/robot_1/target", m.RobotTarget(t, "robot_1", _pose(0.0), tw)),
        ("emu/estop", m.EStop(t, engaged=False, source="test")),
        ("emu/status/ods/ods", m.ServiceStatus(t, "ods", "ods", "running", details={"x": 1.5, "ok": True})),
    ]


def _write(path: Path, n: int, **kw: Any) -> list[tuple[str, msgspec.Struct, int]]:
    written = []
    with RecordingWriter(path, **kw) as w:
        for i in range(n):
            for j, (key, msg) in enumerate(sample_messages(i)):
                log_ns = T0 + i * 10_000_000 + 1_000_000  # received 1 ms after the stamp
                if (i + j) % 2:
                    w.write_raw(key, codec.encode(msg), log_ns)
                else:
                    w.write_msg(key, msg, log_ns)
                written.append((key, msg, log_ns))
    return written


def test_round_trip_every_key_a_channel_with_a_validating_schema(tmp_path: Path) -> None:
    """Truth: the mcap reader sees one JSON channel per key with the type's JSON Schema; every message decodes
    back to what was written, validates against its channel's schema, and log/publish times are receive time
    and the message's own stamp."""
    path = tmp_path / "run.mcap"
    att = attachments_for(ROOT / "scenarios/collision.toml", ROOT / "deploy/labs/default.toml")
    written = _write(path, 50, attachments=att, metadata={"test": {"a": "1"}})
    by_key: dict[str, list[tuple[msgspec.Struct, int]]] = {}
    for key, msg, log_ns in written:
        by_key.setdefault(key, []).append((msg, log_ns))
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: c for c in summary.channels.values()}
        for key, items in by_key.items():
            ch = topics[key]
            assert ch.message_encoding == "json"
            schema = summary.schemas[ch.schema_id]
            typ = type(items[0][0])
            assert schema.name == typ.SCHEMA and schema.encoding == "jsonschema"
            assert json.loads(schema.data) == codec.json_schema(typ)
        got: dict[str, list[tuple[Any, int, int]]] = {}
        for sch, ch, msg in reader.iter_messages():
            got.setdefault(ch.topic, []).append((msg, sch.data, 0))
            _validate(json.loads(msg.data), json.loads(sch.data))
        with pytest.raises(Exception, match=r"timestamp|required"):
            _validate({"sat_id": "x"}, codec.json_schema(m.SatelliteState))
        for key, items in by_key.items():
            recs = got[key]
            assert len(recs) == len(items)
            for (orig, log_ns), (rec, _s, _) in zip(items, recs, strict=True):
                assert codec.decode(rec.data, type(orig)) == orig
                assert rec.log_time == log_ns
                assert rec.publish_time == orig.timestamp.to_ns()  # type: ignore[attr-defined]
        names = {a.name for a in reader.iter_attachments()}
        assert names == {"scenario/collision.toml", "lab/default.toml"}
        meta = {x.name: x.metadata for x in reader.iter_metadata()}
        assert meta["test"] == {"a": "1"}
        for k in ("orbitemu_version", "host", "start_time_utc", "python", "zenoh", "git_revision"):
            assert k in meta["orbitemu.recording"]


def test_frame_transforms_for_foxglove(tmp_path: Path) -> None:
    """Truth: each satellite/robot pose reappears as a foxglove.FrameTransform (R → sat/…, R → com/…) with the
    same translation and stamp; static lab → R and lab → base/… come from the attached lab file."""
    path = tmp_path / "tf.mcap"
    _write(path, 20, attachments=attachments_for(None, ROOT / "deploy/labs/default.toml"))
    rec = load_recording(path)
    sat_tf = rec.channels["emu/tf/sat/sat1"]
    assert sat_tf.schema == "foxglove.FrameTransform"
    sats = rec.channels["emu/sat/sat1/state"].messages
    for tf, st in zip(sat_tf.messages, sats, strict=True):
        assert (tf.parent_frame_id, tf.child_frame_id) == ("R", "sat/sat1")
        assert tf.translation == st.pose.position and tf.timestamp == st.timestamp
    rob = rec.channels["emu/tf/robot/robot_1/tcp"].messages[0]
    assert (rob.parent_frame_id, rob.child_frame_id) == ("R", "com/sat1")
    r_in_lab = rec.channels["emu/tf/static/R"].messages[0]
    assert (r_in_lab.parent_frame_id, r_in_lab.child_frame_id) == ("lab", "R")
    assert r_in_lab.translation.z == pytest.approx(1.1)
    assert rec.channels["emu/tf/static/base/robot_1"].messages[0].child_frame_id == "base/robot_1"
    schema = codec.json_schema(m.FrameTransform)
    assert set(schema["required"]) >= {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}


def test_refuses_to_overwrite(tmp_path: Path) -> None:
    """Truth: an existing recording is never replaced unless overwrite=True."""
    path = tmp_path / "run.mcap"
    _write(path, 2)
    before = path.read_bytes()
    with pytest.raises(FileExistsError):
        RecordingWriter(path)
    assert path.read_bytes() == before
    _write(path, 3, overwrite=True)
    assert path.read_bytes() != before


def test_split_by_duration_and_size(tmp_path: Path) -> None:
    """Truth: parts run.mcap, run.001.mcap… each open alone with the standard reader (schemas repeated), and
    reading the recording joins them back to every message written."""
    path = tmp_path / "run.mcap"
    written = _write(path, 300, split_s=1.0)  # 3 s of data
    parts = recording_parts(path)
    assert [p.name for p in parts] == ["run.mcap", "run.001.mcap", "run.002.mcap"]
    total = 0
    for p in parts:
        with open(p, "rb") as f:
            s = make_reader(f).get_summary()
            assert s is not None and s.statistics is not None
            total += sum(n for cid, n in s.statistics.channel_message_counts.items()
                         if not s.channels[cid].topic.startswith("emu/tf/"))
    assert total == len(written)
    rec = load_recording(path)
    assert len(rec.channels["emu/sat/sat1/state"]) == 300
    size_path = tmp_path / "big.mcap"
    written = _write(size_path, 300, split_bytes=100_000, compression="none")  # ~0.9 MB of messages
    size_parts = recording_parts(size_path)
    assert len(size_parts) >= 8
    # a part's data section (everything before the summary, which repeats schemas and indexes) ends at the message
    # that crossed the limit: the limit plus at most the largest message record, the DataEnd record and what the
    # writer's framing estimate misses (≤ 116 B beyond the crossing message measured over 42 part limits and
    # lengths; 200 B allowed). Where
    # the data section ends is the footer's `summary_start` (the mcap spec: the footer record, opcode 0x02, then
    # summary_start u64, summary_offset_start u64, summary_crc u32, then the 8-byte magic).
    largest = max(len(codec.encode(msg)) for _, msg, _ in written) + 47
    for p in size_parts:
        b = p.read_bytes()
        footer = b[-8 - 29:-8]
        assert b[-8:] == b"\x89MCAP0\r\n" and footer[0] == 0x02
        summary_start = int.from_bytes(footer[9:17], "little")
        assert summary_start <= 100_000 + largest + 200, (p.name, summary_start)
    assert len(load_recording(size_path).channels["emu/robot/robot_1/state"]) == 300


def test_chunks_close_by_age_and_compression_options(tmp_path: Path) -> None:
    """Truth: with max_chunk_age_s = 0.1 s of log time, 3 s of data make ≥ 29 chunks, each spanning ≤ 0.1 s."""
    for comp in ("zstd", "lz4", "none"):
        path = tmp_path / f"c_{comp}.mcap"
        _write(path, 300, max_chunk_age_s=0.1, compression=comp)
        with open(path, "rb") as f:
            s = make_reader(f).get_summary()
        assert s is not None
        assert len(s.chunk_indexes) >= 29
        assert all(ci.message_end_time - ci.message_start_time <= 100_000_000 for ci in s.chunk_indexes)
        assert all(ci.compression == ("" if comp == "none" else comp) for ci in s.chunk_indexes)


def test_deterministic_bytes_without_environment(tmp_path: Path) -> None:
    """Truth: the same messages written twice with environment=False give byte-identical files (simulate)."""
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    _write(a, 30, environment=False)
    _write(b, 30, environment=False)
    assert a.read_bytes() == b.read_bytes()


def test_tidy_tables(tmp_path: Path) -> None:
    """Truth: flattened columns equal the written fields."""
    path = tmp_path / "t.mcap"
    _write(path, 10)
    tab = load_recording(path).channels["emu/sat/sat1/state"].table()
    assert list(tab["pose.position.x"]) == pytest.approx([0.001 * i for i in range(10)])
    assert tab["sat_id"][0] == "sat1"
    assert tab["log_time_ns"][0] == T0 + 1_000_000


def test_recorder_node_filters_and_drains(tmp_path: Path) -> None:
    """Truth: include/exclude patterns decide per key; the callback only queues; drain writes in arrival order
    with the receive time as log time; close finishes a readable file."""
    from services.recorder.recorder import RecorderNode

    w = RecordingWriter(tmp_path / "n.mcap", frame_transforms=False)
    node = RecorderNode(w, include=["emu/**"], exclude=["emu/ft/*/raw", "emu/status/**"])
    msgs = sample_messages(0)
    for k, (key, msg) in enumerate(msgs):
        node.on_sample(key, codec.encode(msg), T0 + k)
    node.on_sample("other/key", b"{}", T0 + 99)  # outside the include pattern
    assert len(node._q) == len(msgs) + 1 and w.message_count == 0  # nothing written by the callback
    node.tick(T0)
    node.close()
    rec = load_recording(tmp_path / "n.mcap")
    assert set(rec.channels) == {k for k, _ in msgs} - {"emu/ft/ft_1/raw", "emu/status/ods/ods"}
    assert node.filtered == 3 and node.written == len(msgs) - 2
    assert rec.channels["emu/estop"].log_ns[0] == T0 + 5


def test_recorder_refuses_an_existing_file(tmp_path: Path) -> None:
    """Truth: the recorder process exits 2 with a message naming --overwrite and leaves the file untouched."""
    import os
    import subprocess
    import sys

    out = tmp_path / "run.mcap"
    out.write_bytes(b"precious")
    proc = subprocess.run([sys.executable, "-m", "services.cli", "recorder", "--out", str(out)], cwd=ROOT,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "overwrite" in proc.stderr and out.read_bytes() == b"precious"


LIVE_PUBLISHER = r"""
import sys, time, zenoh
sys.path.insert(0, sys.argv[2])
from test_recording import sample_messages
from services.runtime.zenoh_bus import make_config, ZenohOptions
from services.interfaces import codec
port, n = int(sys.argv[1]), int(sys.argv[3])
with zenoh.open(make_config(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)))) as s:
    keys = [k for k, _ in sample_messages(0)]
    pubs = {k: s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK) for k in keys}
    deadline = time.monotonic() + 60
    while not all(p.matching_status.matching for p in pubs.values()) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.3)
    for i in range(n):
        for k, msg in sample_messages(i):
            pubs[k].put(codec.encode(msg))
        time.sleep(0.01)
    print("sent", n, flush=True)
"""


@pytest.mark.live
def test_live_recording_every_key_a_channel(tmp_path: Path) -> None:
    """Truth: what a separate publisher process sent over Zenoh on loopback (every published message type on
    its key): a real recorder process's file opens with the mcap reader, has each key as a channel with its
    type's schema, and decodes to exactly the sent messages, in order."""
    import os
    import signal
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    out = tmp_path / "live.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    rec = subprocess.Popen([sys.executable, "-m", "services.cli", "recorder", "--connect", f"tcp/127.0.0.1:{port}",
                            "--out", str(out), "--lab", "default"], cwd=ROOT, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        here = str(Path(__file__).resolve().parent)  # this module's folder: the publisher imports its samples
        pub = subprocess.run([sys.executable, "-c", LIVE_PUBLISHER, str(port), here, "40"], cwd=ROOT,
                             env=env, capture_output=True, text=True, timeout=120)
        assert pub.returncode == 0 and "sent 40" in pub.stdout, pub.stderr
        time.sleep(0.3)
        rec.send_signal(signal.SIGINT)
        assert rec.wait(timeout=30) == 0
    finally:
        if rec.poll() is None:
            rec.kill()
            rec.wait(timeout=5)
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    recording = load_recording(out)
    for key, msg in sample_messages(0):
        assert topics[key] == type(msg).SCHEMA
        got = recording.channels[key].messages
        assert got == [dict(sample_messages(i))[key] for i in range(40)]
    assert "emu/tf/static/R" in topics and "lab/default.toml" in recording.attachments


def test_recorder_sources_are_the_services_heard_recently(tmp_path: Path) -> None:
    """Truth: a service counts as heard while its status arrived within SOURCE_FRESH_S of now, whether its key is
    recorded or filtered out; other keys never make a source."""
    from services.recorder.recorder import SOURCE_FRESH_S, RecorderNode

    now = [T0]
    w = RecordingWriter(tmp_path / "s.mcap", frame_transforms=False)
    node = RecorderNode(w, include=["emu/**"], exclude=["emu/status/controller/**"], clock_ns=lambda: now[0])
    status = codec.encode(m.ServiceStatus(timestamp=m.Time.from_ns(T0), service="ods", id="ods",
                                          state="running"))
    node.on_sample("emu/status/ods/ods", status, T0)
    node.on_sample("emu/status/controller/robot_1", status, T0 + 10)  # filtered: still heard
    node.on_sample("emu/sat/sat1/state", b"{}", T0 + 20)
    node.tick(T0)
    assert node.status()[2]["sources"] == "controller/robot_1,ods/ods"
    now[0] = T0 + round(SOURCE_FRESH_S * 1e9) + 5  # the ODS's status is now too old, the controller's not yet
    assert node.sources() == "controller/robot_1"
    now[0] += 10
    assert node.sources() == ""
    node.close()
