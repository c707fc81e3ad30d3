"""Strict TOML loading into typed structs: unknown keys, wrong types and bad values are errors that name the
file, the dotted key and what is allowed.

Structs declare their constraints with `msgspec.Meta` and `__post_init__`; a `__post_init__` check raises
`ValueError("key: what is allowed")` so the loader can append the key to the path.
"""

from __future__ import annotations

import dataclasses
import re
import typing
from pathlib import Path
from typing import Any, TypeVar

import msgspec

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration file is invalid. `file`, `key` and `reason` carry the parts of the message."""

    def __init__(self, file: str, key: str, reason: str) -> None:
        self.file, self.key, self.reason = file, key, reason
        where = f"{file}: {key}: " if key else f"{file}: "
        super().__init__(where + reason)


_PATH = re.compile(r"^(?P<msg>.*) - at `\$(?P<path>[^`]*)`$", re.S)
_KEYED = re.compile(r"^(?P<key>[A-Za-z_][A-Za-z0-9_]*(?:(?:\.[A-Za-z_][A-Za-z0-9_]*)|\[\d+\])*): (?P<msg>.*)$", re.S)
_UNKNOWN = re.compile(r"^Object contains unknown field `(?P<field>[^`]+)`$")


def _field_type(typ: Any, path: str) -> Any:
    """The declared type at a dotted key path (`robot[0].gains.variant`), or None if it cannot be followed."""
    for chunk in filter(None, re.split(r"\.|\[\d+\]", path)):
        while typing.get_origin(typ) in (list, tuple, typing.Union) or typing.get_origin(typ) is type(int | None):
            args = [a for a in typing.get_args(typ) if a is not type(None) and a is not Ellipsis]
            typ = args[0] if args else None
        try:
            typ = typing.get_type_hints(typ, include_extras=False)[chunk]
        except (TypeError, KeyError, NameError):
            return None
    return typ


def _explain(file: str, err: Exception, typ: Any = None) -> ConfigError:
    text = str(err)
    match = _PATH.match(text)
    msg, path = (match["msg"], match["path"].lstrip(".")) if match else (text, "")
    unknown = _UNKNOWN.match(msg)
    if unknown:
        path = f"{path}.{unknown['field']}" if path else unknown["field"]
        msg = "unknown key (check the spelling; see the example files for the allowed keys)"
    keyed = _KEYED.match(msg)
    if keyed:
        path = f"{path}.{keyed['key']}" if path else keyed["key"]
        msg = keyed["msg"]
    if msg.startswith("Invalid enum value") and typ is not None:
        ftype = _field_type(typ, path)
        if typing.get_origin(ftype) in (typing.Union, type(int | None)):  # an optional key: its Literal
            ftype = next((a for a in typing.get_args(ftype) if a is not type(None)), None)
        allowed = typing.get_args(ftype)
        if allowed:
            msg = f"{msg} (allowed: {', '.join(repr(a) for a in allowed)})"
    if msg.startswith("Object missing required field"):
        field = msg.split("`")[1]
        path = f"{path}.{field}" if path else field
        msg = "required key is missing"
    return ConfigError(file, path, msg)


def _unknown_dataclass_key(raw: Any, typ: Any, path: str = "") -> str | None:
    """The dotted path of the first key of `raw` that a dataclass in `typ` does not declare, or None.

    msgspec forbids unknown keys for Structs (`forbid_unknown_fields`) but ignores them for dataclasses (the
    core types a file may use directly, such as `services.core.push.Push`): this walk makes those strict too."""
    origin = typing.get_origin(typ)
    if origin is typing.Annotated:
        return _unknown_dataclass_key(raw, typing.get_args(typ)[0], path)
    if origin in (typing.Union, type(int | None)):
        for arg in typing.get_args(typ):
            if arg is not type(None):
                found = _unknown_dataclass_key(raw, arg, path)
                if found:
                    return found
        return None
    if origin in (list, tuple) and isinstance(raw, list):
        args = [a for a in typing.get_args(typ) if a is not Ellipsis]
        if len(args) == 1:
            for i, item in enumerate(raw):
                found = _unknown_dataclass_key(item, args[0], f"{path}[{i}]")
                if found:
                    return found
        return None
    if not isinstance(raw, dict) or not isinstance(typ, type):
        return None
    try:
        hints = typing.get_type_hints(typ, include_extras=True)
    except (TypeError, NameError):
        return None
    if dataclasses.is_dataclass(typ):
        names = {f.name for f in dataclasses.fields(typ)}
        for key in raw:
            if key not in names:
                return f"{path}.{key}" if path else key
    elif not issubclass(typ, msgspec.Struct):
        return None
    for key, value in raw.items():
        if key in hints:
            found = _unknown_dataclass_key(value, hints[key], f"{path}.{key}" if path else key)
            if found:
                return found
    return None


def loads(text: str, typ: type[T], file: str = "<string>") -> T:
    """Parse TOML text into `typ`, strictly."""
    try:
        out = msgspec.toml.decode(text, type=typ)
    except msgspec.ValidationError as err:
        raise _explain(file, err, typ) from None
    except msgspec.DecodeError as err:
        raise ConfigError(file, "", f"not valid TOML: {err}") from None
    unknown = _unknown_dataclass_key(msgspec.toml.decode(text), typ)
    if unknown:
        raise ConfigError(file, unknown, "unknown key (check the spelling; see the example files for the allowed keys)")
    return out


def load(path: str | Path, typ: type[T]) -> T:
    """Read and parse a TOML file into `typ`, strictly."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(str(p), "", "file not found") from None
    except OSError as err:
        raise ConfigError(str(p), "", f"cannot read: {err}") from None
    return loads(text, typ, str(p))
