"""Typed configuration: frozen dataclasses loaded from TOML, checked on load.

Every program's config is a dataclass whose fields carry a one-line comment in
``metadata["doc"]``. :func:`from_mapping` turns a TOML table into such a
dataclass and refuses a missing key, an unknown key, a wrong type or a value a
field's own check rejects, with an error that names ``section.field`` and the
value. Nested dataclasses are nested TOML tables.
"""
from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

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


def _convert(tp, value, where: str):
    """Convert one TOML value to the annotated type ``tp`` or raise ConfigError."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, where)
            except ConfigError as exc:
                # an array is wrong as an array, not as the scalar alternative
                errors.append((isinstance(value, (list, tuple)) != (typing.get_origin(a) is tuple), str(exc)))
        raise ConfigError(min(errors, key=lambda e: e[0])[1] if errors else f"{where} = {value!r} has the wrong type")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a table, got {value!r}")
        return from_mapping(tp, value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where} must have {len(args)} elements, got {len(value)}: {value!r}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a table, got {value!r}")
        return {str(k): _convert(args[1], v, f"{where}.{k}") for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be finite, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    if typing.get_origin(tp) is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where} must be one of {list(args)}, got {value!r}")
        return value
    return value


def from_mapping(cls: type[T], data: dict, where: str = "") -> T:
    """Build dataclass ``cls`` from a TOML table, refusing bad or unknown keys."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    prefix = f"{where}." if where else ""
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"unknown key {prefix}{unknown[0]} = {data[unknown[0]]!r} "
                          f"(known: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, f in fields.items():
        key = f"{prefix}{name}"
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"missing key {key}" + (f" ({f.metadata['doc']})" if f.metadata.get("doc") else ""))
            continue
        value = _convert(hints[name], data[name], key)
        check = f.metadata.get("check")
        if check is not None:
            problem = check(value)
            if problem:
                raise ConfigError(f"{key} = {data[name]!r} {problem}")
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as exc:  # a dataclass's __post_init__ cross-field check
        raise ConfigError(f"{where or cls.__name__}: {exc}") from None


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
