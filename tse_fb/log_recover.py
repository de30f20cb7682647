"""Rewriting an MCAP log cut short into a complete one: every whole record kept, a summary and footer added.

A kill, a full disk or a power loss leaves a log whose last record may be torn
and which has no summary section. :func:`recover` reads its records in order up
to the first one that is not whole and writes them again in the layout of a log
the recorder closed cleanly (:func:`log_writer`): unchunked, uncompressed, with
schemas, channels and statistics in the summary, so that any MCAP reader opens
it and finds its index.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from mcap.records import Attachment, Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from .config import ConfigError

MAGIC = b"\x89MCAP0\r\n"
RECORD_LIMIT_BYTES = 64 * 2**20  # a longer record is a corrupt tail: the recorder's records are kilobytes


class LogRecoveryError(ConfigError):
    """The file to recover is missing, empty or not an MCAP log."""


def log_writer(stream) -> Writer:
    """The mcap Writer of the project's logs: unchunked and uncompressed, the layout
    :mod:`tse_fb.log_reader` scans fastest; channels and schemas repeated in the summary."""
    return Writer(stream, use_chunking=False, compression=CompressionType.NONE,
                  repeat_channels=True, repeat_schemas=True)


@dataclasses.dataclass(frozen=True)
class Recovered:
    """What :func:`recover` kept."""

    messages: int      # messages written to the recovered file
    channels: int
    kept_bytes: int    # bytes of the input up to the end of its last whole record
    total_bytes: int   # the input's size
    had_summary: bool  # the input already had its summary (a clean close)
    out: Path


class _WholeReads:
    """A binary file whose short read raises EOFError: the mcap stream reader returns a short
    read as data, so without this a torn last message would come back with a cut payload."""

    def __init__(self, f):
        self._f = f
        self.offset = 0

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        if n is not None and n >= 0 and len(data) < n:
            raise EOFError
        self.offset += len(data)
        return data


def _check_mcap(path: Path) -> int:
    """The size of ``path``, refusing a missing, empty or non-MCAP file by name."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
    except FileNotFoundError:
        raise LogRecoveryError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise LogRecoveryError(f"{path}: is a directory, not an MCAP log") from None
    except OSError as exc:
        raise LogRecoveryError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if size == 0:
        raise LogRecoveryError(f"{path}: empty file (0 bytes), not an MCAP log")
    if head != MAGIC:
        raise LogRecoveryError(f"{path}: not an MCAP file (starts with {head!r}; an MCAP log starts with {MAGIC!r})")
    return size


def _copy_records(f_in, f_out) -> tuple[int, int, int, bool]:
    """Every whole record of ``f_in`` (after its magic) into a new log on ``f_out``.

    Returns (messages, channels, input bytes up to the last whole record, input had a summary)."""
    src = _WholeReads(f_in)
    records = StreamReader(src, skip_magic=False, record_size_limit=RECORD_LIMIT_BYTES).records
    writer = log_writer(f_out)
    schema_ids: dict[int, int] = {}   # input schema id -> output schema id
    channel_ids: dict[int, int] = {}  # likewise for channels
    messages, kept, had_summary = 0, len(MAGIC), False
    started = False
    while True:
        try:
            record = next(records)
        except StopIteration:
            break
        except Exception:  # noqa: BLE001  whatever the reader fails on is the torn or corrupt tail
            break
        kept = src.offset
        if not started:
            header = record if isinstance(record, Header) else Header("", "tse-fb")
            writer.start(profile=header.profile, library=header.library)
            started = True
        if isinstance(record, Schema):
            if record.id not in schema_ids:  # the summary repeats them
                schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            if record.id not in channel_ids and (record.schema_id == 0 or record.schema_id in schema_ids):
                channel_ids[record.id] = writer.register_channel(
                    record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0), record.metadata)
        elif isinstance(record, Message):
            cid = channel_ids.get(record.channel_id)
            if cid is not None:
                writer.add_message(cid, record.log_time, record.data, record.publish_time, record.sequence)
                messages += 1
        elif isinstance(record, Metadata):
            writer.add_metadata(record.name, record.metadata)
        elif isinstance(record, Attachment):
            writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
        elif isinstance(record, Footer):
            had_summary = record.summary_start != 0
    if not started:  # the magic alone, or a torn header: an empty log
        writer.start(profile="", library="tse-fb")
    writer.finish()
    return messages, len(channel_ids), kept, had_summary


def recover(path: str | Path, out: str | Path | None = None) -> Recovered:
    """Rewrite the MCAP log ``path`` into ``out`` (default: ``path`` itself, replaced atomically).

    Keeps the header, every whole schema, channel, message (with its times and sequence),
    metadata and attachment record before the first torn or corrupt record; the input's
    indexes and summary are rebuilt, not copied. Raises LogRecoveryError for a missing,
    empty or non-MCAP file.
    """
    path = Path(path)
    out = Path(out) if out is not None else path
    total = _check_mcap(path)
    tmp = out.with_name(out.name + ".recovering")
    try:
        with open(path, "rb") as f_in, open(tmp, "wb") as f_out:
            messages, channels, kept, had_summary = _copy_records(f_in, f_out)
    except BaseException:
        tmp.unlink(missing_ok=True)  # no half-written file left beside the log
        raise
    os.replace(tmp, out)
    return Recovered(messages, channels, kept, total, had_summary, out)
