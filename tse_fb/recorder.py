"""The recorder: every message under the robot prefix into one MCAP file per run.

Each zenoh key becomes an MCAP channel (topic = the full key, message encoding
``json``) with the message type's JSON Schema (schema encoding ``jsonschema``),
so that the log opens in Foxglove. The file is written unchunked and flushed
after every message: a run that is killed keeps every message received up to
the kill (the file then lacks only its summary section; :func:`read_log` and
Foxglove both read such a file). A clean stop writes the summary and footer.
"""
from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Iterator

import msgspec
import numba
import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message as McapMessage, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from .config import field
from .messages import MESSAGE_TYPES, Message, MessageError, decode, now_ns, schema_bytes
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


@dataclasses.dataclass
class LogRecord:
    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes


# --- reading -----------------------------------------------------------------
# A log of an hour at 360 Hz holds millions of records, too many for a Python
# object per record header. The file is read in blocks; a compiled scan finds
# the records of each block (opcode, length, and for messages the channel and
# times), and only the payloads a caller wants are touched from Python.

_MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x02, 0x04, 0x05, 0x06
_BLOCK_BYTES = 16 * 2**20
_RECORD_LIMIT = 64 * 2**20  # a longer record is treated as a corrupt tail
# columns of a scanned message: channel id, log time, publish time, payload offset, payload length
_M_CH, _M_LOG, _M_PUB, _M_OFF, _M_LEN = range(5)


@numba.njit(cache=True)
def _u64(buf, p):
    v = np.int64(0)
    for i in range(8):
        v |= np.int64(buf[p + i]) << (8 * i)
    return v


@numba.njit(cache=True)
def _scan_block(buf, n, pos, msgs, others):
    """Whole records in ``buf[pos:n]``: messages into ``msgs``, other records (opcode, offset, length) into ``others``.

    Returns (messages, others, position after the last whole record, state):
    state 0 = the block ends inside a record, 1 = footer or corrupt length (stop),
    2 = ``others`` is full (call again from the returned position).
    """
    nm = 0
    no = 0
    while True:
        if pos + 9 > n:
            return nm, no, pos, 0
        op = buf[pos]
        length = _u64(buf, pos + 1)
        if length < 0 or length > _RECORD_LIMIT:
            return nm, no, pos, 1
        body = pos + 9
        if body + length > n:
            return nm, no, pos, 0
        if op == _OP_MESSAGE:
            if length < 22:
                return nm, no, pos, 1
            msgs[nm, _M_CH] = np.int64(buf[body]) | (np.int64(buf[body + 1]) << 8)
            msgs[nm, _M_LOG] = _u64(buf, body + 6)
            msgs[nm, _M_PUB] = _u64(buf, body + 14)
            msgs[nm, _M_OFF] = body + 22
            msgs[nm, _M_LEN] = length - 22
            nm += 1
        else:
            if no == others.shape[0]:
                return nm, no, pos, 2
            others[no, 0] = op
            others[no, 1] = body
            others[no, 2] = length
            no += 1
            if op == _OP_FOOTER:
                return nm, no, body + length, 1
        pos = body + length


@numba.njit(cache=True)
def _gather_json_array(buf, msgs, rows, out):
    """Payloads ``msgs[rows]`` joined as one JSON array ``[p0,p1,...]`` into ``out``; returns its length."""
    k = 0
    out[k] = 91  # '['
    k += 1
    for j in range(rows.shape[0]):
        r = rows[j]
        if j > 0:
            out[k] = 44  # ','
            k += 1
        off = msgs[r, _M_OFF]
        for i in range(msgs[r, _M_LEN]):
            out[k + i] = buf[off + i]
        k += msgs[r, _M_LEN]
    out[k] = 93  # ']'
    return k + 1


def _channel_topic(content: bytes) -> tuple[int, str]:
    """(channel id, topic) of a Channel record's content."""
    cid = int.from_bytes(content[0:2], "little")
    n = int.from_bytes(content[4:8], "little")
    return cid, content[8:8 + n].decode("utf-8", "replace")


class _ChunkedLog(Exception):
    """The file holds chunks: read it with the mcap library instead."""


@dataclasses.dataclass
class _Block:
    buf: np.ndarray      # uint8, the block's bytes
    msgs: np.ndarray     # (n, 5) int64 scanned messages (columns _M_*)
    topics: np.ndarray   # (n,) object: topic of each message (None: channel unknown)


def _scan_blocks(path: str | Path) -> Iterator[_Block]:
    """The messages of an unchunked MCAP file, block by block; stops quietly at a truncated tail.

    Raises _ChunkedLog at the first chunk record (the caller falls back to the mcap library).
    """
    channels: dict[int, str] = {}
    msgs = np.empty((_BLOCK_BYTES // 31 + 1, 5), np.int64)
    others = np.empty((4096, 3), np.int64)
    with open(path, "rb") as f:
        if f.read(len(_MAGIC)) != _MAGIC:
            return
        buf = np.empty(_BLOCK_BYTES, np.uint8)
        have = 0  # bytes of buf holding file data
        eof = False
        while True:
            if not eof:
                got = f.readinto(memoryview(buf)[have:])
                eof = got == 0 or have + got < len(buf)
                have += got
            pos = 0
            state = 2
            while state == 2:
                nm, no, end, state = _scan_block(buf, have, pos, msgs, others)
                for op, off, length in others[:no]:
                    if op == _OP_CHANNEL:
                        cid, topic = _channel_topic(buf[off:off + length].tobytes())
                        channels[cid] = topic
                    elif op == _OP_CHUNK:
                        raise _ChunkedLog
                if nm:
                    ids = msgs[:nm, _M_CH]
                    topics = np.array([channels.get(int(c)) for c in np.unique(ids)], dtype=object)
                    lookup = np.unique(ids)
                    yield _Block(buf, msgs[:nm], topics[np.searchsorted(lookup, ids)])
                pos = end
            if state == 1 or eof:
                return
            # keep the partial record at the end; grow the buffer if one record is longer than it
            rest = have - pos
            buf[:rest] = buf[pos:have]
            have = rest
            if rest == len(buf):
                buf = np.concatenate([buf, np.empty(len(buf), np.uint8)])
                msgs = np.empty((len(buf) // 31 + 1, 5), np.int64)


def _iter_log_generic(path: str | Path, topics: set[str] | None, skip: int) -> Iterator[LogRecord]:
    """iter_log through the mcap library's stream reader (chunked or compressed files)."""
    channels: dict[int, Channel] = {}
    seen = 0
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, record_size_limit=_RECORD_LIMIT)
        try:
            for record in reader.records:
                if isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, McapMessage):
                    ch = channels.get(record.channel_id)
                    if ch is None or (topics is not None and ch.topic not in topics):
                        continue
                    seen += 1
                    if seen <= skip:
                        continue
                    yield LogRecord(ch.topic, record.log_time, record.publish_time, bytes(record.data))
        except (McapError, EOFError, ValueError, OSError):
            return  # truncated tail: everything before it has been yielded


def iter_log(path: str | Path, topics: set[str] | None = None) -> Iterator[LogRecord]:
    """Every message of an MCAP log in file order; reads a log cut short by a kill up to its last whole record."""
    yielded = 0
    try:
        for block in _scan_blocks(path):
            for (cid, log_t, pub_t, off, n), topic in zip(block.msgs.tolist(), block.topics):
                if topic is None or (topics is not None and topic not in topics):
                    continue
                yielded += 1
                yield LogRecord(topic, log_t, pub_t, block.buf[off:off + n].tobytes())
    except _ChunkedLog:
        yield from _iter_log_generic(path, topics, yielded)


def _guess_prefix(topic: str) -> str | None:
    for suffix in sorted(MESSAGE_TYPES, key=len, reverse=True):
        if topic.endswith("/" + suffix):
            return topic[: -len(suffix) - 1]
    return None


def read_log(path: str | Path, prefix: str | None = None) -> dict[str, list[Message]]:
    """A log's messages decoded by type: {'mocap/markers': [MarkerFrame, ...], ...}.

    ``prefix`` defaults to the first topic's robot prefix. Undecodable messages are skipped.
    """
    out: dict[str, list[Message]] = {}
    for rec in iter_log(path):
        if prefix is None:
            prefix = _guess_prefix(rec.topic)
            if prefix is None:
                continue
        suffix = Keys(prefix).suffix(rec.topic)
        cls = MESSAGE_TYPES.get(suffix)
        if cls is None:
            continue
        try:
            out.setdefault(suffix, []).append(decode(rec.data, cls))
        except MessageError:
            continue
    return out


@dataclasses.dataclass
class TopicData:
    """The messages of one topic decoded into a lean type, with the log's times (ns)."""

    items: list
    log_time_ns: np.ndarray      # (n,) int64, when the recorder received each message
    publish_time_ns: np.ndarray  # (n,) int64


def read_topics(path: str | Path, types: dict[str, type], prefix: str | None = None) -> dict[str, TopicData]:
    """Only the topics ``types`` names (key suffix -> msgspec Struct type), decoded in bulk.

    The fast way to read a long log: a type may declare only the fields a caller
    needs (msgspec skips the rest), and each block's payloads of a topic are
    decoded as one JSON array. A message that does not decode is skipped (as in
    :func:`read_log`). ``prefix`` defaults to the first topic's robot prefix.
    """
    decoders = {s: msgspec.json.Decoder(list[t]) for s, t in types.items()}
    singles = {s: msgspec.json.Decoder(t) for s, t in types.items()}
    parts: dict[str, list] = {s: [] for s in types}
    times: dict[str, list] = {s: [] for s in types}
    scratch = np.empty(_BLOCK_BYTES + 2 * (_BLOCK_BYTES // 31 + 2), np.uint8)

    def add(suffix, items, log_t, pub_t):
        parts[suffix].extend(items)
        times[suffix].append(np.stack([log_t, pub_t], axis=1))

    try:
        blocks = _scan_blocks(path)
        for block in blocks:
            if prefix is None:
                first = next((t for t in block.topics if t is not None and _guess_prefix(t)), None)
                if first is None:
                    continue
                prefix = _guess_prefix(first)
            keys = Keys(prefix)
            for suffix in types:
                rows = np.flatnonzero(block.topics == keys(suffix))
                if not len(rows):
                    continue
                need = int(block.msgs[rows, _M_LEN].sum()) + len(rows) + 2
                if need > len(scratch):
                    scratch = np.empty(need, np.uint8)
                n = _gather_json_array(block.buf, block.msgs, rows, scratch)
                try:
                    items = decoders[suffix].decode(memoryview(scratch)[:n])
                    keep = rows
                except (msgspec.ValidationError, msgspec.DecodeError):
                    items, kept = [], []
                    for r in rows:
                        off, ln = block.msgs[r, _M_OFF], block.msgs[r, _M_LEN]
                        try:
                            items.append(singles[suffix].decode(block.buf[off:off + ln].tobytes()))
                            kept.append(r)
                        except (msgspec.ValidationError, msgspec.DecodeError):
                            continue
                    keep = np.asarray(kept, np.int64)
                add(suffix, items, block.msgs[keep, _M_LOG], block.msgs[keep, _M_PUB])
    except _ChunkedLog:
        for s in types:
            parts[s], times[s] = [], []
        for rec in iter_log(path):
            if prefix is None:
                prefix = _guess_prefix(rec.topic)
                if prefix is None:
                    continue
            suffix = Keys(prefix).suffix(rec.topic)
            if suffix not in types:
                continue
            try:
                item = singles[suffix].decode(rec.data)
            except (msgspec.ValidationError, msgspec.DecodeError):
                continue
            add(suffix, [item], np.array([rec.log_time_ns]), np.array([rec.publish_time_ns]))
    out = {}
    for s in types:
        t = np.concatenate(times[s]) if times[s] else np.empty((0, 2), np.int64)
        out[s] = TopicData(parts[s], t[:, 0], t[:, 1])
    return out


def record(config: SystemConfig, out: str | Path, stop: threading.Event, metadata: dict | None = None,
           ready: threading.Event | None = None) -> int:
    """Record ``<prefix>/**`` into ``out`` until ``stop`` is set; returns the message count."""
    zcfg = config.zenoh("recorder")
    log = McapLog(out, zcfg.prefix, metadata)
    keys = Keys(zcfg.prefix)
    try:
        with open_session(zcfg) as session:
            def on_sample(sample):
                ts = sample.timestamp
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
    print(f"recorder: {n} messages in {time.monotonic() - t0:.1f} s -> {out}", file=sys.stderr)
    return 0
