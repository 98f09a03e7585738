"""The receive side of one key: decode, validate, accept and keep the newest message."""

from __future__ import annotations

import itertools
import logging
import threading
from collections import Counter, deque
from collections.abc import Callable
from typing import Generic, TypeVar

import numpy as np
import zenoh

from bridge.wire.clock import Clock, WallClock
from bridge.wire.messages import MasterToSlave, SlaveTelemetry, SlaveToMaster, WireError, newer

log = logging.getLogger("ammt.transport")

T = TypeVar("T", MasterToSlave, SlaveToMaster, SlaveTelemetry)
STATS_WINDOW = 2000


class Inbox(Generic[T]):
    """The receive side of one key: decode and validate on Zenoh's thread, keep the newest
    message for the control loop, count and log rejects (once per kind), record delays.

    The callback only decodes and stores (a slow callback would stall every key of the
    session). Delay = arrival time - the sender's send time: valid when both clocks are the
    same machine's monotonic clock (one-machine runs), otherwise only its changes mean much.
    """

    def __init__(
        self, cls: type[T], name: str, clock: Clock | None = None, keep: int = 200_000
    ) -> None:
        self.cls: type[T] = cls
        self.name = name
        self.clock = clock or WallClock()
        self._lock = threading.Lock()
        self._latest: T | None = None
        self.received = 0
        self.rejected: Counter[str] = Counter()
        self.last_arrival_ns: int | None = None
        self._delays: deque[int] = deque(maxlen=keep)
        self._arrivals: deque[tuple[int, int]] = deque(maxlen=keep)
        self.listeners: list[Callable[[T, int], None]] = []
        """Called with (message, arrival ns) for every valid message (on Zenoh's thread)."""
        self.taps: list[Callable[[bytes, int, T | None, str | None], None]] = []
        """Called with (raw bytes, arrival ns, message or None, reject kind or None) for
        every message received, valid or not (the recorder)."""

    def on_sample(self, sample: zenoh.Sample) -> None:
        now = self.clock.now_ns()
        data = sample.payload.to_bytes()
        try:
            msg = self.cls.from_wire(data)
        except WireError as e:
            self._reject(e.kind, str(e))
            for tap in self.taps:
                tap(data, now, None, e.kind)
            return
        for tap in self.taps:
            tap(data, now, msg, None)
        with self._lock:
            self._latest = newer(self._latest, msg)
            self.received += 1
            self.last_arrival_ns = now
            self._delays.append(now - msg.t_send_ns)
            self._arrivals.append((now, msg.seq))
        for f in self.listeners:
            f(msg, now)

    def _reject(self, kind: str, detail: str) -> None:
        with self._lock:
            self.rejected[kind] += 1
            first = self.rejected[kind] == 1
        if first:
            log.warning(
                "%s: rejected a message (%s); further rejects of this kind are only counted",
                self.name,
                detail,
            )

    def take(self) -> T | None:
        """The newest message since the last take, or None."""
        with self._lock:
            m, self._latest = self._latest, None
        return m

    def delays_ms(self, last: int | None = None) -> np.ndarray:
        """Measured delays (ms), all kept or the `last` ones."""
        with self._lock:
            d = self._delays
            n = len(d)
            src = list(itertools.islice(d, n - last, n)) if last and last < n else list(d)
        return np.array(src, dtype=float) * 1e-6

    def arrivals(self) -> list[tuple[int, int]]:
        with self._lock:
            return list(self._arrivals)

    def stats(self, window: int | None = STATS_WINDOW) -> dict:
        """Counters, and delay percentiles over the last `window` messages (None: all kept;
        the services use that only at exit: it costs milliseconds on a long run)."""
        d = self.delays_ms(window)
        p50, p99 = np.percentile(d, [50, 99]).tolist() if len(d) else (None, None)
        with self._lock:
            return {
                "received": self.received,
                "rejected": dict(self.rejected),
                "rejected_total": sum(self.rejected.values()),
                "delay_ms_p50": p50,
                "delay_ms_p99": p99,
            }
