"""The network process's handle on its servo process (`Servo`): start it, beat, hand over
the newest accepted peer message, drain the ring of per-period rows (its own thread), and
notice a death or a stall; and the servo's loop as the network process sees it from those
rows (`LoopView`).

The parts: `bridge.services.shm` (the shared memory and its records),
`bridge.services.realtime` (scheduling), `bridge.services.servo_proc` (the servo process's
entry point and the end rules), `bridge.services.master_servo` and
`bridge.services.slave_servo` (the two loops).

Start: `spawn` (a fresh interpreter), not `fork`. The network process may already run
threads when the service starts (the recorder's writer; in tests, other services' Zenoh
sessions in the same process), and a fork copies whatever locks those held. So the
arguments are pickled: the service's config, its incarnation and the device factory (the
CLI passes `functools.partial(registry.make_haptic, ...)`; a lambda or a device object made
in the parent cannot go). The spawn costs about a second at start (the child imports numpy
and the drivers), before the slave is waited for.

Each period's row carries the period's encoded message: the servo writes a byte to a pipe
for each row with one, so the network wakes at once (m2s latency) instead of polling; rows
without one wait for the next wake-up (at most `BEAT_NS`).

Faults, fail-safe:
- The network process stalls or dies: see `bridge.services.servo_proc` (silence, then the
  stall bound; gone: the loop ends once safe).
- The servo stalls (SIGSTOP, starved): no row, no status; the peer sees silence and holds
  (its own watchdog). The network process waits for it up to `[watchdog] stall_limit_s`,
  then ends the run (`ServoError`, exit 1).
- The servo dies: the network sees the process sentinel, stops sending (the peer sees
  silence and holds) and ends the run with `ServoError`.
- SIGINT/SIGTERM: each process stops on its own; the servo turns forces off on its way out.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import pickle
import select
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from bridge.services.servo_entry import servo_main
from bridge.services.servo_proc import (
    BEAT_NS,
    FAILED,
    FINISHED,
    READY,
    RUNNING,
    STARTING,
    STATE_NAMES,
    ServoSpec,
    stall_notice_ns,
)
from bridge.services.shm import Channel, Layout
from bridge.services.stall import StallWatch
from bridge.services.steal import StealMeter
from bridge.wire.clock import SHIFT_NS
from devices.interfaces import DeviceError

log = logging.getLogger("ammt.servo")

__all__ = [
    "FINISHED",
    "STATE_NAMES",
    "LoopView",
    "Servo",
    "ServoError",
    "ServoSpec",
]


class ServoError(DeviceError):
    """The servo process failed, died or stalled past the bound: the run ends (the peer
    sees silence)."""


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
        wd = cfg.watchdog
        self.stalls = StallWatch(
            "servo process", stall_notice_ns(wd), int(wd.stall_limit_s * 1e9), log
        )
        """The servo's stalls, as its ticks show them (`wait`)."""
        self.ch.beat()
        try:
            self.proc.start()
        except (TypeError, AttributeError, ValueError, pickle.PicklingError) as e:
            self.ch.close()
            raise ServoError(
                f"the servo process needs a device factory that can be pickled ({e}): a "
                f"module-level function or a functools.partial of one, not a lambda or a "
                f"device object"
            ) from None
        w.close()  # the servo holds the write ends now: EOF when it dies
        lw.close()
        os.set_blocking(self._log_r.fileno(), False)

    @property
    def pid(self) -> int | None:
        return self.proc.pid

    def state(self) -> int:
        v = self.status()
        return STARTING if v is None else int(v.state)

    def status(self) -> Any:
        """The servo's status record (`MasterServoStatus`, `SlaveServoStatus`), or None
        (closed, or a write in progress)."""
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

    def peer_gone(self, gone: bool) -> None:
        """The peer's liveliness token went (True) or came back (False)."""
        if self.ch.control is not None:
            self.ch.beat(peer_gone=gone)

    def go(self) -> None:
        self.ch.beat(go=True)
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
            # a backlog (up to RING_ROWS: 16 s of the master's) in parts, popped one at a
            # time: beat between them, and never all of it as objects at once (a 16k-row
            # list was a 10-20 MB peak after each stall, that the heap kept)
            while rows := self.ch.ring.pop_all(limit=64):
                try:
                    self.on_rows(rows)
                except Exception:  # the run's record must not stop the heartbeat
                    log.exception("handling the servo's rows failed")
                self.ch.beat()
        self.proc.join(5.0)
        self.relay_log()
        if self.state() != FINISHED and self.error is None:
            self.error = self._failure("while running")
        self._ended.set()

    def wait(self, stop: threading.Event, idle: Callable[[], None] | None = None) -> None:
        """Until the servo ends (its own end: duration, task done, a stall of the network
        process past the bound) or `stop` is set (then it is told to stop). Rows are all
        handled on return. `idle`, when given, is called every 50 ms meanwhile (on this
        thread, off the rows' and the messages' paths: `LoopView.idle`).

        A running servo whose ticks stop advancing is stalled (`stalls`): the peer sees
        silence and holds; past `[watchdog] stall_limit_s` the servo is stopped and `error`
        says why. Before its first tick (its real-time set-up after go took 0.28-0.83 s on
        a loaded machine) and after its last (making the device safe) there are no ticks
        to wait for: that is not a stall, but a servo that has not started within the same
        bound is stopped too."""
        t_wait = time.monotonic_ns()
        ticks, progress = -1, t_wait
        while not self._ended.wait(0.05):
            if stop.is_set():
                self.stop()
                break
            now = time.monotonic_ns()
            v = self.status()
            if v is not None and v.state != RUNNING:
                if v.state == READY and now - t_wait > self.stalls.limit_ns:
                    self.error = (
                        f"the servo process has not started its loop {(now - t_wait) * 1e-9:.0f}"
                        " s after go"
                    )
                    log.error("%s: stopping it", self.error)
                    self.stop(timeout_s=1.0)
                    break
                progress = now
            elif v is not None and v.ticks != ticks:
                ticks, progress = v.ticks, now
            if self.stalls.step(now, progress):
                self.error = self.stalls.describe(now)
                log.error("%s: stopping it", self.error)
                self.stop(timeout_s=1.0)
                break
            if idle is not None:
                idle()
        self._ended.wait(10.0)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Tell the servo to stop (forces off, device closed), then SIGTERM, then SIGKILL."""
        if self.ch.control is not None:
            self.ch.beat(stop=True)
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
        self._pending: tuple[list[int], list[int], list[int]] = ([], [], [])
        self.steal = StealMeter()
        """The hypervisor's steal time (`bridge.services.steal`), sampled by
        `idle` while the servo runs: the summary says how much of it fell in the
        run and in its worst second. The first sample is taken now, before the loop's
        first tick, so that its first second is bracketed."""
        self.steal.sample(time.monotonic_ns() + SHIFT_NS)

    def add(self, t_ns: list[int], lateness_ns: list[int], overruns: list[int]) -> None:
        """The rows' timing (on the drain thread, on the message path): kept in lists and
        folded into the statistics by `idle` on the main thread, or here once
        `PENDING_MAX` rows wait. Measured in a demo: the statistics of one or two rows
        per call were 45% of the drain thread's CPU time, at its real-time priority."""
        with self._lock:
            if self.t0_ns is None and t_ns:
                self.t0_ns = t_ns[0]
            self.ticks += len(t_ns)
            if t_ns:
                self.t_last_ns = t_ns[-1]
            if overruns:
                self.overruns = overruns[-1]
            p = self._pending
            p[0].extend(t_ns)
            p[1].extend(lateness_ns)
            p[2].extend(overruns)
            if len(p[0]) >= self.PENDING_MAX:
                self._fold()

    PENDING_MAX = 2000
    """Rows the drain thread keeps before it folds them itself (the main thread, which
    folds them every 50 ms, is starved)."""

    def _fold(self) -> None:
        """The pending rows into the lateness ring and the run's statistics (lock held)."""
        t_ns, lateness_ns, overruns = self._pending
        if not t_ns:
            return
        self._pending = ([], [], [])
        self.lateness_ns.extend(lateness_ns[-self.lateness_ns.size :])
        self.run_stats.add(t_ns, lateness_ns, overruns)

    def idle(self) -> None:
        """The network process's main thread, every 50 ms while it waits for the servo:
        the pending rows folded (`add`), the steal time read if `SAMPLE_EVERY_NS` passed
        since the last reading (a slow /proc/stat, milliseconds on a host with many CPUs,
        delays no message)."""
        with self._lock:
            self._fold()
        self.steal.sample(time.monotonic_ns() + SHIFT_NS)  # no lock: a row's add never waits

    def stats(self, window: int | None = 5000) -> dict[str, Any]:
        import numpy as np

        from bridge.services.loop import _lateness, exact_run

        with self._lock:
            self._fold()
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
        with self._lock:
            self._fold()
        if self.t_last_ns is not None:
            self._t_end = self.t_last_ns + self.period_ns
        self.steal.sample(time.monotonic_ns() + SHIFT_NS, force=True)
