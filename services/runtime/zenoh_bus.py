"""Zenoh session configuration and the live `ZenohBus` (docs/stack_facts.md: zenoh 1.x facts).

Safe by construction: peer mode, multicast scouting **off**, listening on loopback unless told otherwise, a
short lease so a hung peer is noticed within about a second, and quick reconnects.
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypedDict, TypeVar

import msgspec
import zenoh

from services.interfaces import codec
from services.interfaces.keys import Keys
from services.runtime.bus import Inbox, Latest, Rejections, describe
from services.runtime.clock import Clock, WallClock

T = TypeVar("T", bound=msgspec.Struct)
log = logging.getLogger("orbitemu.zenoh")

DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)


@dataclass(frozen=True)
class ZenohOptions:
    """Where a process listens and connects; an optional Zenoh JSON5 config file underneath."""

    #: () = not given: the config file's, else DEFAULT_LISTEN (loopback only)
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str = ""
    lease_ms: int = 1000
    mode: str = "peer"
    extra: dict[str, str] = field(default_factory=dict)
    #: This process's TLS identity (certificate whose common name is its access-control subject) and key;
    #: "" = as the config file says.
    tls_certificate: str = ""
    tls_private_key: str = ""


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """The Zenoh flags every orbitemu process accepts."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:0)")
    g.add_argument("--zenoh-config", default="", metavar="FILE.json5",
                   help="Zenoh configuration file in Zenoh's own JSON5 format (flags override it)")
    g.add_argument("--tls-certificate", default="", metavar="FILE.crt",
                   help="this process's TLS identity certificate (its common name is its access-control identity)")
    g.add_argument("--tls-key", default="", metavar="FILE.key", help="the private key of --tls-certificate")


def options_from_args(args: argparse.Namespace, base: ZenohOptions | None = None) -> ZenohOptions:
    """Merge CLI flags over a base (e.g. from the service's TOML config)."""
    base = base or ZenohOptions()
    return ZenohOptions(
        listen=tuple(args.listen) if args.listen else base.listen,
        connect=tuple(args.connect) if args.connect else base.connect,
        config_file=args.zenoh_config or base.config_file,
        lease_ms=base.lease_ms,
        mode=base.mode,
        tls_certificate=getattr(args, "tls_certificate", "") or base.tls_certificate,
        tls_private_key=getattr(args, "tls_key", "") or base.tls_private_key,
    )


def make_config(opts: ZenohOptions) -> zenoh.Config:
    """A Zenoh config. Without a file: our safe defaults (peer, loopback listener, no connects, 1 s lease, quick
    reconnects) with `opts` on top. With a file (`opts.config_file`), the file is used as written: our code
    only forces multicast scouting off (the one setting no orbitemu process may have, docs/stack_facts.md) and fills
    the settings the file leaves at Zenoh's built-in default; `opts.listen`/`opts.connect` given explicitly
    (flags or the service config) and a TLS identity replace the file's values."""
    builtin = zenoh.Config()
    if opts.config_file:
        path = Path(opts.config_file)
        if not path.exists():
            raise FileNotFoundError(f"--zenoh-config {path}: file not found")
        conf = zenoh.Config.from_file(str(path))
        explicit_listen, explicit_connect = bool(opts.listen), bool(opts.connect)
    else:
        conf = zenoh.Config()
        explicit_listen = explicit_connect = True

    def fill(key: str, value: str, override: bool = False) -> None:
        """Set `key` if `override`, or if the config holds Zenoh's built-in default there (= left out)."""
        if override or conf.get_json(key) == builtin.get_json(key):
            conf.insert_json5(key, value)

    conf.insert_json5("scouting/multicast/enabled", "false")
    fill("mode", json.dumps(opts.mode))
    fill("listen/endpoints", json.dumps(list(opts.listen or DEFAULT_LISTEN)), explicit_listen)
    fill("connect/endpoints", json.dumps(list(opts.connect)), explicit_connect)
    fill("transport/link/tx/lease", str(int(opts.lease_ms)))
    fill("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}))
    if opts.tls_certificate or opts.tls_private_key:
        for side in ("listen", "connect"):
            conf.insert_json5(f"transport/link/tls/{side}_certificate", json.dumps(opts.tls_certificate))
            conf.insert_json5(f"transport/link/tls/{side}_private_key", json.dumps(opts.tls_private_key))
    for k, v in opts.extra.items():
        conf.insert_json5(k, v)
    return conf


class ConfigEndpoints(TypedDict):
    """What a Zenoh config makes a process do on the network (`config_endpoints`)."""

    listen: list[str]
    connect: list[str]
    mode: str
    mtls: bool
    identity: str
    access_control: bool


def config_endpoints(conf: zenoh.Config) -> ConfigEndpoints:
    """What a process will listen on and connect to, and whether its links are authenticated (for its log)."""
    tls = json.loads(conf.get_json("transport/link/tls"))
    return ConfigEndpoints(
        listen=[str(e) for e in json.loads(conf.get_json("listen/endpoints"))],
        connect=[str(e) for e in json.loads(conf.get_json("connect/endpoints"))],
        mode=str(json.loads(conf.get_json("mode")) or "peer"),
        mtls=bool(tls.get("enable_mtls")),
        identity=str(tls.get("connect_certificate") or ""),
        access_control=bool(json.loads(conf.get_json("access_control/enabled"))),
    )


class ZenohPublisher:
    """Encodes and puts one message type on one key.

    Periodic streams use DROP congestion control without `express`: a slow or stalled subscriber (a dashboard
    tab, an overloaded recorder) can never block a control loop; measured here, DROP without express lost no
    message under CPU load (docs/stack_facts.md). Commands whose loss matters (the e-stop) use BLOCK.
    """

    def __init__(self, session: zenoh.Session, key: str, priority: zenoh.Priority, block: bool = False,
                 destination: zenoh.Locality | None = None) -> None:
        self._pub = session.declare_publisher(
            key,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP,
            priority=priority,
            allowed_destination=destination,
        )

        # Zenoh tells a publisher whether any subscriber matches its key: nothing is encoded for nobody.
        self._listener = self._pub.declare_matching_listener(self._on_matching)
        # (zenoh's stub types matching_status as bool; at runtime it is a MatchingStatus)
        self._matching = bool(self._pub.matching_status.matching)  # type: ignore[attr-defined]
        self.skipped = 0

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        self._matching = bool(status.matching)

    @property
    def matching(self) -> bool:
        """Some subscriber matches this key (Zenoh's matching status)."""
        return self._matching

    def put(self, msg: msgspec.Struct) -> None:
        """Publish (skipped, and counted, while no subscriber matches: Zenoh would drop it anyway)."""
        if not self._matching:
            self.skipped += 1
            return
        self._pub.put(codec.encode(msg))

    def undeclare(self) -> None:
        """Release the publisher."""
        self._listener.undeclare()
        self._pub.undeclare()


class ZenohBus:
    """The live bus: one Zenoh session, a liveliness token, latest-value subscriptions, queued queryables."""

    def __init__(
        self,
        opts: ZenohOptions,
        keys: Keys,
        service: str,
        ident: str,
        clock: Clock | None = None,
        watch_liveliness: bool = True,
        announce: bool = True,
        drained: bool = False,
    ) -> None:
        self.clock = clock or WallClock()
        self.keys = keys
        #: Subscriptions feed Zenoh's own ring channels, drained by the loop thread (`drain`) at the start of its
        #: tick, instead of a Python callback thread each; only the loop's wake sources keep a callback (`wake_on`).
        self.drained = drained
        self._channels: list[tuple[str, Latest | Inbox, Any]] = []
        #: Where the node subscriptions take samples from (None: anywhere; `HostBus`: other processes only).
        self.sample_origin: zenoh.Locality | None = None
        self.session = zenoh.open(make_config(opts))
        self._decl: list[object] = []
        self._queryables: list[tuple[object, type, Callable, Callable | None]] = []
        #: Every refused payload, request and value of this process (reported in its ServiceStatus).
        self.rejections = Rejections(log)
        #: Handlers may answer later (a `Future` reply): work that must not run on the loop thread.
        self.deferred_replies = True
        self._alive: set[tuple[str, str]] = set()
        self._alive_lock = threading.Lock()
        self.alive_events: list[tuple[int, str, str, bool]] = []
        self._alive_listeners: list[Callable[[str, str, bool], None]] = []
        if watch_liveliness:
            self._decl.append(
                self.session.liveliness().declare_subscriber(keys.alive_all, self._on_alive, history=True)
            )
        self._alive_key = keys.alive(service, ident)
        self.token: zenoh.LivelinessToken | None = None
        if announce:
            self.announce()

    def announce(self) -> None:
        """Declare this process's liveliness token (peers see it alive from now on). A service announces
        itself once its node is built and about to tick, not while it is still loading models."""
        if self.token is None:
            self.token = self.session.liveliness().declare_token(self._alive_key)

    # ---- liveliness ------------------------------------------------------------------------------------------
    def _on_alive(self, sample: zenoh.Sample) -> None:
        parsed = self.keys.parse_alive(str(sample.key_expr))
        if parsed is None:
            return
        up = sample.kind == zenoh.SampleKind.PUT
        with self._alive_lock:
            (self._alive.add if up else self._alive.discard)(parsed)
            self.alive_events.append((self.clock.now_ns(), parsed[0], parsed[1], up))
            del self.alive_events[:-256]
        for cb in self._alive_listeners:
            cb(parsed[0], parsed[1], up)

    def on_alive_change(self, cb: Callable[[str, str, bool], None]) -> None:
        """Call `cb(service, id, alive)` on every liveliness change (must only hand data over)."""
        self._alive_listeners.append(cb)

    def alive_peers(self) -> set[tuple[str, str]]:
        """(service, id) of every live token, this process's own included."""
        with self._alive_lock:
            return set(self._alive)

    # ---- pub/sub ---------------------------------------------------------------------------------------------
    def publisher(
        self, key: str, priority: zenoh.Priority = zenoh.Priority.REAL_TIME, block: bool = False
    ) -> ZenohPublisher:
        """A publisher on a concrete key (`block=True` for commands that must not be dropped)."""
        pub = ZenohPublisher(self.session, key, priority, block)
        self._decl.append(pub)
        return pub

    def _offer(self, key: str, holder: Latest | Inbox, sample: zenoh.Sample, recv_ns: int) -> None:
        """Hand one sample to its holder (size-checked first); nothing an input does escapes."""
        try:
            payload = sample.payload
            if len(payload) > codec.MAX_PAYLOAD_BYTES:  # refused before it is even copied out of Zenoh
                holder.rejected += 1
                self.rejections.note(str(sample.key_expr),
                                     f"payload of {len(payload)} bytes exceeds {codec.MAX_PAYLOAD_BYTES}")
                return
            holder.offer(str(sample.key_expr), payload.to_bytes(), recv_ns)
        except Exception as err:  # the transport's thread (or the loop) must never see an input's failure
            self.rejections.note(key, describe(err))

    def _declare_callback(self, key: str, holder: Latest | Inbox) -> Any:
        clock = self.clock

        def on_sample(sample: zenoh.Sample) -> None:
            self._offer(key, holder, sample, clock.now_ns())

        return self.session.declare_subscriber(key, on_sample, allowed_origin=self.sample_origin)

    def _subscribe(self, key: str, holder: Latest | Inbox) -> None:
        holder.rejections = self.rejections
        if self.drained:  # a ring as deep as the holder keeps (1 for a latest value): the oldest go first
            depth = holder.maxlen if isinstance(holder, Inbox) else 1
            sub = self.session.declare_subscriber(key, zenoh.handlers.RingChannel(depth),
                                                  allowed_origin=self.sample_origin)
            self._channels.append((key, holder, sub))
            self._decl.append(sub)
            return
        self._decl.append(self._declare_callback(key, holder))

    def drain(self) -> int:
        """Move every sample waiting in the subscriptions' channels into their holders (loop thread, at the start
        of a tick; receive time = now). Returns how many."""
        n = 0
        now = self.clock.now_ns()
        for key, holder, sub in self._channels:
            while (sample := sub.try_recv()) is not None:
                self._offer(key, holder, sample, now)
                n += 1
        return n

    def wake_on(self, holder: Latest | Inbox, event: threading.Event) -> None:
        """Deliveries to `holder` set `event` (an event-driven loop's wake source): such a subscription must run a
        callback, so a drained one is declared again with one."""
        holder.notify = event
        for i, (key, h, sub) in enumerate(self._channels):
            if h is holder:
                self.drain()  # nothing waiting is lost in the switch
                sub.undeclare()
                del self._channels[i]
                self._decl.append(self._declare_callback(key, holder))
                return

    def latest(self, key: str, typ: type[T]) -> Latest[T]:
        """Latest-value subscription (the callback only decodes and stores)."""
        h: Latest[T] = Latest(typ)
        self._subscribe(key, h)
        return h

    def inbox(self, key: str, typ: type[T], maxlen: int = 256) -> Inbox[T]:
        """FIFO subscription."""
        h: Inbox[T] = Inbox(typ, maxlen)
        self._subscribe(key, h)
        return h

    def raw_subscriber(self, key: str, cb: Callable[[str, bytes, int], None]) -> None:
        """Raw bytes subscription (recorder, dashboard): `cb(key, payload, recv_ns)` must only hand over."""
        clock = self.clock

        def on_sample(sample: zenoh.Sample) -> None:
            cb(str(sample.key_expr), sample.payload.to_bytes(), clock.now_ns())

        self._decl.append(self.session.declare_subscriber(key, on_sample))

    # ---- queries ---------------------------------------------------------------------------------------------
    def queryable(self, key: str, req_type: type[T], handler: Callable[[T], msgspec.Struct | Future[Any]],
                  reject: Callable[[str], msgspec.Struct] | None = None) -> None:
        """Queue queries on `key`; they are answered by `handler` on the node thread in `poll_queries`.

        A request that cannot be decoded or breaks its type's bounds is answered with `reject(reason)` (a typed
        "not applied" reply) or, without `reject`, an error reply. A handler may return a `Future` of its reply
        (work that must not run on the loop thread): the query is answered when it completes.
        """
        q = self.session.declare_queryable(key, zenoh.handlers.FifoChannel(64))
        self._queryables.append((q, req_type, handler, reject))

    def poll_queries(self) -> int:
        """Serve every pending query (node thread). Nothing a request does escapes: a malformed one is counted
        and refused, a failing handler is logged and answered with an error."""
        served = 0
        for q, req_type, handler, reject in self._queryables:
            while (query := q.try_recv()) is not None:  # type: ignore[attr-defined]
                served += 1
                try:
                    self._serve(query, req_type, handler, reject)
                except Exception:  # replying itself failed (querier gone): the loop goes on
                    log.debug("reply to a query failed", exc_info=True)
                    query.drop()
        return served

    def _serve(self, query: zenoh.Query, req_type: type, handler: Callable, reject: Callable | None) -> None:
        key = str(query.key_expr)
        try:
            zb = query.payload
            if zb is not None and len(zb) > codec.MAX_PAYLOAD_BYTES:
                raise codec.PayloadRejected(f"payload of {len(zb)} bytes exceeds {codec.MAX_PAYLOAD_BYTES}")
            payload = zb.to_bytes() if zb is not None else b""
            req: Any = codec.decode(payload or b"{}", req_type)
        except Exception as err:  # RecursionError, MemoryError... are refusals too
            reason = f"malformed {req_type.__name__}: {describe(err)}"
            self.rejections.note(key, reason)
            self._reply_rejected(query, reject, reason)
            return
        try:
            reply = handler(req)
        except Exception as err:  # a handler bug must not kill the node loop
            log.exception("query handler on %s failed", key)
            query.reply_err(json.dumps({"ok": False, "message": f"internal error: {err}"}).encode())
            query.drop()
            return
        if isinstance(reply, Future):  # answered when the work is done (from whichever thread completes it)
            reply.add_done_callback(lambda f: self._reply_future(query, key, f))
            return
        query.reply(query.key_expr, codec.encode(reply), encoding=zenoh.Encoding.APPLICATION_JSON)
        query.drop()

    def _reply_future(self, query: zenoh.Query, key: str, fut: Future[Any]) -> None:
        try:
            err = fut.exception()
            if err is None:
                query.reply(query.key_expr, codec.encode(fut.result()), encoding=zenoh.Encoding.APPLICATION_JSON)
            else:
                log.error("deferred query handler on %s failed", key, exc_info=err)
                query.reply_err(json.dumps({"ok": False, "message": f"internal error: {err}"}).encode())
        except Exception:  # the querier may be gone
            log.debug("deferred reply failed", exc_info=True)
        finally:
            query.drop()

    @staticmethod
    def _reply_rejected(query: zenoh.Query, reject: Callable | None, reason: str) -> None:
        body = None
        if reject is not None:
            try:
                body = codec.encode(reject(reason))
            except Exception:  # fall back to the plain error reply
                log.exception("reject reply failed")
        if body is not None:
            query.reply(query.key_expr, body, encoding=zenoh.Encoding.APPLICATION_JSON)
        else:
            query.reply_err(json.dumps({"ok": False, "message": reason}).encode())
        query.drop()

    def query(self, key: str, req: msgspec.Struct, reply_type: type[T], timeout_s: float = 1.0,
              every_peer: bool = False) -> list[T]:
        """Send a query and collect the decoded OK replies (errors raise `QueryError`). `every_peer`: ask every
        queryable on `key` in the other processes (not this session's own, which its loop has not served yet)."""
        return query(self.session, key, req, reply_type, timeout_s, every_peer)

    def close(self) -> None:
        """Undeclare everything and close the session (always do this: an open session hangs exit)."""
        try:
            if self.token is not None:
                self.token.undeclare()
        except Exception:  # the session may already be gone
            pass
        self.session.close()


class QueryError(RuntimeError):
    """A queryable answered with an error, or nobody answered in time."""


def query(session: zenoh.Session, key: str, req: msgspec.Struct, reply_type: type[T], timeout_s: float,
          every_peer: bool = False) -> list[T]:
    """One Zenoh get with a typed request; returns typed replies or raises `QueryError`. `every_peer`: every
    remote queryable answers (target ALL, remote only) instead of the best matching one, and every answer is kept:
    they all reply on the same key, and Zenoh's default consolidation would keep one of them (of its choosing)."""
    out: list[T] = []
    errors: list[str] = []
    extra: dict[str, Any] = (
        {"target": zenoh.QueryTarget.ALL, "allowed_destination": zenoh.Locality.REMOTE,
         "consolidation": zenoh.ConsolidationMode.NONE} if every_peer else {}
    )
    for r in session.get(key, payload=codec.encode(req), timeout=timeout_s, **extra):
        if r.ok is not None:
            out.append(codec.decode(r.ok.payload.to_bytes(), reply_type))
        elif r.err is not None:
            errors.append(r.err.payload.to_bytes().decode(errors="replace"))
    if errors and not out:
        raise QueryError(f"{key}: {'; '.join(errors)}")
    if not out:
        raise QueryError(f"{key}: no reply within {timeout_s} s (is the service running?)")
    return out


def open_client_session(opts: ZenohOptions) -> zenoh.Session:
    """A plain session for tools and tests (same safe config)."""
    return zenoh.open(make_config(opts))


def endpoints(values: Sequence[str] | None) -> tuple[str, ...]:
    """Normalise a list of endpoints from config."""
    return tuple(values or ())
