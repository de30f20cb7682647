"""The recorder: every message under the robot prefix into one MCAP file per run.

Each zenoh key becomes an MCAP channel (topic = the full key, message encoding
``json``) with the message type's JSON Schema (schema encoding ``jsonschema``),
so that the log opens in Foxglove. The file is written unchunked and flushed
after every message: a run that is killed keeps every message received up to
the kill (the file then lacks only its summary section; :func:`tse_fb.log_reader.read_log` and
Foxglove both read such a file). A clean stop writes the summary and footer.
"""
from __future__ import annotations

import argparse
import dataclasses
import signal
import threading
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from .config import field
from .logs import write_line
from .messages import MESSAGE_TYPES, now_ns, schema_bytes
from .sysconfig import SystemConfig
from .transport import Keys, open_session


@dataclasses.dataclass(frozen=True)
class RecorderConfig:
    """``[recorder]``: where and what to record."""

    out: str = field("runs/log.mcap", doc="MCAP file to write (relative to the working directory)")


class McapLog:
    """An MCAP file being written: one channel per key, a schema per message type."""

    def __init__(self, path: str | Path, prefix: str, metadata: dict[str, str] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, use_chunking=False, compression=CompressionType.NONE,
                              repeat_channels=True, repeat_schemas=True)
        self._writer.start(profile="", library="tse-fb")
        if metadata:
            self._writer.add_metadata("tse-fb", {k: str(v) for k, v in metadata.items()})
        self._keys = Keys(prefix)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self.count = 0
        self.closed = False
        self._file.flush()

    def _channel(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            cls = MESSAGE_TYPES.get(self._keys.suffix(key))
            if cls is not None:
                sid = self._schemas.get(cls.__name__)
                if sid is None:
                    sid = self._writer.register_schema(f"tse_fb.{cls.__name__}", "jsonschema", schema_bytes(cls))
                    self._schemas[cls.__name__] = sid
            else:
                sid = 0  # a key with no known type: recorded schemaless
            cid = self._writer.register_channel(key, "json", sid)
            self._channels[key] = cid
        return cid

    def write(self, key: str, data: bytes, log_time_ns: int | None = None, publish_time_ns: int | None = None,
              sequence: int = 0) -> None:
        """Append one message and flush it to the OS (so a kill cannot lose it)."""
        log_time_ns = now_ns() if log_time_ns is None else log_time_ns
        with self._lock:
            if self.closed:
                return
            self._writer.add_message(self._channel(key), log_time_ns, data,
                                     publish_time_ns or log_time_ns, sequence & 0xFFFFFFFF)
            self._file.flush()
            self.count += 1

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._writer.finish()
            self._file.close()


def record(config: SystemConfig, out: str | Path, stop: threading.Event, metadata: dict | None = None,
           ready: threading.Event | None = None) -> int:
    """Record ``<prefix>/**`` into ``out`` until ``stop`` is set; returns the message count."""
    zcfg = config.zenoh("recorder")
    log = McapLog(out, zcfg.prefix, metadata)
    keys = Keys(zcfg.prefix)
    try:
        with open_session(zcfg) as session:
            def on_sample(sample):
                log.write(str(sample.key_expr), sample.payload.to_bytes(), now_ns())

            sub = session.declare_subscriber(keys.all, on_sample)
            if ready is not None:
                ready.set()
            while not stop.wait(0.1):
                pass
            sub.undeclare()
    finally:
        log.close()
    return log.count


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="system config TOML (uses [recorder] and [zenoh])")
    p.add_argument("--out", help="MCAP file to write (default: [recorder].out)")


def main(args: argparse.Namespace) -> int:
    config = SystemConfig(args.config)
    rcfg = config.section("recorder", RecorderConfig, required=False)
    out = args.out or rcfg.out
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    t0 = time.monotonic()
    n = record(config, out, stop)
    write_line(f"recorder: {n} messages in {time.monotonic() - t0:.1f} s -> {out}")
    return 0
