"""Mocap sources: what the mocap bridge reads frames from, behind one small interface, and their registry.

A source class declares, in its own module, everything the bridge needs of it:

* ``kind``: its type string, chosen by ``[mocap] source = "<kind>"``;
* ``config_class``: the dataclass of its own table ``[mocap.<kind>]``;
* ``from_config(cfg, base_dir, log)``: how it is built from that table;
* ``malformed_kinds``: which of its refusal counts are malformed input (the
  bridge sums them into ``malformed_packets``).

``@register`` puts the class in the registry; :func:`sources` imports the
built-in source modules (:data:`BUILTIN_MODULES`) first, so the bridge names no
source. A source anywhere else (a lab's Vicon module, a test's scripted source)
registers itself the same way when its module is imported, by the caller or
through ``[mocap] modules``.

Each source ``open()``s, then ``run(emit, stop)`` calls ``emit(SourceFrame)``
once per frame until ``stop`` is set or the data ends, and ``close()``s. The
bridge does the rest (frame transform, gap counting, publishing), the same for
every source.
"""
from __future__ import annotations

import collections
import dataclasses
import importlib
import threading
from pathlib import Path
from typing import Callable, ClassVar, Literal, NamedTuple

from tse_fb.config import ConfigError

Vec3 = tuple[float, float, float]

BUILTIN_MODULES = ("bridges.natnet_client", "bridges.mocap_replay")
"""The modules of the built-in sources, imported by :func:`sources` so that their ``@register`` runs."""


class SourceFrame(NamedTuple):
    """One frame of the three apex markers, as a source delivers it."""

    frame_number: int
    markers: tuple[Vec3, Vec3, Vec3]   # apex 1, 2, 3; meaningless where not valid
    valid: tuple[bool, bool, bool]
    frame: Literal["mocap", "base"]    # "mocap": the bridge applies mocap2base; "base": already base frame
    received_ns: int                   # arrival on this host (host clock)
    stamp_ns: int                      # capture (mid-exposure) time on this host's clock


class MocapSource:
    """Base of every source. Subclasses set ``kind``, ``config_class``, ``malformed_kinds``, define
    ``from_config`` and implement ``open``, ``run``, ``close``."""

    kind: ClassVar[str] = ""
    config_class: ClassVar[type] = type(None)             # the dataclass of [mocap.<kind>]
    malformed_kinds: ClassVar[frozenset[str]] = frozenset()  # keys of ``counts`` that are malformed input

    def __init__(self, log: Callable[[str], None]):
        self.log = log
        self.counts: collections.Counter = collections.Counter()  # refusals and events, by kind

    @classmethod
    def from_config(cls, cfg, base_dir: Path, log: Callable[[str], None]) -> "MocapSource":
        """The source built from its ``[mocap.<kind>]`` table ``cfg`` (a ``config_class``);
        relative paths are taken from ``base_dir`` (the config file's folder)."""
        raise NotImplementedError

    def open(self) -> None:
        raise NotImplementedError

    def run(self, emit: Callable[[SourceFrame], None], stop: threading.Event) -> None:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def describe(self) -> str:
        """One short line for status displays."""
        return self.kind

    def server_info(self) -> dict:
        """What the source knows about its server (JSON-ready)."""
        return {"source": self.kind}

    def model(self) -> dict:
        """The model definitions the source knows (JSON-ready)."""
        return {}

    def refuse(self, kind: str, message: str) -> None:
        self.counts[kind] += 1
        n = self.counts[kind]
        if n <= 10 or n % 1000 == 0:
            self.log(f"refused ({kind}, #{n}): {message}")


SOURCES: dict[str, type[MocapSource]] = {}
"""Source type string -> class; filled by :func:`register`. Read it through :func:`sources`."""


def register(cls: type[MocapSource]) -> type[MocapSource]:
    """Class decorator: make ``cls`` the source of ``[mocap] source = cls.kind``.

    Refuses (TypeError) a class that does not declare its kind, its config table, its own
    ``from_config`` and its malformed kinds, or a kind another class already holds.
    """
    name = f"{cls.__module__}.{cls.__qualname__}"
    if not (isinstance(cls, type) and issubclass(cls, MocapSource)):
        raise TypeError(f"{name} is not a MocapSource")
    if not isinstance(cls.kind, str) or not cls.kind.isidentifier():
        raise TypeError(f"{name}.kind = {cls.kind!r} must be a name (the [mocap.<kind>] table's)")
    if not dataclasses.is_dataclass(cls.config_class):
        raise TypeError(f"{name}.config_class = {cls.config_class!r} must be the dataclass of [mocap.{cls.kind}]")
    if "from_config" not in vars(cls):
        raise TypeError(f"{name} must define its own from_config (building it from [mocap.{cls.kind}])")
    if not (isinstance(cls.malformed_kinds, frozenset) and all(isinstance(k, str) for k in cls.malformed_kinds)):
        raise TypeError(f"{name}.malformed_kinds = {cls.malformed_kinds!r} must be a frozenset of count names")
    held = SOURCES.get(cls.kind)
    if held is not None and f"{held.__module__}.{held.__qualname__}" != name:   # the same class again: a reload
        raise TypeError(f"mocap source kind {cls.kind!r} of {name} is already {held.__module__}.{held.__qualname__}'s")
    SOURCES[cls.kind] = cls
    return cls


_builtin_loaded = False


def sources() -> dict[str, type[MocapSource]]:
    """Every registered source by kind: the built-in ones (imported here) and any registered since."""
    global _builtin_loaded
    if not _builtin_loaded:
        for module in BUILTIN_MODULES:
            importlib.import_module(module)
        _builtin_loaded = True
    return SOURCES


def lookup(kind: str, where: str = "mocap.source") -> type[MocapSource]:
    """The source class of ``kind``; a ConfigError naming ``where``, the value and the known kinds otherwise."""
    known = sources()
    if kind not in known:
        raise ConfigError(f"{where} = {kind!r} must be one of {sorted(known)}")
    return known[kind]


def import_modules(names) -> None:
    """Import the modules ``names`` so that the sources in them register; a ConfigError names a missing one."""
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise ConfigError(f"mocap.modules: cannot import {name!r}: {exc}") from None
