"""The one mcap writing path of orbitemu: the live `recorder` service and `orbitemu simulate` both write here.

Layout of a recording (docs/recording.md):
- one channel per key (topic = the Zenoh key), `message_encoding="json"`, schema = the JSON Schema of the
  key's message type (`encoding="jsonschema"`, name e.g. `orbitemu.SatelliteState`), exported from
  `services.interfaces.messages` (written once);
- log time = receive time (live) or simulated time (simulate); publish time = the message's own `timestamp`;
- poses repeated as `foxglove.FrameTransform` on extra channels so Foxglove's 3D panel shows the lab:
  `<prefix>/tf/sat/{sat}` (R → `sat/{sat}`, the desired pose from the ODS), `<prefix>/tf/robot/{robot}/tcp`
  (R → `com/{sat}`, the actual mockup COM = TCP) and, when a lab file is attached, static
  `<prefix>/tf/static/R` (lab → R) and `<prefix>/tf/static/base/{robot}` (lab → `base/{robot}`);
- chunked and compressed; a chunk is closed when it holds `chunk_size` bytes or its first message is older
  than `max_chunk_age_s` (in log time), and the file is flushed (optionally fsynced) right after, so a crash
  loses at most that much (`services.recorder.recover` restores the rest);
- split by size or duration into `run.mcap`, `run.001.mcap`, `run.002.mcap`, ... each a complete file with
  the schemas, attachments and metadata;
- attachments (scenario file, lab calibration) and metadata `orbitemu.recording` (versions, host, start time,
  git revision).
"""

from __future__ import annotations

import logging
import os
import platform
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import TracebackType
from typing import IO, Any, cast

import msgspec
from mcap.writer import CompressionType, Writer

from services.interfaces import codec
from services.interfaces import messages as m
from services.interfaces.keys import Keys

log = logging.getLogger("orbitemu.recorder")

#: Compression names accepted by `RecordingWriter(compression=...)`.
COMPRESSIONS: dict[str, CompressionType] = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
#: Attachment name prefixes: `scenario/<file name>` and `lab/<file name>`.
SCENARIO_ATTACHMENT = "scenario/"
LAB_ATTACHMENT = "lab/"
#: Metadata record written by every recording.
RECORDING_METADATA = "orbitemu.recording"
#: Metadata record the simulator writes with its own metrics (compared by `orbitemu review`).
SIMULATE_METRICS_METADATA = "orbitemu.simulate_metrics"
#: Static transforms are repeated this often [s of log time] so a seek in Foxglove always finds them.
STATIC_TF_PERIOD_S = 1.0
#: Estimated framing overhead of one message record inside a chunk [bytes] (opcode, length, ids, times), plus
#: its entry in the chunk's message index written after it (log time and offset, 16 bytes).
_MESSAGE_OVERHEAD_B = 31 + 16
#: Framing of a schema record (opcode, length, id, name/encoding/data lengths, "jsonschema") and of a channel
#: record (opcode, length, ids, topic/encoding lengths, "json", metadata map length) [bytes].
_SCHEMA_OVERHEAD_B = 37
_CHANNEL_OVERHEAD_B = 33
#: Framing of a chunk record (opcode, length, start/end time, uncompressed size and CRC, compression name, records
#: length) and of one message-index record per channel in it (opcode, length, channel id, entries length) [bytes].
_CHUNK_OVERHEAD_B = 1 + 8 + 8 + 8 + 8 + 4 + 4 + 4 + 8
_INDEX_OVERHEAD_B = 1 + 8 + 2 + 4
#: Chunks are never closed by the mcap library itself: we close them by size and age (and flush after).
_NEVER = 1 << 62


#: The largest time an mcap record can hold [ns] (unsigned 64-bit).
MAX_MCAP_TIME_NS = 2**64 - 1


class _Syncer:
    """fsync off the writing thread: the recorder's loop hands each closed chunk to the page cache (what a killed
    process cannot lose any more) and goes on; this thread makes it durable. An fsync blocked for seconds by a busy
    disk (measured on a loaded machine: ticks of 3.5 s) then no longer holds up the loop, whose queue is what a
    SIGKILL loses."""

    def __init__(self) -> None:
        self.lock = threading.Lock()  # held during an fsync; closing the file takes it too
        self._want = threading.Event()
        self._fd = -1
        self._stopping = False
        self.syncs = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="recorder-fsync", daemon=True)
        self._thread.start()

    def request(self, fd: int) -> None:
        """Ask for an fsync of `fd` (coalesced with pending requests)."""
        self._fd = fd
        self._want.set()

    def _run(self) -> None:
        while True:
            self._want.wait()
            self._want.clear()
            if self._stopping:
                return
            with self.lock:
                try:
                    os.fsync(self._fd)
                    self.syncs += 1
                except OSError:  # the part was closed meanwhile (it was fsynced on closing)
                    self.errors += 1

    def stop(self) -> None:
        """End the thread (after a pending fsync)."""
        self._stopping = True
        self._want.set()
        self._thread.join(timeout=30)


class _Stamped(msgspec.Struct):
    """Only the timestamp of any message (the rest of the payload is ignored)."""

    timestamp: m.Time | None = None


class _SatPose(msgspec.Struct):
    """The pose part of a `SatelliteState` payload."""

    timestamp: m.Time
    sat_id: str
    pose: m.Pose


class _RobotPose(msgspec.Struct):
    """The actual-TCP part of a `RobotState` payload."""

    timestamp: m.Time
    robot_id: str
    sat_id: str
    tcp_R: m.Pose


def part_path(path: str | Path, index: int) -> Path:
    """Path of split part `index` of a recording: 0 → `run.mcap`, 1 → `run.001.mcap`, ..."""
    p = Path(path)
    if index == 0:
        return p
    return p.with_name(f"{p.stem}.{index:03d}{p.suffix or '.mcap'}")


def recording_parts(path: str | Path) -> list[Path]:
    """Every existing part of a (possibly split) recording, in order: `run.mcap`, `run.001.mcap`, ..."""
    parts = []
    i = 0
    while part_path(path, i).exists():
        parts.append(part_path(path, i))
        i += 1
    return parts


def _pkg_version(name: str) -> str:
    try:
        return version(name)
    except PackageNotFoundError:
        return "unknown"


def git_revision(repo: Path | None = None) -> str:
    """The git revision of the orbitemu checkout (with `-dirty`), or "" if unknown (read-only git calls)."""
    root = repo or Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=2.0, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=2.0, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""
    return rev + ("-dirty" if dirty else "")


def environment_metadata() -> dict[str, str]:
    """Versions, host, start time and git revision for the `orbitemu.recording` metadata record."""
    return {
        "orbitemu_version": _pkg_version("orbitemu"),
        "git_revision": git_revision(),
        "host": socket.gethostname(),
        "start_time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "start_time_ns": str(time.time_ns()),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "zenoh": _pkg_version("eclipse-zenoh"),
        "mcap": _pkg_version("mcap"),
        "msgspec": _pkg_version("msgspec"),
        "argv": " ".join(sys.argv),
    }


def attachments_for(scenario: str | Path | None = None, lab: str | Path | None = None) -> dict[str, tuple[str, bytes]]:
    """Attachments for a recording: `scenario/<name>` and `lab/<name>` TOML files (paths must exist)."""
    out: dict[str, tuple[str, bytes]] = {}
    for prefix, p in ((SCENARIO_ATTACHMENT, scenario), (LAB_ATTACHMENT, lab)):
        if p:
            path = Path(p)
            out[prefix + path.name] = ("application/toml", path.read_bytes())
    return out


def _tf(t: m.Time, parent: str, child: str, pose: m.Pose) -> m.FrameTransform:
    return m.FrameTransform(timestamp=t, parent_frame_id=parent, child_frame_id=child,
                            translation=pose.position, rotation=pose.orientation)


def _static_transforms(attachments: Mapping[str, tuple[str, bytes]]) -> list[tuple[str, str, str, m.Pose]]:
    """(key suffix, parent, child, pose) of the fixed lab transforms, from an attached lab file (if any)."""
    from services.interfaces.lab import Lab, Transform
    from services.interfaces.tomlconfig import ConfigError, loads

    for name, (_media, data) in attachments.items():
        if not name.startswith(LAB_ATTACHMENT):
            continue
        try:
            lab = loads(data.decode(), Lab, file=name)
        except (ConfigError, UnicodeDecodeError, ValueError) as err:
            log.warning("attached lab file is not valid; no static transforms", extra={"error": str(err)})
            return []

        def pose(tr: Transform) -> m.Pose:
            return m.Pose(position=m.Vector3.of(tr.position_m), orientation=m.Quaternion.of(tr.orientation_xyzw))

        out = [("tf/static/R", "lab", "R", pose(lab.frames.lab_T_R))]
        out += [(f"tf/static/base/{r.id}", "lab", f"base/{r.id}", pose(r.base_in_lab)) for r in lab.robot]
        return out
    return []


class RecordingWriter:
    """Writes orbitemu messages to mcap (see the module docstring for the file layout).

    Not thread-safe: call it from one thread (the recorder's node thread, or the simulation loop).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        overwrite: bool = False,
        chunk_size: int = 256 * 1024,
        max_chunk_age_s: float = 1.0,
        compression: str = "zstd",
        split_bytes: int | None = None,
        split_s: float | None = None,
        key_prefix: str = "emu",
        attachments: dict[str, tuple[str, bytes]] | None = None,
        metadata: dict[str, dict[str, str]] | None = None,
        frame_transforms: bool = True,
        fsync: bool = False,
        environment: bool = True,
    ) -> None:
        """Open `path` for writing.

        Args:
            path: the first file; split parts go next to it (`run.001.mcap`, ...).
            overwrite: replace an existing recording (and its stale split parts); otherwise `FileExistsError`.
            chunk_size: close a chunk once it holds about this many uncompressed bytes [B].
            max_chunk_age_s: close a chunk once its first message is this old in log time [s]; with the
                recorder's idle `flush_if_due` this bounds what a crash can lose.
            compression: "zstd", "lz4" or "none".
            split_bytes: start a new part once the current one reaches this size [B] (None: never).
            split_s: start a new part once the current one spans this much log time [s] (None: never).
            key_prefix: the Zenoh key prefix (selects message types from keys, names the tf channels).
            attachments: name → (media type, bytes), written to every part (see `attachments_for`).
            metadata: extra metadata records name → {key: value}.
            frame_transforms: also write poses as `foxglove.FrameTransform` channels.
            fsync: fsync the file after each chunk (machine-crash safety), on a thread of its own so that a slow
                disk never holds up the writing; synchronously when a part is closed.
            environment: add host, start time, versions and git revision to `orbitemu.recording`; False gives
                byte-identical files for identical inputs (deterministic simulation).
        """
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression {compression!r}: allowed {', '.join(COMPRESSIONS)}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0 bytes, got {chunk_size}")
        if not max_chunk_age_s > 0:
            raise ValueError(f"max_chunk_age_s must be > 0 s, got {max_chunk_age_s}")
        if split_bytes is not None and split_bytes < 4096:
            raise ValueError(f"split_bytes must be >= 4096 bytes, got {split_bytes}")
        if split_s is not None and not split_s > 0:
            raise ValueError(f"split_s must be > 0 s, got {split_s}")
        self.path = Path(path)
        existing = recording_parts(self.path)
        if existing and not overwrite:
            raise FileExistsError(f"{self.path}: recording exists (pass overwrite=True / --overwrite to replace it)")
        for p in existing:
            p.unlink()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.keys = Keys(key_prefix)
        self.chunk_size = int(chunk_size)
        self.max_chunk_age_ns = round(max_chunk_age_s * 1e9)
        self.compression = COMPRESSIONS[compression]
        self.split_bytes = split_bytes
        self.split_ns = round(split_s * 1e9) if split_s else None
        self.frame_transforms = frame_transforms
        self.fsync = fsync
        self._syncer = _Syncer() if fsync else None
        self.attachments = dict(attachments or {})
        self._metadata: dict[str, dict[str, str]] = {}
        base = environment_metadata() if environment else {"orbitemu_version": _pkg_version("orbitemu")}
        base.update({"key_prefix": key_prefix, "compression": compression, "chunk_size": str(chunk_size),
                     "max_chunk_age_s": repr(float(max_chunk_age_s))})
        self._metadata[RECORDING_METADATA] = base
        for name, data in (metadata or {}).items():
            self._metadata[name] = {str(k): str(v) for k, v in data.items()}
        self._attach_time_ns = time.time_ns() if environment else 0
        self._static = _static_transforms(self.attachments) if frame_transforms else []
        self.parts: list[Path] = []
        self.message_count = 0
        #: Records whose log or publish time was outside [0, 2^64) ns and was clamped into it.
        self.clamped_times = 0
        self._type_cache: dict[str, type[msgspec.Struct] | None] = {}
        self._closed = False
        self._open_part()

    # ---- parts ------------------------------------------------------------------------------------------------
    def _open_part(self) -> None:
        p = part_path(self.path, len(self.parts))
        self._file: IO[bytes] = open(p, "wb")  # closed in _close_part
        self._writer = Writer(self._file, chunk_size=_NEVER, compression=self.compression)
        library = f"orbitemu/{_pkg_version('orbitemu')} mcap-python/{_pkg_version('mcap')}"
        self._writer.start(profile="", library=library)
        self._schemas: dict[type[msgspec.Struct] | None, int] = {}
        self._channels: dict[str, int] = {}
        self._chunk_bytes = 0
        self._chunk_t0: int | None = None
        self._chunk_channels: set[int] = set()  # channels with a message in the open chunk (one index record each)
        self._part_t0: int | None = None
        self._next_static_ns: int | None = None
        self.parts.append(p)
        for name, (media, data) in self.attachments.items():
            self._writer.add_attachment(self._attach_time_ns, self._attach_time_ns, name, media, data)
        for name, fields in self._metadata.items():
            meta = dict(fields, part=str(len(self.parts) - 1)) if name == RECORDING_METADATA else fields
            self._writer.add_metadata(name, meta)
        self._file.flush()

    def _close_part(self) -> None:
        self._writer.finish()
        self._file.flush()
        if self.fsync:
            os.fsync(self._file.fileno())
        if self._syncer is not None:
            with self._syncer.lock:
                self._file.close()
        else:
            self._file.close()

    def _maybe_split(self, log_time_ns: int) -> None:
        if self._part_t0 is None:
            return
        too_long = self.split_ns is not None and log_time_ns - self._part_t0 >= self.split_ns
        too_big = self.split_bytes is not None and self._file.tell() + self._chunk_bytes >= self.split_bytes
        if too_long or too_big:
            self._close_part()
            self._open_part()

    # ---- channels ---------------------------------------------------------------------------------------------
    def _channel(self, key: str, typ: type[msgspec.Struct] | None) -> int:
        cid = self._channels.get(key)
        if cid is not None:
            return cid
        sid = self._schemas.get(typ)
        if sid is None:
            if typ is None:
                sid = 0
            else:
                name, data = codec.schema_name(typ), codec.json_schema_bytes(typ)
                sid = self._writer.register_schema(name=name, encoding="jsonschema", data=data)
                # the schema record goes into the open chunk: it counts towards the chunk and the part size
                self._chunk_bytes += len(name) + len(data) + _SCHEMA_OVERHEAD_B
            self._schemas[typ] = sid
        meta = {"orbitemu.type": typ.__name__} if typ is not None else {}
        cid = self._writer.register_channel(topic=key, message_encoding="json", schema_id=sid, metadata=meta)
        self._chunk_bytes += len(key) + sum(len(k) + len(v) + 8 for k, v in meta.items()) + _CHANNEL_OVERHEAD_B
        self._channels[key] = cid
        return cid

    def _type_of(self, key: str) -> type[msgspec.Struct] | None:
        try:
            return self._type_cache[key]
        except KeyError:
            typ = self.keys.message_type(key)
            self._type_cache[key] = typ
            return typ

    # ---- writing ----------------------------------------------------------------------------------------------
    def _add(self, cid: int, payload: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        # mcap times are unsigned 64-bit: a stamp outside [0, 2^64) ns would fail half-way through a record and
        # leave the open chunk unreadable, so every time is validated (clamped, counted) before mcap sees it
        if not (0 <= log_time_ns <= MAX_MCAP_TIME_NS and 0 <= publish_time_ns <= MAX_MCAP_TIME_NS):
            self.clamped_times += 1
            log_time_ns = min(max(int(log_time_ns), 0), MAX_MCAP_TIME_NS)
            publish_time_ns = min(max(int(publish_time_ns), 0), MAX_MCAP_TIME_NS)
        if self._chunk_t0 is None:
            self._chunk_t0 = log_time_ns
            self._chunk_bytes += _CHUNK_OVERHEAD_B
        if cid not in self._chunk_channels:  # the chunk's message index gets a record for this channel
            self._chunk_channels.add(cid)
            self._chunk_bytes += _INDEX_OVERHEAD_B
        self._writer.add_message(channel_id=cid, log_time=log_time_ns, data=payload, publish_time=publish_time_ns)
        self._chunk_bytes += len(payload) + _MESSAGE_OVERHEAD_B
        self.message_count += 1

    def _before(self, log_time_ns: int) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        self._maybe_split(log_time_ns)
        if self._part_t0 is None:
            self._part_t0 = log_time_ns
        if self._static and (self._next_static_ns is None or log_time_ns >= self._next_static_ns):
            self._next_static_ns = log_time_ns + round(STATIC_TF_PERIOD_S * 1e9)
            t = m.Time.from_ns(log_time_ns)
            for suffix, parent, child, pose in self._static:
                key = f"{self.keys.prefix}/{suffix}"
                self._add(self._channel(key, m.FrameTransform), codec.encode(_tf(t, parent, child, pose)),
                          log_time_ns, log_time_ns)

    def _after(self, log_time_ns: int) -> None:
        if self._chunk_bytes >= self.chunk_size:
            self._flush_chunk()
        else:
            self.flush_if_due(log_time_ns)

    def write_raw(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Write JSON bytes as received on `key` at `log_time_ns` [ns]; publish time from the payload's timestamp.

        Payloads that do not decode are still written (the evidence is kept as received); they just get no
        publish time from their stamp (log time is used) and no frame transform.
        """
        self._before(log_time_ns)
        typ = self._type_of(key)
        part: _SatPose | _RobotPose | None = None
        if self.frame_transforms and typ in (m.SatelliteState, m.RobotState):
            try:  # one partial decode gives both the stamp and the pose
                part = cast(_SatPose | _RobotPose, codec.decode(payload, _SatPose if typ is m.SatelliteState
                                                                else _RobotPose))
            except Exception:  # whatever the payload does, it is kept as evidence, without a pose
                part = None
        pub = publish_time_ns
        if pub is None:
            if part is not None:
                pub = part.timestamp.to_ns()
            else:
                try:
                    stamp = codec.decode(payload, _Stamped).timestamp
                    pub = stamp.to_ns() if stamp is not None else log_time_ns
                except Exception:  # not decodable (nested, over the caps, ...): log time
                    pub = log_time_ns
        self._add(self._channel(key, typ), payload, log_time_ns, pub)
        if part is not None:
            self._write_tf(part, log_time_ns)
        self._after(log_time_ns)

    def write_msg(self, key: str, msg: msgspec.Struct, log_time_ns: int) -> None:
        """Write a typed message (simulation); publish time = `msg.timestamp` (log time if it has none)."""
        self._before(log_time_ns)
        typ = self._type_of(key) or type(msg)
        stamp = getattr(msg, "timestamp", None)
        pub = stamp.to_ns() if isinstance(stamp, m.Time) else log_time_ns
        self._add(self._channel(key, typ), codec.encode(msg), log_time_ns, pub)
        if self.frame_transforms and isinstance(msg, m.SatelliteState | m.RobotState):
            self._write_tf(msg, log_time_ns)
        self._after(log_time_ns)

    def _write_tf(self, msg: Any, log_time_ns: int) -> None:
        p = self.keys.prefix
        if hasattr(msg, "pose"):  # satellite: desired pose from the ODS
            key, child, pose = f"{p}/tf/sat/{msg.sat_id}", f"sat/{msg.sat_id}", msg.pose
        else:  # robot: actual TCP (= mockup COM) in R
            child = f"com/{msg.sat_id}" if msg.sat_id else f"tcp/{msg.robot_id}"
            key, pose = f"{p}/tf/robot/{msg.robot_id}/tcp", msg.tcp_R
        tf = _tf(msg.timestamp, "R", child, pose)
        self._add(self._channel(key, m.FrameTransform), codec.encode(tf), log_time_ns, msg.timestamp.to_ns())

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Add a metadata record (to the current part; e.g. `orbitemu.simulate_metrics` at the end of a run)."""
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        rec = {str(k): str(v) for k, v in data.items()}
        self._metadata[name] = rec
        self._writer.add_metadata(name, rec)

    # ---- crash safety -----------------------------------------------------------------------------------------
    def _flush_chunk(self) -> None:
        self._writer.flush()  # closes the chunk (with its message index) and flushes the stream
        if self._syncer is not None:
            self._syncer.request(self._file.fileno())
        self._chunk_bytes = 0
        self._chunk_t0 = None
        self._chunk_channels.clear()

    def flush_if_due(self, now_ns: int) -> bool:
        """Close the open chunk if its first message is older than `max_chunk_age_s` at `now_ns` (log-time clock).

        The recorder calls this every tick so an idle chunk does not wait for the next message.
        """
        if self._chunk_t0 is not None and now_ns - self._chunk_t0 >= self.max_chunk_age_ns:
            self._flush_chunk()
            return True
        return False

    def close(self) -> None:
        """Finish the file (summary, indexes, footer). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._close_part()
        if self._syncer is not None:
            self._syncer.stop()

    @property
    def closed(self) -> bool:
        """True after `close`."""
        return self._closed

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
