"""The recorder: every message under the robot prefix into one MCAP file per run.

Each zenoh key becomes an MCAP channel (topic = the full key, message encoding
``json``) with the message type's JSON Schema (schema encoding ``jsonschema``),
so that the log opens in Foxglove. The file is written unchunked and, after
every message, ends in a footer (:class:`SealedFile`): a run that is killed
keeps every message received up to the kill in a file that any MCAP reader
opens (mcap's ``make_reader``, Foxglove), lacking only the summary's index. A
clean stop writes the summary. ``tse-fb record --recover FILE`` rewrites a
log cut short otherwise (a torn last write, a full disk) into a complete one
(:mod:`tse_fb.log_recover`).
"""
from __future__ import annotations

import argparse
import dataclasses
import io
import os
import signal
import threading
import time
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer

from .access import owner
from .clock import clock_for
from .config import ConfigError, field
from .log_recover import MAGIC, LogRecoveryError, log_writer, recover
from .logs import write_line
from .messages import MESSAGE_TYPES, now_ns, schema_bytes
from .sysconfig import SystemConfig
from .transport import Keys, open_session


@dataclasses.dataclass(frozen=True)
class RecorderConfig:
    """``[recorder]``: where and what to record."""

    out: str = field("runs/log.mcap", doc="MCAP file to write (relative to the working directory)")


def _seal() -> bytes:
    """A data-section end, a footer pointing at no summary, and the closing magic."""
    rb = RecordBuilder()
    DataEnd(data_section_crc=0).write(rb)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(rb)
    return rb.end() + MAGIC


class SealedFile:
    """A file that is a complete MCAP file after every flush.

    The mcap Writer writes into it; a flush writes the pending records followed by
    a seal (DataEnd, a footer with no summary, the magic) in one system call, and
    the next flush overwrites the seal with the next records. A kill between two
    flushes leaves a file that readers open without repair; a kill inside one
    (a write torn by the kernel) leaves what ``--recover`` repairs.
    """

    SEAL = _seal()

    def __init__(self, path: str | Path):
        self._raw = io.FileIO(path, "w")
        self._fd = self._raw.fileno()
        self._pos = 0  # file offset where the seal starts (end of the records)
        self._pending: list[bytes] = []
        self._pending_bytes = 0

    def write(self, data: bytes) -> int:
        self._pending.append(data)
        n = len(data)
        self._pending_bytes += n
        return n

    def tell(self) -> int:
        return self._pos + self._pending_bytes

    def flush(self, seal: bool = True) -> None:
        parts = self._pending
        size = self._pending_bytes
        if seal:
            parts.append(self.SEAL)
            size += len(self.SEAL)
        if _pwritev is None or _pwritev(self._fd, parts, self._pos) != size:
            self._write_rest(parts)
        self._pos += self._pending_bytes
        self._pending, self._pending_bytes = [], 0

    def _write_rest(self, parts: list[bytes]) -> None:
        """Write ``parts`` at the seal's offset with seek and write: where the OS has no pwritev,
        or a write was taken in parts (writing it all again is harmless)."""
        data = memoryview(b"".join(parts))
        self._raw.seek(self._pos)
        done = 0
        while done < len(data):
            done += self._raw.write(data[done:])

    def close(self) -> None:
        """Write what is pending without a seal (the writer has written its own footer) and close."""
        self.flush(seal=False)
        self._raw.truncate(self._pos)
        self._raw.close()


_pwritev = getattr(os, "pwritev", None)  # one system call for the records and the seal (POSIX)


class McapLog:
    """An MCAP file being written: one channel per key, a schema per message type."""

    def __init__(self, path: str | Path, prefix: str, metadata: dict[str, str] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = SealedFile(self.path)
        self._writer = log_writer(self._file)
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
        """Append one message and write it to the OS with a seal after it (so a kill neither loses it
        nor leaves a file that needs repair)."""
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
            clock = clock_for(session, zcfg, "recorder")

            def on_sample(sample):
                key = str(sample.key_expr)
                data = sample.payload.to_bytes()
                role = owner(keys.suffix(key))
                offset = clock.offset_ns(role) if role else 0
                log.write(key, align(data, offset) if offset else data, now_ns())

            sub = session.declare_subscriber(keys.all, on_sample)
            if ready is not None:
                ready.set()
            while not stop.wait(0.1):
                pass
            sub.undeclare()
            clock.close()
    finally:
        log.close()
    return log.count


def align(data: bytes, offset_ns: int) -> bytes:
    """A message from a host whose clock is ``offset_ns`` ahead of ours, with every absolute time
    (the ``*_ns`` fields) on our clock: the log holds one clock. Not JSON: as it came."""
    import msgspec
    try:
        msg = msgspec.json.decode(data)
    except msgspec.DecodeError:
        return data
    if not isinstance(msg, dict):
        return data
    for k, v in msg.items():
        if k.endswith("_ns") and type(v) is int and v > 0:
            msg[k] = v - offset_ns
    return msgspec.json.encode(msg)


def recover_unclean(path: str | Path, exit_code: int | None) -> str | None:
    """Recover the log ``path`` in place when the recorder that wrote it did not exit cleanly
    (``exit_code`` not 0: killed or crashed); returns a line saying what was done, or None."""
    if exit_code == 0 or not Path(path).exists():
        return None
    try:
        got = recover(path)
    except LogRecoveryError as exc:
        return f"recorder exited with {exit_code}; its log was not recovered: {exc}"
    return f"recorder exited with {exit_code}; {_recovered_line(got)}"


def _recovered_line(got) -> str:
    state = f"kept {got.kept_bytes} of {got.total_bytes} bytes" + ("; it had its summary already" if got.had_summary else "")
    return f"recovered {got.messages} messages on {got.channels} channels ({state}) -> {got.out}"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", help="system config TOML (uses [recorder] and [zenoh]); not with --recover")
    p.add_argument("--out", help="MCAP file to write (default: [recorder].out; with --recover: FILE, rewritten in place)")
    p.add_argument("--recover", metavar="FILE",
                   help="rewrite a log cut short (a killed recorder, a full disk) into a complete MCAP with summary "
                        "and footer, keeping every whole record, then exit")


def main(args: argparse.Namespace) -> int:
    if args.recover is not None:
        if args.config is not None:
            raise ConfigError(f"--recover takes no config (got {args.config!r})")
        write_line(f"recorder: {_recovered_line(recover(args.recover, args.out))}")
        return 0
    if args.config is None:
        raise ConfigError("a system config TOML is needed to record (or --recover FILE to repair a log)")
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
