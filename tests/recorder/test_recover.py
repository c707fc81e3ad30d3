"""Crash safety: a recording cut short is readable up to its last closed chunk, and recovery rewrites it.

Truth: the messages that were written (unit test), and, live, a real `orbitemu recorder` process killed with
SIGKILL over a real Zenoh session on loopback: the publisher's own sequence numbers and the kill time.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
from mcap.reader import make_reader

from services.interfaces import codec
from services.interfaces import messages as m
from services.recorder.reading import RecordingTruncatedWarning, load_recording
from services.recorder.recover import is_complete, recover, scan
from services.recorder.writer import RecordingWriter

ROOT = Path(__file__).resolve().parents[2]

PUBLISHER = r"""
import sys, time, zenoh
from services.runtime.zenoh_bus import make_config, ZenohOptions
from services.interfaces import messages as m, codec
port, hz, duration = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
with zenoh.open(make_config(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)))) as s:
    pub = s.declare_publisher("emu/sat/sat1/state", congestion_control=zenoh.CongestionControl.BLOCK)
    print("ready", flush=True)
    t_start = time.monotonic()
    i = 0
    while time.monotonic() - t_start < duration:
        st = m.SatelliteState(timestamp=m.Time.from_ns(time.time_ns()), sat_id="sat1", scenario_time_s=float(i),
                              run_state="running", pose=m.Pose(m.Vector3(i * 1e-3, 0, 0), m.IDENTITY_Q),
                              twist=m.Twist(m.ZERO3, m.ZERO3), applied_wrench=m.Wrench(m.ZERO3, m.ZERO3))
        pub.put(codec.encode(st))
        i += 1
        time.sleep(max(0.0, t_start + i / hz - time.monotonic()))
"""


def free_port() -> int:
    """A free TCP port on loopback."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _sat(i: int) -> m.SatelliteState:
    return m.SatelliteState(m.Time.from_ns(i * 10_000_000), "sat1", i * 0.01, "running",
                            m.Pose(m.Vector3(0, 0, 0), m.IDENTITY_Q), m.Twist(m.ZERO3, m.ZERO3),
                            m.Wrench(m.ZERO3, m.ZERO3))


def test_truncated_file_scans_to_the_last_chunk_and_recovers(tmp_path: Path) -> None:
    """Truth: the written sequence. A file cut anywhere keeps every message of its complete chunks (a prefix of
    the sequence), the standard reader rejects it, and `recover` writes a valid file with exactly that prefix."""
    path = tmp_path / "run.mcap"
    with RecordingWriter(path, max_chunk_age_s=0.1, environment=False, frame_transforms=False) as w:
        for i in range(1000):  # 10 s of 100 Hz → ~100 chunks
            w.write_msg("emu/sat/sat1/state", _sat(i), i * 10_000_000)
    data = path.read_bytes()
    for frac in (0.3, 0.61, 0.95):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        assert not is_complete(cut)
        rep = scan(cut)
        assert not rep.complete and rep.error
        idx = [codec.decode(r.data, m.SatelliteState).scenario_time_s for r in rep.records if hasattr(r, "log_time")]
        n = len(idx)
        assert idx == pytest.approx([i * 0.01 for i in range(n)])  # a prefix, nothing skipped
        assert n >= int(1000 * frac) - 150  # lost at most the open tail (~10 chunks of 10 messages + summary)
        out = recover(cut)
        assert is_complete(out.path.with_name(f"{cut.stem}.recovered.mcap"))
        with open(cut.with_name(f"{cut.stem}.recovered.mcap"), "rb") as f:
            s = make_reader(f).get_summary()
        assert s is not None and s.statistics is not None and s.statistics.message_count == n
    full = scan(path)
    assert full.complete and full.lost_bytes == 0


def test_in_place_recovery_keeps_the_original(tmp_path: Path) -> None:
    """Truth: in-place recovery renames the cut file to *.truncated and leaves a valid file under the name."""
    path = tmp_path / "run.mcap"
    with RecordingWriter(path, max_chunk_age_s=0.1, environment=False, frame_transforms=False) as w:
        for i in range(300):
            w.write_msg("emu/sat/sat1/state", _sat(i), i * 10_000_000)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    recover(path, in_place=True)
    assert is_complete(path) and (tmp_path / "run.mcap.truncated").exists()


@pytest.mark.live
def test_recorder_killed_with_sigkill_loses_at_most_the_chunk_age(tmp_path: Path) -> None:
    """Truth: a real recorder process (chunk age 0.5 s, chunks big enough that only age closes them) is killed
    with SIGKILL while a real publisher sends 200 Hz over Zenoh on loopback. The file is readable (with a
    warning), holds a gap-free run of the publisher's sequence, and its last message was received no earlier
    than kill time − chunk age − one drain tick − 0.1 s margin."""
    port = free_port()
    out = tmp_path / "run.mcap"
    chunk_s = 0.5
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, str(port), "200", "60"], cwd=ROOT, env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    rec = None
    log_path = tmp_path / "recorder.log"
    log_file = open(log_path, "w")
    try:
        assert pub.stdout is not None and pub.stdout.readline().strip() == "ready"
        rec = subprocess.Popen([sys.executable, "-m", "services.cli", "recorder", "--connect", f"tcp/127.0.0.1:{port}",
                                "--out", str(out), "--chunk-s", str(chunk_s), "--chunk-kb", "4096"],
                               cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=log_file)
        deadline = time.monotonic() + 45.0  # generous: start-up takes seconds on a loaded shared machine
        while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 20_000):
            time.sleep(0.05)  # wait until chunks are being written
        assert out.exists() and out.stat().st_size >= 20_000, f"recorder wrote no chunks: {log_path.read_text()}"
        time.sleep(1.3)  # mid-run, not aligned to a chunk boundary
        kill_ns = time.time_ns()
        rec.send_signal(signal.SIGKILL)
        rec.wait(timeout=5)
    finally:
        log_file.close()
        for p in (rec, pub):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=5)
    assert not is_complete(out)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        recording = load_recording(out)
    assert any(issubclass(w.category, RecordingTruncatedWarning) for w in caught)
    ch = recording.channels["emu/sat/sat1/state"]
    seq = [int(x.scenario_time_s) for x in ch.messages]
    assert len(seq) > 200
    assert seq == list(range(seq[0], seq[0] + len(seq)))  # gap-free
    lost_s = (kill_ns - int(ch.log_ns[-1])) * 1e-9
    print(f"SIGKILL: {len(seq)} messages readable, last one {lost_s:.3f} s before the kill (chunk age {chunk_s} s)")
    assert lost_s <= chunk_s + 0.02 + 0.1, f"lost {lost_s:.3f} s after the last chunk"
    rep = recover(out)
    assert rep.messages >= len(seq)
    assert is_complete(tmp_path / "run.recovered.mcap")
