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
import gc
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
from mcap.records import Channel, Message as McapMessage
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

    def first_topic(self) -> str | None:
        for cid in np.unique(self.msgs[:, _M_CH]):
            if int(cid) in self.channels:
                return self.channels[int(cid)]
        return None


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
            for rec in iter_log(path):
                if prefix is None:
                    prefix = _guess_prefix(rec.topic)
                    if prefix is None:
                        continue
                suffix = Keys(prefix).suffix(rec.topic)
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


# --- columns: numeric fields straight from the JSON bytes --------------------------
# For the long logs the tuner reads: chosen top-level fields of each message are
# parsed in compiled code from the block buffer into arrays, with no Python
# object per message. A message the fast parser cannot read (a field missing,
# a value of another shape, a number it does not handle) is decoded with
# msgspec instead, and skipped if that fails too.

_POW10 = np.array([10.0 ** k for k in range(23)])
_WS = (32, 9, 10, 13)
KINDS = {"float": 0, "int": 1, "bool": 2, "text": 3}


@dataclasses.dataclass(frozen=True)
class Field:
    """A top-level JSON field to read into a column.

    ``kind``: "float", "int", "bool" or "text" (the first 8 bytes of a string,
    packed little-endian into an int64: compare with :func:`text_code`);
    ``count``: how many values (a nested array is read flat, in order);
    ``last``: keep only the value of the newest message read (saves memory
    for settings repeated in every message).
    """

    name: str
    kind: str = "float"
    count: int = 1
    last: bool = False  # keep only the newest value (a setting, not a signal): an array of one row


def text_code(text: str) -> int:
    """The int64 a "text" column holds for ``text`` (its first 8 UTF-8 bytes)."""
    return int.from_bytes(text.encode()[:8].ljust(8, b"\0"), "little", signed=True)


@numba.njit(cache=True)
def _is_ws(c):
    return c == 32 or c == 9 or c == 10 or c == 13


@numba.njit(cache=True)
def _find_key(buf, pos, end, key):
    """Index just after ``"key" :`` (and spaces) in buf[pos:end], or -1."""
    k = key.shape[0]
    i = pos
    while i + k < end:
        if buf[i] == 34:  # '"'
            match = True
            for j in range(k):
                if buf[i + 1 + j] != key[j]:
                    match = False
                    break
            if match and buf[i + 1 + k] == 34:
                p = i + k + 2
                while p < end and _is_ws(buf[p]):
                    p += 1
                if p < end and buf[p] == 58:  # ':'
                    p += 1
                    while p < end and _is_ws(buf[p]):
                        p += 1
                    return p
        i += 1
    return -1


@numba.njit(cache=True)
def _parse_scalar(buf, p, end, kind):
    """(float value, int value, next index, ok) of a number or true/false at p.

    The mantissa is gathered as an int64 (up to 19 significant digits) and scaled by exact powers of ten:
    exact for up to 15 digits and moderate exponents, within a few ulp of the correctly rounded value
    otherwise (far below any measurement here).
    """
    if p >= end:
        return 0.0, 0, p, False
    c = buf[p]
    if c == 116 and p + 4 <= end:  # true
        return 1.0, 1, p + 4, kind == 2
    if c == 102 and p + 5 <= end:  # false
        return 0.0, 0, p + 5, kind == 2
    neg = c == 45
    if neg:
        p += 1
    mant = np.int64(0)
    nd = 0       # significant digits kept
    exp10 = 0
    q = p
    while p < end:
        d = np.int64(buf[p]) - 48
        if d < 0 or d > 9:
            break
        if nd < 18:
            mant = mant * 10 + d
            if mant != 0:
                nd += 1
        elif nd == 18 and (mant < 922337203685477580 or (mant == 922337203685477580 and d <= 7)):
            mant = mant * 10 + d  # the 19th digit, if it fits an int64
            nd += 1
        else:
            exp10 += 1
        p += 1
    any_digit = p > q
    is_int = True
    if p < end and buf[p] == 46:  # '.'
        is_int = False
        p += 1
        q = p
        while p < end:
            d = np.int64(buf[p]) - 48
            if d < 0 or d > 9:
                break
            if nd < 18:
                mant = mant * 10 + d
                exp10 -= 1
                if mant != 0:
                    nd += 1
            p += 1
        any_digit = any_digit or p > q
    if p < end and (buf[p] == 101 or buf[p] == 69):  # e E
        is_int = False
        p += 1
        eneg = False
        if p < end and (buf[p] == 45 or buf[p] == 43):
            eneg = buf[p] == 45
            p += 1
        e = 0
        q = p
        while p < end:
            d = np.int64(buf[p]) - 48
            if d < 0 or d > 9:
                break
            e = e * 10 + d
            p += 1
        if p == q:
            return 0.0, 0, p, False
        exp10 += -e if eneg else e
    if not any_digit or kind == 2:
        return 0.0, 0, p, False
    if kind == 1:
        if not is_int or exp10 != 0:
            return 0.0, 0, p, False
        return float(mant), -mant if neg else mant, p, True
    v = float(mant)
    while exp10 > 22:  # exact powers of ten go to 1e22: scale in steps beyond
        v *= 1e22
        exp10 -= 22
    while exp10 < -22:
        v /= 1e22
        exp10 += 22
    v = v * _POW10[exp10] if exp10 >= 0 else v / _POW10[-exp10]
    return (-v if neg else v), 0, p, True


@numba.njit(cache=True)
def _parse_values(buf, p, end, kind, count, out_f, out_i, row, col):
    """Read ``count`` scalars (flat, any nesting) into out_f/out_i[row, col:]; returns the next index or -1."""
    depth = 0
    got = 0
    while got < count:
        while p < end and (_is_ws(buf[p]) or buf[p] == 44):
            p += 1
        if p >= end:
            return -1
        c = buf[p]
        if c == 91:
            depth += 1
            p += 1
            continue
        if c == 93:
            depth -= 1
            if depth <= 0:
                return -1  # the array ended before count values
            p += 1
            continue
        fv, iv, p, ok = _parse_scalar(buf, p, end, kind)
        if not ok:
            return -1
        if kind == 0:
            out_f[row, col + got] = fv
        else:
            out_i[row, col + got] = iv
        got += 1
        if depth == 0 and got < count:
            return -1
    while depth > 0:  # close the arrays; anything else means more values than count
        while p < end and _is_ws(buf[p]):
            p += 1
        if p >= end or buf[p] != 93:
            return -1
        depth -= 1
        p += 1
    while p < end and _is_ws(buf[p]):
        p += 1
    if p >= end or not (buf[p] == 44 or buf[p] == 125):
        return -1
    return p


@numba.njit(cache=True)
def _parse_text(buf, p, end, out_i, row, col):
    if p >= end or buf[p] != 34:
        return -1
    p += 1
    v = np.int64(0)
    n = 0
    while p < end and buf[p] != 34:
        if buf[p] == 92:  # an escape: not a plain code
            return -1
        if n < 8:
            v |= np.int64(buf[p]) << (8 * n)
            n += 1
        p += 1
    if p >= end:
        return -1
    out_i[row, col] = v
    return p + 1


@numba.njit(cache=True)
def _parse_fields(buf, start, end, keys, key_off, kinds, counts, cols, out_f, out_i, j, hints, learn, skip):
    """The fields of one payload into row j; True if all parsed. ``hints``: where each key was found in an
    earlier payload of the topic (relative to its start); looked at first, a few bytes before, then from
    the previous field on. ``learn``: record this payload's key offsets into ``hints``. Fields where
    ``skip`` holds are not read."""
    nf = kinds.shape[0]
    pos = start
    for f in range(nf):
        if skip[f]:
            continue
        key = keys[key_off[f]:key_off[f + 1]]
        p = -1
        if hints[f] >= 0:
            h = max(pos, start + hints[f] - 24)
            p = _find_key(buf, h, min(end, h + key.shape[0] + 64), key)
        if p < 0:
            p = _find_key(buf, pos, end, key)
        if p < 0:
            p = _find_key(buf, start, end, key)  # fields out of the usual order
        if p < 0:
            return False
        if learn:
            hints[f] = p - start - key.shape[0] - 3
        if kinds[f] == 3:
            p = _parse_text(buf, p, end, out_i, j, cols[f])
        else:
            p = _parse_values(buf, p, end, kinds[f], counts[f], out_f, out_i, j, cols[f])
        if p < 0:
            return False
        pos = p
    return True


@numba.njit(parallel=True, cache=True)
def _extract(buf, offs, lens, keys, key_off, kinds, counts, cols, out_f, out_i, ok, row0, last_only):
    """Fields of payload buf[offs[j]:offs[j]+lens[j]] into row row0 + j of out_f/out_i; ok[row] = all parsed.

    The first payload is parsed alone and teaches where the keys lie; the rest, in parallel, look there
    first. Fields where ``last_only`` holds are read from the last payload only.
    """
    n = offs.shape[0]
    nf = kinds.shape[0]
    hints = np.full(nf, -1, np.int64)
    if n == 0:
        return
    none = np.zeros(nf, np.bool_)
    ok[row0] = _parse_fields(buf, offs[0], offs[0] + lens[0], keys, key_off, kinds, counts, cols, out_f, out_i,
                             row0, hints, True, none)
    for jj in numba.prange(1, n):
        skip = none if jj == n - 1 else last_only
        ok[row0 + jj] = _parse_fields(buf, offs[jj], offs[jj] + lens[jj], keys, key_off, kinds, counts, cols,
                                      out_f, out_i, row0 + jj, hints, False, skip)


class _Table:
    """The rows of one topic: float and int matrices that grow (capacity doubling) as blocks are parsed."""

    def __init__(self, nf: int, ni: int):
        self.f = np.empty((4096, nf))
        self.i = np.zeros((4096, ni), np.int64)
        self.ok = np.zeros(4096, np.bool_)
        self.t = np.empty((4096, 2), np.int64)
        self.n = 0

    def reserve(self, k: int, expect: int = 0) -> int:
        """Room for k more rows (and for ``expect`` in all, if more); returns the first of them."""
        if self.n + k > len(self.ok):
            cap = max(2 * len(self.ok), self.n + k, expect)
            for name in ("f", "i", "ok", "t"):
                old = getattr(self, name)
                new = np.zeros((cap,) + old.shape[1:], old.dtype)
                new[:self.n] = old[:self.n]
                setattr(self, name, new)
        row = self.n
        self.n += k
        return row


@dataclasses.dataclass
class Columns:
    """Columns of one topic: ``data[name]`` (n,) or (n, count), and the log's times (ns)."""

    data: dict
    log_time_ns: np.ndarray
    publish_time_ns: np.ndarray
    fallback: int = 0  # messages read by msgspec after the fast parser gave up on them

    def __len__(self) -> int:
        return len(self.log_time_ns)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]


def _flatten(v) -> list:
    if isinstance(v, (list, tuple)):
        return [x for item in v for x in _flatten(item)]
    return [v]


def _fallback(payload: bytes, fields: tuple[Field, ...]):
    """One message's fields through msgspec (generic JSON), or None if it does not have them."""
    try:
        obj = msgspec.json.decode(payload)
    except msgspec.DecodeError:
        return None
    if not isinstance(obj, dict):
        return None
    out = []
    for f in fields:
        v = obj.get(f.name)
        if v is None and f.last:  # a setting read from the newest message only: not needed here
            out.append([0] * (1 if f.kind == "text" else f.count))
            continue
        if f.kind == "text":
            if not isinstance(v, str):
                return None
            out.append([text_code(v)])
            continue
        flat = _flatten(v)
        if len(flat) != f.count:
            return None
        if f.kind == "bool" and not all(isinstance(x, bool) for x in flat):
            return None
        if f.kind == "int" and not all(isinstance(x, int) and not isinstance(x, bool) for x in flat):
            return None
        if f.kind == "float" and not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in flat):
            return None
        out.append(flat)
    return out


def read_columns(path: str | Path, specs: dict[str, tuple[Field, ...]], prefix: str | None = None) -> dict[str, Columns]:
    """Chosen fields of chosen topics (key suffix -> fields) as arrays: the fast reader for long logs.

    Float fields come out as float64, int, bool and text fields as int64
    (bool as 0/1; text as :func:`text_code`). A field of ``count`` 1 is an
    (n,) column, else (n, count). Messages that lack a field or do not parse
    are skipped, as :func:`read_log` skips undecodable ones.
    """
    plan = {}
    for suffix, fields in specs.items():
        cls = MESSAGE_TYPES.get(suffix)
        if cls is not None:  # parse in the order the encoder writes the fields: one pass over each payload
            order = {name: i for i, name in enumerate(cls.__struct_fields__)}
            fields = tuple(sorted(fields, key=lambda f: order.get(f.name, len(order))))
        kinds = np.array([KINDS[f.kind] for f in fields], np.int64)
        counts = np.array([1 if f.kind == "text" else f.count for f in fields], np.int64)
        keys = [f.name.encode() for f in fields]
        key_off = np.cumsum([0] + [len(k) for k in keys]).astype(np.int64)
        key_buf = np.frombuffer(b"".join(keys), np.uint8).copy()
        is_f = kinds == 0
        cols = np.zeros(len(fields), np.int64)
        cols[is_f] = np.cumsum(np.r_[0, counts[is_f]])[:-1]
        cols[~is_f] = np.cumsum(np.r_[0, counts[~is_f]])[:-1]
        last_only = np.array([f.last for f in fields], np.bool_)
        plan[suffix] = (fields, key_buf, key_off, kinds, counts, cols, int(counts[is_f].sum()), int(counts[~is_f].sum()),
                        last_only)
    def fresh():
        return {suffix: _Table(pl[6], pl[7]) for suffix, pl in plan.items()}

    tables = fresh()
    fallbacks = {s: 0 for s in specs}

    file_bytes = max(Path(path).stat().st_size, 1)

    def run(suffix, buf, offs, lens, log_t, pub_t, done_bytes=None):
        fields, key_buf, key_off, kinds, counts, cols, nf, ni, last_only = plan[suffix]
        tab = tables[suffix]
        # size the table for the whole file from the share of it read so far (no repeated doubling)
        expect = int(1.05 * (tab.n + len(offs)) * file_bytes / done_bytes) if done_bytes else 0
        row = tab.reserve(len(offs), expect)
        _extract(buf, offs, lens, key_buf, key_off, kinds, counts, cols, tab.f, tab.i, tab.ok, row, last_only)
        tab.t[row:row + len(offs), 0] = log_t
        tab.t[row:row + len(offs), 1] = pub_t
        for j in np.flatnonzero(~tab.ok[row:row + len(offs)]):
            vals = _fallback(buf[offs[j]:offs[j] + lens[j]].tobytes(), fields)
            if vals is None:
                continue
            for f, v, col in zip(fields, vals, cols):
                if f.kind == "float":
                    tab.f[row + j, col:col + len(v)] = v
                else:
                    tab.i[row + j, col:col + len(v)] = [int(x) for x in v]
            tab.ok[row + j] = True
            fallbacks[suffix] += 1

    try:
        for prefix, suffix, block, rows in _block_rows(path, specs, prefix):
            sel = block.msgs[rows]
            run(suffix, block.buf, sel[:, _M_OFF], sel[:, _M_LEN], sel[:, _M_LOG], sel[:, _M_PUB],
                block.end_offset)
    except _ChunkedLog:
        tables = fresh()
        fallbacks = {s: 0 for s in specs}
        for rec in iter_log(path):
            if prefix is None:
                prefix = _guess_prefix(rec.topic)
                if prefix is None:
                    continue
            suffix = Keys(prefix).suffix(rec.topic)
            if suffix in specs:
                buf = np.frombuffer(rec.data, np.uint8)
                run(suffix, buf, np.array([0]), np.array([len(buf)]), np.array([rec.log_time_ns]),
                    np.array([rec.publish_time_ns]))
    out = {}
    for suffix in specs:
        fields, _, _, kinds, counts, cols, nf, ni, _ = plan[suffix]
        tab = tables.pop(suffix)
        ok = tab.ok[:tab.n]
        rows = slice(0, tab.n) if ok.all() else np.flatnonzero(ok)
        data = {}
        for f, kind, cnt, col in zip(fields, kinds, counts, cols):
            src = tab.f if kind == 0 else tab.i
            if f.last:
                last = np.flatnonzero(ok)[-1:]
                v = src[last, col:col + cnt].copy()
            else:
                v = np.ascontiguousarray(src[rows, col:col + cnt])
            if kind == 2:
                v = v.astype(bool)
            data[f.name] = v[:, 0] if f.count == 1 or f.kind == "text" else v
        t = tab.t[rows]
        del tab
        out[suffix] = Columns(data, t[:, 0].copy(), t[:, 1].copy(), fallbacks[suffix])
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
