"""The lab's e-stop as a latched state a late joiner can recall.

What and why: `emu/estop` is a plain publication (the dashboard re-publishes a latched e-stop every 0.5 s; `orbitemu
ctl estop` sends it three times and exits). A controller or ODS (re)started while the e-stop is engaged would
otherwise track — or start a scenario — until the next re-publish, or for ever after a `ctl estop`. So every node that
follows the e-stop (ODS, controllers) answers `emu/estop/latched` with the newest `EStop` it received,
and a starting service asks before its loop runs (`recall_estop`): every peer's answer is kept (not Zenoh's default
of one per key) and the newest by time stamp decides (a peer that missed a release answers with the older engage;
the release is newer). No answer (nobody up yet): nothing is known, the live subscription decides from then on. (The
dashboard re-publishes instead of answering.)
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from services.interfaces.keys import Keys
from services.interfaces.messages import EStop, EStopLatchReply, EStopLatchRequest
from services.runtime.bus import Bus
from services.runtime.zenoh_bus import QueryError, ZenohBus

log = logging.getLogger("orbitemu.estop")

#: How long a starting service waits for the peers' answers [s] (they answer within one loop tick when alive).
RECALL_TIMEOUT_S = 1.0
#: An answer stamped this far past our clock is not believed [s]: the lab's clocks agree to well under a
#: millisecond (docs/deploy.md), and a release dated in the future would otherwise win every later recall.
FUTURE_TOLERANCE_S = 2.0


def believable(msg: EStop | None, now_ns: int, tolerance_s: float = FUTURE_TOLERANCE_S) -> bool:
    """An e-stop message a recall may use: not stamped after `now_ns` + `tolerance_s`."""
    return msg is not None and msg.timestamp.to_ns() <= now_ns + int(tolerance_s * 1e9)


def newest(*msgs: EStop | None) -> EStop | None:
    """The newest e-stop message by its time stamp (None if none)."""
    have = [m for m in msgs if m is not None]
    return max(have, key=lambda m: m.timestamp.to_ns()) if have else None


def serve_estop_latch(bus: Bus, keys: Keys, service: str, ident: str, last: Callable[[], EStop | None]) -> None:
    """Answer `emu/estop/latched` with `last()`, the newest e-stop message this node received."""
    bus.queryable(keys.estop_latched, EStopLatchRequest,
                  lambda _req: EStopLatchReply(service=service, id=ident, last=last()))


def recall_estop(bus: ZenohBus, keys: Keys, timeout_s: float = RECALL_TIMEOUT_S) -> EStop | None:
    """Ask the running nodes for the e-stop they last saw; the newest believable answer (None: no node answered, or
    none has seen an e-stop message). Only the ODS and the controllers may answer (the access control)."""
    try:
        replies = bus.query(keys.estop_latched, EStopLatchRequest(), EStopLatchReply, timeout_s, every_peer=True)
    except QueryError as err:
        log.info("no peer knows an e-stop state yet", extra={"why": str(err)})
        return None
    now = time.time_ns()
    doubtful = [r for r in replies if r.last is not None and not believable(r.last, now)]
    if doubtful:
        log.warning("e-stop answers stamped in the future ignored (a wrong clock, or a forged answer)",
                    extra={"from": [f"{r.service}/{r.id}" for r in doubtful],
                           "ahead_s": [round((r.last.timestamp.to_ns() - now) / 1e9, 3)  # type: ignore[union-attr]
                                       for r in doubtful]})
    found = newest(*(r.last for r in replies if believable(r.last, now)))
    if found is not None and found.engaged:
        log.warning("the lab's e-stop is engaged: starting latched",
                    extra={"source": found.source, "reason": found.reason,
                           "told_by": [f"{r.service}/{r.id}" for r in replies if r.last is not None]})
    return found
