"""Reading an ammt MCAP log back: every message, the metadata, whether it was complete."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import msgpack

from bridge.logs.session import TICKS


@dataclass
class LogMessage:
    topic: str
    metadata: dict
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


def read_log(path: str | Path) -> tuple[list[LogMessage], dict[str, dict], bool]:
    """Every message (in file order), the metadata records, and whether the file was
    complete. A file cut off by a crash is read with the stream reader up to the last
    complete chunk."""
    from mcap.records import Channel, Footer, Message, Metadata
    from mcap.stream_reader import StreamReader

    channels: dict[int, Channel] = {}
    out: list[LogMessage] = []
    meta: dict[str, dict] = {}
    complete = False
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels[rec.channel_id]
                    out.append(
                        LogMessage(
                            ch.topic,
                            dict(ch.metadata),
                            rec.log_time,
                            rec.publish_time,
                            rec.sequence,
                            rec.data,
                        )
                    )
                elif isinstance(rec, Metadata):
                    meta[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Footer):
                    complete = True
        except Exception:  # a truncated chunk or record: stop at the last good one
            complete = False
    return out, meta, complete


def iter_ticks(msgs: list[LogMessage], topic: str) -> Iterator[dict]:
    names = [n for n, _ in TICKS[topic]]
    for m in msgs:
        if m.topic == topic:
            yield dict(zip(names, msgpack.unpackb(m.data), strict=True))
