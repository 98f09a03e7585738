"""Reading an ammt MCAP log back: every message, the metadata, whether it was complete.

`scan_log` walks the file's top-level records itself rather than trusting the stream
reader to the end: a chunk whose CRC or compression is broken (flipped bytes, a bad
sector) is skipped and counted, and the walk carries on with the next record (found by
its length, or by searching for the next well-formed chunk or metadata record when the
framing itself is damaged). A file cut off by a crash is read up to its last complete
record."""

from __future__ import annotations

import io
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bridge.logs.columns import concat, decode_message, rows
from bridge.logs.session import TICK_DEFAULTS, TICKS

MAGIC = b"\x89MCAP0\r\n"

# top-level opcodes (MCAP spec)
_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_METADATA, _DATA_END = 0x0C, 0x0F
_KNOWN = frozenset(range(0x01, 0x10))
_COMPRESSIONS = (b"", b"zstd", b"lz4")


class NotMcapError(ValueError):
    """The file does not start with the MCAP magic."""


@dataclass
class LogMessage:
    topic: str
    metadata: dict
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


@dataclass
class Scan:
    """Everything readable in a log, in file order, and what was lost."""

    schemas: dict = field(default_factory=dict)
    """id -> mcap Schema (first seen)."""
    channels: dict = field(default_factory=dict)
    """id -> mcap Channel (first seen, from a chunk or the summary)."""
    messages: list = field(default_factory=list)
    """mcap Message records."""
    metadata: list[tuple[str, dict]] = field(default_factory=list)
    complete: bool = False
    """The footer was read."""
    truncated: bool = False
    """The file ends inside a record (cut off)."""
    skipped_chunks: int = 0
    """Chunks (or other records) dropped because they were corrupt."""
    skipped_bytes: int = 0


def check_mcap(path: str | Path) -> None:
    """Raise `NotMcapError` unless the file starts with the MCAP magic."""
    with open(path, "rb") as fh:
        head = fh.read(len(MAGIC))
    if head != MAGIC:
        what = "empty" if not head else "no MCAP magic at its start"
        raise NotMcapError(f"{path}: not an MCAP file ({what})")


def _stream(body: bytes):
    from mcap.data_stream import ReadDataStream

    return ReadDataStream(io.BytesIO(body))


def _chunk_plausible(data: bytes, pos: int, length: int) -> bool:
    """Does a chunk record's inner framing add up (before decompressing it)?"""
    b = pos + 9
    if length < 8 * 3 + 4 + 4 + 8:
        return False
    clen = int.from_bytes(data[b + 28 : b + 32], "little")
    if clen > 4 or data[b + 32 : b + 32 + clen] not in _COMPRESSIONS:
        return False
    rlen = int.from_bytes(data[b + 32 + clen : b + 40 + clen], "little")
    return rlen == length - (40 + clen)


def _metadata_plausible(data: bytes, pos: int, length: int) -> bool:
    b = pos + 9
    if length < 8:
        return False
    nlen = int.from_bytes(data[b : b + 4], "little")
    if nlen > 256 or nlen + 8 > length:
        return False
    mlen = int.from_bytes(data[b + 4 + nlen : b + 8 + nlen], "little")
    return mlen == length - (8 + nlen)


def _resync(data: bytes, start: int) -> int | None:
    """The offset of the next well-formed chunk or metadata record after `start`."""
    n = len(data)
    i = start
    while True:
        cands = [j for j in (data.find(b"\x06", i), data.find(b"\x0c", i)) if j >= 0]
        if not cands:
            return None
        j = min(cands)
        if j + 9 <= n:
            length = int.from_bytes(data[j + 1 : j + 9], "little")
            if j + 9 + length <= n:
                ok = (
                    _chunk_plausible(data, j, length)
                    if data[j] == _CHUNK
                    else _metadata_plausible(data, j, length)
                )
                if ok and _parse(data[j], data[j + 9 : j + 9 + length], length) is not None:
                    return j
        i = j + 1


def _parse(op: int, body: bytes, length: int) -> list | None:
    """The records of one top-level record (a chunk's inner ones), None when corrupt."""
    from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
    from mcap.stream_reader import breakup_chunk

    try:
        s = _stream(body)
        if op == _CHUNK:
            return list(breakup_chunk(Chunk.read(s), validate_crc=True))
        if op == _SCHEMA:
            return [Schema.read(s)]
        if op == _CHANNEL:
            return [Channel.read(s)]
        if op == _MESSAGE:
            return [Message.read(s, length)]
        if op == _METADATA:
            return [Metadata.read(s)]
        if op == _FOOTER:
            return [Footer.read(s)]
        return []  # indexes, statistics, attachments, data end: not needed
    except Exception:
        return None


def scan_log(path: str | Path, progress: Callable[[int], None] | None = None) -> Scan:
    """Every readable record of a log (see the module's docstring). `progress(n)` is
    called with the bytes consumed since the last call. Raises `NotMcapError`."""
    from mcap.records import Channel, Footer, Message, Metadata, Schema

    check_mcap(path)
    data = Path(path).read_bytes()
    out = Scan()
    n = len(data)
    pos = last = len(MAGIC)

    def take(recs: list) -> None:
        for rec in recs:
            if isinstance(rec, Message):
                out.messages.append(rec)
            elif isinstance(rec, Channel):
                out.channels.setdefault(rec.id, rec)
            elif isinstance(rec, Schema):
                out.schemas.setdefault(rec.id, rec)
            elif isinstance(rec, Metadata):
                out.metadata.append((rec.name, dict(rec.metadata)))
            elif isinstance(rec, Footer):
                out.complete = True

    while pos < n and not out.complete:
        if progress is not None and pos - last > 1 << 20:
            progress(pos - last)
            last = pos
        if pos + 9 > n:
            out.truncated = True
            break
        op = data[pos]
        length = int.from_bytes(data[pos + 1 : pos + 9], "little")
        end = pos + 9 + length
        recs = None
        if op in _KNOWN and end <= n:
            recs = _parse(op, data[pos + 9 : end], length)
            if recs is not None:
                take(recs)
                pos = end
                continue
        nxt = _resync(data, pos + 1)
        if nxt is None:
            if op in _KNOWN and end > n and op != _FOOTER:
                out.truncated = True  # the cut-off tail
            else:
                out.skipped_chunks += 1
                out.skipped_bytes += n - pos
            break
        out.skipped_chunks += 1
        out.skipped_bytes += nxt - pos
        pos = nxt
    if progress is not None:
        progress(min(pos, n) - last)
    if out.complete and out.skipped_chunks:
        out.complete = False  # a footer, but not everything in between
    return out


def read_log(path: str | Path) -> tuple[list[LogMessage], dict[str, dict], bool]:
    """Every message (in file order), the metadata records, and whether the file was
    complete. A file cut off by a crash is read up to the last complete chunk, a corrupt
    chunk is skipped (`scan_log`). Raises `NotMcapError`."""
    s = scan_log(path)
    out: list[LogMessage] = []
    for rec in s.messages:
        ch = s.channels.get(rec.channel_id)
        if ch is None:  # its channel record was in a lost chunk
            continue
        out.append(
            LogMessage(
                ch.topic, dict(ch.metadata), rec.log_time, rec.publish_time, rec.sequence, rec.data
            )
        )
    meta = dict(s.metadata)
    return out, meta, s.complete


def tick_columns(msgs: list[LogMessage], topic: str) -> dict[str, np.ndarray]:
    """Every tick record of `topic` (/master/tick, /slave/tick) as column arrays, in
    record order: int64, float64 and bool arrays, (n, 3) float64 for vec3 fields. Reads
    both layouts: columnar batches (`bridge.logs.columns`) and the old one message per
    record; a field the log predates has its default (`TICK_DEFAULTS`). Raises
    `ColumnsError` for a batch that does not decode."""
    fields, defaults = TICKS[topic], TICK_DEFAULTS[topic]
    return concat(
        fields,
        (decode_message(fields, m.metadata, m.data, defaults) for m in msgs if m.topic == topic),
    )


def iter_ticks(msgs: list[LogMessage], topic: str) -> Iterator[dict]:
    """Every tick record of `topic` as a dict of plain values (int, float, bool, [x, y, z]
    lists), in record order, from either layout (`tick_columns`)."""
    return rows(TICKS[topic], tick_columns(msgs, topic))


def read_ticks(path: str | Path, topic: str) -> dict[str, np.ndarray]:
    """`tick_columns` of one log file."""
    return tick_columns(read_log(path)[0], topic)
