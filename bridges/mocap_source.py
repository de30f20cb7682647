"""Mocap sources: what the mocap bridge reads frames from, behind one small interface.

A source is chosen by a type string in ``[mocap] source`` through :data:`SOURCES`
(``"natnet"``: a live Motive; ``"csv"``: a Motive CSV export; ``"mcap"``: a
recorded log). Each source ``open()``s, then ``run(emit, stop)`` calls
``emit(SourceFrame)`` once per frame until ``stop`` is set or the data ends,
and ``close()``s. The bridge does the rest (frame transform, gap counting,
publishing), the same for every source.
"""
from __future__ import annotations

import collections
import threading
from typing import Callable, ClassVar, Literal, NamedTuple

Vec3 = tuple[float, float, float]


class SourceFrame(NamedTuple):
    """One frame of the three apex markers, as a source delivers it."""

    frame_number: int
    markers: tuple[Vec3, Vec3, Vec3]   # apex 1, 2, 3; meaningless where not valid
    valid: tuple[bool, bool, bool]
    frame: Literal["mocap", "base"]    # "mocap": the bridge applies mocap2base; "base": already base frame
    received_ns: int                   # arrival on this host (host clock)
    stamp_ns: int                      # capture (mid-exposure) time on this host's clock


class MocapSource:
    """Base of every source. Subclasses set ``kind`` and implement ``open``, ``run``, ``close``."""

    kind: ClassVar[str] = ""

    def __init__(self, log: Callable[[str], None]):
        self.log = log
        self.counts: collections.Counter = collections.Counter()  # refusals and events, by kind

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
"""Source type string -> class; filled by :func:`register`."""


def register(cls: type[MocapSource]) -> type[MocapSource]:
    SOURCES[cls.kind] = cls
    return cls
