"""`orbitemu recorder`: every key under the prefix to mcap (one channel per key), Foxglove-readable, crash-safe.

The Zenoh callback only appends (key, payload, receive time) to a queue; the node thread drains it each tick into
the `RecordingWriter` (services.recorder.writer) and closes chunks older than `--chunk-s`, so a SIGKILL loses at
most that much (see docs/recording.md for the measured numbers and `services.recorder.recover`).

Options (flags override the `[options]` table of `--config`): `out`, `overwrite`, `include` / `exclude` (lists
of key patterns with `*` and `**`), `split_mb`, `split_s`, `chunk_s`, `chunk_kb`, `compression`, `fsync`,
`rate_hz`, `queue_max`.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from services.interfaces import codec
from services.interfaces.lab import resolve_lab_path
from services.plan import load_plan
from services.recorder.writer import COMPRESSIONS, RecordingWriter, attachments_for
from services.runtime.bus import Rejections, describe, key_matches
from services.runtime.service import Node, ServiceConfig, run_node_service
from services.runtime.zenoh_bus import ZenohBus

log = logging.getLogger("orbitemu.recorder")

#: Node tick rate [Hz]: how often the queue is drained into the file.
DEFAULT_RATE_HZ = 50.0
#: Queue bound [messages]; beyond it the oldest are dropped and counted (≈ 20 s at 5,000 msg/s).
DEFAULT_QUEUE_MAX = 100_000
#: Oldest a chunk may get before it is closed, flushed and fsynced [s]. A SIGKILL loses the open chunk and what is
#: still queued (≤ one drain period, 1/DEFAULT_RATE_HZ = 0.02 s): 0.05 + 0.02 = 0.07 s, leaving 30 ms of a 0.1 s
#: bound (issue 14) for a tick that runs late on a loaded machine (0.08 s left none: 0.12 s lost once, measured in
#: docs/recording.md). The writer's own default (1 s) stays for `simulate`, whose chunks fill by size first.
DEFAULT_CHUNK_S = 0.05
#: A service counts as heard (`RecorderNode.sources`) while its status arrived this recently [s].
SOURCE_FRESH_S = 2.0
#: Longest one drain may write before the tick ends [s] (the rest waits in the queue for the next tick).
DRAIN_BUDGET_S = 0.05


class RecorderNode(Node):
    """Drains received samples into a `RecordingWriter`; applies include/exclude key patterns."""

    service = "recorder"

    def __init__(self, writer: RecordingWriter, include: list[str], exclude: list[str], ident: str = "recorder",
                 rate_hz: float = DEFAULT_RATE_HZ, queue_max: int = DEFAULT_QUEUE_MAX,
                 clock_ns: Any = time.time_ns) -> None:
        self.writer = writer
        self.include, self.exclude = list(include), list(exclude)
        self.ident, self.rate_hz = ident, rate_hz
        self._q: deque[tuple[str, bytes, int]] = deque()
        self._queue_max = queue_max
        self._clock_ns = clock_ns
        self._lock = threading.Lock()
        self._decision: dict[str, bool] = {}
        self.received = 0
        self.written = 0
        self.dropped = 0
        self.filtered = 0
        self.errors = 0
        self.oversized = 0
        self.malformed = 0
        self._types: dict[str, type | None] = {}
        #: status key -> its newest receive time [ns]: the services this recorder hears (`sources`)
        self._status_prefix = f"{writer.keys.prefix}/status/"
        self._status_seen: dict[str, int] = {}
        #: Where refused samples are counted (the bus's, set by `make_recorder`; None = only the counters).
        self.rejections: Rejections | None = None

    def wanted(self, key: str) -> bool:
        """Whether a key passes the include/exclude patterns (cached per key)."""
        ok = self._decision.get(key)
        if ok is None:
            ok = any(key_matches(p, key) for p in self.include) and not any(key_matches(p, key) for p in self.exclude)
            self._decision[key] = ok
        return ok

    def on_sample(self, key: str, payload: bytes, recv_ns: int) -> None:
        """Transport callback: hand over only (never blocks on the file). A payload over the transport cap is
        not queued (it would only hold memory), it is counted."""
        self.received += 1
        if len(payload) > codec.MAX_PAYLOAD_BYTES:
            self.oversized += 1
            if self.rejections is not None:
                self.rejections.note(key, f"payload of {len(payload)} bytes exceeds {codec.MAX_PAYLOAD_BYTES}")
            return
        if len(self._q) >= self._queue_max:
            with self._lock:
                self._q.popleft()
                self.dropped += 1
        self._q.append((key, payload, recv_ns))

    def drain(self) -> int:
        """Write what was queued when called; returns how many samples were written. Bounded by the queue's length
        at the start: with samples arriving faster than they are written, `while q` never returned — the tick never
        ended, no chunk was closed by age and no status went out (seen on a loaded machine: ticks of 10 s)."""
        n = 0
        q = self._q
        w = self.writer
        deadline = time.perf_counter() + DRAIN_BUDGET_S
        for i in range(len(q)):
            if i & 63 == 63 and time.perf_counter() > deadline:
                break  # the rest next tick: the loop stays live (age-closed chunks, status) when it falls behind
            try:
                key, payload, recv_ns = q.popleft()
            except IndexError:
                break
            if key.startswith(self._status_prefix) and (key in self._status_seen or len(self._status_seen) < 256):
                self._status_seen[key] = recv_ns
            if not self.wanted(key):
                self.filtered += 1
                continue
            try:
                w.write_raw(key, payload, recv_ns)
                n += 1
                self._check(key, payload)
            except Exception as err:  # one sample's failure never stops the recording
                self.errors += 1
                if self.errors in (1, 10, 100, 1000):
                    log.error("write failed", extra={"key": key, "error": str(err), "errors": self.errors})
        self.written += n
        return n

    def _check(self, key: str, payload: bytes) -> None:
        """Count a recorded sample that does not decode as its key's message type (it is kept as evidence)."""
        if key in self._types:
            typ = self._types[key]
        else:
            typ = self._types[key] = self.writer.keys.message_type(key) if len(self._types) < 4096 else None
        if typ is None:
            return
        try:
            codec.decode(payload, typ)
        except Exception as err:
            self.malformed += 1
            if self.rejections is not None:
                self.rejections.note(key, f"recorded as received, not a valid {typ.__name__}: {describe(err)}")

    def tick(self, now_ns: int) -> None:
        """Drain the queue, then close the chunk if it is older than the configured age."""
        self.drain()
        self.writer.flush_if_due(self._clock_ns())

    def status(self) -> tuple[str, str, dict[str, float | int | str | bool]]:
        """Counters for the periodic status."""
        return "recording", str(self.writer.parts[-1]), {
            "received": self.received, "written": self.written, "dropped": self.dropped, "filtered": self.filtered,
            "errors": self.errors, "queued": len(self._q), "parts": len(self.writer.parts),
            "oversized": self.oversized, "malformed": self.malformed, "clamped_times": self.writer.clamped_times,
            "lag_s": round(self.lag_s(), 4), "keys": len(self._types), "sources": self.sources(),
        }

    def sources(self) -> str:
        """The services this recorder receives from now ("service/id,…", sorted, at most 64): those whose periodic
        status (every 0.5 s) arrived in the last SOURCE_FRESH_S, recorded or filtered. A recorded run starts only
        once the recorder hears every service of the scenario (`OdsNode.recorder_gaps`): Zenoh's links between
        processes that start together can take seconds to form on a loaded machine, and a run started earlier
        misses its start in the recording."""
        now = self._clock_ns()
        fresh = [k for k, t in self._status_seen.items() if now - t <= SOURCE_FRESH_S * 1e9]
        return ",".join(sorted(k[len(self._status_prefix):] for k in fresh)[:64])

    def lag_s(self) -> float:
        """How long the oldest queued sample has waited [s] (0 when the recorder keeps up): what a kill loses on
        top of the open chunk."""
        try:
            return max(0.0, (self._clock_ns() - self._q[0][2]) * 1e-9)
        except IndexError:
            return 0.0

    def close(self) -> None:
        """Write what is left and finish the file."""
        while self._q:  # everything queued, in budget-sized drains (stop if one makes no progress)
            before = len(self._q)
            self.drain()
            if len(self._q) >= before:
                break
        self.writer.close()
        log.info("recording closed", extra={"files": ",".join(str(p) for p in self.writer.parts),
                                            "messages": self.writer.message_count, "dropped": self.dropped})


def add_recorder_args(p: argparse.ArgumentParser) -> None:
    """The recorder's own flags."""
    g = p.add_argument_group("recording")
    g.add_argument("--out", default="", metavar="FILE.mcap", help="output file (default run-<UTC time>.mcap)")
    g.add_argument("--overwrite", action="store_true", default=None, help="replace an existing recording")
    g.add_argument("--include", action="append", default=None, metavar="PATTERN",
                   help="record keys matching this pattern (repeatable; default <prefix>/**)")
    g.add_argument("--exclude", action="append", default=None, metavar="PATTERN",
                   help="do not record keys matching this pattern (repeatable)")
    g.add_argument("--split-mb", type=float, default=None, help="start a new file every N MB")
    g.add_argument("--split-s", type=float, default=None, help="start a new file every N s")
    g.add_argument("--chunk-s", type=float, default=None,
                   help=f"close a chunk at most this old [s] (what a crash can lose; default {DEFAULT_CHUNK_S:g})")
    g.add_argument("--chunk-kb", type=float, default=None, help="chunk size [KiB] (default 256)")
    g.add_argument("--compression", choices=sorted(COMPRESSIONS), default=None, help="chunk compression (zstd)")
    g.add_argument("--no-fsync", dest="fsync", action="store_false", default=None,
                   help="do not fsync after each chunk (only process crashes are then covered)")
    g.add_argument("--rate-hz", type=float, default=None, help=f"drain rate [Hz] (default {DEFAULT_RATE_HZ:g})")


_OPTION_KEYS = {"out", "overwrite", "include", "exclude", "split_mb", "split_s", "chunk_s", "chunk_kb",
                "compression", "fsync", "rate_hz", "queue_max"}


def _option(args: argparse.Namespace, opts: dict[str, Any], name: str, default: Any) -> Any:
    v = getattr(args, name, None)
    if v is not None:
        return v
    return opts.get(name, default)


def make_recorder(bus: ZenohBus, cfg: ServiceConfig, args: argparse.Namespace) -> RecorderNode:
    """Build the recorder node from config + flags and subscribe to the include patterns."""
    opts = dict(cfg.options)
    unknown = sorted(set(opts) - _OPTION_KEYS)
    if unknown:
        raise ValueError(f"[options]: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(sorted(_OPTION_KEYS))})")
    prefix = bus.keys.prefix
    out = _option(args, opts, "out", "") or time.strftime("run-%Y%m%d-%H%M%S.mcap", time.gmtime())
    scenario_path = lab_path = None
    if cfg.scenario:
        rec_plan = load_plan(cfg.scenario, cfg.lab).recorder  # the files as every block runs them
        scenario_path, lab_path = rec_plan.scenario_path, rec_plan.lab_path
    elif cfg.lab:
        lab_path = resolve_lab_path(cfg.lab)
    split_mb = _option(args, opts, "split_mb", None)
    chunk_kb = float(_option(args, opts, "chunk_kb", 256))
    try:
        writer = RecordingWriter(
            Path(out),
            overwrite=bool(_option(args, opts, "overwrite", False)),
            chunk_size=int(chunk_kb * 1024),
            max_chunk_age_s=float(_option(args, opts, "chunk_s", DEFAULT_CHUNK_S)),
            compression=str(_option(args, opts, "compression", "zstd")),
            split_bytes=int(float(split_mb) * 1e6) if split_mb else None,
            split_s=_option(args, opts, "split_s", None),
            key_prefix=prefix,
            attachments=attachments_for(scenario_path, lab_path),
            metadata={"orbitemu.recorder": {"scenario": str(scenario_path or ""), "lab": str(lab_path or "")}},
            fsync=bool(_option(args, opts, "fsync", True)),
        )
    except FileExistsError as err:
        raise ValueError(str(err)) from None
    node = RecorderNode(
        writer,
        include=list(_option(args, opts, "include", None) or [f"{prefix}/**"]),
        exclude=list(_option(args, opts, "exclude", None) or []),
        ident=cfg.id or "recorder",
        rate_hz=float(_option(args, opts, "rate_hz", DEFAULT_RATE_HZ)),
        queue_max=int(opts.get("queue_max", DEFAULT_QUEUE_MAX)),
        clock_ns=bus.clock.now_ns,
    )
    node.rejections = bus.rejections
    for pattern in node.include:  # overlapping include patterns would record a sample twice: keep them disjoint
        bus.raw_subscriber(pattern, node.on_sample)
    log.info("recording", extra={"out": out, "include": ",".join(node.include), "exclude": ",".join(node.exclude)})
    return node


def main(argv: list[str] | None = None) -> int:
    """`orbitemu recorder [--out FILE.mcap] [--scenario S] [--lab L] ...`."""
    return run_node_service("orbitemu recorder", "record every key to mcap (Foxglove-readable, crash-safe)",
                            "recorder", make_recorder, argv, needs_id=False, extra_args=add_recorder_args)
