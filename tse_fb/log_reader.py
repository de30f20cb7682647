"""Reading the recorder's MCAP logs: records, typed messages, and per-topic batches.

:func:`iter_log` yields the raw records, :func:`read_log` decodes every message
into its type, :func:`read_topics` decodes chosen topics in batches for long
logs. A log cut short by a kill (no summary section, a torn last record) reads
up to its last whole record. Numeric columns straight from the JSON bytes, for
the longest logs, are in :mod:`tse_fb.log_columns`.
"""
from __future__ import annotations

import dataclasses
import gc
from pathlib import Path
from typing import Iterator

import msgspec
import numba
import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message as McapMessage
from mcap.stream_reader import StreamReader

from .messages import MESSAGE_TYPES, Message, MessageError, decode
from .transport import Keys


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
    k = 1
    out[0] = 91  # '['
    for j in range(rows.shape[0]):
        r = rows[j]
        if j > 0:
            out[k] = 44  # ','
            k += 1
        off = msgs[r, 3]
        n = msgs[r, 4]
        out[k:k + n] = buf[off:off + n]
        k += n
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
    channels: dict       # channel id -> topic, as known at this block
    end_offset: int = 0  # file offset just after the block's last whole record

    @property
    def topics(self) -> np.ndarray:
        """(n,) object: the topic of each message (None: channel unknown)."""
        ids = self.msgs[:, _M_CH]
        lookup = np.unique(ids)
        names = np.array([self.channels.get(int(c)) for c in lookup], dtype=object)
        return names[np.searchsorted(lookup, ids)]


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
        base = len(_MAGIC)  # file offset of buf[0]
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
                    yield _Block(buf, msgs[:nm], channels, base + end)
                pos = end
            if state == 1 or eof:
                return
            # keep the partial record at the end; grow the buffer if one record is longer than it
            rest = have - pos
            buf[:rest] = buf[pos:have]
            have = rest
            base += pos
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


def _prefix_of(block: _Block) -> str | None:
    """The robot prefix of the first message in a block whose topic ends in a known key suffix."""
    for cid in block.msgs[:, _M_CH]:
        topic = block.channels.get(int(cid))
        if topic is not None and _guess_prefix(topic):
            return _guess_prefix(topic)
    return None


def _suffixed_records(path: str | Path, prefix: str | None) -> Iterator[tuple[str, LogRecord]]:
    """(key suffix under ``prefix``, record) for each record; ``prefix`` None: the robot prefix of
    the first topic that has one (records before it are skipped)."""
    keys = None if prefix is None else Keys(prefix)
    for rec in iter_log(path):
        if keys is None:
            guess = _guess_prefix(rec.topic)
            if guess is None:
                continue
            keys = Keys(guess)
        yield keys.suffix(rec.topic), rec


def read_log(path: str | Path, prefix: str | None = None) -> dict[str, list[Message]]:
    """A log's messages decoded by type: {'mocap/markers': [MarkerFrame, ...], ...}.

    ``prefix`` defaults to the first topic's robot prefix. Undecodable messages are skipped.
    """
    out: dict[str, list[Message]] = {}
    for suffix, rec in _suffixed_records(path, prefix):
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
    """The messages of one topic decoded into a lean type, with the log's times (ns).

    ``items``: the decoded messages, or empty when the topic had a converter;
    then ``columns`` holds the converter's arrays concatenated over the log.
    """

    items: list
    log_time_ns: np.ndarray      # (n,) int64, when the recorder received each message
    publish_time_ns: np.ndarray  # (n,) int64
    columns: dict = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.log_time_ns)


def _block_rows(path, suffixes, prefix):
    """(prefix, suffix, block, rows) for each block of an unchunked log and each wanted key
    ``<prefix>/<suffix>`` that has messages in it; ``prefix`` is taken from the first block
    when None. Raises _ChunkedLog (from _scan_blocks) for a chunked file."""
    for block in _scan_blocks(path):
        if prefix is None:
            prefix = _prefix_of(block)
            if prefix is None:
                continue
        keys = Keys(prefix)
        ids = block.msgs[:, _M_CH]
        for suffix in suffixes:
            want = [cid for cid, topic in block.channels.items() if topic == keys(suffix)]
            if not want:
                continue
            rows = np.flatnonzero(ids == want[0]) if len(want) == 1 else np.flatnonzero(np.isin(ids, want))
            if len(rows):
                yield prefix, suffix, block, rows


def read_topics(path: str | Path, types: dict[str, type], prefix: str | None = None,
                convert: dict | None = None) -> dict[str, TopicData]:
    """Only the topics ``types`` names (key suffix -> msgspec Struct type), decoded in bulk.

    The fast way to read a long log: a type may declare only the fields a caller
    needs (msgspec skips the rest), and each block's payloads of a topic are
    decoded as one JSON array. ``convert`` (suffix -> function of a list of
    decoded messages returning a dict of arrays) turns each block's messages
    into arrays at once, so that an hour of messages never lives as Python
    objects. A message that does not decode is skipped (as in :func:`read_log`).
    ``prefix`` defaults to the first topic's robot prefix.
    """
    convert = convert or {}
    decoders = {s: msgspec.json.Decoder(list[t]) for s, t in types.items()}
    singles = {s: msgspec.json.Decoder(t) for s, t in types.items()}
    parts: dict[str, list] = {s: [] for s in types}
    cols: dict[str, list] = {s: [] for s in types}
    times: dict[str, list] = {s: [] for s in types}
    scratch = np.empty(_BLOCK_BYTES + 2 * (_BLOCK_BYTES // 31 + 2), np.uint8)

    def add(suffix, items, log_t, pub_t):
        if not len(items):
            return
        if suffix in convert:
            cols[suffix].append(convert[suffix](items))
        else:
            parts[suffix].extend(items)
        times[suffix].append(np.stack([log_t, pub_t], axis=1))

    gc_was = gc.isenabled()
    gc.disable()  # millions of short-lived message objects: the cyclic collector would rescan them all
    try:
        try:
            for prefix, suffix, block, rows in _block_rows(path, types, prefix):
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
                parts[s], cols[s], times[s] = [], [], []
            pending: dict[str, list] = {s: [] for s in types}
            for suffix, rec in _suffixed_records(path, prefix):
                if suffix not in types:
                    continue
                try:
                    pending[suffix].append((singles[suffix].decode(rec.data), rec.log_time_ns, rec.publish_time_ns))
                except (msgspec.ValidationError, msgspec.DecodeError):
                    continue
            for s, got in pending.items():
                if got:
                    add(s, [g[0] for g in got], np.array([g[1] for g in got]), np.array([g[2] for g in got]))
    finally:
        if gc_was:
            gc.enable()
    out = {}
    for s in types:
        t = np.concatenate(times[s]) if times[s] else np.empty((0, 2), np.int64)
        columns = {}
        if cols[s]:
            columns = {k: np.concatenate([c[k] for c in cols[s]]) for k in cols[s][0]}
        out[s] = TopicData(parts[s], t[:, 0], t[:, 1], columns)
    return out


