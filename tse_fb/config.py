"""Typed configuration: frozen dataclasses loaded from TOML, checked on load.

Every program's config is a dataclass whose fields carry a one-line comment in
``metadata["doc"]``. :func:`from_mapping` turns a TOML table into such a
dataclass with ``msgspec.convert`` and refuses a missing key, an unknown key, a
wrong type, a non-finite float or a value a field's own check rejects, with an
error that names ``section.field`` and the value. Nested dataclasses are nested
TOML tables. ``python -m tse_fb.config_template`` writes each field's doc above
its key in the shipped TOMLs.
"""
from __future__ import annotations

import dataclasses
import math
import re
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import msgspec

T = TypeVar("T")


class ConfigError(ValueError):
    """A config file, section or field is missing or has a bad value."""


def field(default: Any = dataclasses.MISSING, *, doc: str = "", check=None, default_factory=dataclasses.MISSING):
    """A dataclass field with a doc string and an optional value check.

    ``check(value)`` returns an error string (``"must be > 0"``) or None.
    """
    meta = {"doc": doc, "check": check}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def positive(v) -> str | None:
    return None if v > 0 else "must be > 0"


def non_negative(v) -> str | None:
    return None if v >= 0 else "must be >= 0"


def ipv4(v: str) -> str | None:
    """Check: a dotted IPv4 address."""
    import socket
    try:
        socket.inet_aton(v)
    except OSError:
        return "must be an IPv4 address"
    return None


def read_toml(path: str | Path) -> dict:
    """Read a TOML file; a missing or unparsable file is a ConfigError naming it."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file {str(path)!r} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {str(path)!r} is not valid TOML: {exc}") from None


_HINTS: dict = {}


def _hints(cls) -> dict:
    """``cls``'s resolved annotations (cached: start-up only, but resolving is slow)."""
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _convert(value, tp, where: str):
    """``msgspec.convert`` of a TOML value to ``tp``; its error worded with ``where`` and the value."""
    try:
        return msgspec.convert(value, type=tp, strict=True)
    except msgspec.ValidationError as exc:
        if isinstance(exc.__cause__, ConfigError):  # raised by a __post_init__ as it is
            raise exc.__cause__ from None
        raise ConfigError(_explain(str(exc), value, tp, where)) from None


def _members(tp) -> tuple:
    """The types of ``X | Y | None`` but None; ``(tp,)`` for any other type."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return tuple(a for a in typing.get_args(tp) if a is not type(None))
    return (tp,)


def _explain(message: str, value, tp, where: str) -> str:
    """msgspec's ``"Expected `float`, got `str` - at `$.a[1]`"`` as ``"where.a[1] must be a number, got 'x'"``."""
    text, _, path = message.rpartition(" - at `")
    if not text:
        text, path = message, "$`"
    for key, index in re.findall(r"\.([^.\[`]+)|\[(\d+)\]", path[1:-1]):
        where = _join(where, key) if key else f"{where}[{index}]"
        value = value[key] if key else value[int(index)]
        tp = _member(tp, key or int(index))
    got = f", got {value!r}"
    members = _members(tp)
    if len(members) > 1 and isinstance(value, (list, tuple)):  # "one value or one per scissor": the array's
        arrays = [m for m in members if typing.get_origin(m) in (tuple, list)]
        members = arrays or members
    tp = members[0] if len(members) == 1 else tp  # several: msgspec's "`int | str`" says it
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is tuple and text.startswith("Expected `array` of length"):
        return f"{where} must have {len(args)} elements, got {len(value)}: {value!r}"
    if text.startswith("Expected `") or text.startswith("Invalid enum value"):
        if origin is typing.Literal:
            return f"{where} must be one of {list(args)}{got}"
        kind = "a table" if dataclasses.is_dataclass(tp) else _KIND.get(origin or tp)
        return f"{where} must be {kind or text.removeprefix('Expected ').split(', got')[0]}{got}"
    return f"{where or 'config'}: {text}"  # a __post_init__ cross-field check


_KIND = {float: "a number", int: "an integer", bool: "true or false", str: "a string",
         tuple: "an array", list: "an array", dict: "a table"}


def _member(tp, key):
    """The type of item ``key`` (field name or index) inside type ``tp``."""
    tp = _members(tp)[0]
    if dataclasses.is_dataclass(tp):
        return _hints(tp)[key]
    args = typing.get_args(tp)
    if typing.get_origin(tp) is tuple:
        return args[0] if len(args) == 2 and args[1] is Ellipsis else args[key]
    if typing.get_origin(tp) in (list, dict):
        return args[-1]
    return tp


def _refuse(tp, value, where: str) -> None:
    """What msgspec does not check, leaves first: unknown and missing keys, non-finite
    floats, each field's own ``check``. ``tp`` is the annotated type of ``value``."""
    if isinstance(value, dict):
        cls = next((t for t in _members(tp) if dataclasses.is_dataclass(t)), None)
        if cls is not None:
            _refuse_table(cls, value, where)
        elif typing.get_origin(tp) is dict:
            for k, v in value.items():
                _refuse(_member(tp, k), v, _join(where, str(k)))
    elif isinstance(value, (list, tuple)) and typing.get_origin(_members(tp)[0]) in (tuple, list):
        fixed = typing.get_args(_members(tp)[0])
        for i, v in enumerate(value):
            if typing.get_origin(_members(tp)[0]) is tuple and fixed[-1] is not Ellipsis and i >= len(fixed):
                break  # the length error is msgspec's
            _refuse(_member(tp, i), v, f"{where}[{i}]")
    elif isinstance(value, float) and not math.isfinite(value) and float in _members(tp):
        raise ConfigError(f"{where} must be finite, got {value!r}")


def _refuse_table(cls, data: dict, where: str) -> None:
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        key = unknown[0]
        raise ConfigError(f"unknown key {_join(where, key)} = {data[key]!r} (known: {', '.join(sorted(fields))})")
    hints = _hints(cls)
    for name, f in fields.items():
        key = _join(where, name)
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"missing key {key}" + (f" ({f.metadata['doc']})" if f.metadata.get("doc") else ""))
            continue
        _refuse(hints[name], data[name], key)
        check = f.metadata.get("check")
        if check is not None:
            problem = check(_convert(data[name], hints[name], key))
            if problem:
                raise ConfigError(f"{key} = {data[name]!r} {problem}")


def from_mapping(cls: type[T], data: dict, where: str = "") -> T:
    """Build dataclass ``cls`` from a TOML table with msgspec, refusing bad or unknown keys.

    Errors name ``where.field`` and the value: a missing or unknown key, a wrong type,
    a non-finite float, a value the field's ``check`` rejects, a ``__post_init__`` error.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__} must be a table, got {data!r}")
    _refuse_table(cls, data, where)
    return _convert(data, cls, where)


def to_mapping(obj) -> dict:
    """A dataclass as a plain TOML-ready table (tuples become lists, None dropped)."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if v is None:
            continue
        if dataclasses.is_dataclass(v):
            v = to_mapping(v)
        elif isinstance(v, tuple):
            v = [to_mapping(x) if dataclasses.is_dataclass(x) else x for x in v]
        out[f.name] = v
    return out


def dumps_toml(table: dict, _prefix: str = "") -> str:
    """Write a table of scalars, arrays and sub-tables as TOML (enough for our configs)."""
    scalars, tables = [], []
    for k, v in table.items():
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            scalars.append(f"{k} = {_toml_value(v)}")
    out = "\n".join(scalars) + ("\n" if scalars else "")
    for k, v in tables:
        name = f"{_prefix}{k}"
        out += f"\n[{name}]\n" + dumps_toml(v, name + ".")
    return out


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")
