"""Replay sources: a Motive CSV export, or a recorded MCAP log, behind the live source's interface.

Motive CSV export (format 1.2x): a metadata line (``Format Version,1.23,...,
Length Units,Meters,...``), a blank line, header rows ``Type`` (``Marker``,
``Rigid Body``, ``Rigid Body Marker``, ...), ``Name`` (``plate:Marker1``),
``ID``, optionally ``Parent``, the category row (``Position``, ``Rotation``,
...), the axis row ``Frame,Time (Seconds),X,Y,Z,...``, then one row per frame;
an occluded marker has empty cells. Columns are found by their headers, so extra
assets, a TimeCode column or a different column order do not matter. Positions
are in Motive's frame and in the file's length unit; the bridge applies
``mocap2base``.

MCAP log (the recorder's format): ``MarkerFrame`` messages encoded as JSON on a
channel whose topic is the full zenoh key (``tse/tse1/mocap/markers``), message
encoding ``json``, schema encoding ``jsonschema``. They are in the base frame
already. With ``restamp`` the replayed frames carry times of now, each keeping its
recorded capture-to-arrival latency.

Both replay at the recorded pace times ``speed`` (``speed = 0``: as fast as
possible) and refuse bad rows or messages with a count, never a crash.
"""
from __future__ import annotations

import csv
import dataclasses
import math
import struct
import time
from pathlib import Path

from tse_fb.config import ConfigError, field, non_negative
from tse_fb.messages import MarkerFrame, MessageError, decode, now_ns

from .mocap_source import MocapSource, SourceFrame, register

LENGTH_UNITS = {"meters": 1.0, "metres": 1.0, "millimeters": 1e-3, "millimetres": 1e-3,
                "centimeters": 1e-2, "centimetres": 1e-2}
_HEADER_LABELS = ("Type", "Name", "ID", "Parent")


@dataclasses.dataclass(frozen=True)
class CsvReplayConfig:
    """``[mocap.csv]``: replay of a Motive CSV export."""

    path: str = field("", doc="the CSV file, relative to the config file")
    marker_names: tuple[str, str, str] = field(("plate:Marker1", "plate:Marker2", "plate:Marker3"),
                                               doc="column name of apex 1, 2, 3 markers in the export")
    marker_type: str = field("Marker", doc="column type to read: 'Marker' (measured) or 'Rigid Body Marker' "
                                           "(Motive's solved positions)")
    speed: float = field(1.0, doc="replay speed (1: as recorded, 0: as fast as possible)", check=non_negative)
    loop: bool = field(False, doc="start again at the end")
    delay_s: float = field(0.0, doc="capture -> arrival latency to stamp on replayed frames (s)",
                           check=non_negative)


@dataclasses.dataclass(frozen=True)
class McapReplayConfig:
    """``[mocap.mcap]``: replay of MarkerFrame messages from a recorded MCAP log."""

    path: str = field("", doc="the MCAP file, relative to the config file")
    topic: str = field("", doc="channel topic to read ('' : any topic ending in '/mocap/markers')")
    speed: float = field(1.0, doc="replay speed (1: as recorded, 0: as fast as possible)", check=non_negative)
    loop: bool = field(False, doc="start again at the end")
    restamp: bool = field(True, doc="stamp replayed frames with times of now (keeping each frame's latency)")


class MotiveCsvError(ValueError):
    """A Motive CSV export that cannot be read (names the file, row and column)."""


class MotiveCsv:
    """The three apex markers' columns of a Motive CSV export.

    ``rows`` holds ``(frame_number, time_s, markers (3 x 3, m, Motive frame), valid (3))``.
    """

    def __init__(self, path: str | Path, marker_names, marker_type: str = "Marker"):
        self.path = Path(path)
        self.bad_rows: list[str] = []
        try:
            with self.path.open(newline="", encoding="utf-8-sig") as f:
                table = list(csv.reader(f))
        except FileNotFoundError:
            raise ConfigError(f"Motive CSV {str(self.path)!r} does not exist") from None
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise MotiveCsvError(f"{self.path}: cannot read as CSV: {exc}") from None
        if not table or not table[0] or table[0][0].strip() != "Format Version":
            raise MotiveCsvError(f"{self.path}: not a Motive CSV export (line 1 does not start with 'Format Version')")
        meta = {table[0][i].strip(): table[0][i + 1].strip() for i in range(0, len(table[0]) - 1, 2)}
        self.meta = meta
        unit = meta.get("Length Units", "Meters").lower()
        if unit not in LENGTH_UNITS:
            raise MotiveCsvError(f"{self.path}: unknown Length Units {meta.get('Length Units')!r}")
        self.scale = LENGTH_UNITS[unit]
        axis_row = next((i for i, r in enumerate(table) if len(r) >= 2 and r[0].strip() == "Frame"
                         and r[1].strip().startswith("Time")), None)
        if axis_row is None:
            raise MotiveCsvError(f"{self.path}: no 'Frame,Time (Seconds),...' header row")
        headers: dict[str, list[str]] = {}
        unlabeled = []
        for r in table[1:axis_row]:
            if not any(c.strip() for c in r):
                continue
            label = (r[1].strip() if len(r) > 1 else "") or r[0].strip()
            if label in _HEADER_LABELS:
                headers[label] = r
            else:
                unlabeled.append(r)
        # exports without row labels: Type, Name, ID in order; the category row (Position, ...) last
        if unlabeled:
            headers["Category"] = unlabeled[-1]
            for label, r in zip([lb for lb in ("Type", "Name", "ID") if lb not in headers], unlabeled[:-1]):
                headers[label] = r
        for need in ("Type", "Name"):
            if need not in headers:
                raise MotiveCsvError(f"{self.path}: no {need!r} header row above the axis row")
        axes = table[axis_row]

        def cell(row, c):
            return row[c].strip().strip('"') if row is not None and c < len(row) else ""

        self.columns = []
        for k, name in enumerate(marker_names):
            col = None
            for c in range(2, len(axes) - 2):
                if (cell(headers["Type"], c) == marker_type and cell(headers["Name"], c) == name
                        and cell(headers.get("Category"), c) in ("Position", "")
                        and [cell(axes, c + j) for j in range(3)] == ["X", "Y", "Z"]):
                    col = c
                    break
            if col is None:
                names = sorted({cell(headers["Name"], c) for c in range(2, len(axes))
                                if cell(headers["Type"], c) == marker_type})
                raise MotiveCsvError(f"{self.path}: no {marker_type!r} columns named {name!r} for apex {k + 1} "
                                     f"(the export has {names})")
            self.columns.append(col)
        self.rows = []
        for i, r in enumerate(table[axis_row + 1:], start=axis_row + 2):
            if not any(c.strip() for c in r):
                continue
            try:
                fn = int(r[0])
                t = float(r[1])
                if not math.isfinite(t):
                    raise ValueError(f"time {r[1]!r}")
                pos, valid = [], []
                for col in self.columns:
                    vals = [cell(r, col + j) for j in range(3)]
                    if any(v == "" for v in vals):
                        pos.append((0.0, 0.0, 0.0))
                        valid.append(False)
                        continue
                    xyz = tuple(float(v) * self.scale for v in vals)
                    ok = all(math.isfinite(x) for x in xyz)
                    pos.append(xyz if ok else (0.0, 0.0, 0.0))
                    valid.append(ok)
            except (ValueError, IndexError) as exc:
                self.bad_rows.append(f"{self.path}:{i}: {exc}")
                continue
            self.rows.append((fn, t, tuple(pos), tuple(valid)))


def _pace(t_rel: float, start: float, speed: float, stop) -> bool:
    """Sleep until ``t_rel`` (recorded seconds since the first frame) at ``speed``; False if stopped."""
    if speed <= 0:
        return not stop.is_set()
    delay = start + t_rel / speed - time.monotonic()
    if delay > 0:
        return not stop.wait(delay)
    return not stop.is_set()


@register
class CsvReplaySource(MocapSource):
    """Replays the apex markers of a Motive CSV export."""

    kind = "csv"
    config_class = CsvReplayConfig
    malformed_kinds = frozenset({"bad csv rows"})

    @classmethod
    def from_config(cls, cfg: CsvReplayConfig, base_dir: Path, log) -> "CsvReplaySource":
        return cls(cfg, base_dir, log)

    def __init__(self, cfg: CsvReplayConfig, base_dir: Path, log):
        super().__init__(log)
        if not cfg.path:
            raise ConfigError("mocap.csv.path is empty: name the Motive CSV export to replay")
        self.cfg = cfg
        self.path = Path(base_dir) / cfg.path
        self.take: MotiveCsv | None = None

    def open(self):
        try:
            self.take = MotiveCsv(self.path, self.cfg.marker_names, self.cfg.marker_type)
        except MotiveCsvError as exc:
            raise ConfigError(str(exc)) from None
        for msg in self.take.bad_rows:
            self.refuse("bad csv rows", msg)
        self.log(f"replaying {len(self.take.rows)} frames of {self.path}")

    def run(self, emit, stop):
        rows = self.take.rows
        if not rows:
            return
        delay_ns = int(self.cfg.delay_s * 1e9)
        while True:
            start, t0 = time.monotonic(), rows[0][1]
            for fn, t, pos, valid in rows:
                if not _pace(t - t0, start, self.cfg.speed, stop):
                    return
                rx = now_ns()
                emit(SourceFrame(fn, pos, valid, "mocap", rx, rx - delay_ns))
            if not self.cfg.loop:
                return

    def describe(self) -> str:
        return f"csv {self.path.name}"

    def server_info(self) -> dict:
        return {"source": self.kind, "path": str(self.path), "metadata": self.take.meta if self.take else None}


@register
class McapReplaySource(MocapSource):
    """Replays MarkerFrame messages of a recorded MCAP log."""

    kind = "mcap"
    config_class = McapReplayConfig
    malformed_kinds = frozenset({"bad messages", "bad log"})

    @classmethod
    def from_config(cls, cfg: McapReplayConfig, base_dir: Path, log) -> "McapReplaySource":
        return cls(cfg, base_dir, log)

    def __init__(self, cfg: McapReplayConfig, base_dir: Path, log):
        super().__init__(log)
        if not cfg.path:
            raise ConfigError("mocap.mcap.path is empty: name the MCAP log to replay")
        self.cfg = cfg
        self.path = Path(base_dir) / cfg.path
        self.topics: list[str] = []

    def _records(self):
        """The log's records in file order; a tail cut short by a killed recorder ends them, counted."""
        from mcap.exceptions import McapError
        from mcap.stream_reader import StreamReader
        with self.path.open("rb") as f:
            try:
                yield from StreamReader(f, skip_magic=False, record_size_limit=64 << 20).records
            except (McapError, EOFError, ValueError, OSError, struct.error) as exc:
                self.refuse("bad log", f"{self.path}: {type(exc).__name__}: {exc} (replay stops here)")

    def open(self):
        from mcap.records import Channel
        if not self.path.exists():
            raise ConfigError(f"MCAP log {str(self.path)!r} does not exist")
        seen = []
        for rec in self._records():
            if isinstance(rec, Channel):
                seen.append(rec.topic)
                if self._wanted(rec.topic):
                    self.topics.append(rec.topic)
                    break
        if not self.topics:
            raise ConfigError(f"MCAP log {str(self.path)!r} has no channel "
                              f"{self.cfg.topic or '*/mocap/markers'!r} (it has {sorted(set(seen))})")
        self.counts.clear()
        self.log(f"replaying {', '.join(self.topics)} from {self.path}")

    def _wanted(self, topic: str) -> bool:
        return topic == self.cfg.topic if self.cfg.topic else topic.endswith("/mocap/markers")

    def run(self, emit, stop):
        from mcap.records import Channel, Message
        while True:
            start, t0 = time.monotonic(), None
            channels: dict[int, Channel] = {}
            for rec in self._records():
                if isinstance(rec, Channel):
                    channels[rec.id] = rec
                    continue
                if not isinstance(rec, Message):
                    continue
                channel = channels.get(rec.channel_id)
                if channel is None or not self._wanted(channel.topic):
                    continue
                if channel.message_encoding != "json":
                    self.refuse("not json", f"channel {channel.topic!r} encoding {channel.message_encoding!r}")
                    continue
                try:
                    m = decode(rec.data, MarkerFrame)
                except MessageError as exc:
                    self.refuse("bad messages", f"{channel.topic} at {rec.log_time}: {exc}")
                    continue
                t0 = rec.log_time if t0 is None else t0
                if not _pace((rec.log_time - t0) / 1e9, start, self.cfg.speed, stop):
                    return
                if self.cfg.restamp:
                    rx = now_ns()
                    orig_rx = m.received_ns or m.publish_ns or m.stamp_ns
                    stamp = rx - max(0, orig_rx - m.stamp_ns)
                else:
                    rx, stamp = (m.received_ns or m.publish_ns), m.stamp_ns
                emit(SourceFrame(m.frame_number, m.markers_base_m, m.valid, "base", rx, stamp))
            if not self.cfg.loop:
                return

    def describe(self) -> str:
        return f"mcap {self.path.name}"

    def server_info(self) -> dict:
        return {"source": self.kind, "path": str(self.path), "topics": self.topics}
