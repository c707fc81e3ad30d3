"""`RecordingWriter` in a child process: `orbitemu simulate` hands it JSON payloads in batches and keeps
simulating while the child frames, compresses and writes them — the second core does the recording.

The file is the one `RecordingWriter.write_msg` would write in-process, byte for byte (the child calls
`write_raw` with the payload `codec.encode` made and the publish time `write_msg` would take; JSON floats round
trip exactly, so the frame transforms decoded from the payload are the same numbers).

Protocol on the child's stdin: frames of a 4-byte big-endian length and a msgpack body; bodies are
``["open", kwargs]``, ``["batch", [[key, payload, log_ns, publish_ns], ...]]``, ``["meta", name, data]`` and
``["close"]``. The child answers on stdout with one frame per ``open`` and ``close`` (``["ok", info]`` or
``["error", exception type, message]``). On end of input without ``close`` (the parent died) the child still
finishes the file, so what was written is a valid recording.
"""

from __future__ import annotations

import fcntl
import logging
import os
import signal
import struct
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import IO, Any

import msgspec

from services.interfaces import codec
from services.interfaces import messages as m

log = logging.getLogger("orbitemu.recorder")

#: Messages per batch sent to the child (≈ 0.1 s of a two-robot scenario).
BATCH = 512
#: How long to wait for the child to open or finish the file [s].
REPLY_TIMEOUT_S = 120.0
_HEADER = struct.Struct(">I")
_ERRORS: dict[str, type[Exception]] = {"FileExistsError": FileExistsError, "ValueError": ValueError,
                                       "OSError": OSError, "PermissionError": PermissionError}


def _write_frame(stream: IO[bytes], body: object) -> None:
    data = msgspec.msgpack.encode(body)
    stream.write(_HEADER.pack(len(data)) + data)


def _grow_pipe(stream: IO[bytes] | None) -> None:
    """Give the pipe to the child room for several batches (Linux: up to `fs.pipe-max-size`, 1 MiB by default;
    the default 64 KiB made every batch's write wait for the child to drain it). Best effort."""
    set_size = getattr(fcntl, "F_SETPIPE_SZ", None)
    if stream is None or set_size is None:
        return
    for size in (1 << 20, 1 << 18):
        try:
            fcntl.fcntl(stream.fileno(), set_size, size)
            return
        except OSError:  # above the system's limit: try smaller, else keep the default
            continue


def _read_frame(stream: IO[bytes]) -> Any:
    """One frame's body, or None at end of input."""
    head = stream.read(_HEADER.size)
    if len(head) < _HEADER.size:
        return None
    (n,) = _HEADER.unpack(head)
    data = stream.read(n)
    if len(data) < n:
        return None
    return msgspec.msgpack.decode(data)


class WriterProcess:
    """The `RecordingWriter` interface `simulate` uses (`write_msg`, `add_metadata`, `close`), writing in a
    child process. Raises what `RecordingWriter` raises when the file cannot be opened (`FileExistsError`,
    `ValueError`, `OSError`) and `RuntimeError` if the child fails later."""

    def __init__(self, path: str | Path, **kwargs: Any) -> None:
        """Start the child and open `path` there with `RecordingWriter(path, **kwargs)`."""
        self.path = Path(path)
        root = str(Path(__file__).resolve().parents[2])  # the tree this module runs from, first on the child's path
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])))
        self._err = tempfile.TemporaryFile()  # a file, not a pipe: a chatty child can never block on it
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "services.recorder.writer_process"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._err, env=env,
        )
        _grow_pipe(self._proc.stdin)
        self._batch: list[tuple[str, bytes, int, int]] = []
        self._closed = False
        self.message_count = 0
        self.parts: list[Path] = []
        attachments = {k: [media, data] for k, (media, data) in (kwargs.pop("attachments", None) or {}).items()}
        self._send(["open", {"path": str(self.path), "attachments": attachments, **kwargs}])
        self._reply()

    def _send(self, body: object) -> None:
        assert self._proc.stdin is not None
        try:
            _write_frame(self._proc.stdin, body)
        except (BrokenPipeError, OSError) as err:
            raise RuntimeError(f"{self.path}: the writer process failed: {self._stderr() or err}") from None

    def _stderr(self) -> str:
        try:
            self._proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            return ""
        self._err.seek(0)
        return self._err.read().decode(errors="replace").strip()

    def _reply(self) -> dict[str, Any]:
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._proc.stdin.flush()
        body = _read_frame(self._proc.stdout)
        if body is None:
            raise RuntimeError(f"{self.path}: the writer process exited: {self._stderr()}")
        if body[0] == "error":
            self._closed = True
            self._proc.stdin.close()
            self._proc.wait(timeout=REPLY_TIMEOUT_S)
            raise _ERRORS.get(body[1], RuntimeError)(body[2])
        return dict(body[1])

    def write_msg(self, key: str, msg: msgspec.Struct, log_time_ns: int) -> None:
        """Queue a typed message (publish time = `msg.timestamp`, log time if it has none), as
        `RecordingWriter.write_msg`."""
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        stamp = getattr(msg, "timestamp", None)
        pub = stamp.to_ns() if isinstance(stamp, m.Time) else log_time_ns
        self._batch.append((key, codec.encode(msg), log_time_ns, pub))
        if len(self._batch) >= BATCH:
            self.flush()

    def flush(self) -> None:
        """Send the queued messages to the child."""
        if self._batch:
            self._send(["batch", self._batch])
            self.message_count += len(self._batch)
            self._batch = []

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Add a metadata record (after every message queued so far)."""
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        self.flush()
        self._send(["meta", name, {str(k): str(v) for k, v in data.items()}])

    def close(self) -> None:
        """Write everything, finish the file and wait for the child. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.flush()
        self._send(["close"])
        info = self._reply()
        assert self._proc.stdin is not None
        self._proc.stdin.close()
        self._proc.wait(timeout=REPLY_TIMEOUT_S)
        self.parts = [Path(p) for p in info.get("parts", [])]

    def abort(self) -> None:
        """Stop the child without sending what is queued (it still finishes the file with what it has)."""
        if self._closed:
            return
        self._closed = True
        assert self._proc.stdin is not None
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        try:
            self._proc.wait(timeout=REPLY_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()

    def __del__(self) -> None:
        proc = getattr(self, "_proc", None)
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()


def serve(inp: IO[bytes], out: IO[bytes]) -> int:
    """The child: open, write batches, close; 0 after a clean close, 1 otherwise."""
    from services.recorder.writer import RecordingWriter

    writer = None
    try:
        while True:
            body = _read_frame(inp)
            if body is None:  # the parent is gone: keep what arrived as a valid file
                return 1
            op = body[0]
            if op == "batch":
                assert writer is not None
                write = writer.write_raw
                for key, payload, log_ns, pub_ns in body[1]:
                    write(key, payload, log_ns, pub_ns)
            elif op == "open":
                kw = dict(body[1])
                path = kw.pop("path")
                kw["attachments"] = {k: (media, bytes(data)) for k, (media, data) in kw["attachments"].items()}
                try:
                    writer = RecordingWriter(path, **kw)
                except (FileExistsError, ValueError, OSError) as err:
                    _write_frame(out, ["error", type(err).__name__, str(err)])
                    out.flush()
                    return 1
                _write_frame(out, ["ok", {}])
                out.flush()
            elif op == "meta":
                assert writer is not None
                writer.add_metadata(body[1], body[2])
            elif op == "close":
                assert writer is not None
                writer.close()
                _write_frame(out, ["ok", {"parts": [str(p) for p in writer.parts],
                                          "messages": writer.message_count}])
                out.flush()
                return 0
            else:
                raise ValueError(f"unknown writer command {op!r}")
    finally:
        if writer is not None:
            writer.close()


if __name__ == "__main__":
    # Ctrl-C reaches the whole process group: the parent decides (abort = end of input), the child never stops
    # in the middle of a record; it finishes the file once its input ends.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    sys.exit(serve(sys.stdin.buffer, sys.stdout.buffer))
