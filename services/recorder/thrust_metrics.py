"""Rendezvous metrics from a run's thrust messages — pure: messages in, numbers out (no I/O).

Per chaser (`emu/sat/{sat}/thrust`, one `Thrust` per guidance period, docs/rendezvous.md):

- `max_force_{x,y,z}_n`: the largest |force| per body axis (what the thruster limits apply to);
- `dv_used_mps`: the Δv used, Σ over periods and axes of |impulse|/m (the guidance's running total, last value);
- `hold_point_error_m`: |r − r_hold| at the planned arrival of the two-impulse transfer;
- `final_reference_error_m`: |r − reference| at the last period (the stand-off point once there);
- `phases`: the guidance phases in the order they were reached;
- `periods`, `firing_periods`: guidance periods seen, and those with a non-zero thrust.

`ThrustLog` is the same as a bus tap (`orbitemu simulate` reports it as `metrics.thrust`).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from services.interfaces.messages import Thrust


@dataclass
class ThrustSeries:
    """One chaser's thrust, period by period (scenario time of each period's start)."""

    sat_id: str
    t_s: list[float] = field(default_factory=list)
    force_R: list[list[float]] = field(default_factory=list)
    force_body: list[list[float]] = field(default_factory=list)
    dv_used: list[float] = field(default_factory=list)
    reference_error: list[float] = field(default_factory=list)
    phase: list[str] = field(default_factory=list)
    arrival_error: list[float] | None = None

    def add(self, msg: Thrust) -> None:
        """Take one period (a period already seen — a repeated message — is ignored)."""
        if self.t_s and msg.scenario_time_s <= self.t_s[-1]:
            return
        self.t_s.append(msg.scenario_time_s)
        self.force_R.append(msg.force.to_list())
        self.force_body.append(msg.force_body.to_list())
        self.dv_used.append(msg.delta_v_used_mps)
        self.reference_error.append(float(np.linalg.norm(msg.reference_error.to_list())))
        self.phase.append(msg.phase)
        if msg.arrival_error is not None and self.arrival_error is None:
            self.arrival_error = msg.arrival_error.to_list()

    def metrics(self) -> dict[str, Any]:
        """The numbers of the module docstring."""
        fb = np.abs(np.asarray(self.force_body, dtype=float).reshape(-1, 3))
        phases: list[str] = []
        for p in self.phase:
            if not phases or phases[-1] != p:
                phases.append(p)
        out: dict[str, Any] = {
            "periods": len(self.t_s),
            "firing_periods": int(np.count_nonzero(fb.any(axis=1))) if fb.size else 0,
            "dv_used_mps": self.dv_used[-1] if self.dv_used else 0.0,
            "hold_point_error_m": (float(np.linalg.norm(self.arrival_error)) if self.arrival_error is not None
                                   else float("nan")),
            "final_reference_error_m": self.reference_error[-1] if self.reference_error else float("nan"),
            "phases": phases,
        }
        for i, a in enumerate("xyz"):
            out[f"max_force_{a}_n"] = float(fb[:, i].max()) if fb.size else 0.0
        return out


class ThrustLog:
    """A bus tap (key, message, log time) collecting every chaser's `ThrustSeries`."""

    def __init__(self) -> None:
        self.series: dict[str, ThrustSeries] = {}

    def add(self, key: str, msg: msgspec.Struct, log_ns: int) -> None:
        """Take one message (anything but a `Thrust` is ignored)."""
        del key, log_ns
        if type(msg) is Thrust:
            self.series.setdefault(msg.sat_id, ThrustSeries(msg.sat_id)).add(msg)

    def metrics(self) -> dict[str, dict[str, Any]]:
        """Per chaser, its metrics."""
        return {sat: s.metrics() for sat, s in sorted(self.series.items())}


def thrust_series(messages: Iterable[Thrust]) -> dict[str, ThrustSeries]:
    """Every chaser's series from its messages (in order)."""
    log = ThrustLog()
    for msg in messages:
        log.add("", msg, 0)
    return log.series


def flat(metrics: dict[str, dict[str, Any]]) -> dict[str, float]:
    """The numeric metrics as `thrust.{sat}.{name}` (review's table)."""
    return {f"thrust.{sat}.{k}": float(v) for sat, mm in metrics.items() for k, v in mm.items()
            if isinstance(v, int | float)}
