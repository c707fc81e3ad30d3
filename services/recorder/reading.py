"""Read a recording (live or simulated, split or not, closed or cut short) into tidy numpy arrays per channel.

`load_recording("run.mcap")` reads every part (`run.mcap`, `run.001.mcap`, ...); a part that was cut short
(recorder killed) is read through `services.recorder.recover.scan` with a warning. Messages are decoded into
their typed structs (`services.interfaces.messages`) from the channel's schema name. `Recording.metrics_inputs()`
turns the channels into `services.recorder.metrics.MetricsInputs`; `inputs_from_messages` does the same for
in-memory messages (the simulation), so both compute identical metrics.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np
from mcap.records import Attachment, Channel, Message, Metadata, Schema

from services.interfaces import codec
from services.interfaces import messages as m
from services.interfaces.tomlconfig import ConfigError
from services.recorder import metrics as mt
from services.recorder.metrics import _origin, inputs_from_messages
from services.recorder.recover import ScanReport, is_complete, iter_records
from services.recorder.writer import RECORDING_METADATA, SCENARIO_ATTACHMENT, recording_parts

if TYPE_CHECKING:
    from services.plan import RunPlan

log = logging.getLogger("orbitemu.recorder")

#: Schema name → message type (every published type).
TYPES_BY_SCHEMA: dict[str, type[msgspec.Struct]] = {codec.schema_name(t): t for t in m.ALL_MESSAGES}


class RecordingTruncatedWarning(UserWarning):
    """A recording part was cut short and read through recovery (the tail after the last chunk is lost)."""


def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    """Nested dicts/lists → flat `a.b.0` keys (for tidy tables and CSV)."""
    out: dict[str, Any] = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            out.update(flatten(v, f"{prefix}.{i}" if prefix else str(i)))
    else:
        out[prefix or "value"] = obj
    return out


@dataclass
class ChannelData:
    """One channel: its key, schema, log and publish times [ns] and the decoded messages (log-time order)."""

    key: str
    schema: str
    typ: type[msgspec.Struct] | None
    log_ns: np.ndarray
    publish_ns: np.ndarray
    messages: list[Any]
    rejected: int = 0

    def __len__(self) -> int:
        return len(self.messages)

    def table(self) -> dict[str, np.ndarray]:
        """Flattened columns (`log_time_ns`, `publish_time_ns`, then e.g. `pose.position.x`); missing values
        are None. Numeric columns are float/int arrays, the others object arrays."""
        rows = [flatten(msgspec.to_builtins(x) if isinstance(x, msgspec.Struct) else x) for x in self.messages]
        cols: dict[str, None] = {}
        for r in rows:
            cols.update(dict.fromkeys(r))
        out: dict[str, np.ndarray] = {"log_time_ns": self.log_ns, "publish_time_ns": self.publish_ns}
        for c in cols:
            vals = [r.get(c) for r in rows]
            if all(isinstance(v, bool) for v in vals):
                out[c] = np.array(vals, dtype=bool)
            elif all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
                out[c] = np.array(vals, dtype=np.int64)
            elif all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals):
                out[c] = np.array(vals, dtype=float)
            else:
                out[c] = np.array(vals, dtype=object)
        return out


@dataclass
class Recording:
    """A whole recording in memory."""

    paths: list[Path]
    channels: dict[str, ChannelData]
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, tuple[str, bytes]] = field(default_factory=dict)
    truncated: list[ScanReport] = field(default_factory=list)
    t0_ns: int = 0

    @property
    def key_prefix(self) -> str:
        """The recording's Zenoh key prefix."""
        return self.metadata.get(RECORDING_METADATA, {}).get("key_prefix", "emu")

    def t_s(self, ns: np.ndarray) -> np.ndarray:
        """Nanosecond stamps → seconds since the recording's origin `t0_ns`."""
        return (np.asarray(ns, dtype=np.int64) - self.t0_ns) * 1e-9

    def of_type(self, typ: type[msgspec.Struct]) -> dict[str, ChannelData]:
        """The channels carrying `typ`, by key."""
        return {k: c for k, c in self.channels.items() if c.typ is typ}

    def plan(self) -> RunPlan | None:
        """The run plan of the attached scenario and lab (the lab the scenario names if none is attached), or
        None if no scenario is attached or it does not compile."""
        from services.plan import plan_from_texts

        lab_text = next((data.decode(errors="replace") for name, (_m, data) in self.attachments.items()
                         if name.startswith("lab/")), None)
        for name, (_media, data) in self.attachments.items():
            if name.startswith(SCENARIO_ATTACHMENT):
                try:
                    return plan_from_texts(data.decode(), lab_text, file=name)
                except (ConfigError, UnicodeDecodeError, ValueError, KeyError, FileNotFoundError) as err:
                    log.warning("attached scenario does not compile", extra={"error": str(err)})
        return None

    def metrics_inputs(self) -> mt.MetricsInputs:
        """Arrays for `services.recorder.metrics.compute_metrics`."""
        plan = self.plan()
        items = ((c.key, msg, int(ln)) for c in self.channels.values() if c.typ in _METRIC_TYPES
                 for msg, ln in zip(c.messages, c.log_ns, strict=True))
        expected = plan.expected_restitution if plan is not None else None
        return inputs_from_messages(items, t0_ns=self.t0_ns, expected_restitution=expected)


_METRIC_TYPES = (m.SatelliteState, m.RobotState, m.ContactWrench, m.ServiceStatus)


def _read_part(path: Path, channels: dict[str, dict[str, Any]], rec: Recording) -> None:
    complete = is_complete(path)
    report = ScanReport(path)
    schemas: dict[int, Schema] = {}
    chans: dict[int, Channel] = {}
    for r in iter_records(path, report):
        if isinstance(r, Schema):
            schemas[r.id] = r
        elif isinstance(r, Channel):
            chans[r.id] = r
        elif isinstance(r, Message):
            ch = chans.get(r.channel_id)
            if ch is None:
                continue
            slot = channels.get(ch.topic)
            if slot is None:
                sch = schemas.get(ch.schema_id)
                name = sch.name if sch is not None else ""
                slot = channels[ch.topic] = {"schema": name, "typ": TYPES_BY_SCHEMA.get(name), "log": [], "pub": [],
                                             "msgs": [], "rejected": 0}
            typ = slot["typ"]
            try:
                msg: Any = codec.decode(r.data, typ) if typ is not None else msgspec.json.decode(r.data)
            except (msgspec.DecodeError, msgspec.ValidationError):
                slot["rejected"] += 1
                continue
            slot["log"].append(r.log_time)
            slot["pub"].append(r.publish_time)
            slot["msgs"].append(msg)
        elif isinstance(r, Metadata):
            rec.metadata.setdefault(r.name, {}).update(r.metadata)
        elif isinstance(r, Attachment):
            rec.attachments[r.name] = (r.media_type, r.data)
    if not complete:
        rec.truncated.append(report)
        msg = (f"{path}: recording was cut short (recorder killed?); read {report.messages} messages from "
               f"{report.chunks} complete chunks, {report.lost_bytes} bytes of tail lost. "
               f"`orbitemu review --recover {path}` writes a repaired file.")
        warnings.warn(msg, RecordingTruncatedWarning, stacklevel=3)
        log.warning(msg)


def load_recording(path: str | Path) -> Recording:
    """Read every part of a recording (closed or cut short) into per-channel arrays."""
    parts = recording_parts(path)
    if not parts:
        raise FileNotFoundError(f"{path}: no such recording")
    rec = Recording(paths=parts, channels={})
    raw: dict[str, dict[str, Any]] = {}
    for p in parts:
        _read_part(p, raw, rec)
    for key, s in raw.items():
        log_ns = np.array(s["log"], dtype=np.int64)
        order = np.argsort(log_ns, kind="stable")
        rec.channels[key] = ChannelData(key, s["schema"], s["typ"], log_ns[order],
                                        np.array(s["pub"], dtype=np.int64)[order], [s["msgs"][i] for i in order],
                                        s["rejected"])
    rec.t0_ns = _origin((c.typ, c.messages) for c in rec.channels.values())
    return rec


def raw_messages(path: str | Path, exclude_tf: bool = True, key_prefix: str | None = None
                 ) -> list[tuple[int, str, bytes, int]]:
    """Every message of a recording as received: (log time [ns], key, payload bytes, publish time [ns]), in
    log-time order across parts; truncated parts are read through recovery. `exclude_tf` drops the
    recording-only `<prefix>/tf/**` channels (they never were on the bus)."""
    parts = recording_parts(path)
    if not parts:
        raise FileNotFoundError(f"{path}: no such recording")
    out: list[tuple[int, str, bytes, int]] = []
    for part in parts:
        topics: dict[int, str] = {}
        for r in iter_records(part):
            if isinstance(r, Channel):
                topics[r.id] = r.topic
            elif isinstance(r, Metadata) and r.name == RECORDING_METADATA and key_prefix is None:
                key_prefix = r.metadata.get("key_prefix", "emu")
            elif isinstance(r, Message) and r.channel_id in topics:
                out.append((r.log_time, topics[r.channel_id], r.data, r.publish_time))
    if exclude_tf:
        tf = f"{key_prefix or 'emu'}/tf/"
        out = [x for x in out if not x[1].startswith(tf)]
    out.sort(key=lambda x: x[0])
    return out


__all__ = ["ChannelData", "Recording", "RecordingTruncatedWarning", "flatten", "inputs_from_messages",
           "load_recording", "raw_messages"]
