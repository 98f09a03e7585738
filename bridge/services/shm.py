"""Shared memory between a service's network process and its servo process: a "latest
value" slot (`Seqlock`), a single-producer ring of fixed-size rows (`RowRing`), and the
records they carry, generated from dataclasses (`Record`, `MessageSlot`) so that a field is
read by its name, never by its position in a struct.

A row or slot is written with `struct.pack_into` and published by a count (ring) or a
sequence number (seqlock) stored after it: on x86-64 stores become visible in program order
(TSO), and the interpreter does not reorder them."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import struct
import threading
import time
import typing
from collections.abc import Callable
from multiprocessing import shared_memory
from typing import Any

from bridge.wire.clock import SHIFT_NS
from bridge.wire.messages import Vec3

RING_ROWS = 1 << 14
"""Rows the ring holds: 16 s at 1 kHz, 4 s at 4 kHz. A longer network stall drops the
oldest-but-unread periods' rows (counted: `RowRing.dropped`); their messages would be stale
by the time they could be sent anyway."""
PAYLOAD_MAX = 256
"""The longest encoded message a row carries (a MasterToSlave/SlaveToMaster is ~120 B)."""
EXTRAS_MAX = 4096

_SEQ = struct.Struct("<q")
_COUNT = struct.Struct("<q")
_KIND_FMT = {"int": "q", "float": "d", "bool": "?", "vec3": "3d"}
_HINT_KIND = {int: "int", float: "float", bool: "bool", Vec3: "vec3"}


def record_kinds(cls: type) -> tuple[tuple[str, str], ...]:
    """(name, kind) of every field of a dataclass, kind one of int, float, bool, vec3."""
    hints = typing.get_type_hints(cls)
    return tuple((f.name, _HINT_KIND[hints[f.name]]) for f in dataclasses.fields(cls))


class Record:
    """The fields of one or more dataclasses as one struct (`fmt`), and back:
    `values(*objs)` flattens instances (a vec3 as three doubles) in field order, `build(vals)`
    makes them again (one instance for one class, else a tuple). Both are generated once from
    the fields (as the wire's encoders are), so a row is read by name (`tick.f_m`) and a field
    added to a dataclass is in the struct too."""

    def __init__(self, *classes: type) -> None:
        if not classes:
            raise ValueError("a Record needs at least one dataclass")
        self.classes = classes
        self.kinds = tuple(k for cls in classes for k in record_kinds(cls))
        self.fmt = "".join(_KIND_FMT[k] for _, k in self.kinds)
        self.width = sum(3 if k == "vec3" else 1 for _, k in self.kinds)
        flat: list[str] = []
        made: list[str] = []
        i = 0
        for c, cls in enumerate(classes):
            args = []
            for name, kind in record_kinds(cls):
                if kind == "vec3":
                    flat.append(f"*o{c}.{name}")
                    args.append(f"(v[{i}], v[{i + 1}], v[{i + 2}])")
                    i += 3
                else:
                    flat.append(f"o{c}.{name}")
                    args.append(f"v[{i}]")
                    i += 1
            made.append(f"c{c}({', '.join(args)})")
        objs = ", ".join(f"o{c}" for c in range(len(classes)))
        out = made[0] if len(made) == 1 else "(" + ", ".join(made) + ",)"
        src = (
            f"def values({objs}):\n    return ({', '.join(flat)},)\n"
            f"def build(v):\n    return {out}\n"
        )
        scope: dict[str, Any] = {f"c{c}": cls for c, cls in enumerate(classes)}
        exec(src, scope)  # noqa: S102 - source built above from the dataclasses' own fields
        self.values: Callable[..., tuple[Any, ...]] = scope["values"]
        self.build: Callable[[tuple[Any, ...]], Any] = scope["build"]


class RecordSlot:
    """A `Seqlock` holding one `Record`: `write(*objs)`, `read()` -> the instance(s) or
    None (a writer stopped mid-write: the caller keeps what it had)."""

    def __init__(self, lock: Seqlock, record: Record) -> None:
        self.lock, self.record = lock, record

    def write(self, *objs: Any) -> None:
        self.lock.write(*self.record.values(*objs))

    def read(self, retries: int = 4) -> Any:
        v = self.lock.read(retries)
        return None if v is None else self.record.build(v)


def _round8(n: int) -> int:
    return (n + 7) & ~7


class Seqlock:
    """A "latest value" slot: one writer (a lock serializes writers of one process), any
    reader. The writer makes the sequence number odd, writes, makes it even; a reader that
    saw an odd number or a change retries, `retries` times, then returns None (a writer
    stopped mid-write: the caller keeps what it had)."""

    def __init__(self, buf: memoryview, offset: int, fmt: str) -> None:
        self.buf = buf
        self.off = offset
        self.data = struct.Struct("<" + fmt)
        self.size = 8 + _round8(self.data.size)
        self._lock = threading.Lock()

    def write(self, *values: Any) -> None:
        with self._lock:
            s = _SEQ.unpack_from(self.buf, self.off)[0] | 1
            _SEQ.pack_into(self.buf, self.off, s)
            self.data.pack_into(self.buf, self.off + 8, *values)
            _SEQ.pack_into(self.buf, self.off, s + 1)

    def read(self, retries: int = 4) -> tuple[Any, ...] | None:
        buf, off = self.buf, self.off
        for _ in range(retries):
            s1 = _SEQ.unpack_from(buf, off)[0]
            if s1 & 1:
                continue
            v = self.data.unpack_from(buf, off + 8)
            if _SEQ.unpack_from(buf, off)[0] == s1:
                return v
        return None


class RowRing:
    """Single producer, single consumer: fixed-size rows (a struct and up to `payload_max`
    bytes). The producer never blocks: on a full ring the row is dropped and counted."""

    HEADER = 128  # the write count at 0, the read count at 64: separate cache lines

    def __init__(
        self, buf: memoryview, offset: int, fmt: str, capacity: int, payload_max: int
    ) -> None:
        self.buf, self.off, self.capacity = buf, offset, capacity
        self.row = struct.Struct("<" + fmt + "H")
        self.payload_max = payload_max
        self.stride = _round8(self.row.size + payload_max)
        self.size = self.HEADER + capacity * self.stride
        self._w = _COUNT.unpack_from(buf, offset)[0]
        self._r = _COUNT.unpack_from(buf, offset + 64)[0]
        self.dropped = 0

    def push(self, values: tuple[Any, ...], payload: bytes = b"") -> bool:
        w = self._w
        if w - _COUNT.unpack_from(self.buf, self.off + 64)[0] >= self.capacity:
            self.dropped += 1
            return False
        n = len(payload)
        if n > self.payload_max:
            raise ValueError(f"a {n}-byte message does not fit a ring row ({self.payload_max})")
        pos = self.off + self.HEADER + (w % self.capacity) * self.stride
        self.row.pack_into(self.buf, pos, *values, n)
        if n:
            p = pos + self.row.size
            self.buf[p : p + n] = payload
        self._w = w + 1
        _COUNT.pack_into(self.buf, self.off, w + 1)
        return True

    def pop_all(self, limit: int | None = None) -> list[tuple[tuple[Any, ...], bytes]]:
        """Every row written since the last call, oldest first: (values, payload); at most
        `limit` of them (the rest stay for the next call)."""
        w = _COUNT.unpack_from(self.buf, self.off)[0]
        r = self._r
        if limit is not None:
            w = min(w, r + limit)
        out = []
        row, buf = self.row, self.buf
        while r < w:
            pos = self.off + self.HEADER + (r % self.capacity) * self.stride
            vals = row.unpack_from(buf, pos)
            n = vals[-1]
            payload = bytes(buf[pos + row.size : pos + row.size + n]) if n else b""
            out.append((vals[:-1], payload))
            r += 1
        self._r = r
        _COUNT.pack_into(buf, self.off + 64, r)
        return out


class MessageSlot:
    """A wire message's fields (its `SPEC`) as a struct, and back."""

    def __init__(self, cls: Any) -> None:
        self.cls = cls
        self.kinds = [kind for _, kind, _, _ in cls.SPEC]
        self.fmt = "".join(_KIND_FMT[k] for k in self.kinds)

    def flatten(self, msg: Any) -> list[Any]:
        out: list[Any] = []
        for name, kind, _, _ in self.cls.SPEC:
            v = getattr(msg, name)
            if kind == "vec3":
                out.extend(v)
            else:
                out.append(v)
        return out

    def build(self, vals: tuple[Any, ...]) -> Any:
        args: list[Any] = []
        i = 0
        for kind in self.kinds:
            if kind == "vec3":
                args.append((vals[i], vals[i + 1], vals[i + 2]))
                i += 3
            else:
                args.append(vals[i])
                i += 1
        return self.cls(*args)


@dataclasses.dataclass
class Control:
    """Network -> servo: the network's heartbeat (its monotonic time, every `BEAT_NS`), go
    (it has paired), stop (the operator's stop), and whether the peer's liveliness token is
    gone (its process died or its session closed: silence with no render-through)."""

    beat_ns: int = 0
    go: bool = False
    stop: bool = False
    peer_gone: bool = False


@dataclasses.dataclass(frozen=True)
class Layout:
    """What a role's shared memory holds: the peer's message type (the inbound slot carries
    its fields), the servo's status record and its ring rows' records (dataclasses)."""

    rx_cls: type
    status_cls: type
    row_classes: tuple[type, ...]


class Channel:
    """The shared memory block of one servo and its slots; `create=True` in the network
    process (which unlinks it at the end), by `name` in the servo.

    - `control` (network -> servo): `Control`.
    - `inbound` (network -> servo, seqlock): the newest accepted peer message's fields (after
      the Inbox's MAC check, validation, pairing rules), its arrival time, a count of accepted
      messages (a new count is a new message to take) and the last arrival (the watchdog's).
    - `status` (servo -> network): the layout's status record, for status queries.
    - `extras` (servo -> network, seqlock): JSON (limit counters, what real-time set-up was
      applied, why the loop ended, an error).
    - `ring` (servo -> network): one row per period (`row`, the layout's row records), never
      overwritten before the network has read it."""

    def __init__(self, layout: Layout, name: str | None = None) -> None:
        self.layout = layout
        self.msg = MessageSlot(layout.rx_cls)
        self.row = Record(*layout.row_classes)
        control, status = Record(Control), Record(layout.status_cls)
        # sizes first, then the block, then the views on it
        sizes = [
            8 + _round8(struct.calcsize("<" + control.fmt)),
            8 + _round8(struct.calcsize("<qqq" + self.msg.fmt)),
            8 + _round8(struct.calcsize("<" + status.fmt)),
            8 + _round8(struct.calcsize(f"<H{EXTRAS_MAX}s")),
        ]
        ring_size = RowRing.HEADER + RING_ROWS * _round8(
            struct.calcsize("<" + self.row.fmt + "H") + PAYLOAD_MAX
        )
        total = sum(sizes) + ring_size
        if name is None:
            self.shm = shared_memory.SharedMemory(create=True, size=total)
            assert self.shm.buf is not None
            self.shm.buf[:total] = bytes(total)  # the pages exist before the servo runs
            self.owner = True
        else:
            self.shm = shared_memory.SharedMemory(name=name)
            self.owner = False
        buf = self.shm.buf
        assert buf is not None
        off = 0
        self.control = RecordSlot(Seqlock(buf, off, control.fmt), control)
        off += sizes[0]
        self.inbound = Seqlock(buf, off, "qqq" + self.msg.fmt)  # count, arrival, last, msg
        off += sizes[1]
        self.status = RecordSlot(Seqlock(buf, off, status.fmt), status)
        off += sizes[2]
        self.extras = Seqlock(buf, off, f"H{EXTRAS_MAX}s")
        off += sizes[3]
        self.ring = RowRing(buf, off, self.row.fmt, RING_ROWS, PAYLOAD_MAX)
        self._control = Control()
        self._beat_lock = threading.Lock()

    @property
    def name(self) -> str:
        return self.shm.name

    # network side
    def beat(
        self,
        now_ns: int | None = None,
        go: bool | None = None,
        stop: bool | None = None,
        peer_gone: bool | None = None,
    ) -> None:
        """The heartbeat (now, or `now_ns`), and go, stop, peer_gone when given."""
        c = self._control
        c.beat_ns = time.monotonic_ns() + SHIFT_NS if now_ns is None else now_ns
        if go is not None:
            c.go = go
        if stop is not None:
            c.stop = stop
        if peer_gone is not None:
            c.peer_gone = peer_gone
        with self._beat_lock:  # the drain thread and a liveliness callback both beat
            self.control.write(c)

    def read_extras(self) -> dict[str, Any]:
        if self.extras is None:  # closed
            return {}
        v = self.extras.read(retries=100)
        if v is None or not v[0]:
            return {}
        try:
            out: dict[str, Any] = json.loads(v[1][: v[0]])
            return out
        except ValueError:
            return {}

    # servo side
    def write_extras(self, obj: dict[str, Any]) -> None:
        data = json.dumps(obj).encode()[:EXTRAS_MAX]
        self.extras.write(len(data), data)

    def close(self) -> None:
        # drop the views first: a SharedMemory with exported buffers cannot close
        for a in ("control", "inbound", "status", "extras", "ring"):
            setattr(self, a, None)
        with contextlib.suppress(BufferError):
            self.shm.close()
        if self.owner:
            with contextlib.suppress(FileNotFoundError):
                self.shm.unlink()
