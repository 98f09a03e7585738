"""A simulated ATI Net F/T that speaks RDT on 127.0.0.1, so the real driver
(`devices.netft.NetFTSensor`) is exercised end to end, sockets and all, without hardware.

It answers the RDT requests a Net F/T does: command 2 (real-time) and 3 (buffered, treated
like 2) stream records to the requester at `rate_hz`, endlessly or for exactly the requested
sample count; command 0 stops; command 0x42 tares the stand-in's own output. It binds
127.0.0.1 only (never another address). Faults for tests: `drop_every`, `skip_sequence(n)`,
`stall()` / `resume()`, and `status` (the status word every record carries).
"""

from __future__ import annotations

import select
import socket
import threading
import time
from collections.abc import Callable

import numpy as np

from devices.netft import (
    CMD_SET_SOFTWARE_BIAS,
    CMD_START_BUFFERED,
    CMD_START_REALTIME,
    CMD_STOP,
    RECORD,
    unpack_request,
)

Fn3 = Callable[[], tuple[float, float, float]]

_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1
_IDLE_S = 0.05  # the thread's longest wait, so close() never waits longer than this
_MAX_BURST = 20  # samples sent at once when late; further behind, the schedule jumps ahead


def _zero() -> tuple[float, float, float]:
    return (0.0, 0.0, 0.0)


def _clamp(c: int) -> int:
    return _I32_MIN if c < _I32_MIN else _I32_MAX if c > _I32_MAX else c


def _counts(v: float, per_unit: float) -> int:
    return _clamp(int(round(v * per_unit)))


class SimNetFT:
    """A UDP server on 127.0.0.1:`port` (0 picks a free port; `.port` tells which after
    `start()`) streaming `force_fn()` (N) plus Gaussian noise of std `noise_std` per force
    axis (seeded), and `torque_fn()` (N·m, default zero), in counts.

    What it saw, for tests: `commands` ((command, count) in arrival order; `wait_command()`
    waits for one), `sent` (records sent), `dropped` (by `drop_every`), `bad_requests`,
    `streaming`, `client` (the address it streams to).
    """

    def __init__(
        self,
        port: int = 0,
        rate_hz: float = 1000.0,
        counts_per_force: float = 1e6,
        counts_per_torque: float = 1e6,
        force_fn: Fn3 | None = None,
        torque_fn: Fn3 | None = None,
        noise_std: float = 0.0,
        seed: int = 0,
        status: int = 0,
        drop_every: int = 0,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self._want_port = port
        self.period_s = 1.0 / rate_hz
        self.counts_per_force = counts_per_force
        self.counts_per_torque = counts_per_torque
        self.force_fn: Fn3 = force_fn or _zero
        self.torque_fn: Fn3 = torque_fn or _zero
        self.noise_std = noise_std
        self.rng = np.random.default_rng(seed)
        self.status = status
        self.drop_every = drop_every
        self.bias_counts: tuple[int, ...] = (0,) * 6
        self.commands: list[tuple[int, int]] = []
        self.sent = 0
        self.dropped = 0
        self.bad_requests = 0
        self.client: tuple[str, int] | None = None
        self.streaming = False
        self._remaining: int | None = None  # None: endless
        self._rdt_seq = 0
        self._ft_seq = 0
        self._skip = 0
        self._stalled = False
        self._resync = False
        self._next_t = 0.0
        self._noise = np.empty((0, 3))
        self._noise_i = 0
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self.port = 0

    # ------------------------------------------------------------------------- lifecycle

    def start(self) -> SimNetFT:
        """Bind 127.0.0.1:port and serve on a daemon thread; returns self."""
        if self._sock is not None:
            return self
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", self._want_port))
        sock.setblocking(False)
        self._sock = sock
        self.port = sock.getsockname()[1]
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._serve, name=f"sim-netft-{self.port}", daemon=True
        )
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop serving; returns within about 50 ms. Safe to call twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self.streaming = False

    def __enter__(self) -> SimNetFT:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------- faults

    def skip_sequence(self, n: int) -> None:
        """The next record's rdt_sequence jumps ahead by `n` (the receiver sees n missed)."""
        with self._lock:
            self._skip += n

    def stall(self) -> None:
        """Stop sending (the stream stays requested) until `resume()`."""
        self._stalled = True

    def resume(self) -> None:
        """Send again, from now on (no burst for the time stalled)."""
        with self._lock:
            self._resync = True
            self._stalled = False

    def wait_command(self, command: int, timeout: float = 1.0) -> bool:
        """Whether `command` arrived (already or within `timeout` s)."""
        with self._cond:
            return self._cond.wait_for(lambda: any(c == command for c, _ in self.commands), timeout)

    # ------------------------------------------------------------------------- serving

    def _serve(self) -> None:
        sock, stop = self._sock, self._stop
        assert sock is not None
        while not stop.is_set():
            if self.streaming and not self._stalled:
                wait = min(_IDLE_S, max(0.0, self._next_t - time.monotonic()))
            else:
                wait = _IDLE_S
            readable, _, _ = select.select([sock], [], [], wait)
            if readable:
                self._take_requests(sock)
            if self.streaming and not self._stalled:
                self._send_due(sock)

    def _take_requests(self, sock: socket.socket) -> None:
        while True:
            try:
                data, addr = sock.recvfrom(64)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. an ICMP error from a client that went away
            try:
                command, count = unpack_request(data)
            except ValueError:
                self.bad_requests += 1
                continue
            with self._cond:
                self.commands.append((command, count))
                if command in (CMD_START_REALTIME, CMD_START_BUFFERED):
                    self.client = addr
                    self._remaining = count or None
                    self.streaming = True
                    self._next_t = time.monotonic()
                elif command == CMD_STOP:
                    self.streaming = False
                elif command == CMD_SET_SOFTWARE_BIAS:
                    f, t = self._raw()
                    self.bias_counts = (*f, *t)
                self._cond.notify_all()

    def _draw_noise(self) -> tuple[float, float, float]:
        if self.noise_std <= 0:
            return (0.0, 0.0, 0.0)
        if self._noise_i >= len(self._noise):
            self._noise = self.rng.standard_normal((1024, 3))
            self._noise_i = 0
        n = self._noise[self._noise_i] * self.noise_std
        self._noise_i += 1
        return float(n[0]), float(n[1]), float(n[2])

    def _raw(self) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        """The untared counts of one sample (force with noise, torque)."""
        f, t, n = self.force_fn(), self.torque_fn(), self._draw_noise()
        cf, ct = self.counts_per_force, self.counts_per_torque
        return (
            (_counts(f[0] + n[0], cf), _counts(f[1] + n[1], cf), _counts(f[2] + n[2], cf)),
            (_counts(t[0], ct), _counts(t[1], ct), _counts(t[2], ct)),
        )

    def _send_due(self, sock: socket.socket) -> None:
        now = time.monotonic()
        with self._lock:
            if self._resync:
                self._resync = False
                self._next_t = now
            if now - self._next_t > _MAX_BURST * self.period_s:
                self._next_t = now  # far behind (a descheduled thread): skip, don't burst
        sent = 0
        while self.streaming and self._next_t <= now and sent < _MAX_BURST:
            self._next_t += self.period_s
            sent += 1
            self._send_one(sock)

    def _send_one(self, sock: socket.socket) -> None:
        with self._lock:
            self._rdt_seq = (self._rdt_seq + 1 + self._skip) & 0xFFFFFFFF
            self._skip = 0
            seq = self._rdt_seq
            client = self.client
        self._ft_seq = (self._ft_seq + 1) & 0xFFFFFFFF
        f, t = self._raw()
        b = self.bias_counts
        if self._remaining is not None:
            self._remaining -= 1
            if self._remaining <= 0:
                self.streaming = False
        if self.drop_every and seq % self.drop_every == 0:
            self.dropped += 1
            return
        data = RECORD.pack(
            seq,
            self._ft_seq,
            self.status & 0xFFFFFFFF,
            *(_clamp(c - z) for c, z in zip((*f, *t), b, strict=True)),
        )
        if client is None:
            return
        try:
            sock.sendto(data, client)
            self.sent += 1
        except OSError:
            pass
