"""systemd's notify protocol, spoken directly over `$NOTIFY_SOCKET` (an AF_UNIX datagram socket; sd_notify(3)).

`Type=notify` units learn from `READY=1` that a service is built and ticking (not merely exec'd), and with
`WatchdogSec=` systemd kills and restarts a service whose `WATCHDOG=1` pings stop. The pings are sent from the
service's own loop (`ping()` once per cycle, rate-limited here to half the watchdog interval), so a hung loop —
not just a dead process — is what stops them. Outside systemd (`NOTIFY_SOCKET` unset) every call is a no-op.
"""

from __future__ import annotations

import logging
import os
import socket
import time

log = logging.getLogger("orbitemu.sdnotify")


class SdNotify:
    """One service's channel to systemd (or to nothing)."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self.address = env.get("NOTIFY_SOCKET", "")
        self._sock: socket.socket | None = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        watchdog_s = int(usec) / 1e6 if usec.isdigit() and int(usec) > 0 else 0.0
        if pid and pid.isdigit() and int(pid) != os.getpid():
            watchdog_s = 0.0  # the watchdog is meant for another process (e.g. a wrapper shell)
        #: how often the loop must prove itself alive [s]; 0 = no watchdog requested
        self.watchdog_s = watchdog_s
        self._interval_ns = round(watchdog_s / 2 * 1e9)
        self._next_ns = 0
        self.pings = 0
        if self.address:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            except OSError as err:
                log.warning("cannot open the systemd notify socket", extra={"error": str(err)})
                self._sock = None

    @property
    def enabled(self) -> bool:
        """True under systemd's notify protocol."""
        return self._sock is not None

    def send(self, text: str) -> bool:
        """Send one notification (`KEY=value` lines); False if it could not be delivered."""
        if self._sock is None:
            return False
        addr = self.address
        target = "\0" + addr[1:] if addr.startswith("@") else addr  # '@' = Linux abstract namespace
        try:
            self._sock.sendto(text.encode(), target)
            return True
        except OSError as err:
            log.warning("systemd notification failed", extra={"error": str(err), "message": text.split("\n")[0]})
            return False

    def ready(self, status: str = "") -> None:
        """The service is up: built, announced, about to tick."""
        self.send("READY=1" + (f"\nSTATUS={status}" if status else "") + f"\nMAINPID={os.getpid()}")
        self._next_ns = 0

    def ping(self, now_ns: int | None = None) -> None:
        """Called every loop cycle: sends `WATCHDOG=1` at most every half watchdog interval."""
        if self._sock is None or not self._interval_ns:
            return
        now = time.monotonic_ns() if now_ns is None else now_ns
        if now < self._next_ns:
            return
        self._next_ns = now + self._interval_ns
        if self.send("WATCHDOG=1"):
            self.pings += 1

    def status(self, text: str) -> None:
        """A one-line status shown by `systemctl status`."""
        self.send(f"STATUS={text}")

    def stopping(self) -> None:
        """The service is shutting down cleanly (no watchdog kill during the stop)."""
        self.send("STOPPING=1")

    def close(self) -> None:
        """Release the socket."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
