"""Recovery of an mcap file cut short (recorder killed with SIGKILL, machine crash).

Such a file has no summary, footer or closing magic, and the standard reader cannot open it (docs/stack_facts.md). Every
chunk the writer closed is complete on disk (the writer flushes after each chunk, `max_chunk_age_s` apart at
most), so everything up to the last complete chunk is readable with the low-level `StreamReader`: `scan` yields
those records, `recover` rewrites them into a new valid file. Reading (`services.recorder.reading`), review and
replay use `scan` automatically with a warning; `orbitemu review --recover RUN.mcap` writes the repaired files.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

log = logging.getLogger("orbitemu.recorder")

Record = Schema | Channel | Message | Attachment | Metadata


@dataclass
class ScanReport:
    """What a scan found: complete or not, how many records, where the readable part ends."""

    path: Path
    complete: bool = False
    messages: int = 0
    chunks: int = 0
    bad_chunks: int = 0
    last_log_time_ns: int = 0
    readable_bytes: int = 0
    file_bytes: int = 0
    error: str = ""
    records: list[Record] = field(default_factory=list, repr=False)

    @property
    def lost_bytes(self) -> int:
        """Bytes after the last complete record (the cut-off tail) [B]."""
        return max(0, self.file_bytes - self.readable_bytes)


def is_complete(path: str | Path) -> bool:
    """True if the standard reader opens the file and finds its summary (a properly closed recording)."""
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary() is not None
    except Exception:  # the reader raises McapError, struct.error, ValueError... on a bad file
        return False


class _Offset:
    """A file wrapper counting how far the reader got (to report where the readable part ends)."""

    def __init__(self, f):
        self._f = f

    def read(self, n: int = -1) -> bytes:
        return self._f.read(n)

    def tell(self) -> int:
        return self._f.tell()


def iter_records(path: str | Path, report: ScanReport | None = None) -> Iterator[Record]:
    """Every complete schema, channel, message, attachment and metadata record of a possibly truncated file.

    Stops quietly at the first incomplete record (the cut-off tail); a chunk that does not decompress or fails
    its CRC is skipped and counted. `report` (if given) is filled in as the scan goes.
    """
    rep = report or ScanReport(Path(path))
    rep.file_bytes = os.path.getsize(path)
    with open(path, "rb") as f:
        wrapped = _Offset(f)
        reader = StreamReader(wrapped, emit_chunks=True)  # type: ignore[arg-type]
        it = reader.records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except Exception as err:  # EndOfFile, struct.error, decompression of a partial record...
                rep.error = f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
                break
            rep.readable_bytes = wrapped.tell()
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as err:
                    rep.bad_chunks += 1
                    log.warning("skipping a corrupt chunk", extra={"file": str(path), "error": str(err)})
                    continue
                rep.chunks += 1
                for r in inner:
                    if isinstance(r, Message):
                        rep.messages += 1
                        rep.last_log_time_ns = max(rep.last_log_time_ns, r.log_time)
                    yield r  # type: ignore[misc]
            elif isinstance(rec, Message):
                rep.messages += 1
                rep.last_log_time_ns = max(rep.last_log_time_ns, rec.log_time)
                yield rec
            elif isinstance(rec, Schema | Channel | Attachment | Metadata):
                yield rec
            elif isinstance(rec, DataEnd | Footer):
                rep.complete = isinstance(rec, Footer) or rep.complete
        if rep.complete:
            rep.readable_bytes = rep.file_bytes


def scan(path: str | Path, keep_records: bool = True) -> ScanReport:
    """Scan a file (see `iter_records`); the records are kept in `report.records` unless told not to."""
    rep = ScanReport(Path(path))
    for rec in iter_records(path, rep):
        if keep_records:
            rep.records.append(rec)
    return rep


def default_recovered_path(path: str | Path) -> Path:
    """`run.mcap` → `run.recovered.mcap`."""
    p = Path(path)
    return p.with_name(f"{p.stem}.recovered{p.suffix or '.mcap'}")


def recover(path: str | Path, out: str | Path | None = None, *, in_place: bool = False,
            overwrite: bool = False) -> ScanReport:
    """Rewrite every complete record of `path` into a new valid mcap file; returns the scan report.

    `out` defaults to `run.recovered.mcap`. With `in_place`, the original is kept as `run.mcap.truncated` and
    the repaired file takes its name (so the split-part chain `run.mcap`, `run.001.mcap`... stays intact).
    """
    src = Path(path)
    if in_place:
        target = src
        backup = src.with_name(src.name + ".truncated")
        if backup.exists() and not overwrite:
            raise FileExistsError(f"{backup}: exists (pass overwrite=True to replace it)")
    else:
        target = Path(out) if out else default_recovered_path(src)
        if target.exists() and not overwrite:
            raise FileExistsError(f"{target}: exists (pass overwrite=True / --overwrite to replace it)")
    rep = ScanReport(src)
    tmp = target.with_name(target.name + ".tmp")
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="orbitemu-recover")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for rec in iter_records(src, rep):
            if isinstance(rec, Schema):
                if rec.id not in schema_ids:
                    schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                if rec.id not in channel_ids:
                    channel_ids[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                             schema_ids.get(rec.schema_id, 0), rec.metadata)
            elif isinstance(rec, Message):
                cid = channel_ids.get(rec.channel_id)
                if cid is not None:
                    w.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, rec.metadata)
        w.add_metadata("orbitemu.recovery", {
            "source": src.name, "complete": str(rep.complete), "messages": str(rep.messages),
            "chunks": str(rep.chunks), "bad_chunks": str(rep.bad_chunks), "lost_bytes": str(rep.lost_bytes),
            "last_log_time_ns": str(rep.last_log_time_ns), "error": rep.error})
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    if in_place:
        os.replace(src, src.with_name(src.name + ".truncated"))
    os.replace(tmp, target)
    log.info("recovered", extra={"source": str(src), "out": str(target), "messages": rep.messages,
                                 "lost_bytes": rep.lost_bytes})
    return rep
