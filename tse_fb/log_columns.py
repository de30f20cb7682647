"""Numeric columns of chosen message fields, parsed in compiled code from a log's bytes.

What ``tse-fb tune`` reads from an hour-long 360 Hz log (millions of messages)
without a Python object per message; see :func:`read_columns`.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import msgspec
import numba
import numpy as np

from .messages import MESSAGE_TYPES
from .log_reader import _M_LEN, _M_LOG, _M_OFF, _M_PUB, _ChunkedLog, _block_rows, _suffixed_records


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
        for suffix, rec in _suffixed_records(path, prefix):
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


