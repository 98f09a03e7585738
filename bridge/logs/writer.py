"""MCAP recording of every exchange, on a thread of its own (or synchronously).

The control loop calls `write(...)`, which only appends to a queue; one writer thread owns
the MCAP writer (`bridge.logs.fastmcap.McapWriter`: not thread-safe, ~0.5 us a message
where `mcap.writer.Writer` takes 5-6.5 us), closes a chunk at least every `flush_s` (so a
process killed mid-run loses at most that much: `ammt log recover` salvages the rest), and
finishes the file on `close()`. `threaded=False` (the simulator) writes in the caller's
thread instead: no queue, no thread switching, no fight for the interpreter lock; chunks
close by size, and every `flush_s` at the next `write_later` (a tick batch: every 100 ms
of log time), so a simulator killed mid-run loses about its open batch and `flush_s`.

`write_later` takes a zero-argument callable instead of bytes: it is called where the
message is written (on the writer thread), so a caller can hand over work, e.g. the
columnar encoding of a batch of tick records (`bridge.logs.columns`), without doing it in
its control period.

Channels carry the wire bytes exactly as sent or received (`message_encoding = "msgpack"`,
with a jsonschema describing the array), so nothing is re-encoded on the hot path;
`ammt log export --foxglove` turns them into JSON channels Foxglove can plot.
Times: log_time = when this process sent or received the message, publish_time = the
sender's send time, sequence = the message's sequence number; all are the monotonic clock
shifted to Unix time by one offset per process (metadata "clock" holds it).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge import __version__
from bridge.logs.fastmcap import McapWriter
from bridge.wire.clock import monotonic_ns
from bridge.wire.messages import WireMessage

log = logging.getLogger("ammt.recorder")


def _array_schema(title: str, fields: list[tuple[str, str]]) -> bytes:
    types: dict[str, dict[str, Any]] = {
        "int": {"type": "integer"},
        "float": {"type": "number"},
        "bool": {"type": "boolean"},
        "vec3": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
    }
    items: list[dict[str, Any]] = [
        {"title": "schema_version", "type": "integer"},
        {"title": "tag", "type": "integer"},
    ]
    items += [{"title": name, **types[kind]} for name, kind in fields]
    return json.dumps(
        {"title": title, "type": "array", "prefixItems": items, "items": False}
    ).encode()


def wire_schema(cls: type[WireMessage]) -> tuple[str, bytes]:
    """The jsonschema of a wire message class (`bridge.wire.messages`)."""
    return (
        f"ammt.{cls.__name__}",
        _array_schema(cls.__name__, [(n, k) for n, k, _, _ in cls.SPEC]),
    )


@dataclass
class ChannelSpec:
    topic: str
    schema_name: str
    schema: bytes
    encoding: str = "msgpack"
    schema_encoding: str = "jsonschema"
    metadata: dict[str, str] | None = None


_STOP = object()


class Recorder:
    """An MCAP file written on its own thread (`threaded=False`: in the caller's).
    `channel()` and `write()` are thread-safe when threaded."""

    def __init__(
        self,
        path: str | Path,
        flush_s: float = 1.0,
        profile: str = "ammt",
        compression: str = "zstd",
        clock_offset_ns: int | None = None,
        threaded: bool = True,
        chunk_size: int = 1 << 20,
        zstd_level: int = 1,
    ) -> None:
        """clock_offset_ns: added to every time on disk; None: Unix time minus the
        monotonic clock, now (0 for the simulator's virtual time). chunk_size:
        uncompressed bytes per chunk at most (a chunk also closes every flush_s)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_s = flush_s
        self.threaded = threaded
        self.clock_offset_ns = (
            time.time_ns() - monotonic_ns() if clock_offset_ns is None else clock_offset_ns
        )
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._channels: dict[str, int] = {}
        self._before_close: list[Callable[[], None]] = []
        if compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"unknown compression {compression!r}; choose zstd, lz4 or none")
        self._fh = open(self.path, "wb")
        self._writer = McapWriter(
            self._fh, compression=compression, chunk_size=chunk_size, zstd_level=zstd_level
        )
        self._writer.start(profile=profile, library=f"ammt {__version__}")
        self._closed = False
        self.error: str | None = None
        self._schemas: dict[str, int] = {}
        self._thread: threading.Thread | None = None
        self._next_flush = time.monotonic() + flush_s
        """Not threaded: when `write_later` next closes the chunk and flushes the file."""
        if threaded:
            self._thread = threading.Thread(target=self._run, name="ammt-recorder", daemon=True)
            self._thread.start()
        else:  # the short path: no queue, handles are the writer's channel ids
            off = self.clock_offset_ns
            add = self._writer.add_message
            if off == 0:
                self.write = add  # type: ignore[assignment]
            else:

                def write(
                    ch: int, log_time_ns: int, data: bytes, publish_time_ns: int, sequence: int = 0
                ) -> None:
                    add(ch, log_time_ns + off, data, publish_time_ns + off, sequence)

                self.write = write  # type: ignore[method-assign]
        self.metadata(
            "clock",
            {
                "log_time": "CLOCK_MONOTONIC ns + monotonic_to_unix_offset_ns",
                "monotonic_to_unix_offset_ns": str(self.clock_offset_ns),
            },
        )

    def channel(self, spec: ChannelSpec) -> int:
        """Register a channel (once per topic and direction); returns its handle."""
        key = spec.topic + "|" + json.dumps(spec.metadata or {}, sort_keys=True)
        with self._lock:  # registration queued before any thread can write to the handle
            if key in self._channels:
                return self._channels[key]
            h = len(self._channels) + 1
            self._channels[key] = h
            if self.threaded:
                self._q.put(("channel", h, spec))
            else:
                self._register(h, spec)
        return h

    @property
    def written(self) -> int:
        """Messages written so far: in closed chunks while running, all after `close()`."""
        if self._closed:
            return sum(self._writer.counts.values())
        return self._writer.messages

    def before_close(self, fn: Callable[[], None]) -> None:
        """Call `fn` first thing in `close()` (a `SessionLog` writes its open tick batches)."""
        self._before_close.append(fn)

    def write(
        self, ch: int, log_time_ns: int, data: bytes, publish_time_ns: int, sequence: int = 0
    ) -> None:
        """Queue one message (times in monotonic ns; shifted to Unix time on disk;
        sequence mod 2^32)."""
        if self.error is None:  # a dead writer would let the queue grow without bound
            self._q.put((ch, log_time_ns, data, publish_time_ns, sequence))

    def write_later(
        self,
        ch: int,
        log_time_ns: int,
        make: Callable[[], bytes],
        publish_time_ns: int,
        sequence: int = 0,
    ) -> None:
        """`write` of the bytes `make()` returns, called on the writer thread (in the
        caller's when not threaded): work handed over, out of the caller's period."""
        if not self.threaded:
            self.write(ch, log_time_ns, make(), publish_time_ns, sequence)
            now = time.monotonic()
            if now >= self._next_flush:  # tick batches come every 100 ms of log time
                self._writer.flush()
                self._next_flush = now + self.flush_s
        elif self.error is None:
            self._q.put((ch, log_time_ns, make, publish_time_ns, sequence))

    def metadata(self, name: str, data: dict[str, Any]) -> None:
        md = {k: str(v) for k, v in data.items()}
        if self.threaded:
            self._q.put(("metadata", name, md))
        else:
            self._writer.add_metadata(name, md)

    def _register(self, h: int, spec: ChannelSpec) -> None:
        w = self._writer
        if spec.schema_name not in self._schemas:
            self._schemas[spec.schema_name] = w.register_schema(
                spec.schema_name, spec.schema_encoding, spec.schema
            )
        cid = w.register_channel(
            spec.topic,
            spec.encoding,
            self._schemas[spec.schema_name],
            {k: str(v) for k, v in (spec.metadata or {}).items()},
        )
        assert cid == h, "handles are registered in order, once each"

    def _run(self) -> None:
        try:
            self._drain()
        except Exception as e:  # a dead writer must not go unnoticed
            self.error = f"{type(e).__name__}: {e}"
            log.error("MCAP writer stopped: %s; %s is incomplete", self.error, self.path)

    def _drain(self) -> None:
        w = self._writer
        add = w.add_message
        off = self.clock_offset_ns
        next_flush = time.monotonic() + self.flush_s
        get = self._q.get
        while True:
            timeout = max(0.0, next_flush - time.monotonic())
            try:
                item = get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is _STOP:
                break
            if item is not None:
                if type(item[0]) is int:
                    ch, t, data, pub, seq = item
                    if type(data) is not bytes:
                        data = data()
                    add(ch, t + off, data, pub + off, seq)
                elif item[0] == "channel":
                    self._register(item[1], item[2])
                else:
                    w.add_metadata(item[1], item[2])
            if time.monotonic() >= next_flush:
                w.flush()
                next_flush = time.monotonic() + self.flush_s

    def close(self) -> dict[str, int]:
        """Finish the file; returns the messages written per channel."""
        if self._closed:
            return {}
        for fn in self._before_close:
            fn()
        self._closed = True
        if self._thread is not None:
            self._q.put(_STOP)
            self._thread.join()
        if self.error is None:
            try:
                self._writer.finish()
            except Exception as e:
                self.error = f"{type(e).__name__}: {e}"
                log.error("MCAP writer stopped: %s; %s is incomplete", self.error, self.path)
        self._fh.close()
        counts = self._writer.counts
        return {key: counts.get(h, 0) for key, h in self._channels.items()}
