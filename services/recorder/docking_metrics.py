"""Docking captures seen in a run's satellite states — pure: messages in, events out (no I/O).

A capture is the first `SatelliteState` of a satellite whose `docked_with` names a partner (the ODS latched the
two into one rigid stack, services/ods/docking_engine.py). `orbitemu simulate` reports them under
`metrics.captures` (the sweep's `captured` column); each pair is reported once.
"""

from __future__ import annotations

from typing import Any

import msgspec

from services.interfaces.messages import SatelliteState


class CaptureLog:
    """A bus tap (key, message, log time) that keeps the first capture of every pair."""

    def __init__(self) -> None:
        self._seen: set[tuple[str, str]] = set()
        self.events: list[dict[str, Any]] = []

    def add(self, key: str, msg: msgspec.Struct, log_ns: int) -> None:
        """Take one message (anything but a docked satellite state is ignored)."""
        del key, log_ns
        if type(msg) is not SatelliteState or not msg.docked_with:
            return
        a, b = sorted((msg.sat_id, msg.docked_with))
        pair = (a, b)
        if pair in self._seen:
            return
        self._seen.add(pair)
        self.events.append({"sat_a": pair[0], "sat_b": pair[1], "scenario_time_s": msg.scenario_time_s,
                            "stamp_s": msg.timestamp.to_s()})

    def captures(self) -> list[dict[str, Any]]:
        """Every capture, in order."""
        return list(self.events)
