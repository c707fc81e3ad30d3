"""The Zenoh key-expression registry (docs/architecture.md), written once.

Every process builds its keys from a `Keys` instance, so the prefix (`emu` by default) is configurable per
lab and no key string is spelled twice. `CHANNELS` maps key patterns to message types for the recorder,
replay and the dashboard.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import msgspec

from services.interfaces import messages as m

#: Ids (satellites, robots, sensors, services) become key chunks: no '/', wildcards or Zenoh specials.
ID_PATTERN = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def check_id(value: str, what: str = "id") -> str:
    """Return `value` if it is a valid id chunk, else raise ValueError saying what is allowed."""
    if not ID_PATTERN.match(value):
        raise ValueError(f"invalid {what} {value!r}: use 1-64 of A-Z a-z 0-9 _ - (it becomes a Zenoh key chunk)")
    return value


@dataclass(frozen=True)
class Keys:
    """Key expressions under one prefix."""

    prefix: str = "emu"

    def __post_init__(self) -> None:
        for chunk in self.prefix.split("/"):
            check_id(chunk, "key prefix chunk")

    def sat_state(self, sat: str) -> str:
        """Satellite state in R (ods)."""
        return f"{self.prefix}/sat/{sat}/state"

    def sat_wrench(self, sat: str) -> str:
        """Contact wrench at the satellite COM in R (ftsensor)."""
        return f"{self.prefix}/sat/{sat}/wrench"

    def sat_thrust(self, sat: str) -> str:
        """The thrust a chaser's guidance applies, one message per guidance period (ods)."""
        return f"{self.prefix}/sat/{sat}/thrust"

    def robot_state(self, robot: str) -> str:
        """Measured robot state (controller)."""
        return f"{self.prefix}/robot/{robot}/state"

    def robot_target(self, robot: str) -> str:
        """TCP target being tracked, base frame (controller)."""
        return f"{self.prefix}/robot/{robot}/target"

    def robot_gains(self, robot: str) -> str:
        """Queryable: get/set VFDM gains (controller)."""
        return f"{self.prefix}/robot/{robot}/gains"

    def robot_approach(self, robot: str) -> str:
        """Queryable: start / abort / status of the operator-commanded approach to the start pose (controller)."""
        return f"{self.prefix}/robot/{robot}/approach"

    def ft_raw(self, sensor: str) -> str:
        """Raw wrench in the sensor frame (ftsensor)."""
        return f"{self.prefix}/ft/{sensor}/raw"

    def ft_command(self, sensor: str) -> str:
        """Queryable: tare / clear_fault / push (ftsensor)."""
        return f"{self.prefix}/ft/{sensor}/command"

    def plan(self, service: str, ident: str) -> str:
        """Queryable: the scenario version a service runs; check / load another one (every node)."""
        return f"{self.prefix}/plan/{service}/{ident}"

    @property
    def ods_control(self) -> str:
        """Queryable: load / start / pause / resume / reset / stop (ods)."""
        return f"{self.prefix}/ods/control"

    @property
    def estop(self) -> str:
        """Latched emergency stop / release."""
        return f"{self.prefix}/estop"

    @property
    def estop_latched(self) -> str:
        """Queryable: the newest e-stop / release a node has seen (late joiners recall the latch: ods,
        controller)."""
        return f"{self.prefix}/estop/latched"

    def alive(self, service: str, ident: str) -> str:
        """Liveliness token of one running service."""
        return f"{self.prefix}/alive/{service}/{ident}"

    @property
    def alive_all(self) -> str:
        """Pattern matching every liveliness token."""
        return f"{self.prefix}/alive/**"

    def status(self, service: str, ident: str) -> str:
        """Periodic service status."""
        return f"{self.prefix}/status/{service}/{ident}"

    @property
    def everything(self) -> str:
        """Pattern matching every key under the prefix."""
        return f"{self.prefix}/**"

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """(service, id) of a liveliness key, or None if it is not one."""
        parts = key.split("/")
        n = len(self.prefix.split("/"))
        if len(parts) == n + 3 and "/".join(parts[:n]) == self.prefix and parts[n] == "alive":
            return parts[n + 1], parts[n + 2]
        return None

    def message_type(self, key: str) -> type[msgspec.Struct] | None:
        """The message type published on a concrete key (None for unknown keys)."""
        rest = key[len(self.prefix) + 1 :] if key.startswith(self.prefix + "/") else None
        if rest is None:
            return None
        for pattern, typ in _CHANNEL_PATTERNS:
            if pattern.match(rest):
                return typ
        return None


# Patterns relative to the prefix. Queryables are not listed: they carry no published samples.
_CHANNEL_PATTERNS: tuple[tuple[re.Pattern[str], type[msgspec.Struct]], ...] = (
    (re.compile(r"^sat/[^/]+/state$"), m.SatelliteState),
    (re.compile(r"^sat/[^/]+/wrench$"), m.ContactWrench),
    (re.compile(r"^sat/[^/]+/thrust$"), m.Thrust),
    (re.compile(r"^robot/[^/]+/state$"), m.RobotState),
    (re.compile(r"^robot/[^/]+/target$"), m.RobotTarget),
    (re.compile(r"^ft/[^/]+/raw$"), m.RawWrench),
    (re.compile(r"^estop$"), m.EStop),
    (re.compile(r"^status/[^/]+/[^/]+$"), m.ServiceStatus),
)

#: Services and the liveliness names they use.
SERVICES = ("ods", "controller", "ftsensor", "recorder", "dashboard", "supervisor")
