"""A lean MCAP writer for the recorder's hot path.

`mcap.writer.Writer.add_message` costs 4.7 us per message in this CPython (6.5 us with
zstd): it builds a `Message` dataclass, serialises it field by field through a `BytesIO`,
and updates statistics and a `MessageIndex` object per call. A log takes ~3 000 wire
messages per simulated second, so that cost alone was a third of the simulator's logged
run. `McapWriter.add_message` packs the message record with one precompiled `struct` into
the open chunk's `bytearray` and appends (log_time, offset) to a flat per-channel list
(~0.5 us); everything that happens once per chunk or once per file (schemas, channels,
metadata, the chunk, its message indexes, chunk indexes, statistics, summary offsets,
footer) is serialised by the `mcap` library's own record classes, so the framing is the
library's. The files are ordinary MCAP: `mcap.reader.make_reader` reads them with CRC
checks on (tests/logs/test_columnar.py), and so does `bridge.logs.reader.scan_log`.

Same API subset as `mcap.writer.Writer`: `start`, `register_schema`, `register_channel`,
`add_message`, `add_metadata`, `flush`, `finish`. Not thread-safe (the recorder's one
writer thread, or the simulator's loop, owns it).
"""

from __future__ import annotations

import struct
import sys
import tempfile
import zlib
from array import array
from concurrent.futures import ThreadPoolExecutor
from typing import IO, Any

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
_MSG = struct.Struct("<BQHIQQ")
"""Message record head: opcode, length, channel_id, sequence, log_time, publish_time."""
_MSG_FIXED = 2 + 4 + 8 + 8
_MESSAGE_INDEX = struct.Struct("<BQHI")
"""Message index head: opcode, length, channel_id, byte length of the (time, offset) array."""
_LITTLE = sys.byteorder == "little"


def _compressor(compression: str, level: int):
    if compression == "zstd":
        import zstandard

        return "zstd", zstandard.ZstdCompressor(level=level).compress
    if compression == "lz4":
        import lz4.frame

        return "lz4", lz4.frame.compress
    if compression in ("", "none"):
        return "", None
    raise ValueError(f"unknown compression {compression!r}; choose zstd, lz4 or none")


class McapWriter:
    """An indexed, chunked MCAP file (see the module's docstring)."""

    def __init__(
        self,
        stream: IO[bytes],
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        zstd_level: int = 1,
        background: bool = True,
    ) -> None:
        """chunk_size: uncompressed bytes after which a chunk is closed. zstd_level: 1 is
        zstd's fastest (about twice level 3's speed here, a few % larger files).
        background: compress each chunk on a helper thread while the next one fills
        (zstd and lz4 release the interpreter lock while they work, so this runs on
        another core); one chunk at most waits there, and `flush()` writes it."""
        self._fh = stream
        self._compression, self._compress = _compressor(compression, zstd_level)
        self.chunk_size = chunk_size
        self._chunk = bytearray()
        self._index: dict[int, list[int]] = {}
        """channel id -> [log_time, offset, log_time, offset, ...] of the open chunk."""
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: IO[bytes] | None = None
        """The summary's chunk index records, serialised, in an anonymous temporary file
        (opened at the first chunk): one a chunk, a chunk at least every second of a
        recorder's run, so kept in memory they grow without bound (about 1 kB a chunk)."""
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._t_min: int | None = None
        self._t_max = 0
        self._n_chunks = 0
        self._n_metadata = 0
        self._pos = 0
        self.messages = 0
        self._pending: tuple | None = None
        self._pool: ThreadPoolExecutor | None = None
        if background and self._compress is not None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="ammt-mcap-compress")

    @property
    def counts(self) -> dict[int, int]:
        """Messages per channel id, the open chunk's included."""
        out = dict(self._counts)
        for cid, ix in self._index.items():
            out[cid] = out.get(cid, 0) + len(ix) // 2
        return out

    def _write(self, data: bytes) -> None:
        self._fh.write(data)
        self._pos += len(data)

    def _record(self, rec) -> bytes:
        b = RecordBuilder()
        rec.write(b)
        return b.end()

    def start(self, profile: str = "", library: str = "ammt") -> None:
        self._write(MAGIC)
        self._write(self._record(Header(profile=profile, library=library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        s = Schema(id=sid, name=name, encoding=encoding, data=data)
        self._schemas[sid] = s
        self._chunk += self._record(s)  # in the chunk too: a file cut off still has it
        return sid

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]
    ) -> int:
        cid = len(self._channels) + 1
        c = Channel(
            id=cid,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata),
        )
        self._channels[cid] = c
        self._chunk += self._record(c)
        return cid

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        """One message into the open chunk (sequence: taken mod 2^32)."""
        buf = self._chunk
        ix = self._index.get(channel_id)
        if ix is None:
            ix = self._index[channel_id] = []
        ix.append(log_time)
        ix.append(len(buf))
        buf += _MSG.pack(
            5, _MSG_FIXED + len(data), channel_id, sequence & 0xFFFFFFFF, log_time, publish_time
        )
        buf += data
        if len(buf) >= self.chunk_size:
            self._close_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record in the data section (outside chunks, as mcap's writer does)."""
        rec = self._record(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(rec), name=name))
        self._write(rec)
        self._n_metadata += 1

    def _close_chunk(self) -> None:
        """Hand the open chunk to the compressor; write the one before it."""
        if not self._index:
            return  # schemas and channels only stay for the next chunk (or the summary)
        raw = bytes(self._chunk)
        t_lo, t_hi = None, 0
        bodies: list[tuple[int, bytes]] = []
        for cid, ix in self._index.items():
            times = ix[0::2]
            lo, hi = min(times), max(times)
            t_lo = lo if t_lo is None or lo < t_lo else t_lo
            t_hi = hi if hi > t_hi else t_hi
            self._counts[cid] = self._counts.get(cid, 0) + len(times)
            self.messages += len(times)
            a = array("Q", ix)
            if not _LITTLE:
                a.byteswap()
            bodies.append((cid, a.tobytes()))
        assert t_lo is not None
        self._chunk = bytearray()
        self._index = {}
        if self._compress is None:
            data: Any = raw
        elif self._pool is not None:
            data = self._pool.submit(self._compress, raw)
        else:
            data = self._compress(raw)
        self._write_pending()
        self._pending = (raw, data, t_lo, t_hi, bodies)

    def _write_pending(self) -> None:
        """Write the chunk in the compressor (waiting for it) and its message indexes."""
        if self._pending is None:
            return
        raw, data, t_lo, t_hi, bodies = self._pending
        self._pending = None
        if not isinstance(data, bytes):
            data = data.result()
        chunk = Chunk(
            message_start_time=t_lo,
            message_end_time=t_hi,
            uncompressed_size=len(raw),
            uncompressed_crc=zlib.crc32(raw),
            compression=self._compression,
            data=data,
        )
        rec = self._record(chunk)
        chunk_start = self._pos
        self._write(rec)
        index_start = self._pos
        offsets: dict[int, int] = {}
        parts: list[bytes] = []
        n = 0
        for cid, body in bodies:
            offsets[cid] = index_start + n
            part = _MESSAGE_INDEX.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(body), cid, len(body))
            parts += (part, body)
            n += len(part) + len(body)
        self._write(b"".join(parts))
        if self._chunk_indexes is None:
            self._chunk_indexes = tempfile.TemporaryFile()
        index = self._record(
            ChunkIndex(
                message_start_time=t_lo,
                message_end_time=t_hi,
                chunk_start_offset=chunk_start,
                chunk_length=len(rec),
                message_index_offsets=offsets,
                message_index_length=n,
                compression=self._compression,
                compressed_size=len(data),
                uncompressed_size=len(raw),
            )
        )
        self._chunk_indexes.write(index)
        self._n_chunks += 1
        self._t_min = t_lo if self._t_min is None else min(self._t_min, t_lo)
        self._t_max = max(self._t_max, t_hi)

    def flush(self) -> None:
        """Close the open chunk (if it holds a message), write it, flush the stream."""
        self._close_chunk()
        self._write_pending()
        self._fh.flush()

    def _spooled_chunk_indexes(self) -> bytes:
        """Every chunk index record so far, in order (the temporary file is closed)."""
        fh, self._chunk_indexes = self._chunk_indexes, None
        if fh is None:
            return b""
        with fh:
            fh.seek(0)
            return fh.read()

    def finish(self) -> None:
        """The last chunk, data end, summary (schemas, channels, statistics, chunk and
        metadata indexes), summary offsets and footer. The stream stays open."""
        self._close_chunk()
        self._write_pending()
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        self._write(self._record(DataEnd(data_section_crc=0)))
        summary_start = self._pos
        groups: list[tuple[int, bytes]] = [
            (Opcode.SCHEMA, b"".join(self._record(s) for s in self._schemas.values())),
            (Opcode.CHANNEL, b"".join(self._record(c) for c in self._channels.values())),
            (
                Opcode.STATISTICS,
                self._record(
                    Statistics(
                        message_count=self.messages,
                        schema_count=len(self._schemas),
                        channel_count=len(self._channels),
                        attachment_count=0,
                        metadata_count=self._n_metadata,
                        chunk_count=self._n_chunks,
                        message_start_time=self._t_min or 0,
                        message_end_time=self._t_max,
                        channel_message_counts=dict(self._counts),
                    )
                ),
            ),
            (Opcode.CHUNK_INDEX, self._spooled_chunk_indexes()),
            (
                Opcode.METADATA_INDEX,
                b"".join(self._record(i) for i in self._metadata_indexes),
            ),
        ]
        summary = bytearray()
        offsets = []
        for op, body in groups:
            if body:
                offsets.append(
                    SummaryOffset(
                        group_opcode=op,
                        group_start=summary_start + len(summary),
                        group_length=len(body),
                    )
                )
                summary += body
        summary_offset_start = summary_start + len(summary)
        for o in offsets:
            summary += self._record(o)
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start),
            crc,
        )
        self._write(bytes(summary))
        self._write(
            self._record(
                Footer(
                    summary_start=summary_start,
                    summary_offset_start=summary_offset_start,
                    summary_crc=crc,
                )
            )
        )
        self._write(MAGIC)
        self._fh.flush()
