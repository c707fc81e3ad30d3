"""What a service logs about its Zenoh session: the endpoints it listens on and connects to, whether links are
mutually authenticated and access-controlled, and every link that comes up or goes down (with the peer's
certificate identity), so a lab can read from the journal who is connected to whom."""

from __future__ import annotations

import logging
from typing import Any

import zenoh

from services.runtime.zenoh_bus import ZenohOptions, config_endpoints, make_config

log = logging.getLogger("orbitemu.zenoh")

#: Zenoh's own log (Rust): warnings and errors by default — a listener refusing a peer without a certificate
#: logs "peer sent no certificates" at warn. `RUST_LOG=...access_control=trace` shows each message the access
#: control refuses (docs/deploy.md).
ZENOH_LOG_DEFAULT = "warn"


def init_zenoh_log() -> None:
    """Route Zenoh's own log to stderr (level from `RUST_LOG`, default warn). Idempotent."""
    try:
        zenoh.init_log_from_env_or(ZENOH_LOG_DEFAULT)
    except Exception:  # already initialised in this process
        pass


def log_session(session: zenoh.Session, opts: ZenohOptions) -> Any:
    """Log the session's endpoints once and its link events from now on; returns the listener (keep it)."""
    info = config_endpoints(make_config(opts))
    log.info("zenoh session", extra={"zid": str(session.info.zid()), "config_file": opts.config_file or "-",
                                     **{k: (",".join(v) if isinstance(v, list) else v) for k, v in info.items()}})

    def on_link(ev: Any) -> None:
        link = ev.link
        up = ev.kind == zenoh.SampleKind.PUT
        log.info("zenoh link up" if up else "zenoh link down",
                 extra={"local": str(link.src), "remote": str(link.dst), "peer": str(link.zid),
                        "peer_identity": str(link.auth_identifier or "-")})

    try:
        return session.info.declare_link_events_listener(on_link, history=True)
    except Exception as err:  # an older Zenoh without link events: the endpoints line still stands
        log.warning("no zenoh link events", extra={"error": str(err)})
        return None
