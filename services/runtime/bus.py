"""The message bus a node talks through: `ZenohBus` live (services.runtime.zenoh_bus), `LocalBus` in simulation.

Nodes only see this interface, so the same node code runs in the live distributed mode and in the
deterministic in-process simulation. Subscriptions are *latest-value holders* or bounded inboxes: the
transport callback only decodes and hands over; all work happens on the node's own thread.
Queries are served on the node's thread too (`poll_queries`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, Generic, Protocol, TypeVar

import msgspec

from services.interfaces import codec
from services.runtime.clock import Clock

T = TypeVar("T", bound=msgspec.Struct)
R = TypeVar("R", bound=msgspec.Struct)
log = logging.getLogger("orbitemu.bus")


class Rejections:
    """Counts refused inputs per key with the last reason, and logs every distinct reason once, then counts.

    Shared by every subscription and queryable of one bus (and by node-level checks on decoded values), so a
    service's `ServiceStatus` reports them all (`StatusPublisher`). Thread-safe: transport callbacks count too.
    """

    #: Keys counted separately; beyond, rejections are counted under "other" (a flood of keys stays bounded).
    MAX_KEYS = 64
    #: Distinct reasons logged in full; beyond, they are only counted.
    MAX_REASONS = 256
    #: Least time between two "rejections so far" count lines in the log [s].
    COUNT_LOG_PERIOD_S = 10.0

    def __init__(self, logger: logging.Logger | None = None) -> None:
        self.by_key: dict[str, int] = {}
        self.total = 0
        self.last_reason = ""
        self.last_key = ""
        self._reasons: set[tuple[str, str]] = set()
        self._lock = threading.Lock()
        self._log = logger or log
        self._logged_total = 0
        self._next_count_log = 0.0

    def note(self, key: str, reason: str) -> None:
        """Count one refused input on `key` (a payload, a request or a decoded value) and why."""
        reason = reason[:300]
        with self._lock:
            k = key if (key in self.by_key or len(self.by_key) < self.MAX_KEYS) else "other"
            self.by_key[k] = self.by_key.get(k, 0) + 1
            self.total += 1
            self.last_reason, self.last_key = reason, key
            kind = (k, _reason_kind(reason))
            first = kind not in self._reasons and len(self._reasons) < self.MAX_REASONS
            if first:
                self._reasons.add(kind)
        if first:
            self._log.warning("rejected input on %s: %s", key, reason,
                              extra={"key": key, "reason": reason, "rejected_on_key": self.by_key[k]})

    def log_counts(self) -> None:
        """Log the counts if some rejections were not logged yet (at most every `COUNT_LOG_PERIOD_S`)."""
        now = time.monotonic()
        if self.total == self._logged_total or now < self._next_count_log:
            return
        self._next_count_log = now + self.COUNT_LOG_PERIOD_S
        with self._lock:
            counts = dict(self.by_key)
            self._logged_total = self.total
        self._log.warning("rejected inputs so far: %d", self._logged_total,
                          extra={"rejected": ",".join(f"{k}={v}" for k, v in counts.items()),
                                 "last_reason": self.last_reason})

    def details(self) -> dict[str, int | str]:
        """Status details: `rejected` total, `rejected:<key>` per key, `rejected_last_reason` (and its key)."""
        with self._lock:
            out: dict[str, int | str] = {"rejected": self.total}
            out.update({f"rejected:{k}": v for k, v in self.by_key.items()})
            if self.total:
                out["rejected_last_reason"] = self.last_reason
                out["rejected_last_key"] = self.last_key
        return out


def _reason_kind(reason: str) -> str:
    """What makes two reasons "the same" for the log: the text without its numbers and field paths."""
    head = reason.split(" - at ", 1)[0]
    return "".join("#" if c.isdigit() else c for c in head)[:120]


def describe(err: BaseException) -> str:
    """A one-line reason for a refused input (exception type and message)."""
    text = str(err).strip() or type(err).__name__
    return text if isinstance(err, msgspec.DecodeError | msgspec.ValidationError) else f"{type(err).__name__}: {text}"


class Received(Generic[T]):
    """A decoded message with its key and receive time [ns, the bus clock] (read-only by convention; a plain
    slotted class because one is made per delivered message)."""

    __slots__ = ("key", "msg", "recv_ns")

    def __init__(self, key: str, msg: T, recv_ns: int) -> None:
        self.key, self.msg, self.recv_ns = key, msg, recv_ns

    def __repr__(self) -> str:
        return f"Received(key={self.key!r}, msg={self.msg!r}, recv_ns={self.recv_ns!r})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Received):
            return NotImplemented
        return (self.key, self.msg, self.recv_ns) == (other.key, other.msg, other.recv_ns)

    def __hash__(self) -> int:
        return hash((self.key, self.msg, self.recv_ns))


class Latest(Generic[T]):
    """Holds the newest message of one subscription (thread-safe by single reference assignment)."""

    def __init__(self, typ: type[T]) -> None:
        self.typ = typ
        self._item: Received[T] | None = None
        self.count = 0
        self.rejected = 0
        self._seen = 0
        #: Set after every delivery (live event-driven loops wait on it; None = nobody waits).
        self.notify: threading.Event | None = None
        #: Where refused payloads are counted (the bus's; None = only `rejected`).
        self.rejections: Rejections | None = None
        #: Optional check of a decoded message at its receipt, `validate(msg, recv_ns) -> reason` ("" = keep):
        #: a refused message is counted and never replaces the value held (e.g. an implausible stamp).
        self.validate: Callable[[T, int], str] | None = None

    def _refused(self, key: str, msg: T, recv_ns: int) -> bool:
        try:
            reason = self.validate(msg, recv_ns) if self.validate is not None else ""
        except Exception as err:  # a failing check refuses, it never lets the message through
            reason = f"check failed: {describe(err)}"
        if not reason:
            return False
        self.rejected += 1
        if self.rejections is not None:
            self.rejections.note(key, f"{self.typ.__name__}: {reason}")
        return True

    def offer(self, key: str, payload: bytes, recv_ns: int) -> None:
        """Transport side: decode and keep (any failure is counted, never raised: it runs on the transport's
        thread, an exception there would be lost or kill the callback)."""
        try:
            msg = codec.decode(payload, self.typ)
        except Exception as err:  # every input failure is counted, none may escape
            self.rejected += 1
            if self.rejections is not None:
                self.rejections.note(key, f"{self.typ.__name__}: {describe(err)}")
            elif self.rejected in (1, 10, 100, 1000):
                log.warning("rejected malformed %s on %s (%d so far): %s", self.typ.__name__, key, self.rejected, err)
            return
        if self.validate is not None and self._refused(key, msg, recv_ns):
            return
        self._item = Received(key, msg, recv_ns)
        self.count += 1
        if self.notify is not None:
            self.notify.set()

    def put_local(self, key: str, msg: T, recv_ns: int) -> None:
        """In-process side: keep an already-typed message (no serialisation)."""
        if self.validate is not None and self._refused(key, msg, recv_ns):
            return
        self._item = Received(key, msg, recv_ns)
        self.count += 1
        if self.notify is not None:
            self.notify.set()

    def get(self) -> Received[T] | None:
        """The newest message, or None if nothing arrived yet."""
        return self._item

    def take_new(self) -> Received[T] | None:
        """The newest message if it arrived since the last `take_new`, else None."""
        n = self.count
        if n == self._seen:
            return None
        self._seen = n
        return self._item


class Inbox(Generic[T]):
    """A bounded FIFO of messages (oldest dropped and counted when full)."""

    def __init__(self, typ: type[T], maxlen: int = 256) -> None:
        self.typ = typ
        self.maxlen = maxlen
        self._q: deque[Received[T]] = deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self.dropped = 0
        self.rejected = 0
        #: The newest message ever received (kept across drains), for readiness checks.
        self.last: Received[T] | None = None
        #: Set after every delivery (live event-driven loops wait on it; None = nobody waits).
        self.notify: threading.Event | None = None
        #: Where refused payloads are counted (the bus's; None = only `rejected`).
        self.rejections: Rejections | None = None

    def offer(self, key: str, payload: bytes, recv_ns: int) -> None:
        """Transport side: decode and append (any failure counted, never raised)."""
        try:
            msg = codec.decode(payload, self.typ)
        except Exception as err:  # every input failure is counted, none may escape
            self.rejected += 1
            if self.rejections is not None:
                self.rejections.note(key, f"{self.typ.__name__}: {describe(err)}")
            elif self.rejected in (1, 10, 100, 1000):
                log.warning("rejected malformed %s on %s (%d so far): %s", self.typ.__name__, key, self.rejected, err)
            return
        self.put_local(key, msg, recv_ns)

    def put_local(self, key: str, msg: T, recv_ns: int) -> None:
        """Append a typed message."""
        with self._lock:
            if len(self._q) == self._q.maxlen:
                self.dropped += 1
            rec = Received(key, msg, recv_ns)
            self._q.append(rec)
            self.last = rec
        if self.notify is not None:
            self.notify.set()

    def get(self) -> Received[T] | None:
        """The newest message ever received (drained or not), like `Latest.get`: one subscription can serve
        both a FIFO consumer and a latest-value reader."""
        return self.last

    def drain(self) -> list[Received[T]]:
        """Every message received since the last drain, oldest first."""
        with self._lock:
            items = list(self._q)
            self._q.clear()
        return items


class Publisher(Protocol):
    """Sends one message type on one key."""

    @property
    def matching(self) -> bool:
        """True while some subscriber (or recording tap) would receive what is put: a node may skip building a
        message nobody receives."""
        ...

    def put(self, msg: msgspec.Struct) -> None:
        """Publish a message."""
        ...


class Bus(Protocol):
    """What a node may do with the outside world."""

    clock: Clock
    #: Refused inputs of this process (payloads, requests, implausible values), reported in its status.
    rejections: Rejections

    def publisher(self, key: str) -> Publisher:
        """A publisher on `key`."""
        ...

    def latest(self, key: str, typ: type[T]) -> Latest[T]:
        """A latest-value subscription on `key` (may be a pattern)."""
        ...

    def inbox(self, key: str, typ: type[T], maxlen: int = 256) -> Inbox[T]:
        """A FIFO subscription on `key` (may be a pattern)."""
        ...

    def queryable(self, key: str, req_type: type[T], handler: Callable[[T], msgspec.Struct | Future[Any]],
                  reject: Callable[[str], msgspec.Struct] | None = None) -> None:
        """Serve queries on `key`; `handler` runs on the node thread from `poll_queries`. `reject(reason)` makes
        the typed reply to a request that cannot be decoded or is out of bounds (None: an error reply)."""
        ...

    def poll_queries(self) -> int:
        """Serve pending queries now (node thread); returns how many were served."""
        ...

    def alive_peers(self) -> set[tuple[str, str]] | None:
        """(service, id) of every live liveliness token, or None if liveliness is not tracked."""
        ...


class LocalPublisher:
    """In-process publisher: delivers typed messages synchronously to every matching local subscription."""

    def __init__(self, bus: LocalBus, key: str) -> None:
        self._bus, self.key = bus, key
        self._holders: list[Latest | Inbox] | None = None
        self._generation = -1

    @property
    def matching(self) -> bool:
        """A local subscription or a tap exists for this key."""
        bus = self._bus
        self._rematch()
        return bool(self._holders) or bool(bus.taps)

    def _rematch(self) -> None:
        bus = self._bus
        if self._generation != bus._generation:  # a subscription was added since: match again
            self._holders = bus._holders_for(self.key)
            self._generation = bus._generation

    def put(self, msg: msgspec.Struct) -> None:
        """Deliver to subscribers and to the bus taps (the simulation's recorder)."""
        bus = self._bus
        self._rematch()
        now = bus.clock.now_ns()
        key = self.key
        for h in self._holders:  # type: ignore[union-attr]
            h.put_local(key, msg, now)
        for tap in bus.taps:
            tap(key, msg, now)


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh-style match of a concrete key against a pattern with `*` (one chunk) and `**` (any chunks)."""
    p, k = pattern.split("/"), key.split("/")

    def rec(i: int, j: int) -> bool:
        if i == len(p):
            return j == len(k)
        if p[i] == "**":
            return any(rec(i + 1, jj) for jj in range(j, len(k) + 1))
        if j == len(k):
            return False
        return (p[i] == "*" or p[i] == k[j]) and rec(i + 1, j + 1)

    return rec(0, 0)


class LocalBus:
    """The deterministic in-process bus of `orbitemu simulate`: synchronous delivery, no serialisation loss.

    Messages are delivered in publish order. `taps` see every message (key, msg, time) — the simulation's
    recorder hangs there. Queries are direct calls.
    """

    def __init__(self, clock: Clock) -> None:
        self.clock = clock
        self._subs: list[tuple[str, Latest | Inbox]] = []
        self._handlers: dict[str, tuple[type, Callable]] = {}
        self.taps: list[Callable[[str, msgspec.Struct, int], None]] = []
        self._match_cache: dict[str, list[Latest | Inbox]] = {}
        self._generation = 0  # bumped on every new subscription (publishers re-match then)
        self.rejections = Rejections()

    def publisher(self, key: str) -> LocalPublisher:
        """A publisher on a concrete key."""
        return LocalPublisher(self, key)

    def _add(self, key: str, holder: Latest | Inbox) -> None:
        holder.rejections = self.rejections
        self._subs.append((key, holder))
        self._match_cache.clear()
        self._generation += 1

    def latest(self, key: str, typ: type[T]) -> Latest[T]:
        """A latest-value subscription."""
        h: Latest[T] = Latest(typ)
        self._add(key, h)
        return h

    def inbox(self, key: str, typ: type[T], maxlen: int = 256) -> Inbox[T]:
        """A FIFO subscription."""
        h: Inbox[T] = Inbox(typ, maxlen)
        self._add(key, h)
        return h

    def _holders_for(self, key: str) -> list[Latest | Inbox]:
        holders = self._match_cache.get(key)
        if holders is None:
            holders = [h for pat, h in self._subs if key_matches(pat, key)]
            self._match_cache[key] = holders
        return holders

    def deliver(self, key: str, msg: msgspec.Struct) -> None:
        """Hand a message to every matching subscription and tap."""
        now = self.clock.now_ns()
        for h in self._holders_for(key):
            h.put_local(key, msg, now)
        for tap in self.taps:
            tap(key, msg, now)

    def queryable(self, key: str, req_type: type[T], handler: Callable[[T], msgspec.Struct | Future[Any]],
                  reject: Callable[[str], msgspec.Struct] | None = None) -> None:
        """Register a handler callable through `query` (typed requests in-process: nothing to reject)."""
        self._handlers[key] = (req_type, handler)

    def poll_queries(self) -> int:
        """Nothing is pending in-process: queries are direct calls."""
        return 0

    def query(self, key: str, req: msgspec.Struct) -> msgspec.Struct:
        """Call the handler registered on `key` directly."""
        if key not in self._handlers:
            raise KeyError(f"no queryable on {key!r}")
        reply = self._handlers[key][1](req)
        return reply.result() if isinstance(reply, Future) else reply  # (in-process nothing defers: done)

    def alive_peers(self) -> set[tuple[str, str]] | None:
        """In-process every node is alive by construction."""
        return None
