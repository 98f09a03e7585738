"""The receive side of one key: decode, validate, accept and keep the newest message."""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Callable
from typing import Generic, TypeVar

import numpy as np
import zenoh

from bridge.net.pairing import QUIET_KINDS, PeerFilter
from bridge.wire.auth import Authenticator
from bridge.wire.clock import Clock, WallClock
from bridge.wire.messages import MasterToSlave, SlaveTelemetry, SlaveToMaster, WireError, newer
from bridge.wire.ring import IntRing
from bridge.wire.timesync import ClockSync

log = logging.getLogger("ammt.transport")

T = TypeVar("T", MasterToSlave, SlaveToMaster, SlaveTelemetry)
STATS_WINDOW = 2000


class Inbox(Generic[T]):
    """The receive side of one key: check the MAC, decode and validate, accept only the
    paired peer (on Zenoh's thread), keep the newest message for the control loop, count
    and log rejects (once per kind), record delays.

    The callback only decodes and stores (a slow callback would stall every key of the
    session). Delay = arrival time - the sender's send time, on the sender's clock; with a
    `ClockSync` (the services) the accepted messages' clock echoes feed it and the delays
    are taken on one clock through its offset estimate (None until there is one); without
    (tools, tests) the two clocks are taken to be one.
    """

    def __init__(
        self,
        cls: type[T],
        name: str,
        clock: Clock | None = None,
        keep: int = 200_000,
        auth: Authenticator | None = None,
        peer: PeerFilter | None = None,
        sync: ClockSync | None = None,
    ) -> None:
        self.cls: type[T] = cls
        self.name = name
        self.clock = clock or WallClock()
        self.auth = auth
        """With a pair key: every message must carry a valid MAC (`bridge.wire.auth`)."""
        self.peer = peer
        """The paired incarnation and its sequence and age rules (`bridge.net.pairing`);
        None: every valid message is accepted (tools, tests)."""
        self.sync = sync
        self._lock = threading.Lock()
        self._latest: T | None = None
        self._latest_arrival = 0
        self.taken_arrival_ns = 0
        """When the message the last `take` returned arrived (the station's clock echo)."""
        self.received = 0
        self.rejected: Counter[str] = Counter()
        self.last_arrival_ns: int | None = None
        """Arrival time of the last *accepted* message: what the watchdogs watch."""
        self._delays = IntRing(keep)
        self._arrival_ns = IntRing(keep)
        self._arrival_seq = IntRing(keep)
        self._seq_boot: int | None = None
        self._seq_first = self._seq_newest = 0
        self._seq_taken = 0
        """The sequence numbers the current incarnation (boot) has had accepted: the first,
        the newest, and how many advanced the newest (`stats`' `missing`)."""
        self.listeners: list[Callable[[T, int], None]] = []
        """Called with (message, arrival ns) for every accepted message (on Zenoh's
        thread)."""
        self.taps: list[Callable[[bytes, int, T | None, str | None], None]] = []
        """Called with (bytes, arrival ns, message or None, reject kind or None) for every
        message received, accepted or not (the recorder); the bytes without the MAC."""

    def on_sample(self, sample: zenoh.Sample) -> None:
        now = self.clock.now_ns()
        data = sample.payload.to_bytes()
        try:
            if self.auth is not None:
                data = self.auth.verify(data)
            msg = self.cls.from_wire(data)
        except WireError as e:
            self._reject(e.kind, str(e))
            for tap in self.taps:
                tap(data, now, None, e.kind)
            return
        with self._lock:
            kind = None
            if self.peer is not None:
                kind = self.peer.check(msg.boot, msg.seq, msg.t_send_ns, now)
            if kind is None:
                self._latest = newer(self._latest, msg)
                if self._latest is msg:
                    self._latest_arrival = now
                self.received += 1
                self.last_arrival_ns = now
                if msg.boot != self._seq_boot:
                    self._seq_boot, self._seq_taken = msg.boot, 1
                    self._seq_first = self._seq_newest = msg.seq
                elif msg.seq > self._seq_newest:
                    self._seq_newest = msg.seq
                    self._seq_taken += 1
                self._delays.append(now - msg.t_send_ns)
                self._arrival_ns.append(now)
                self._arrival_seq.append(msg.seq)
            elif kind == "overtaken":
                # delivered, only late: its delay belongs in the figures (without it a
                # jittery link's delays read low, the late half dropped)
                self._delays.append(now - msg.t_send_ns)
        if kind is None and self.sync is not None and not isinstance(msg, SlaveTelemetry):
            if msg.t_echo_ns:
                self.sync.add(msg.t_echo_ns, msg.t_echo_rx_ns, msg.t_send_ns, now)
        if kind is not None:
            self._reject(kind, f"{kind} message from incarnation {msg.boot:x}, seq {msg.seq}")
            for tap in self.taps:
                tap(data, now, None, kind)
            return
        for tap in self.taps:
            tap(data, now, msg, None)
        for f in self.listeners:
            f(msg, now)

    def pair(self, boot: int, next_seq: int) -> None:
        """Accept incarnation `boot` from now on (its next sequence number `next_seq`);
        drops a message of the previous peer still waiting to be taken."""
        if self.peer is None:
            raise RuntimeError("this inbox has no peer filter")
        with self._lock:
            new_peer = self.peer.peer_boot != boot
            self.peer.pair(boot, next_seq, self.clock.now_ns())
            self._latest = None
        if new_peer and self.sync is not None:
            self.sync.reset()

    def _reject(self, kind: str, detail: str) -> None:
        with self._lock:
            self.rejected[kind] += 1
            first = self.rejected[kind] == 1
        if first:
            (log.info if kind in QUIET_KINDS else log.warning)(
                "%s: rejected a message (%s); further rejects of this kind are only counted",
                self.name,
                detail,
                # once per kind already: the services' repeat filter lets each kind through
                # (bridge.services.lograte.ONCE_ATTR)
                extra={"logged_once": True},
            )

    def take(self) -> T | None:
        """The newest message since the last take, or None."""
        with self._lock:
            m, self._latest = self._latest, None
            if m is not None:
                self.taken_arrival_ns = self._latest_arrival
        return m

    def delays_ms(self, last: int | None = None) -> np.ndarray:
        """Measured delays (ms), all kept or the `last` ones; on one clock through the
        clock estimate where there is a `sync` (empty until it has one)."""
        with self._lock:
            d = self._delays.last(last or None)
        if self.sync is None:
            return d.astype(float) * 1e-6
        est = self.sync.estimate()
        if est is None:
            return np.zeros(0)
        return (d.astype(float) + est.offset_ns) * 1e-6

    def arrivals(self) -> list[tuple[int, int]]:
        with self._lock:
            return list(zip(self._arrival_ns, self._arrival_seq, strict=True))

    def stats(self, window: int | None = STATS_WINDOW) -> dict:
        """Counters, and delay percentiles over the last `window` messages (None: all kept;
        the services use that only at exit: it costs milliseconds on a long run).

        `seq_first` and `seq_newest`: the sequence numbers of the current incarnation's
        first and newest accepted message (None before one); `missing`: how many numbers
        between them were never accepted: lost on the way, or arrived after a newer one
        (`overtaken`, counted apart from those dropped around pairing; a late duplicate
        counts there too). Without duplicates, `missing` - `overtaken` is what the link
        lost since the first message accepted.
        A sender's `sent_seq` minus the receiver's `seq_newest` is what it sent after the
        newest message received (in flight, or after the receiver stopped listening)."""
        d = self.delays_ms(window)
        p50, p99 = np.percentile(d, [50, 99]).tolist() if len(d) else (None, None)
        with self._lock:
            return {
                "received": self.received,
                "rejected": dict(self.rejected),
                "rejected_total": sum(n for k, n in self.rejected.items() if k not in QUIET_KINDS),
                "dropped_around_pairing": sum(
                    n for k, n in self.rejected.items() if k in QUIET_KINDS and k != "overtaken"
                ),
                "overtaken": self.rejected.get("overtaken", 0),
                "delay_ms_p50": p50,
                "delay_ms_p99": p99,
                "seq_first": None if self._seq_boot is None else self._seq_first,
                "seq_newest": None if self._seq_boot is None else self._seq_newest,
                "missing": None
                if self._seq_boot is None
                else self._seq_newest - self._seq_first + 1 - self._seq_taken,
            }
