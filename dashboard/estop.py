"""The dashboard's e-stop latch: engage, release and the periodic re-publish of a latched e-stop, ordered.

Engage and release run on viser's event thread, the re-publish on the render thread. Each decides and puts
under one lock, so a re-publish that read the latch before a release can never reach the bus after that release
(the controllers would latch the e-stop again and the operator's release would seem to do nothing).
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

from services.interfaces.messages import EStop, Time

SOURCE = "dashboard"


class _Publisher(Protocol):
    def put(self, msg: EStop) -> None: ...


class EStopLatch:
    """The operator's e-stop as the dashboard holds it (latched until released)."""

    def __init__(self, publisher: _Publisher) -> None:
        self._pub = publisher
        self._lock = threading.Lock()
        self.latched = False

    def _put(self, engaged: bool, reason: str) -> None:
        self._pub.put(EStop(timestamp=Time.from_ns(time.time_ns()), engaged=engaged, source=SOURCE, reason=reason))

    def engage(self) -> None:
        """Latch and publish (always sent: stopping needs no peer)."""
        with self._lock:
            self.latched = True
            self._put(True, "operator e-stop button")

    def release(self) -> None:
        """Unlatch and publish the release (once; a lost release leaves the robots holding — the safe side)."""
        with self._lock:
            self.latched = False
            self._put(False, "operator release")

    def republish(self) -> None:
        """While latched, publish the e-stop again (late joiners, lossy links)."""
        with self._lock:
            if self.latched:
                self._put(True, "operator e-stop button (latched)")
