"""A fuzz corpus generated from the message schemas (msgspec's JSON Schema of every message type) and the key
registry: for every field of every message, wrong types, NaN/Inf/huge numbers, missing, extra, nested and
oversized values, plus payloads that are not JSON at all. Each payload is kept only if the message type itself
refuses it (`codec.decode` raises): the oracle is the type, not this generator, so every payload sent must be
counted as a rejection by every service that decodes its key.

Timing mutations (far-future / far-past stamps, replays, out-of-order delivery) are applied to *genuine*
messages captured from the bus: well-formed, so only receivers that judge stamps can refuse them.
"""

from __future__ import annotations

import copy
import json
import random
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import msgspec

from services.interfaces import codec

#: Raw JSON tokens for non-finite and out-of-range numbers (NaN/Infinity are not JSON: the parser must refuse).
NUMBER_TOKENS = ("NaN", "Infinity", "-Infinity", "1e400", "-1e400", "1e300", "-1e300", "18446744073709551616",
                 "-9223372036854775809")
#: Nesting depths: just over the cap, the depth that killed the queryables, the one that killed the recorder.
NESTING = (40, 1000, 1500)
#: A string that makes the payload exceed the size cap.
OVERSIZE = "x" * (codec.MAX_PAYLOAD_BYTES + 100)
_RAW = "\u0000RAW:"  # marks a raw token inside the JSON tree until serialisation


@dataclass(frozen=True)
class Payload:
    """One hostile payload for `key`, and how it was made."""

    key: str
    data: bytes
    kind: str
    path: str


def valid_instance(node: dict[str, Any], root: dict[str, Any]) -> Any:
    """A JSON value valid for the schema `node` (all optional properties present, so every field is mutated)."""
    if "$ref" in node:
        ref = node["$ref"]
        return valid_instance(root if ref == "#" else root["$defs"][ref.rsplit("/", 1)[-1]], root)
    if "anyOf" in node:
        alts = [a for a in node["anyOf"] if a.get("type") != "null"] or node["anyOf"]
        return valid_instance(alts[0], root)
    if "enum" in node:
        return node["enum"][0]
    t = node.get("type")
    if t == "object":
        if "properties" in node:
            return {k: valid_instance(v, root) for k, v in node["properties"].items()}
        return {}
    if t == "array":
        n = max(int(node.get("minItems", 1)), 1)
        return [valid_instance(node.get("items", {"type": "number"}), root) for _ in range(n)]
    if t == "integer":
        return max(int(node.get("minimum", 1)), min(1, int(node.get("maximum", 1))))
    if t == "number":
        lo, hi = float(node.get("minimum", -1.0)), float(node.get("maximum", 1.0))
        return min(max(0.5, lo), hi)
    if t == "string":
        return "x"
    if t == "boolean":
        return True
    return None


def _paths(value: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[tuple[Any, ...], Any]]:
    """Every (path, value) of a JSON tree (first two array items only)."""
    yield path, value
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, (*path, k))
    elif isinstance(value, list):
        for i, v in enumerate(value[:2]):
            yield from _paths(v, (*path, i))


def _set(tree: Any, path: tuple[Any, ...], new: Any) -> Any:
    out = copy.deepcopy(tree)
    if not path:
        return new
    node = out
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = new
    return out


def _delete(tree: Any, path: tuple[Any, ...]) -> Any:
    out = copy.deepcopy(tree)
    node = out
    for p in path[:-1]:
        node = node[p]
    del node[path[-1]]
    return out


_RAW_ESCAPED = json.dumps(_RAW)[1:-1]  # how the marker looks inside serialised JSON


def _dump(tree: Any) -> bytes:
    text = json.dumps(tree, separators=(",", ":"))
    while (i := text.find(_RAW_ESCAPED)) >= 0:  # replace the "<marker>token" string by the bare token
        j = text.index('"', i)
        token = text[i + len(_RAW_ESCAPED): j]
        text = text[: i - 1] + token + text[j + 1:]
    return text.encode()


def _wrong_type(v: Any) -> list[Any]:
    if isinstance(v, bool):
        return ["yes", 1.5]
    if isinstance(v, int):
        return ["1", 1.5, [1]]
    if isinstance(v, float):
        return ["0.5", [0.5], {"v": 0.5}]
    if isinstance(v, str):
        return [123, ["x"], None]
    if isinstance(v, list):
        return [{"a": 1}, "list", []]
    if isinstance(v, dict):
        return [[1, 2], "object", 7]
    return [1]


def mutations(typ: type[msgspec.Struct]) -> Iterator[tuple[str, str, bytes]]:
    """(kind, path, payload) of every mutation of a valid instance of `typ` (not yet filtered by the oracle)."""
    schema = codec.json_schema(typ)
    base = valid_instance(schema, schema)
    yield "not_json", "$", b"\xff\xfe\x00"
    yield "not_json", "$", b"{"
    yield "not_json", "$", b""
    yield "truncated", "$", _dump(base)[: max(len(_dump(base)) // 2, 1)]
    for top in ([], 1, "x", None, True):
        yield "wrong_type", "$", _dump(top)
    for path, v in _paths(base):
        where = "$" + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path)
        if path:
            for w in _wrong_type(v):
                yield "wrong_type", where, _dump(_set(base, path, w))
            if isinstance(v, int | float) and not isinstance(v, bool):
                for tok in NUMBER_TOKENS:
                    yield "nan_inf_huge", where, _dump(_set(base, path, _RAW + tok))
            if isinstance(path[-1], str):
                yield "missing", where, _dump(_delete(base, path))
            for d in NESTING:
                yield "nested", where, _dump(_set(base, path, _RAW + "[" * d + "]" * d))
            yield "oversized", where, _dump(_set(base, path, OVERSIZE))
        if isinstance(v, dict):
            yield "extra", where, _dump({**v, "zz_extra": 1} if not path else _set(base, path, {**v, "zz_extra": 1}))
        if isinstance(v, list):
            yield "extra", where, _dump(_set(base, path, [*v, *v, *v, *v]))  # more items than a fixed length


def refused(data: bytes, typ: type[msgspec.Struct]) -> bool:
    """The oracle: the message type refuses the payload."""
    try:
        codec.decode(data, typ)
    except Exception:
        return True
    return False


def corpus(keys_and_types: list[tuple[str, type[msgspec.Struct]]], per_key: int, seed: int = 14
           ) -> tuple[list[Payload], dict[str, int]]:
    """At most `per_key` refused payloads per key, stratified over the mutation kinds (round robin, seeded
    shuffle within a kind), and how many generated payloads the types accepted (dropped: not hostile)."""
    rng = random.Random(seed)
    out: list[Payload] = []
    accepted: dict[str, int] = {}
    cache: dict[type, tuple[dict[str, list[tuple[str, bytes]]], int]] = {}
    for key, typ in keys_and_types:
        if typ not in cache:
            by_kind: dict[str, list[tuple[str, bytes]]] = {}
            n_ok = 0
            for kind, path, data in mutations(typ):
                if refused(data, typ):
                    by_kind.setdefault(kind, []).append((path, data))
                else:
                    n_ok += 1
            cache[typ] = (by_kind, n_ok)
        by_kind, n_ok = cache[typ]
        accepted[typ.__name__] = n_ok
        pools = {k: rng.sample(v, len(v)) for k, v in sorted(by_kind.items())}
        picked = 0
        while picked < per_key and any(pools.values()):
            for kind in sorted(pools):
                if pools[kind] and picked < per_key:
                    path, data = pools[kind].pop()
                    out.append(Payload(key, data, kind, path))
                    picked += 1
    return out, accepted
