"""The servo process: a control loop isolated from networking and recording.

Why a process: the haptic loop shares nothing with Zenoh's callbacks, the link shim's thread
and the recorder but this module's block of shared memory. In one process those threads
take the interpreter lock from the loop whenever they run: measured in `ammt demo` at 4 kHz,
lateness p99 161-240 us and 0.7-1.6 % overruns, also with gc frozen and a 20-50 us switch
interval (docs/architecture.md). Two processes do not share a lock.

Start: `spawn` (a fresh interpreter), not `fork`. The network process may already run
threads when the service starts (the recorder's writer; in tests, other services' Zenoh
sessions in the same process), and a fork copies whatever locks those held. So the
arguments are pickled: the service's config, its incarnation and the device factory (the
CLI passes `functools.partial(registry.make_haptic, ...)`; a lambda or a device object made
in the parent cannot go: use `isolation = "thread"` for those). The spawn costs about a
second at start (the child imports numpy and the drivers), before the slave is waited for.

Shared memory (`multiprocessing.shared_memory`), one block per servo:
- `control` (network -> servo, seqlock): the network's heartbeat (its monotonic time, every
  `BEAT_NS`), go, stop.
- `inbound` (network -> servo, seqlock): the newest accepted peer message's fields (after
  the Inbox's MAC check, validation, pairing rules), its arrival time, a count of accepted
  messages (a new count is a new message for `take`) and the last arrival (the watchdog's).
- `status` (servo -> network, seqlock): live figures for status queries (f_m, k_md, mode,
  seq, watchdog, ...); `extras` (seqlock): JSON, written every `EXTRAS_EVERY_NS` (limit
  counters, what real-time setup was applied, an error).
- `ring` (servo -> network): one fixed-size row per period, never overwritten before the
  network has read it: the tick record, the loop's lateness and overruns, and the encoded
  message of the period (the network signs, submits and logs every one). The servo writes a
  byte to a pipe for each row with a message, so the network wakes at once (m2s latency)
  instead of polling; rows without one wait for the next wake-up (at most `BEAT_NS`).
A row or slot is written with `struct.pack_into` and published by a count (ring) or a
sequence number (seqlock) stored after it: on x86-64 stores become visible in program order
(TSO), and the interpreter does not reorder them.

Faults, fail-safe:
- The network process dies or stalls: no arrival is handed over any more, so the arrival
  watchdog sees silence after its timeout and ramps the force to zero, as for a silent
  peer; a dead parent (reparented: `os.getppid()` changes) is silence at once. Its
  heartbeat goes stale too: after `timeout + ramp + EXIT_GRACE_NS` of that (or once the ramp
  is done with the parent gone) the servo ends, turns the device's forces off and closes
  it. A late heartbeat alone (the network's drain thread descheduled for 50 ms while
  messages still arrive) is not silence: only the arrivals count, as for a peer.
- The servo dies: the network sees the process sentinel, stops sending (the peer sees
  silence and holds) and ends the run with `ServoError`.
- SIGINT/SIGTERM: each process stops on its own; the servo turns forces off on its way out.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import json
import logging
import math
import multiprocessing as mp
import os
import pickle
import select
import signal
import struct
import sys
import threading
import time
from collections.abc import Callable, Sequence
from multiprocessing import shared_memory
from typing import Any

from bridge.services.steal import StealMeter
from bridge.wire.clock import SHIFT_NS
from bridge.wire.messages import thread_packer
from devices.interfaces import DeviceError, SlaveReadings

log = logging.getLogger("ammt.servo")

BEAT_NS = 2_000_000
"""The network's heartbeat period (its drain thread's longest sleep)."""
EXIT_GRACE_NS = 500_000_000
"""After the watchdog's timeout and ramp, how much longer a servo waits for a stale network
before it ends."""
EXTRAS_EVERY_NS = 100_000_000
STATUS_EVERY = 4
"""The servo writes its status slot every this many ticks."""
RING_ROWS = 1 << 14
"""Rows the ring holds: 4 s at 4 kHz, much more than a network stall it survives."""
PAYLOAD_MAX = 256
"""The longest encoded message a row carries (a MasterToSlave/SlaveToMaster is ~120 B)."""
EXTRAS_MAX = 4096

# servo states (status slot)
STARTING, READY, RUNNING, FINISHED, FAILED = range(5)
STATE_NAMES = ("starting", "ready", "running", "finished", "failed")

_SEQ = struct.Struct("<q")
_COUNT = struct.Struct("<q")


class ServoError(DeviceError):
    """The servo process failed or died: the run ends (the peer sees silence)."""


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


_KIND_FMT = {"int": "q", "float": "d", "bool": "?", "vec3": "3d"}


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


@dataclasses.dataclass(frozen=True)
class Layout:
    """What a role's shared memory holds (the formats of its slots and its ring's row)."""

    rx_cls: type
    """The peer's message type (the inbound slot carries its fields)."""
    status_fmt: str
    row_fmt: str


class Channel:
    """The shared memory block of one servo and its slots; `create=True` in the network
    process (which unlinks it at the end), by `name` in the servo."""

    def __init__(self, layout: Layout, name: str | None = None) -> None:
        self.layout = layout
        self.msg = MessageSlot(layout.rx_cls)
        # sizes first, then the block, then the views on it
        sizes = [
            8 + _round8(struct.calcsize("<qqq")),
            8 + _round8(struct.calcsize("<qqq" + self.msg.fmt)),
            8 + _round8(struct.calcsize("<" + layout.status_fmt)),
            8 + _round8(struct.calcsize(f"<H{EXTRAS_MAX}s")),
        ]
        ring_size = RowRing.HEADER + RING_ROWS * _round8(
            struct.calcsize("<" + layout.row_fmt + "H") + PAYLOAD_MAX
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
        self.control = Seqlock(buf, off, "qqq")  # heartbeat ns, go, stop
        off += sizes[0]
        self.inbound = Seqlock(buf, off, "qqq" + self.msg.fmt)  # count, arrival, last, msg
        off += sizes[1]
        self.status = Seqlock(buf, off, layout.status_fmt)
        off += sizes[2]
        self.extras = Seqlock(buf, off, f"H{EXTRAS_MAX}s")
        off += sizes[3]
        self.ring = RowRing(buf, off, layout.row_fmt, RING_ROWS, PAYLOAD_MAX)
        self._control = [0, 0, 0]

    @property
    def name(self) -> str:
        return self.shm.name

    # network side
    def beat(self, now_ns: int | None = None, go: int | None = None, stop: int | None = None):
        c = self._control
        c[0] = time.monotonic_ns() + SHIFT_NS if now_ns is None else now_ns
        if go is not None:
            c[1] = go
        if stop is not None:
            c[2] = stop
        self.control.write(*c)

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


def realtime(rt_priority: int, cpu: int) -> dict[str, str]:
    """Ask for SCHED_FIFO at `rt_priority` (0: not asked) and pin to `cpu` (-1: the last
    allowed CPU, -2: not pinned); what was applied, or why not, for the summary."""
    out: dict[str, str] = {}
    if cpu == -2:
        out["affinity"] = "not pinned (servo_cpu = -2)"
    else:
        try:
            allowed = sorted(os.sched_getaffinity(0))
            target = allowed[-1] if cpu == -1 else cpu
            os.sched_setaffinity(0, {target})
            out["affinity"] = f"CPU {target} of {len(allowed)}"
        except (OSError, ValueError, AttributeError) as e:
            out["affinity"] = f"refused: {e}"
    if rt_priority <= 0:
        out["sched"] = "SCHED_OTHER (servo_rt_priority = 0)"
    else:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            out["sched"] = f"SCHED_FIFO {rt_priority}"
        except (OSError, AttributeError) as e:
            out["sched"] = f"SCHED_OTHER: SCHED_FIFO refused ({e})"
    return out


def start_realtime_threads(start: Callable[[], object], rt_priority: int) -> str:
    """Call `start`, which starts threads, at SCHED_FIFO `rt_priority` (0: not asked): a
    thread inherits its creator's policy, so those threads run at it; the calling thread
    then goes back to SCHED_OTHER. Not pinned. What was applied, or why not."""
    if rt_priority <= 0:
        start()
        return "SCHED_OTHER (not asked)"
    sched = realtime(rt_priority, cpu=-2)["sched"]
    try:
        start()
    finally:
        leave_realtime()
    return sched


def raise_io_threads(
    rt_priority: int, threads: Sequence[threading.Thread]
) -> tuple[str, list[threading.Thread]]:
    """The drivers' I/O threads (`devices.interfaces`' `io_threads()`: FRI's
    receive-and-answer, Net F/T's receive, which block on their sockets between datagrams)
    at SCHED_FIFO `rt_priority`, on any CPU; no other thread of the process. At normal
    priority they starve when the machine is loaded, and the servo reads their last sample
    again (measured in `ammt demo` with the FRI and Net F/T stand-ins and a test suite on
    both cores: 574-767 of about 6 700 periods with a repeated position or force; in one run
    1031 FRI answers over 50 ms late). What was applied, or why not, and the threads raised
    (for `leave_realtime`)."""
    me = threading.get_ident()
    raised: list[str] = []
    refused: list[str] = []
    done: list[threading.Thread] = []
    for t in threads:
        if t.ident == me or t.native_id is None or not t.is_alive() or t in done:
            continue
        try:
            os.sched_setscheduler(t.native_id, os.SCHED_FIFO, os.sched_param(rt_priority))
            raised.append(t.name)
            done.append(t)
        except (OSError, AttributeError) as e:
            refused.append(f"{t.name} ({e})")
    out = [f"SCHED_FIFO {rt_priority}: {', '.join(raised)}"] if raised else []
    out += [f"refused: {', '.join(refused)}"] if refused else []
    return "; ".join(out) or "none", done


def leave_realtime(threads: Sequence[threading.Thread] = ()) -> None:
    """Back to SCHED_OTHER once the loop is over (forces off, robot holding), this thread
    and those of `threads` still running (the I/O threads `raise_io_threads` raised; a
    thread that ended is skipped: its id may be another process's by now): what the servo
    does next (closing the device, writing its report, the interpreter's exit, tens of
    milliseconds) must not hold the other servo off its CPU (measured: the slave's loop
    19-33 ms late when the master's servo ended at FIFO 80)."""
    ids = [0] + [
        t.native_id
        for t in threads
        if t.native_id is not None
        and t.is_alive()
        and os.path.exists(f"/proc/self/task/{t.native_id}")
    ]
    for tid in ids:
        try:
            if os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except (OSError, AttributeError):
            pass  # not granted, gone already, or not Linux: nothing to leave


def lock_memory() -> str:
    """mlockall(MCL_CURRENT | MCL_FUTURE): no page of the servo is paged out, and memory it
    maps later is faulted in when mapped, not when the tick first touches it."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(3) != 0:
            return f"refused: {os.strerror(ctypes.get_errno())}"
        return "yes"
    except (OSError, AttributeError) as e:
        return f"refused: {e}"


@dataclasses.dataclass
class ServoSpec:
    """What the servo process is started with (pickled: `spawn`)."""

    role: str
    """"master" or "slave" (`ROLES`)."""
    cfg: Any
    boot: int
    make_device: Callable[[], Any]
    shm_name: str
    wake_fd: Any
    """The write end of the wake pipe (a `multiprocessing` connection: it survives spawn)."""
    log_fd: Any = None
    """The write end of the log pipe: the servo's log lines go to the network process,
    which writes them (`PipeLogHandler`)."""
    verbose: bool = False


class Servo:
    """The network process's handle on its servo: starts it, beats, feeds the newest peer
    message, drains the ring (in its own thread), and notices a death."""

    def __init__(
        self,
        role: str,
        layout: Layout,
        cfg: Any,
        boot: int,
        make_device: Callable[[], Any],
        on_rows: Callable[[list[tuple[tuple[Any, ...], bytes]]], None],
    ) -> None:
        self.ch = Channel(layout)
        self.on_rows = on_rows
        ctx = mp.get_context("spawn")
        r, w = ctx.Pipe(duplex=False)
        self._wake_r, self._wake_w = r, w
        lr, lw = ctx.Pipe(duplex=False)
        self._log_r = lr
        spec = ServoSpec(
            role,
            cfg,
            boot,
            make_device,
            self.ch.name,
            w,
            lw,
            log.getEffectiveLevel() <= logging.DEBUG,
        )
        self.proc = ctx.Process(target=servo_main, args=(spec,), name=f"ammt-{role}-servo")
        self.error: str | None = None
        self._count = 0
        self._last_arrival = 0
        self._drain: threading.Thread | None = None
        self._ended = threading.Event()
        self.ch.beat()
        try:
            self.proc.start()
        except (TypeError, AttributeError, ValueError, pickle.PicklingError) as e:
            self.ch.close()
            raise ServoError(
                f'isolation = "process" needs a device factory that can be pickled ({e}); '
                f'use isolation = "thread" for this device'
            ) from None
        w.close()  # the servo holds the write ends now: EOF when it dies
        lw.close()
        os.set_blocking(self._log_r.fileno(), False)

    @property
    def pid(self) -> int | None:
        return self.proc.pid

    def state(self) -> int:
        v = self.ch.status.read(retries=100) if self.ch.status is not None else None
        return STARTING if v is None else int(v[0])

    def status(self) -> tuple[Any, ...] | None:
        return self.ch.status.read(retries=100) if self.ch.status is not None else None

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Until the servo has its device open (forces off) and waits for go."""
        t_end = time.monotonic() + timeout_s
        while True:
            self.ch.beat()
            self.relay_log()
            st = self.state()
            if st == READY:
                return
            if st == FAILED or not self.proc.is_alive():
                self.proc.join(5.0)
                raise ServoError(self._failure("at start"))
            if time.monotonic() > t_end:
                raise ServoError(f"the servo process did not start within {timeout_s:g} s")
            time.sleep(0.005)

    def _failure(self, when: str) -> str:
        err = self.ch.read_extras().get("error")
        if err:
            return str(err)
        code = self.proc.exitcode
        how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
        return f"the servo process (pid {self.proc.pid}) died {when} ({how})"

    def offer(self, msg: Any, t_arrival: int) -> None:
        """An accepted peer message (an Inbox listener, on Zenoh's thread)."""
        self._count += 1
        self._last_arrival = t_arrival
        if self.ch.inbound is not None:
            self.ch.inbound.write(self._count, t_arrival, t_arrival, *self.ch.msg.flatten(msg))

    def clear(self) -> None:
        """No message waits any longer (a new pairing drops the old peer's), the last
        arrival stays."""
        n = len(self.ch.msg.fmt.replace("3d", "ddd"))
        self._count += 1
        zeros = [0] * n
        # a count with arrival 0 is "nothing to take"
        if self.ch.inbound is not None:
            self.ch.inbound.write(self._count, 0, self._last_arrival, *zeros)

    def go(self) -> None:
        self.ch.beat(go=1)
        self._drain = threading.Thread(target=self._drain_loop, name="servo-drain", daemon=True)
        self._drain.start()

    def relay_log(self) -> None:
        """Write what the servo logged to this process's stderr."""
        try:
            data = os.read(self._log_r.fileno(), 65536)
        except (BlockingIOError, OSError, ValueError):
            return
        if data:
            sys.stderr.write(data.decode(errors="replace"))
            sys.stderr.flush()

    def _drain_loop(self) -> None:
        fd = self._wake_r.fileno()
        lfd = self._log_r.fileno()
        sentinel = self.proc.sentinel
        dead = False
        while not dead:
            try:
                r, _, _ = select.select([fd, lfd, sentinel], [], [], BEAT_NS * 1e-9)
            except (OSError, ValueError):
                break
            if fd in r:
                try:
                    os.read(fd, 65536)
                except OSError:
                    pass
            if lfd in r:
                self.relay_log()
            dead = sentinel in r
            self.ch.beat()
            # a backlog (up to RING_ROWS: 16 s of the master's) in parts, popped one at a time: beat
            # between them, and never all of it as objects at once (a 16k-row list was a
            # 10-20 MB peak after each stall, that the heap kept: memory rose with stalls)
            while rows := self.ch.ring.pop_all(limit=64):
                try:
                    self.on_rows(rows)
                except Exception:  # the run's record must not stop the heartbeat
                    log.exception("handling the servo's rows failed")
                self.ch.beat()
        self.proc.join(5.0)
        self.relay_log()
        if self.state() != FINISHED:
            self.error = self._failure("while running")
        self._ended.set()

    def wait(self, stop: threading.Event, idle: Callable[[], None] | None = None) -> None:
        """Until the servo ends (its own end: duration, task done, network silence) or
        `stop` is set (then it is told to stop). Rows are all handled on return. `idle`,
        when given, is called every 50 ms meanwhile (on this thread, off the rows' and the
        messages' paths: `LoopView.sample_steal`)."""
        while not self._ended.wait(0.05):
            if stop.is_set():
                self.stop()
                break
            if idle is not None:
                idle()
        self._ended.wait(10.0)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Tell the servo to stop (forces off, device closed), then SIGTERM, then SIGKILL."""
        if self.ch.control is not None:
            self.ch.beat(stop=1)
        self.proc.join(timeout_s)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(2.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(2.0)
        if self._drain is not None:
            self._ended.wait(10.0)

    def close(self) -> None:
        self.stop(timeout_s=1.0)
        self.relay_log()
        with contextlib.suppress(OSError):
            self._wake_r.close()
            self._log_r.close()
        self.ch.close()


class LoopView:
    """The servo's loop as the network process sees it, from the rows: `stats` answers as
    `PeriodicLoop.stats` does (recent-window lateness, the whole run, the worst second)."""

    def __init__(self, rate_hz: float, keep: int = 400_000) -> None:
        from bridge.services.loop import LoopStats
        from bridge.wire.ring import IntRing

        self.period_ns = int(round(1e9 / rate_hz))
        self.run_stats = LoopStats(self.period_ns)
        self.lateness_ns = IntRing(keep)
        self.ticks = 0
        self.overruns = 0
        self.t0_ns: int | None = None
        self.t_last_ns: int | None = None
        self._t_end: int | None = None
        self._lock = threading.Lock()
        self.steal = StealMeter()
        """The hypervisor's steal time (`bridge.services.steal`), sampled by
        `sample_steal` while the servo runs: the summary says how much of it fell in the
        run and in its worst second. The first sample is taken now, before the loop's
        first tick, so that its first second is bracketed."""
        self.steal.sample(time.monotonic_ns() + SHIFT_NS)

    def add(self, t_ns: list[int], lateness_ns: list[int], overruns: list[int]) -> None:
        with self._lock:
            if self.t0_ns is None and t_ns:
                self.t0_ns = t_ns[0]
            ring = self.lateness_ns
            for v in lateness_ns[-ring.size :]:
                ring.append(v)
            self.ticks += len(t_ns)
            if t_ns:
                self.t_last_ns = t_ns[-1]
            if overruns:
                self.overruns = overruns[-1]
            self.run_stats.add(t_ns, lateness_ns, overruns)

    def sample_steal(self) -> None:
        """Read the steal time if `SAMPLE_EVERY_NS` passed since the last reading (the
        network process's main thread calls this while it waits for the servo: a slow
        /proc/stat, milliseconds on a host with many CPUs, delays no message)."""
        self.steal.sample(time.monotonic_ns() + SHIFT_NS)  # no lock: a row's add never waits

    def stats(self, window: int | None = 5000) -> dict[str, Any]:
        import numpy as np

        from bridge.services.loop import _lateness, exact_run

        with self._lock:
            lat = self.lateness_ns.last(window or None).astype(float) / 1e3
            now = self._t_end or time.monotonic_ns() + SHIFT_NS
            elapsed = (now - self.t0_ns) * 1e-9 if self.t0_ns else 0.0
            out: dict[str, Any] = {
                "rate_hz_set": 1e9 / self.period_ns,
                "ticks": self.ticks,
                "rate_hz": self.ticks / elapsed if elapsed > 0 else 0.0,
                "overruns": self.overruns,
            }
            if len(lat):
                out.update(_lateness(np.asarray(lat)))
            if self.ticks:
                out.update(self.run_stats.summary())
                exact_run(out, lat, window)
                self._add_steal(out)
        return out

    def _add_steal(self, out: dict[str, Any]) -> None:
        """The steal time over the run and in the worst second, where it is measured:
        `steal_ms` (all CPUs) and `steal_ms_by_cpu`."""
        from bridge.services.loop import WINDOW_NS

        def put(d: dict[str, Any] | None, v: tuple[float, ...] | None) -> None:
            if d is not None and v is not None:
                d["steal_ms"] = round(sum(v), 3)
                d["steal_ms_by_cpu"] = list(v)

        t0, t_last = self.run_stats.t0_ns, self.t_last_ns
        if t0 is None or t_last is None:
            return
        end = t_last + self.period_ns
        newest = self.steal.newest_ns()
        if newest is not None:  # while running (`ammt status`): up to the newest reading
            end = min(end, newest)
        put(out.get("run"), self.steal.between(t0, end))
        w = out.get("worst_second")
        if w is not None:
            start = t0 + int(w["t_s"]) * WINDOW_NS
            # the run's last second may end before a whole second
            put(w, self.steal.between(start, min(start + WINDOW_NS, end)))

    def end(self) -> None:
        """After the run: the rate is over the ticks' span (one period after the last),
        not up to when the summary is written."""
        if self.t_last_ns is not None:
            self._t_end = self.t_last_ns + self.period_ns
        self.steal.sample(time.monotonic_ns() + SHIFT_NS, force=True)


# ---------------------------------------------------------------- the servo process


def log_directly(role_name: str) -> None:
    """After the loop (forces off, robot holding): log lines go to stderr directly, so the
    reason the servo ended is written even when the network process is dead or stopped."""
    root = logging.getLogger()
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(
        logging.Formatter(
            f"ammt-{role_name} %(asctime)s %(levelname)s %(message)s", datefmt="%H:%M:%S"
        )
    )
    root.handlers[:] = [h]


class PipeLogHandler(logging.Handler):
    """Log lines into a non-blocking pipe to the network process. The servo never writes
    the log file itself: a write to a file the network process is appending to waits for
    that process's inode lock, and a descheduled network process would stall the loop
    (priority inversion: measured, overruns of 5-17 ms at 4 kHz). A full pipe drops the
    line (counted)."""

    def __init__(self, fd: int) -> None:
        super().__init__()
        self.fd = fd
        self.dropped = 0

    def emit(self, record: logging.LogRecord) -> None:
        try:
            os.write(self.fd, (self.format(record) + "\n").encode())
        except (BlockingIOError, BrokenPipeError):
            self.dropped += 1
        except Exception:  # noqa: BLE001 - logging never stops the loop
            self.dropped += 1


def servo_main(spec: ServoSpec) -> None:
    """The servo process's entry point (spawned)."""
    role_name = f"{spec.role}-servo"
    if spec.log_fd is not None:
        fd = spec.log_fd.fileno()
        os.set_blocking(fd, False)
        h = PipeLogHandler(fd)
        h.setFormatter(
            logging.Formatter(
                f"ammt-{role_name} %(asctime)s %(levelname)s %(message)s", datefmt="%H:%M:%S"
            )
        )
        root = logging.getLogger()
        root.handlers[:] = [h]
        root.setLevel(logging.DEBUG if spec.verbose else logging.INFO)
    else:
        from bridge.services.common import setup_logging

        setup_logging(role_name, spec.verbose)
    stop = {"signal": 0}

    def on_signal(signum, frame):  # noqa: ARG001
        stop["signal"] = signum

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    layout = LAYOUTS[spec.role]()
    ch = Channel(layout, spec.shm_name)
    wake = spec.wake_fd.fileno()
    os.set_blocking(wake, False)
    role = ROLES[spec.role](spec, ch, wake, stop)
    code = 0
    try:
        role.run()
    except BaseException as e:  # noqa: BLE001 - reported to the network, then re-raised
        code = 1
        msg = str(e) if isinstance(e, DeviceError) else f"{type(e).__name__}: {e}"
        with contextlib.suppress(Exception):
            ch.write_extras({**role.extras, "error": f"servo: {msg}"})
            role.write_status(FAILED)
        if not isinstance(e, (DeviceError, KeyboardInterrupt)):
            log.exception("the servo failed")
    finally:
        ch.close()
    sys.exit(code)


def master_layout() -> Layout:
    from bridge.wire.messages import SlaveToMaster

    return Layout(
        SlaveToMaster,
        # state, f_m, f_md, k_md, mode, seq, wd tripped, events, scale, stale, model updates,
        # task_done, forces_enabled, t0_ns, ticks, overruns, dropped
        "qdddqqqqdqqqqqqqq",
        # the MasterTick (t_ns p_m v_m taken_seq taken_boot scale f_m f_md jump mode phase
        # window k_md x_ref E_m), then x_m f_e x_s slave_mode reset_jump lateness overruns
        # record sent_seq
        "q3d3dqqddddqq?ddd" + "dddqdqq?q",
    )


LAYOUTS: dict[str, Callable[[], Layout]] = {"master": master_layout}


class _ServoRole:
    """What the master's and the slave's servo share: the channel, the signals, the
    wait for go, the real-time set-up, the report."""

    def __init__(self, spec: ServoSpec, ch: Channel, wake_fd: int, stop: dict) -> None:
        self.spec, self.ch, self.wake_fd, self.stop = spec, ch, wake_fd, stop
        self.cfg = spec.cfg
        self.extras: dict[str, Any] = {"pid": os.getpid()}
        self.t0_ns = 0
        self.ppid = os.getppid()
        self.io_threads: list[threading.Thread] = []
        """The I/O threads `_realtime` raised (`raise_io_threads`)."""

    def write_status(self, state: int) -> None:
        raise NotImplementedError

    def run(self) -> None:
        raise NotImplementedError

    def _wait_go(self) -> bool:
        """Devices open, nothing commanded, until the network says go (it has paired) or
        stop, or is gone. The network pairs for up to wait_peer_s before its heartbeat
        runs: only its death or a signal ends this wait.

        Memory is locked and the shared block mapped first, here, at normal priority: an
        mlockall faults in every page the process has (tens of milliseconds), which under
        SCHED_FIFO would stall the other servo on the same CPU (measured: the slave's loop
        late by 122 ms when the master's servo started)."""
        self.extras["mlockall"] = lock_memory()
        buf = self.ch.shm.buf
        if buf is not None:  # every page of the block mapped now, not in the first periods
            bytes(buf)
        while True:
            v = self.ch.control.read()
            if self.stop["signal"] or (v is not None and v[2]):
                return False
            if v is not None and v[1]:
                return True
            if os.getppid() != self.ppid:
                log.warning("the network process is gone before the start: exiting")
                return False
            time.sleep(0.002)

    def _realtime(self, loop: Any, loop_cfg: Any, devices: Sequence[Any]) -> None:
        """gc collected, frozen and disabled (`run` turns it back on); then SCHED_FIFO and
        the CPU as configured (`realtime`), the I/O threads of `devices` (open) one below it
        (`raise_io_threads`); the shorter spin when FIFO was granted. The
        collection comes first: a full collection at FIFO priority on the CPU the other
        servo runs on holds that servo off it for as long as it takes (one demo before this
        order had the slave's loop 8.7 ms late as the master's servo started; none of four
        after)."""
        thread_packer()  # this thread's wire encoder made now, not in the first tick
        # asked before the servo is at FIFO: a driver that fails here leaves nothing raised
        io = [t for d in devices for t in d.io_threads()]
        gc.collect()
        gc.freeze()
        gc.disable()
        self.extras.update(realtime(loop_cfg.servo_rt_priority, loop_cfg.servo_cpu))
        if self.extras["sched"].startswith("SCHED_FIFO"):
            loop.spin_ns = min(loop.spin_ns, int(loop_cfg.fifo_spin_us * 1e3))
            # just below the servo: it preempts them on its CPU, they preempt the rest
            if loop_cfg.servo_rt_priority >= 2:
                said, self.io_threads = raise_io_threads(loop_cfg.servo_rt_priority - 1, io)
            else:
                said = "not raised: no priority below the servo's 1"
            self.extras["io_threads"] = said
        self.extras["spin_us"] = loop.spin_ns / 1e3
        self.extras["gc"] = "frozen and disabled in the loop"


class _NetworkView:
    """What a servo reads of the network process each period, one reader for both roles:
    the heartbeat (`beat`) and stop, the newest message handed over and the last accepted
    arrival (the watchdog's), and whether the parent is gone (checked every 64 periods)."""

    def __init__(self, role: _ServoRole, when_gone: str) -> None:
        self.ch, self.stop, self.ppid = role.ch, role.stop, role.ppid
        self.when_gone = when_gone
        """What the servo does when the network process is gone (the log line says it)."""
        self.beat = time.monotonic_ns() + SHIFT_NS
        self.parent_gone = False
        self.last_arrival: int | None = None
        self._taken = 0

    def poll(self, i: int) -> tuple[str | None, Any, int]:
        """Period `i`: (why the loop must end or None, the newest message if it is new,
        else None, its arrival time or 0)."""
        c = self.ch.control.read()
        if c is not None:
            self.beat = c[0]
            if c[2]:
                return "stopped by the network process", None, 0
        if self.stop["signal"]:
            return f"signal {self.stop['signal']}", None, 0
        if (i & 63) == 0 and not self.parent_gone and os.getppid() != self.ppid:
            self.parent_gone = True
            log.warning("the network process is gone: %s", self.when_gone)
        v = self.ch.inbound.read()
        if v is not None:
            self.last_arrival = v[2] or self.last_arrival
            if v[0] != self._taken:
                self._taken = v[0]
                if v[1]:
                    return None, self.ch.msg.build(v[3:]), v[1]
        return None, None, 0


class MasterServo(_ServoRole):
    """The master's haptic loop in the servo process: the device, `MasterStation.tick`
    (the control laws of `bridge.control`, unchanged), the `PeriodicLoop` and the arrival
    watchdog, as the in-process loop of `MasterService._loop` does them."""

    def __init__(self, spec: ServoSpec, ch: Channel, wake_fd: int, stop: dict) -> None:
        from bridge.control.station import MasterStation
        from bridge.control.tasks import TASKS
        from bridge.services.loop import PeriodicLoop
        from bridge.wire.units import F_TARGET

        super().__init__(spec, ch, wake_fd, stop)
        cfg = self.cfg
        m = cfg.master
        self.send_every = max(1, int(round(m.rate_hz / m.m2s_rate_hz)))
        self.loop = PeriodicLoop(m.rate_hz, spin_us=m.spin_us, run_stats=False)
        self.station = MasterStation(
            cfg.control, 1.0 / m.rate_hz, boot=spec.boot, send_every=self.send_every
        )
        self.wd = cfg.watchdog.make()
        f_target = TASKS[cfg.sim.task]().f_target if cfg.sim.task in TASKS else F_TARGET
        limits = cfg.limits.make(f_target, (0.0, 0.0, 0.0), cfg.control.normal)
        self.station.ctrl.set_limits(limits)
        self.task_done = False
        self.forces_enabled = True

    def write_status(self, state: int) -> None:
        c, wd = self.station.ctrl, self.wd
        self.ch.status.write(
            state,
            c.f_m * wd.scale,
            c.f_md,
            c.model.k,
            int(c.mode),
            c.seq,
            int(wd.tripped),
            wd.events,
            wd.scale,
            c.rejected_stale,
            len(self.station.jumps),
            int(self.task_done),
            int(self.forces_enabled),
            self.t0_ns,
            self.loop.ticks,
            self.loop.overruns,
            self.ch.ring.dropped,
        )

    def _write_extras(self) -> None:
        self.extras["limits"] = self.station.ctrl.limit_counts()
        self.ch.write_extras(self.extras)

    def run(self) -> None:
        device = self.spec.make_device()
        self.write_status(STARTING)
        with device:
            try:
                self.write_status(READY)
                if self._wait_go():
                    self._realtime(self.loop, self.cfg.master, [device])
                    self._write_extras()
                    device.enable_force(True)
                    try:
                        reason = self._loop(device)
                    finally:
                        try:
                            device.set_force((0.0, 0.0, 0.0))
                        finally:  # forces off even when the device refused the zero
                            try:
                                device.enable_force(False)
                            finally:
                                leave_realtime(self.io_threads)
                                gc.enable()
                                log_directly(f"{self.spec.role}-servo")
                    self.extras["end"] = reason
                    log.info("servo stopped: %s; forces off", reason)
                else:
                    self.extras["end"] = "stopped before the start"
            finally:
                self._write_extras()
        self.write_status(FINISHED)

    def _loop(self, device: Any) -> str:
        from bridge.control.params import along
        from bridge.control.tasks import NO_PHASE, ForceDisplay, TaskProgress
        from bridge.services.loop import MasterForceGate

        cfg = self.cfg
        st, wd, loop, ch = self.station, self.wd, self.loop, self.ch
        ctrl = st.ctrl
        normal = cfg.control.normal
        rec_every = max(1, int(round(cfg.master.rate_hz / cfg.master.record_rate_hz)))
        show = device.show if isinstance(device, ForceDisplay) else None
        progress = device if isinstance(device, TaskProgress) else None
        dur_ns = int(cfg.master.duration_s * 1e9)
        timeout_ns = wd.timeout_ns
        exit_ns = wd.timeout_ns + wd.ramp_ns + EXIT_GRACE_NS
        ring = ch.ring
        push, wake = ring.push, self.wake_fd
        f_e = x_s = 0.0
        slave_mode = 0
        net = _NetworkView(self, "ramping the force to zero")
        gate = MasterForceGate(
            wd, cfg.watchdog.timeout_ms, cfg.watchdog.ramp_ms, cfg.watchdog.resume_ms, log
        )
        net_silent = False
        t_done = None
        t_extras = 0
        i = 0
        t0 = None
        while True:
            now = loop.wait()
            if t0 is None:
                t0 = self.t0_ns = now
            device.poll(now)
            why, msg, arrival = net.poll(i)
            if why is not None:
                return why
            # a stalled or dead network process hands over no arrival: the watchdog sees
            # the silence by itself; the heartbeat decides when to give up (exit_ns)
            stale = now - net.beat > timeout_ns
            if stale != net_silent:
                net_silent = stale
                if stale:
                    log.warning(
                        "the network process is silent (heartbeat %.0f ms old)",
                        (now - net.beat) / 1e6,
                    )
                else:
                    log.info("the network process is back")
            if msg is not None:
                f_e, slave_mode = msg.f_e, msg.slave_mode
                x_s = along(normal, msg.x_s)
                if show is not None:
                    show(msg.f_e)
            scale = gate.scale(
                now,
                None if net.parent_gone else net.last_arrival,
                device.forces_enabled,
                net.parent_gone,
            )
            self.forces_enabled = not gate.forces_off
            phase, window = (
                (int(progress.phase), bool(progress.in_task_window))
                if progress is not None
                else (NO_PHASE, False)
            )
            tk = st.tick(
                now,
                device.position(),
                device.velocity(),
                msg,
                scale,
                phase,
                window,
                arrival_ns=arrival or None,
            )
            device.set_force(st.force)
            out = st.sent
            payload = out.to_wire() if out is not None else b""
            rj = ctrl.reset_jump
            push(
                (
                    tk.t_ns,
                    *tk.p_m,
                    *tk.v_m,
                    tk.taken_seq,
                    tk.taken_boot,
                    tk.scale,
                    tk.f_m,
                    tk.f_md,
                    tk.jump,
                    tk.mode,
                    tk.phase,
                    tk.window,
                    tk.k_md,
                    tk.x_ref,
                    tk.E_m,
                    ctrl.x_m,
                    f_e,
                    x_s,
                    slave_mode,
                    math.nan if rj is None else rj,
                    loop.lateness_ns[-1],
                    loop.overruns,
                    i % rec_every == 0,
                    out.seq if out is not None else 0,
                ),
                payload,
            )
            if payload:
                try:
                    os.write(wake, b"\0")
                except (BlockingIOError, BrokenPipeError):
                    pass  # the network is behind (it drains all rows) or gone
            if i % STATUS_EVERY == 0:
                self.write_status(RUNNING)
            if now - t_extras >= EXTRAS_EVERY_NS:
                t_extras = now
                self._write_extras()
            i += 1
            if now - net.beat > exit_ns or (net.parent_gone and wd.scale == 0.0):
                return (
                    "the network process is gone"
                    if net.parent_gone
                    else (f"the network process was silent for {(now - net.beat) / 1e6:.0f} ms")
                )
            if dur_ns and now - t0 >= dur_ns:
                return "duration reached"
            if progress is not None and progress.done:
                self.task_done = True
                t_done = t_done or now
                if cfg.master.stop_when_done and now - t_done > 500_000_000:
                    return "the simulated operator is done"


def slave_layout() -> Layout:
    from bridge.wire.messages import MasterToSlave

    return Layout(
        MasterToSlave,
        # state, f_e, k, segment, episode, holding, mode, seq, wd tripped, events, scale,
        # stale, t0_ns, ticks, overruns, dropped
        "qddqqqqqqqdqqqqq",
        # the SlaveTick (t_ns p_s f_e taken_seq taken_boot holding x_sd mode k segment
        # f_e_true fresh), then lateness overruns sent_seq
        "q3ddqq?3dqdqd?" + "qqq",
    )


LAYOUTS["slave"] = slave_layout


class SlaveServo(_ServoRole):
    """The slave's control loop in the servo process: the robot and its force sensor,
    `SlaveStation.tick` (unchanged), the `PeriodicLoop` at the robot's rate and the arrival
    watchdog (silence: the robot holds), as `SlaveService._loop` does them; telemetry and
    the log lines about the master's silence stay in the network process."""

    def __init__(self, spec: ServoSpec, ch: Channel, wake_fd: int, stop: dict) -> None:
        from bridge.control.station import SlaveStation
        from bridge.control.tasks import TASKS
        from bridge.services.loop import PeriodicLoop
        from bridge.wire.units import F_TARGET

        super().__init__(spec, ch, wake_fd, stop)
        cfg = self.cfg
        sl = cfg.slave
        self.loop = PeriodicLoop(sl.rate_hz, spin_us=sl.spin_us, run_stats=False)
        self.station = SlaveStation(cfg.control, 1.0 / sl.rate_hz, boot=spec.boot)
        self.wd = cfg.watchdog.make()
        self.f_target = TASKS[cfg.sim.task]().f_target if cfg.sim.task in TASKS else F_TARGET

    def write_status(self, state: int) -> None:
        c, wd = self.station.ctrl, self.wd
        self.ch.status.write(
            state,
            c.f_e,
            c.k,
            c.segment,
            c.episode,
            int(self.station.holding),
            int(c.mode),
            c.seq,
            int(wd.tripped),
            wd.events,
            wd.scale,
            c.rejected_stale,
            self.t0_ns,
            self.loop.ticks,
            self.loop.overruns,
            self.ch.ring.dropped,
        )

    def _write_extras(self) -> None:
        self.extras["limits"] = self.station.ctrl.limit_counts()
        self.ch.write_extras(self.extras)

    def run(self) -> None:
        robot, sensor = self.spec.make_device()
        self.write_status(STARTING)
        with robot, sensor:
            try:
                self.write_status(READY)
                if self._wait_go():
                    self._realtime(self.loop, self.cfg.slave, [robot, sensor])
                    self._write_extras()
                    try:
                        reason = self._loop(robot, sensor)
                    finally:
                        try:
                            robot.hold()
                        finally:
                            leave_realtime(self.io_threads)
                            gc.enable()
                            log_directly(f"{self.spec.role}-servo")
                    self.extras["end"] = reason
                    log.info("servo stopped: %s; the robot holds", reason)
                else:
                    self.extras["end"] = "stopped before the start"
            finally:
                self._write_extras()
        self.write_status(FINISHED)

    def _loop(self, robot: Any, sensor: Any) -> str:
        from bridge.control.params import along

        cfg = self.cfg
        st, wd, loop, ch = self.station, self.wd, self.loop, self.ch
        ctrl = st.ctrl
        n = cfg.control.normal
        dur_ns = int(cfg.slave.duration_s * 1e9)
        exit_ns = wd.timeout_ns + wd.ramp_ns + EXIT_GRACE_NS
        push, wake = ch.ring.push, self.wake_fd
        net = _NetworkView(self, "holding position")
        readings = SlaveReadings(robot, sensor)
        t_extras = 0
        i = 0
        t0 = None
        while True:
            now = loop.wait()
            if t0 is None:
                t0 = self.t0_ns = now
            robot.poll(now)
            sensor.poll(now)
            if i == 0:  # the workspace box is around where the robot starts
                p0 = robot.position()
                ctrl.set_limits(cfg.limits.make(self.f_target, p0, n), p0)
            why, msg, arrival = net.poll(i)
            if why is not None:
                return why
            wd.step(now, None if net.parent_gone else net.last_arrival)
            was_holding = st.holding
            p_s, f, fresh = readings()
            tk = st.tick(
                now,
                p_s,
                along(n, f),
                msg,
                master_silent=wd.tripped,
                arrival_ns=arrival or None,
                fresh=fresh,
            )
            if tk.holding:
                if not was_holding:
                    robot.hold()
            else:
                robot.command(tk.x_sd)
            out = st.sent
            payload = out.to_wire() if out is not None else b""
            push(
                (
                    tk.t_ns,
                    *tk.p_s,
                    tk.f_e,
                    tk.taken_seq,
                    tk.taken_boot,
                    tk.holding,
                    *tk.x_sd,
                    tk.mode,
                    tk.k,
                    tk.segment,
                    tk.f_e_true,
                    tk.fresh,
                    loop.lateness_ns[-1],
                    loop.overruns,
                    out.seq if out is not None else 0,
                ),
                payload,
            )
            if payload:
                try:
                    os.write(wake, b"\0")
                except (BlockingIOError, BrokenPipeError):
                    pass
            if i % STATUS_EVERY == 0:
                self.write_status(RUNNING)
            if now - t_extras >= EXTRAS_EVERY_NS:
                t_extras = now
                self._write_extras()
            i += 1
            if now - net.beat > exit_ns or (net.parent_gone and wd.tripped):
                return (
                    "the network process is gone"
                    if net.parent_gone
                    else f"the network process was silent for {(now - net.beat) / 1e6:.0f} ms"
                )
            if dur_ns and now - t0 >= dur_ns:
                return "duration reached"


ROLES: dict[str, type[_ServoRole]] = {"master": MasterServo, "slave": SlaveServo}
