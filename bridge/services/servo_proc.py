"""The servo process's side of a service: what it is started with (`ServoSpec`), its logging
into the network process, and what the master's and the slave's loops share (`ServoRole`):
the wait for go, the real-time set-up, the view of the network process (`NetworkView`) and
the rules by which a loop ends. Its entry point is `bridge.services.servo_entry`.

Why a process: the haptic loop shares nothing with Zenoh's callbacks, the link shim's thread
and the recorder but a block of shared memory (`bridge.services.shm`). In one process those
threads take the interpreter lock from the loop whenever they run: measured in `ammt demo`
at 4 kHz, lateness p99 161-240 us and 0.7-1.6 % overruns, also with gc frozen and a 20-50 us
switch interval (docs/architecture.md). Two processes do not share a lock.

End rules (`bridge.services.stall.End`): the network process stalled (its heartbeat late:
a loaded machine, SIGSTOP) is silence: no arrival is handed over, so the arrival watchdog
fails safe by itself (the master ramps its force to zero, the slave holds), and the loop goes
on and resumes when the heartbeat does, for stalls up to `[watchdog] stall_limit_s`; past
that the loop ends ("stall", exit 1). The network process gone (reparented: `os.getppid()`
changes) ends the loop once it is safe ("gone"). A signal or the network's stop is the
operator's stop; the duration or the simulated operator's end is the task's end."""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import logging
import os
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from bridge.services.realtime import leave_realtime, lock_memory, raise_io_threads, realtime
from bridge.services.shm import Channel, Layout
from bridge.services.stall import End, StallWatch
from bridge.wire.clock import SHIFT_NS
from bridge.wire.messages import thread_packer

log = logging.getLogger("ammt.servo")

BEAT_NS = 2_000_000
"""The network's heartbeat period (its drain thread's longest sleep)."""
EXTRAS_EVERY_NS = 100_000_000
STATUS_EVERY = 4
"""The servo writes its status slot every this many ticks."""

# servo states (status slot)
STARTING, READY, RUNNING, FINISHED, FAILED = range(5)
STATE_NAMES = ("starting", "ready", "running", "finished", "failed")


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


STALL_NOTICE_NS = 200_000_000
"""A sibling without progress for this long (or the watchdog's timeout, if longer) is
stalled: counted and logged. Shorter gaps are ordinary scheduling on a loaded machine (the
network process's heartbeat was measured up to 600 ms late at load 14 on 2 cores); the
arrival watchdog fails safe on its own timeout either way."""


def stall_notice_ns(wd: Any) -> int:
    """When a sibling's silence counts as a stall, for `[watchdog]` settings `wd`."""
    return max(STALL_NOTICE_NS, int(wd.timeout_ms * 1e6))


class ServoRole:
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
        self.station: Any = None
        """The role's tick object (`MasterStation`, `SlaveStation`)."""
        self.loop: Any = None
        """The role's `PeriodicLoop`."""
        self.net: NetworkView | None = None
        """The view of the network process, while the loop runs."""

    @staticmethod
    def layout() -> Layout:
        """What this role's shared memory holds."""
        raise NotImplementedError

    safe_state = ""
    """What `make_safe` leaves the devices in, for the last log line."""

    def open_devices(self) -> list[Any]:
        """The role's devices (not open yet), in the order they are opened."""
        raise NotImplementedError

    def loop_config(self) -> Any:
        """The role's loop table (`[master]`, `[slave]`): its real-time settings."""
        raise NotImplementedError

    def start(self, devices: list[Any]) -> None:
        """Just before the first period (the master turns its forces on)."""

    def make_safe(self, devices: list[Any]) -> None:
        """Whatever ended the loop: forces off, the robot holding."""
        raise NotImplementedError

    def _loop(self, *devices: Any) -> End:
        raise NotImplementedError

    def run(self) -> None:
        """Open the devices (nothing commanded), wait for go, the real-time set-up, the loop;
        whatever ends it, the devices are made safe first, the process leaves real time,
        then the end is reported (`extras` "end", "end_kind")."""
        devices = self.open_devices()
        self.write_status(STARTING)
        with contextlib.ExitStack() as opened:
            for d in devices:
                opened.enter_context(d)
            try:
                self.write_status(READY)
                if self._wait_go():
                    self._realtime(self.loop, self.loop_config(), devices)
                    self._write_extras()
                    self.start(devices)
                    try:
                        end = self._loop(*devices)
                    finally:
                        try:
                            self.make_safe(devices)
                        finally:
                            leave_realtime(self.io_threads)
                            gc.enable()
                            log_directly(f"{self.spec.role}-servo")
                    self.extras["end"], self.extras["end_kind"] = end.why, end.kind
                    log.info("servo stopped: %s; %s", end.why, self.safe_state)
                else:
                    self.extras["end"] = "stopped before the start"
                    self.extras["end_kind"] = "stop"
            finally:
                self._write_extras()
        self.write_status(FINISHED)

    def _write_extras(self) -> None:
        self.extras["limits"] = self.station.ctrl.limit_counts()
        if self.net is not None:
            now = time.monotonic_ns() + SHIFT_NS
            self.extras["network_stalls"] = self.net.stalls.report(now)
        self.ch.write_extras(self.extras)

    def write_status(self, state: int) -> None:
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
            c = self.ch.control.read()
            if self.stop["signal"] or (c is not None and c.stop):
                return False
            if c is not None and c.go:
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
        servo runs on holds that servo off it for as long as it takes (milliseconds)."""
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


class NetworkView:
    """What a servo reads of the network process each period, one reader for both roles:
    the heartbeat and stop, the newest message handed over and the last accepted arrival
    (the watchdog's), whether the parent is gone (checked every 64 periods), and the
    network's stalls (`StallWatch` on its heartbeat: silence, until the bound)."""

    def __init__(self, role: ServoRole, when_gone: str) -> None:
        self.ch, self.stop, self.ppid = role.ch, role.stop, role.ppid
        self.when_gone = when_gone
        """What the servo does when the network process is gone (the log line says it)."""
        self.beat = time.monotonic_ns() + SHIFT_NS
        self.parent_gone = False
        self.peer_gone = False
        """The peer's liveliness token is gone (the network process says): its arrivals
        count no more (no render-through for a peer that is dead)."""
        self.stall_end: End | None = None
        """Set once a stall passed the bound: the loop fails safe at once (no render-through)
        and then ends with it."""
        self.last_arrival: int | None = None
        self._taken = 0
        wd = role.cfg.watchdog
        self.stalls = StallWatch(
            "network process",
            stall_notice_ns(wd),
            int(wd.stall_limit_s * 1e9),
            log,
        )

    def poll(self, i: int, now: int) -> tuple[End | None, Any, int]:
        """Period `i` at `now`: (why the loop must end or None, the newest message if it
        is new, else None, its arrival time or 0)."""
        c = self.ch.control.read()
        if c is not None:
            self.beat = c.beat_ns
            self.peer_gone = c.peer_gone
            if c.stop:
                return End("stop", "stopped by the network process"), None, 0
        if self.stop["signal"]:
            return End("stop", f"signal {self.stop['signal']}"), None, 0
        if (i & 63) == 0 and not self.parent_gone and os.getppid() != self.ppid:
            self.parent_gone = True
            log.warning("the network process is gone: %s", self.when_gone)
        if self.stall_end is None and self.stalls.step(now, self.beat):
            self.stall_end = End("stall", self.stalls.describe(now))
            log.warning("%s: failing safe, then ending", self.stall_end.why)
        v = self.ch.inbound.read()
        if v is not None:
            self.last_arrival = v[2] or self.last_arrival
            if v[0] != self._taken:
                self._taken = v[0]
                if v[1]:
                    return None, self.ch.msg.build(v[3:]), v[1]
        return None, None, 0

    def last_heard(self) -> int | None:
        """The last accepted arrival, for the watchdog: None when the network process is
        cut off or the peer is gone (the watchdog then fails safe at once)."""
        return None if self.cut_off or self.peer_gone else self.last_arrival

    @property
    def cut_off(self) -> bool:
        """The network process is gone, or stalled past the bound: no arrival counts any
        more (the watchdog ramps at once, without rendering through)."""
        return self.parent_gone or self.stall_end is not None

    def gone(self, safe: bool) -> End | None:
        """The end once the network process is gone or stalled past the bound and the loop
        is `safe` (force ramped to zero, robot holding)."""
        if self.stall_end is not None and safe:
            return self.stall_end
        if self.parent_gone and safe:
            return End("gone", "the network process is gone")
        return None
