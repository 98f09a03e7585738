"""What goes into an ammt MCAP log, and reading it back.

Topics (channel metadata says `role` and `direction`: tx = sent, rx = received, bus = seen
by `ammt record`):
  /m2s/state, /s2m/state, /s2m/telemetry   wire bytes (msgpack arrays, `bridge.wire.messages`)
  /rejected                                received bytes that failed validation (metadata
                                           of each channel: the key); raw, encoding ""
  /master/tick, /slave/tick                the controller's inputs and outputs of every
                                           control period, enough to re-run it (`ammt
                                           replay --resim`), in columnar batches of 100 ms
                                           (`bridge.logs.columns`; older logs: one msgpack
                                           array per period)
  /clock                                   twice a second, this side's estimate of the
                                           peer's clock and the one-way delays both ways
                                           (JSON, `bridge.wire.timesync.ClockReport`)
Metadata records: "clock", "run" (role, pair, scheme, seed, versions), "config" (the full
config as JSON), "link" (egress link settings).
"""

from __future__ import annotations

import dataclasses
import json
import typing
from collections.abc import Callable
from functools import partial
from typing import Any

from bridge.control.station import TICK_RECORDS, MasterTick, SlaveTick
from bridge.logs.columns import (
    KIND_TYPES,
    LAYOUT,
    LAYOUT_VERSION,
    encode_packed,
    fields_spec,
    pack_source,
    row_struct,
)
from bridge.logs.writer import ChannelSpec, Recorder, _array_schema, wire_schema
from bridge.wire.messages import MasterToSlave, SlaveTelemetry, SlaveToMaster, Vec3, WireMessage
from bridge.wire.timesync import ClockEstimate, ClockReport

WIRE_TOPICS: dict[str, type[WireMessage]] = {
    "/m2s/state": MasterToSlave,
    "/s2m/state": SlaveToMaster,
    "/s2m/telemetry": SlaveTelemetry,
}
KEY_SUFFIX = {
    "/m2s/state": "m2s/state",
    "/s2m/state": "s2m/state",
    "/s2m/telemetry": "s2m/telemetry",
}
MAC_DIRECTION = {"/m2s/state": "m2s", "/s2m/state": "s2m", "/s2m/telemetry": "telemetry"}
"""The MAC context of each wire topic (`bridge.wire.auth.DIRECTIONS`)."""


def record_fields(cls: type) -> tuple[tuple[str, str], ...]:
    """(name, kind) of every field of a tick record dataclass, kind one of int, float, bool,
    vec3: what its MCAP schema and readers are generated from."""
    hints = typing.get_type_hints(cls)
    kinds = {int: "int", float: "float", bool: "bool", Vec3: "vec3"}
    return tuple((f.name, kinds[hints[f.name]]) for f in dataclasses.fields(cls))


TICKS = {topic: record_fields(cls) for topic, cls in TICK_RECORDS.items()}
"""Each tick channel's fields, from `bridge.control.station`'s records."""


def record_defaults(cls: type) -> dict[str, Any]:
    """The fields of a tick record dataclass that have a default: fields added after older
    logs were written, which reading such a log fills in with the default."""
    return {
        f.name: f.default for f in dataclasses.fields(cls) if f.default is not dataclasses.MISSING
    }


TICK_DEFAULTS = {topic: record_defaults(cls) for topic, cls in TICK_RECORDS.items()}
"""Each tick channel's fields with a default (`record_defaults`)."""
assert all(f[0] == ("t_ns", "int") for f in TICKS.values()), "t_ns first: batch times use it"


TICK_BATCH_S = 0.1
"""Log time one tick batch spans at most (a crash loses at most the open batch)."""
TICK_BATCH_ROWS = 4096
"""Rows in one tick batch at most (a loop faster than 40 kHz closes batches by count)."""


def tick_schema(topic: str) -> tuple[str, bytes]:
    """The jsonschema of ONE tick record as an array (the old per-record layout, and the
    row `ammt log export` expands batches into)."""
    fields = TICKS[topic]
    title = "ammt." + topic.strip("/").replace("/", "_")
    schema = json.loads(_array_schema(title, list(fields)))
    schema["prefixItems"] = schema["prefixItems"][2:]  # no version/tag on tick records
    return title, json.dumps(schema).encode()


def tick_batch_schema(topic: str) -> tuple[str, bytes]:
    """The jsonschema of a tick channel's columnar batch (`bridge.logs.columns`),
    generated from the record's fields."""
    fields = TICKS[topic]
    title = "ammt." + topic.strip("/").replace("/", "_") + "_batch"
    cols = {
        name: {
            "type": "string",
            "contentEncoding": "binary",
            "description": f"{KIND_TYPES[kind]} little-endian, one per row",
        }
        for name, kind in fields
    }
    schema = {
        "title": title,
        "type": "object",
        "properties": {
            "version": {"type": "integer", "const": LAYOUT_VERSION},
            "rows": {"type": "integer"},
            "columns": {"type": "object", "properties": cols},
        },
    }
    return title, json.dumps(schema).encode()


def tick_channel_metadata(topic: str) -> dict[str, str]:
    """A batched tick channel's metadata: role, layout and its version, the fields."""
    return {
        "role": topic.split("/")[1],
        "direction": "local",
        "layout": LAYOUT,
        "layout_version": str(LAYOUT_VERSION),
        "fields": fields_spec(TICKS[topic]),
        "batch_s": repr(TICK_BATCH_S),
        "batch_log_time": "first row",
    }


_ADDER = """\
def {name}({params}, *, _b=_b, _pack=_pack, _emit=_emit, _span=_span, _most=_most, _len=len):
{pre}    _rows = _b.rows
    _rows.append({call})
    if {t_ns} >= _b.t_end or _len(_rows) >= _most:
        if _len(_rows) == 1:
            _b.t0, _b.t_end = {t_ns}, {t_ns} + _span
        else:
            _emit(_b)
"""
"""A tick batch's row adder: the row packed (`bridge.logs.columns.pack_source`), and the
batch written once it spans `TICK_BATCH_S` of log time or holds `TICK_BATCH_ROWS` rows
(one comparison a row: an empty batch's `t_end` is before any time, and its first row sets
`t0` and `t_end`).
Every name of its own starts with "_" (fields may not), so no field shadows one."""


_OPEN = -(2**63)
"""An empty batch's `t_end`: any row's time is past it."""


class _TickBatch:
    __slots__ = ("ch", "fields", "rows", "t0", "t_end", "first", "add_record", "add_row")

    def __init__(self, ch: int, topic: str, emit: Callable[[_TickBatch], None]) -> None:
        self.ch = ch
        self.fields = TICKS[topic]
        self.rows: list[bytes] = []
        """The open batch's rows, packed (`bridge.logs.columns.row_struct`)."""
        self.t0 = 0
        self.t_end = _OPEN
        """`t0` + `TICK_BATCH_S`: the batch is written at its first row at or past this."""
        self.first = 0
        """Index of the open batch's first row in the channel."""
        ns: dict[str, Any] = {
            "_b": self,
            "_pack": row_struct(self.fields).pack,
            "_emit": emit,
            "_span": int(TICK_BATCH_S * 1e9),
            "_most": TICK_BATCH_ROWS,
        }
        names = [n for n, _ in self.fields]
        for name, params, value in (
            ("add_record", "_r", lambda n: f"_r.{n}"),
            ("add_row", ", ".join(names), lambda n: n),
        ):
            pre, call = pack_source(self.fields, value)
            src = _ADDER.format(name=name, params=params, pre=pre, call=call, t_ns=value("t_ns"))
            exec(src, ns)  # noqa: S102  (the source is built from dataclass field names only)
        self.add_record: Callable[[Any], None] = ns["add_record"]
        """Adds a record object (its fields read by name)."""
        self.add_row: Callable[..., None] = ns["add_row"]
        """Adds a row from its fields' values, passed in record order."""


def clock_schema() -> tuple[str, bytes]:
    """The /clock channel's jsonschema, from `ClockReport`'s fields (null: no estimate yet)."""
    hints = typing.get_type_hints(ClockReport)
    props = {
        f.name: {"type": "integer"} if hints[f.name] is int else {"type": ["number", "null"]}
        for f in dataclasses.fields(ClockReport)
    }
    title = "ammt.ClockReport"
    return title, json.dumps({"title": title, "type": "object", "properties": props}).encode()


ALIGNMENT_KEY = "alignment.master"
"""The log metadata record of how the master put the slave's send times on its own clock
for its summary's metrics (`alignment_metadata`), which `ammt report` applies again."""


def alignment_metadata(est: ClockEstimate | None) -> dict[str, str]:
    """The record under `ALIGNMENT_KEY`: the final clock estimate, exactly (repr), or
    that there was none and the arrival times stood in for the send times."""
    if est is None:
        return {"by": "arrival"}
    return {
        "by": "clock estimate",
        "offset_ns": repr(float(est.offset_ns)),
        "drift_ppm": repr(float(est.drift_ppm)),
        "t_ref_ns": str(int(est.t_ref_ns)),
    }


def aligned_send_times(meta: dict, t_send_ns, arrival_ns):
    """The slave's send times on the master's clock as the master's summary took them (the
    record under `ALIGNMENT_KEY`); None for a log without the record (an older one)."""
    import numpy as np

    rec = meta.get(ALIGNMENT_KEY)
    if not rec:
        return None
    if rec.get("by") != "clock estimate":
        return np.asarray(arrival_ns)
    est = ClockEstimate(
        float(rec["offset_ns"]), float(rec["drift_ppm"]), int(rec["t_ref_ns"]), 0, 0.0
    )
    return np.asarray(est.to_own(np.asarray(t_send_ns)))


def jsonable(obj):
    """Dataclasses, enums and tuples as plain JSON values."""
    import dataclasses
    from enum import Enum

    if dataclasses.is_dataclass(obj):
        return {f.name: jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Enum):
        return obj.value
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj


def control_metadata(
    rec: Recorder, role: str, params, dt: float, boot: int, send_every: int = 1
) -> None:
    """What `--resim` needs to rebuild a role's station (`bridge.control.station`)."""
    rec.metadata(
        f"control.{role}",
        {
            "params": json.dumps(jsonable(params)),
            "dt": repr(dt),
            "boot": str(boot),
            "send_every": str(send_every),
        },
    )


class WireBytes:
    """The wire bytes of messages logged when sent, for logging them again when received
    (the simulator's links carry message objects: its rx records would otherwise encode
    each message a second time). Keyed by the object itself, so a message that is not the
    one sent (or was sent too long ago) is encoded afresh: never a wrong record.

    Two generations of `limit` entries each: the messages of the last `limit` to
    2 x `limit` sends are found (1 000 m2s a second: 0.5 to 1 s of flight time), and few
    objects are kept alive for the garbage collector to walk.

    The records of message objects (`SessionLog.tx_msg`, `rx_msg`) wait in `pending`, in
    the order they happened, and are encoded and written together (`drain`) before a tick
    batch is written and at the recorder's close: the same records in the same order, but
    done in one tight loop every 100 ms of log time instead of spread over the control
    periods (a quarter of their cost: the encoder and the writer stay in the CPU's caches).
    Messages are immutable once sent, so encoding them later gives the same bytes."""

    def __init__(self, limit: int = 512) -> None:
        self.sent: dict[int, tuple[object, bytes]] = {}
        """id(msg) -> (msg, bytes); the reference keeps the id from being reused."""
        self.older: dict[int, tuple[object, bytes]] = {}
        self.limit = limit
        self.pending: list[tuple[int, int, Any, bool]] = []
        """(channel, log time, message, sent) of each record not yet written."""
        self.rec: Recorder | None = None
        """The recorder of every session sharing this (`drain` writes there)."""

    def drain(self) -> None:
        """Write the pending records (`keep`'s bytes for a sent one, `of`'s for a received
        one), in order."""
        pending = self.pending
        if not pending:
            return
        assert self.rec is not None  # set by the first SessionLog
        write, keep, of = self.rec.write, self.keep, self.of
        failed: Exception | None = None
        for ch, t_ns, msg, sent in pending:
            try:
                if sent:
                    write(ch, t_ns, keep(msg), t_ns, msg.seq)
                else:
                    write(ch, t_ns, of(msg), msg.t_send_ns, msg.seq)
            except Exception as e:  # this record is lost; the others are still written
                failed = failed or e
        pending.clear()  # each once, also the one that failed
        if failed is not None:
            raise failed

    def keep(self, msg) -> bytes:
        """`msg.to_wire()`, remembered for `of`."""
        data: bytes = msg.to_wire()
        if len(self.sent) >= self.limit:
            self.older, self.sent = self.sent, {}
        self.sent[id(msg)] = (msg, data)
        return data

    def of(self, msg) -> bytes:
        """The bytes `keep` returned for this very object, else `msg.to_wire()`."""
        e = self.sent.get(id(msg)) or self.older.get(id(msg))
        if e is not None and e[0] is msg:
            return e[1]
        data: bytes = msg.to_wire()
        return data


class SessionLog:
    """One process's view of the exchange, into a `Recorder`. `tick` batches rows: one
    thread ticks a given SessionLog (its control loop), and the recorder is closed after
    that loop stopped (close writes the open batches)."""

    def __init__(self, rec: Recorder, role: str, wire_bytes: WireBytes | None = None) -> None:
        """wire_bytes: shared by the sessions of one process whose links carry message
        objects (the simulator), for `tx_msg` / `rx_msg`."""
        self.rec = rec
        self.role = role
        self.wire_bytes = wb = wire_bytes if wire_bytes is not None else WireBytes()
        if wb.rec is None:
            wb.rec = rec
        elif wb.rec is not rec:
            raise ValueError("sessions sharing their WireBytes must share their recorder")
        self._pending = wb.pending
        self._ch: dict[tuple[str, str], int] = {}
        self._batches: dict[str, _TickBatch] = {}
        self._tx: dict[str, int] = {}
        self._rx: dict[str, int] = {}
        """The handles of this role's own tx and rx channels by topic (the hot path)."""
        rec.before_close(self.flush)

    def wire_channel(self, topic: str, direction: str, role: str | None = None) -> int:
        key = (topic, direction + (role or self.role))
        if key not in self._ch:
            name, schema = wire_schema(WIRE_TOPICS[topic])
            self._ch[key] = self.rec.channel(
                ChannelSpec(
                    topic,
                    name,
                    schema,
                    metadata={"role": role or self.role, "direction": direction},
                )
            )
        return self._ch[key]

    def tx(self, topic: str, t_ns: int, payload: bytes, seq: int, role: str | None = None) -> None:
        ch = self._tx.get(topic) if role is None else None
        if ch is None:
            ch = self.wire_channel(topic, "tx", role)
            if role is None:
                self._tx[topic] = ch
        self.rec.write(ch, t_ns, payload, t_ns, seq)

    def rx(self, topic: str, t_ns: int, payload: bytes, msg, role: str | None = None) -> None:
        ch = self._rx.get(topic) if role is None else None
        if ch is None:
            ch = self.wire_channel(topic, "rx", role)
            if role is None:
                self._rx[topic] = ch
        self.rec.write(ch, t_ns, payload, msg.t_send_ns, msg.seq)

    def tx_msg(self, topic: str, t_ns: int, msg) -> None:
        """`tx` of a message object: encoded once, the bytes kept for its `rx_msg`
        (`WireBytes.keep`); written with the next tick batch (`WireBytes.drain`)."""
        ch = self._tx.get(topic)
        if ch is None:
            ch = self._tx[topic] = self.wire_channel(topic, "tx")
        self._pending.append((ch, t_ns, msg, True))

    def rx_msg(self, topic: str, t_ns: int, msg) -> None:
        """`rx` of a message object, with the bytes it was sent as (`WireBytes.of`);
        written with the next tick batch."""
        ch = self._rx.get(topic)
        if ch is None:
            ch = self._rx[topic] = self.wire_channel(topic, "rx")
        self._pending.append((ch, t_ns, msg, False))

    def rejected(self, key: str, t_ns: int, payload: bytes, kind: str) -> None:
        ck = ("/rejected", key + kind)
        if ck not in self._ch:
            self._ch[ck] = self.rec.channel(
                ChannelSpec(
                    "/rejected",
                    "",
                    b"",
                    encoding="",
                    schema_encoding="",
                    metadata={"role": self.role, "direction": "rx", "key": key, "kind": kind},
                )
            )
        self.rec.write(self._ch[ck], t_ns, payload, t_ns, 0)

    def tap(self, topic: str, key: str, role: str | None = None):
        """An `Inbox` tap that records what arrives on `topic`."""

        def tap(data: bytes, now: int, msg, kind: str | None) -> None:
            if msg is None:
                self.rejected(key, now, data, kind or "?")
            else:
                self.rx(topic, now, data, msg, role)

        return tap

    def clock(self, t_ns: int, report: ClockReport) -> None:
        """This side's clock estimate on /clock (JSON, which Foxglove plots)."""
        key = ("/clock", "local")
        if key not in self._ch:
            name, schema = clock_schema()
            self._ch[key] = self.rec.channel(
                ChannelSpec(
                    "/clock",
                    name,
                    schema,
                    encoding="json",
                    metadata={"role": self.role, "direction": "local"},
                )
            )
        data = json.dumps(dataclasses.asdict(report)).encode()
        self.rec.write(self._ch[key], t_ns, data, t_ns, 0)

    def tick(self, topic: str, record: MasterTick | SlaveTick) -> None:
        """One tick record (`bridge.control.station`) into `topic`'s open batch; the batch
        is written when it spans `TICK_BATCH_S` of log time or holds `TICK_BATCH_ROWS`
        rows (its columnar encoding runs on the recorder's thread when it has one), and
        at `flush()` / the recorder's close."""
        b = self._batches.get(topic)
        if b is None:
            b = self._open_batch(topic)
        b.add_record(record)

    def row_sink(self, topic: str) -> Callable[..., None]:
        """`tick` without the record object: a function taking the record's field values
        positionally, in its dataclass's order, exactly as the record type itself does
        (`MasterStation.record(make=...)` calls either). The simulator's logged run uses
        it: one call a period, no object made and read back."""
        b = self._batches.get(topic)
        if b is None:
            b = self._open_batch(topic)
        return b.add_row

    def _open_batch(self, topic: str) -> _TickBatch:
        name, schema = tick_batch_schema(topic)
        ch = self.rec.channel(
            ChannelSpec(topic, name, schema, metadata=tick_channel_metadata(topic))
        )
        b = self._batches[topic] = _TickBatch(ch, topic, self._emit)
        return b

    def _emit(self, b: _TickBatch) -> None:
        self.wire_bytes.drain()  # the messages of the batch's time first, as they happened
        rows, b.rows = b.rows, []
        b.t_end = _OPEN
        first, b.first = b.first, b.first + len(rows)
        t1 = int.from_bytes(rows[-1][:8], "little", signed=True)  # t_ns: the first field
        self.rec.write_later(b.ch, b.t0, partial(encode_packed, b.fields, rows), t1, first)

    def flush(self) -> None:
        """Write the pending message records and the open tick batches (the recorder's
        `close()` calls this first). Call it from the thread that calls `tick`, or after
        that thread stopped."""
        self.wire_bytes.drain()
        for b in self._batches.values():
            if b.rows:
                self._emit(b)
