"""`HostBus`: one Zenoh session shared by several nodes of one process (`orbitemu host`, `up --one-process`).

What one node publishes reaches the other nodes of the process the way `LocalBus` delivers in `orbitemu simulate`:
the typed message, handed over synchronously on the publishing (loop) thread — no encoding, no Zenoh thread, no
Python callback thread, no GIL hand-over. The same publication goes out on Zenoh to the other processes only
(`allowed_destination=REMOTE`: the dashboard, the recorder, `orbitemu ctl`, nodes on another machine), and this
session's subscriptions take only what comes from other processes (`allowed_origin=REMOTE`), so nothing is
delivered twice. Queryables, queries and liveliness are the `ZenohBus`'s: every node declares its own token.
(`raw_subscriber`, the recorder's and dashboard's, would not see this process's own publications: those run as
processes of their own.)
"""

from __future__ import annotations

import threading

import msgspec
import zenoh

from services.interfaces.keys import Keys
from services.runtime.bus import Inbox, Latest, key_matches
from services.runtime.clock import Clock
from services.runtime.zenoh_bus import ZenohBus, ZenohOptions, ZenohPublisher


class HostPublisher:
    """Delivers to this process's matching subscriptions (typed, at once), and to other processes over Zenoh."""

    def __init__(self, bus: HostBus, key: str, remote: ZenohPublisher) -> None:
        self._bus, self.key, self.remote = bus, key, remote
        self._holders: list[Latest | Inbox] = []
        self._generation = -1

    def _rematch(self) -> list[Latest | Inbox]:
        bus = self._bus
        if self._generation != bus.generation:  # a subscription was added since: match again
            self._holders = bus.local_holders(self.key)
            self._generation = bus.generation
        return self._holders

    @property
    def matching(self) -> bool:
        """A node of this process or a subscriber elsewhere would receive what is put."""
        return bool(self._rematch()) or self.remote.matching

    def put(self, msg: msgspec.Struct) -> None:
        """Hand the message to the local subscriptions, then publish it to the other processes."""
        holders = self._rematch()
        if holders:
            now = self._bus.clock.now_ns()
            key = self.key
            for h in holders:
                h.put_local(key, msg, now)
        self.remote.put(msg)  # skipped (counted) by the Zenoh publisher while nobody elsewhere matches

    def undeclare(self) -> None:
        """Release the Zenoh publisher."""
        self.remote.undeclare()


class HostBus(ZenohBus):
    """A `ZenohBus` whose nodes talk to each other in-process (see the module doc). Not announced as a service of
    its own: each node declares its token with `announce_node` once it is built."""

    def __init__(self, opts: ZenohOptions, keys: Keys, clock: Clock | None = None, drained: bool = False) -> None:
        super().__init__(opts, keys, "host", "host", clock=clock, announce=False, drained=drained)
        self.sample_origin = zenoh.Locality.REMOTE
        self._local: list[tuple[str, Latest | Inbox]] = []
        self._local_lock = threading.Lock()
        #: bumped on every new subscription: publishers match again
        self.generation = 0
        self._tokens: dict[tuple[str, str], zenoh.LivelinessToken] = {}

    def announce_node(self, service: str, ident: str) -> None:
        """Declare `alive/{service}/{ident}` for one node of this process (peers gate their start on it)."""
        if (service, ident) not in self._tokens:
            self._tokens[(service, ident)] = self.session.liveliness().declare_token(self.keys.alive(service, ident))

    def announce(self) -> None:
        """The host itself has no token: its nodes have theirs (`announce_node`)."""

    def local_holders(self, key: str) -> list[Latest | Inbox]:
        """This process's subscriptions matching a concrete key."""
        with self._local_lock:
            return [h for pat, h in self._local if key_matches(pat, key)]

    def publisher(  # type: ignore[override]  # (a HostPublisher: the same put/matching/undeclare)
        self, key: str, priority: zenoh.Priority = zenoh.Priority.REAL_TIME, block: bool = False
    ) -> HostPublisher:
        """A publisher whose messages reach this process's nodes in-process and the others over Zenoh."""
        remote = ZenohPublisher(self.session, key, priority, block, destination=zenoh.Locality.REMOTE)
        pub = HostPublisher(self, key, remote)
        self._decl.append(pub)
        return pub

    def _subscribe(self, key: str, holder: Latest | Inbox) -> None:
        with self._local_lock:
            self._local.append((key, holder))
            self.generation += 1
        super()._subscribe(key, holder)

    def close(self) -> None:
        """Drop every node's token, then close the session."""
        for tok in self._tokens.values():
            try:
                tok.undeclare()
            except Exception:  # the session may already be gone
                pass
        self._tokens.clear()
        super().close()
