"""`WriterProcess` (services.recorder.writer_process): the mcap file written in a child process.

Truth: the in-process `RecordingWriter` fed the same messages (the files must be equal byte for byte), the
independent `mcap` reader, and the open/error behaviour of `RecordingWriter` itself.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import msgspec
import pytest
from mcap.reader import make_reader

from services.interfaces.lab import resolve_lab_path
from services.interfaces.scenario import load_scenario
from services.recorder.writer import RecordingWriter
from services.recorder.writer_process import BATCH, WriterProcess
from services.sim import Simulation


@pytest.fixture(scope="module")
def messages() -> list[tuple[str, msgspec.Struct, int]]:
    """0.3 s of the collision scenario (every message type of a run: states, wrenches, targets, status)."""
    sim = Simulation.of("collision", keep_messages=True)
    sim.run(0.3, warmup_s=0.2)
    sim.close()
    return sim.messages


def _kwargs() -> dict[str, object]:
    lab = resolve_lab_path(load_scenario("collision").lab)  # a lab file: the static transforms are written too
    attachments = {f"lab/{lab.name}": ("application/toml", lab.read_bytes())}
    return {"environment": False, "attachments": attachments, "metadata": {"orbitemu.run": {"mode": "test"}},
            "chunk_size": 64 * 1024}


def test_same_bytes_as_the_in_process_writer(tmp_path: Path, messages: list) -> None:
    assert len(messages) > 3 * BATCH  # several batches, and a partial one at the end
    kinds = {type(msg).__name__ for _, msg, _ in messages}
    assert {"SatelliteState", "RobotState", "ContactWrench", "RawWrench", "ServiceStatus"} <= kinds
    a, b = tmp_path / "inline.mcap", tmp_path / "child.mcap"
    inline = RecordingWriter(a, **_kwargs())  # type: ignore[arg-type]
    child = WriterProcess(b, **_kwargs())
    for w in (inline, child):
        for key, msg, t in messages:
            w.write_msg(key, msg, t)
        w.add_metadata("orbitemu.simulate_metrics", {"x": "1.0"})
        w.close()
    assert child.parts == [b]
    with pytest.raises(ValueError, match="closed"):  # as RecordingWriter
        child.write_msg(*messages[0])
    assert a.read_bytes() == b.read_bytes()
    with open(b, "rb") as f:
        n = sum(1 for _ in make_reader(f).iter_messages())
    assert n > len(messages)  # plus the frame transforms of every state


def test_open_errors_are_raised_in_the_parent(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(b"keep me")
    with pytest.raises(FileExistsError, match="exists"):
        WriterProcess(path, environment=False)
    assert path.read_bytes() == b"keep me"
    with pytest.raises(ValueError, match="compression"):
        WriterProcess(tmp_path / "y.mcap", compression="gzip")


def test_a_dead_child_is_an_error_not_a_hang(tmp_path: Path, messages: list) -> None:
    w = WriterProcess(tmp_path / "x.mcap", environment=False)
    os.kill(w._proc.pid, signal.SIGKILL)
    w._proc.wait(timeout=10)
    with pytest.raises(RuntimeError, match="writer process"):
        for key, msg, t in messages:  # the first full batch meets the broken pipe
            w.write_msg(key, msg, t)
        w.close()


def test_an_abort_leaves_a_complete_file(tmp_path: Path, messages: list) -> None:
    path = tmp_path / "x.mcap"
    w = WriterProcess(path, environment=False)
    sent = messages[: 2 * BATCH]
    for key, msg, t in sent:
        w.write_msg(key, msg, t)
    w.abort()
    assert w._proc.returncode == 1  # ended without "close": the parent went away
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None  # footer and summary written: a finished file
        topics = [ch.topic for _, ch, _ in reader.iter_messages() if "/tf/" not in ch.topic]
    assert topics == [k for k, _, _ in sent]


def test_the_pipe_to_the_child_holds_several_batches(tmp_path: Path) -> None:
    """Linux's default 64 KiB pipe made each ≈ 300 KB batch wait for the child to drain it; the writer grows it
    (to 1 MiB, or 256 KiB where `fs.pipe-max-size` is lower)."""
    fcntl = pytest.importorskip("fcntl")
    if not hasattr(fcntl, "F_GETPIPE_SZ"):
        pytest.skip("no F_GETPIPE_SZ on this platform")
    w = WriterProcess(tmp_path / "p.mcap")
    try:
        assert w._proc.stdin is not None
        assert fcntl.fcntl(w._proc.stdin.fileno(), fcntl.F_GETPIPE_SZ) >= 1 << 18
    finally:
        w.close()
