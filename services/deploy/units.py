"""Reading systemd unit files the way systemd does for the parts orbitemu relies on: `ExecStart=`,
`WorkingDirectory=`, `Environment=` and the `%i` / `%%` specifiers (systemd.unit(5), systemd.service(5)).
The two-host test starts every process with exactly its unit's command line through these."""

from __future__ import annotations

import shlex
from pathlib import Path


def parse_unit(path: Path) -> dict[str, list[str]]:
    """`Section.Key` → every value, in order (comments and blank lines skipped, no line continuations)."""
    out: dict[str, list[str]] = {}
    section = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise ValueError(f"{path}: not a Key=value line: {raw!r}")
        out.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return out


def expand(value: str, instance: str = "") -> str:
    """Expand the specifiers orbitemu's units use: `%i` (instance) and `%%` (a literal %)."""
    out, i = [], 0
    while i < len(value):
        c = value[i]
        if c == "%" and i + 1 < len(value):
            nxt = value[i + 1]
            if nxt == "%":
                out.append("%")
            elif nxt == "i":
                out.append(instance)
            else:
                raise ValueError(f"unsupported specifier %{nxt} in {value!r}")
            i += 2
            continue
        out.append(c)
        i += 1
    return "".join(out)


def exec_start(path: Path, instance: str = "") -> list[str]:
    """The argv systemd runs for this unit (instance for templates)."""
    values = parse_unit(path).get("Service.ExecStart", [])
    if len(values) != 1:
        raise ValueError(f"{path}: expected exactly one ExecStart=, found {len(values)}")
    return shlex.split(expand(values[0], instance))


def environment(path: Path, instance: str = "") -> dict[str, str]:
    """The unit's `Environment=` assignments."""
    env: dict[str, str] = {}
    for value in parse_unit(path).get("Service.Environment", []):
        for item in shlex.split(expand(value, instance)):
            k, _, v = item.partition("=")
            env[k] = v
    return env


def working_directory(path: Path, instance: str = "") -> str:
    """The unit's `WorkingDirectory=` ("" if none)."""
    values = parse_unit(path).get("Service.WorkingDirectory", [])
    return expand(values[-1], instance) if values else ""


def scheduling_prefix(path: Path, instance: str = "") -> list[str]:
    """The unit's `CPUSchedulingPolicy=fifo`/`CPUSchedulingPriority=` and `Nice=` as a `chrt`/`nice` prefix:
    what systemd applies to the process before exec, for running a unit's command line outside systemd."""
    u = parse_unit(path)
    out: list[str] = []
    policy = (u.get("Service.CPUSchedulingPolicy") or [""])[-1]
    if policy == "fifo":
        out += ["chrt", "-f", expand((u.get("Service.CPUSchedulingPriority") or ["1"])[-1], instance)]
    nice = (u.get("Service.Nice") or [""])[-1]
    if nice:
        out += ["nice", "-n", expand(nice, instance)]
    return out
