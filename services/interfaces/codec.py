"""JSON encoding/decoding of the message types and their JSON Schemas (for mcap channels).

One cached `msgspec` decoder per type; decoding validates types, so a malformed payload raises
`DecodeError` instead of reaching control code. Every payload is checked against the transport caps
(`MAX_PAYLOAD_BYTES`, `MAX_NESTING_DEPTH`) *before* it is parsed: a hostile payload can neither make a decoder
allocate without bound nor recurse until `RecursionError` (docs/fault_tolerance.md).
"""

from __future__ import annotations

import json
import re
from functools import cache
from typing import Any, TypeVar

import msgspec
import numpy as np

T = TypeVar("T", bound=msgspec.Struct)

DecodeError = msgspec.DecodeError
_encoder = msgspec.json.Encoder()

#: Largest payload any orbitemu key carries [bytes]. The largest real message (a `RobotState`, a status with its
#: details) is about 1.5 KB; 64 KiB leaves room for growth and still bounds what one sample can cost.
MAX_PAYLOAD_BYTES = 65_536
#: Deepest nesting of JSON arrays/objects any message has (a `RobotState` pose is 3 deep); 32 leaves room and
#: stays far below the recursion limit of the decoders (about 1,000).
MAX_NESTING_DEPTH = 32

_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)
_NOT_BRACKET = bytes(c for c in range(256) if c not in b"[]{}")


class PayloadRejected(msgspec.DecodeError):
    """A payload over the transport caps (size or nesting depth), refused before any parsing."""


def nesting_depth(data: bytes) -> int:
    """The deepest nesting of JSON arrays/objects in `data` (brackets inside strings do not count)."""
    brackets = np.frombuffer(_STRING.sub(b"", data).translate(None, _NOT_BRACKET), dtype=np.uint8)
    if brackets.size == 0:
        return 0
    steps = np.where((brackets == 91) | (brackets == 123), 1, -1)  # '[' '{' open, ']' '}' close
    return max(int(np.cumsum(steps).max()), 0)


def check_payload(data: bytes | bytearray | memoryview) -> str:
    """"" if `data` is within the transport caps, else why not. Cheap for real messages: a payload with no
    more opening brackets than the depth cap cannot nest deeper, so only suspicious ones are scanned."""
    n = len(data)
    if n > MAX_PAYLOAD_BYTES:
        return f"payload of {n} bytes exceeds {MAX_PAYLOAD_BYTES}"
    raw = data if isinstance(data, bytes) else bytes(data)
    if raw.count(b"[") + raw.count(b"{") > MAX_NESTING_DEPTH:
        depth = nesting_depth(raw)
        if depth > MAX_NESTING_DEPTH:
            return f"nesting depth {depth} exceeds {MAX_NESTING_DEPTH}"
    return ""


def encode(msg: msgspec.Struct) -> bytes:
    """Message → JSON bytes."""
    return _encoder.encode(msg)


@cache
def _decoder(typ: type[T]) -> msgspec.json.Decoder[T]:
    return msgspec.json.Decoder(typ)


def decode(data: bytes | bytearray | memoryview, typ: type[T]) -> T:
    """JSON bytes → message of type `typ`; raises `DecodeError` (a ValueError) on any mismatch, and its subclass
    `PayloadRejected` for a payload over the caps (checked before parsing)."""
    problem = check_payload(data)
    if problem:
        raise PayloadRejected(problem)
    return _decoder(typ).decode(data)


def schema_name(typ: type[msgspec.Struct]) -> str:
    """The schema name of a message type (e.g. `orbitemu.SatelliteState`, `foxglove.FrameTransform`)."""
    return str(typ.SCHEMA)  # type: ignore[attr-defined]


@cache
def json_schema(typ: type[msgspec.Struct]) -> dict[str, Any]:
    """A self-contained JSON Schema (draft 2020-12) of a message type, `$defs` inlined by reference."""
    schema = msgspec.json.schema(typ)
    # msgspec returns {"$ref": "#/$defs/Name", "$defs": {...}}; hoist the root so tools see its properties.
    ref = schema.get("$ref", "")
    defs = schema.get("$defs", {})
    root_name = ref.rsplit("/", 1)[-1]
    root = dict(defs.get(root_name, schema))
    others = {k: v for k, v in defs.items() if k != root_name}
    if others:
        root["$defs"] = others
    root["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    root["title"] = schema_name(typ)
    return _rewrite_self_refs(root, root_name)


_BOUNDS = ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum")


def _rewrite_self_refs(node: Any, root_name: str) -> Any:
    if isinstance(node, dict):
        out = {
            k: ("#" if (k == "$ref" and v == f"#/$defs/{root_name}") else _rewrite_self_refs(v, root_name))
            for k, v in node.items()
        }
        if out.get("type") == "number":  # one spelling of a float bound in every process: typing caches
            # `Annotated[float, Meta(ge=0.0)]` as an equal `Meta(ge=0)` seen earlier, so 0 or 0.0 came out
            # depending on import order (the recorder's child process wrote other schema bytes)
            out.update({k: float(out[k]) for k in _BOUNDS if k in out})
        return out
    if isinstance(node, list):
        return [_rewrite_self_refs(v, root_name) for v in node]
    return node


def json_schema_bytes(typ: type[msgspec.Struct]) -> bytes:
    """The JSON Schema as UTF-8 bytes (mcap `Schema.data`)."""
    return json.dumps(json_schema(typ), separators=(",", ":")).encode()
