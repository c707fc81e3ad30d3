"""Sweep grids: dotted scenario keys, their values, and the scenario of each grid point — pure (no I/O beyond
reading the base scenario file in `base_document` and a point's lab file in `point_scenario`).

A key is the scenario file's own dotted TOML path: `contact.restitution`, `ods.publish_hz`,
`satellite[0].velocity_mps[0]` (an array of tables by index) or `satellite[sat1].velocity_mps[0]` (by id), a
component of a vector by `[i]`. Every point's scenario is validated exactly as a scenario file is
(`services.interfaces.tomlconfig.loads`) and compiled into its run plan (`services.plan.compile_plan`, as
`simulate` does): an unknown key, a wrong type or an impossible value is a
`ConfigError` naming the dotted key.
"""

from __future__ import annotations

import itertools
import math
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec

from services.interfaces.scenario import Scenario, load_scenario, resolve_scenario_path
from services.interfaces.tomlconfig import ConfigError, loads

#: Most points one sweep may have (a typo such as `0:1:10000` must not start ten thousand processes).
MAX_POINTS = 10_000
_SEGMENT = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?P<idx>(\[[^\[\]]+\])*)$")


@dataclass(frozen=True)
class Axis:
    """One dimension of the grid: one or more keys that take their i-th values together."""

    keys: tuple[str, ...]
    values: tuple[tuple[Any, ...], ...]  # values[k][i]: key k's i-th value

    @property
    def size(self) -> int:
        """Number of values along this axis."""
        return len(self.values[0])


@dataclass(frozen=True)
class Point:
    """One grid point: its index, the value of every swept key, the seed."""

    index: int
    settings: tuple[tuple[str, Any], ...]
    seed: int

    @property
    def name(self) -> str:
        """File stem of this point's outputs."""
        return f"point_{self.index:04d}_seed{self.seed}"


# ---------------------------------------------------------------------------------------------------------------
# Parsing --set KEY=VALUES
# ---------------------------------------------------------------------------------------------------------------


def _split_top(text: str) -> list[str]:
    """Split on commas outside brackets and quotes (`[1,2],[3,4]` is two values)."""
    out: list[str] = []
    cur: list[str] = []
    depth, quote = 0, ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur))
    return [v.strip() for v in out]


def parse_value(text: str) -> Any:
    """One value as TOML (`0.3`, `true`, `"ods"`, `[0.1, 0, 0]`); a bare word is a string (`ods`)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_.\-]*", text):
            return text
        raise ValueError(f"{text!r} is not a TOML value (numbers, true/false, \"strings\", [arrays])") from None


def parse_values(text: str) -> list[Any]:
    """`V1,V2,...` or `start:stop:n` (n evenly spaced values, both ends included)."""
    text = text.strip()
    if not text:
        raise ValueError("no values (write KEY=V1,V2,... or KEY=start:stop:n)")
    if re.fullmatch(r"[^:\[\]\"',]+:[^:\[\]\"',]+:[^:\[\]\"',]+", text):
        a, b, n = (s.strip() for s in text.split(":"))
        try:
            start, stop, count = float(a), float(b), int(n)
        except ValueError:
            raise ValueError(f"{text!r}: a range is start:stop:n with numbers and a whole n") from None
        if not (math.isfinite(start) and math.isfinite(stop)) or not 1 <= count <= MAX_POINTS:
            raise ValueError(f"{text!r}: start and stop must be finite and 1 <= n <= {MAX_POINTS}")
        if count == 1:
            return [start]
        return [start + (stop - start) * i / (count - 1) for i in range(count)]
    return [parse_value(v) for v in _split_top(text)]


def parse_assignment(text: str) -> tuple[str, list[Any]]:
    """`KEY=VALUES` → (key, values)."""
    key, sep, values = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"{text!r}: write KEY=V1,V2,... or KEY=start:stop:n")
    split_key(key)
    try:
        return key, parse_values(values)
    except ValueError as err:
        raise ValueError(f"{key}: {err}") from None


def build_axes(assignments: Sequence[tuple[str, str]]) -> list[Axis]:
    """(`set` | `with`, `KEY=VALUES`) in command-line order → axes; a `with` joins the axis before it (the same
    number of values, taken together: e.g. both satellites' velocities of one approach speed)."""
    axes: list[tuple[list[str], list[list[Any]]]] = []
    seen: set[str] = set()
    for kind, text in assignments:
        key, values = parse_assignment(text)
        if key in seen:
            raise ValueError(f"{key}: set twice")
        seen.add(key)
        if kind == "with":
            if not axes:
                raise ValueError(f"--with {key}: needs a --set before it to join")
            if len(values) != len(axes[-1][1][0]):
                raise ValueError(f"--with {key}: has {len(values)} values, the axis of {axes[-1][0][0]} has "
                                 f"{len(axes[-1][1][0])}")
            axes[-1][0].append(key)
            axes[-1][1].append(values)
        else:
            axes.append(([key], [values]))
    return [Axis(tuple(k), tuple(tuple(v) for v in vals)) for k, vals in axes]


def grid_points(axes: Sequence[Axis], seeds: int = 1, seed0: int = 0) -> list[Point]:
    """The Cartesian product of the axes (the last axis varies fastest), each with `seeds` seeds."""
    if seeds < 1:
        raise ValueError("--seeds must be >= 1")
    total = math.prod(a.size for a in axes) * seeds if axes else seeds
    if total > MAX_POINTS:
        raise ValueError(f"the grid has {total} runs (at most {MAX_POINTS})")
    points: list[Point] = []
    for index, combo in enumerate(itertools.product(*(range(a.size) for a in axes))):
        settings = tuple((key, axis.values[k][i]) for axis, i in zip(axes, combo, strict=True)
                         for k, key in enumerate(axis.keys))
        points += [Point(index, settings, seed0 + s) for s in range(seeds)]
    return points


# ---------------------------------------------------------------------------------------------------------------
# Applying a key to the scenario document
# ---------------------------------------------------------------------------------------------------------------


def split_key(key: str) -> list[str | int | tuple[str]]:
    """`satellite[sat1].velocity_mps[0]` → ['satellite', ('sat1',), 'velocity_mps', 0] (a tuple: select by id)."""
    parts: list[str | int | tuple[str]] = []
    for seg in key.split("."):
        m = _SEGMENT.match(seg)
        if not m:
            raise ValueError(f"{key}: not a dotted scenario key (e.g. contact.restitution, "
                             "satellite[0].velocity_mps[0], satellite[sat1].mass_kg)")
        parts.append(m["name"])
        for idx in re.findall(r"\[([^\[\]]+)\]", m["idx"]):
            parts.append(int(idx) if idx.strip().lstrip("-").isdigit() else (idx.strip(),))
    return parts


def _canonical(parts: Sequence[str | int | tuple[str]]) -> str:
    out = ""
    for p in parts:
        if isinstance(p, tuple):
            out += f"[{p[0]}]"
        else:
            out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def base_document(scenario: str) -> tuple[Path, dict[str, Any]]:
    """The scenario file's path and its full document: every key with its value or default (so every valid key
    exists in it), as plain TOML-ready data."""
    path = resolve_scenario_path(scenario)
    doc = msgspec.to_builtins(load_scenario(path))
    return path, _listify(doc)


def _listify(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _listify(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_listify(v) for v in x]
    return x


def set_key(doc: dict[str, Any], key: str, value: Any, file: str = "<scenario>") -> None:
    """Set a dotted key in the document in place; `ConfigError` naming the key if it does not exist."""
    parts = split_key(key)
    node: Any = doc
    for n, part in enumerate(parts):
        last = n == len(parts) - 1
        where = _canonical(parts[: n + 1])
        if isinstance(part, str):
            if not isinstance(node, dict) or part not in node:
                allowed = ", ".join(sorted(node)) if isinstance(node, dict) else "none (not a table)"
                raise ConfigError(file, where, f"unknown key (allowed here: {allowed})")
            if last:
                node[part] = value
            else:
                node = node[part]
            continue
        if not isinstance(node, list):
            raise ConfigError(file, where, "not an array: it cannot be indexed")
        if isinstance(part, tuple):
            ids = [x.get("id") for x in node if isinstance(x, dict)]
            if part[0] not in ids:
                raise ConfigError(file, where, f"no entry with id {part[0]!r} (ids: {', '.join(map(str, ids))})")
            i = ids.index(part[0])
        else:
            if not -len(node) <= part < len(node):
                raise ConfigError(file, where, f"index out of range (the array has {len(node)} entries)")
            i = part
        if last:
            node[i] = value
        else:
            node = node[i]


def to_toml(doc: dict[str, Any]) -> str:
    """A scenario document as TOML (tables, arrays of tables, inline arrays; None values are left out)."""
    lines: list[str] = []

    def scalar(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int):
            return str(v)
        if isinstance(v, float):
            if math.isnan(v):
                return "nan"
            if math.isinf(v):
                return "inf" if v > 0 else "-inf"
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {scalar(x)}" for k, x in v.items() if x is not None) + "}"
        raise TypeError(f"cannot write {type(v).__name__} as TOML")

    def is_table_array(v: Any) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)

    def table(prefix: str, t: dict[str, Any], header: str | None) -> None:
        if header is not None:
            lines.append("")
            lines.append(header)
        for k, v in t.items():
            if v is None or isinstance(v, dict) or is_table_array(v):
                continue
            lines.append(f"{k} = {scalar(v)}")
        for k, v in t.items():
            name = f"{prefix}.{k}" if prefix else k
            if isinstance(v, dict):
                table(name, v, f"[{name}]")
            elif is_table_array(v):
                for item in v:
                    table(name, item, f"[[{name}]]")

    table("", doc, None)
    return "\n".join(lines).lstrip("\n") + "\n"


def point_scenario(doc: dict[str, Any], point: Point, file: str) -> tuple[str, Scenario]:
    """The TOML text of a point's scenario and the scenario it validates to (`ConfigError` naming the key)."""
    import copy

    d = copy.deepcopy(doc)
    for key, value in point.settings:
        set_key(d, key, value, file)
    text = to_toml(d)
    label = f"{file} with " + ", ".join(f"{k}={v!r}" for k, v in point.settings) if point.settings else file
    sc = loads(text, Scenario, label)
    # what the scenario loader cannot see alone (the lab, `[ods] time_scale` with forces) is the plan's decision:
    # compile it as `simulate` will, so a bad point is refused before anything runs
    from services.interfaces.lab import load_lab
    from services.plan import Overrides, compile_plan

    try:
        compile_plan(sc, load_lab(sc.lab), Overrides(simulate=True), name=label).require_complete()
    except ConfigError as e:
        raise ConfigError(label, e.key, e.reason) from None
    except (KeyError, ValueError, FileNotFoundError) as e:
        raise ConfigError(label, "", str(e).strip("'\"")) from None
    return text, sc
