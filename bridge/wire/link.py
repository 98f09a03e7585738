"""The link between master and slave, one direction per object: a netem-like shim.

`LinkShim` decides, for each message handed to it at time t, whether and when it leaves:
a constant delay, jitter (normal, uniform or Pareto, with a correlation), loss (with a
correlation), duplication, reordering (netem's "reorder": some messages skip the delay) and a
rate limit (each message occupies the link for size*8/rate seconds). It keeps no clock of its
own: `send(t_ns, msg)` and `pop_due(t_ns)` take the time, so the simulator runs it on virtual
time and the services on the wall clock (`bridge.net.transport.ShimPump`).

Correlation: jitter follows a stationary AR(1) process z_n = rho z_{n-1} + sqrt(1 - rho^2) e_n
(started from a draw of its stationary distribution), so every message's jitter has the
configured std whatever rho < 1 is (netem's own correlation shrinks it). Correlated loss
thresholds a second such process: a message is lost when Phi(z_n) < p, so the loss rate is
p for any correlation and losses come in runs that lengthen as rho grows (netem's rule on a
uniform, u_n = rho u_{n-1} + (1 - rho) U_n, would shrink the rate far below p).

Bounded queue: a late control message is worth less than the next one, so the link never
holds messages without bound. Behind a rate limit, a message that would wait longer than
`max_queue_ms` for the link to be free makes room by dropping the oldest waiting messages
(counted as `rate_dropped`), so a rate below the traffic loses messages instead of
delivering them seconds late; and at most `queue_limit` messages are in flight (not yet due),
the one due soonest dropped first (`queue_dropped`). Both only act when their limit is hit:
below it the schedule is exactly that of an unbounded link. Drop decisions depend only on
the `send()` calls (times must not go backwards), so a run stays reproducible from a seed.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import random
from collections import deque
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any, Generic, TypeVar

T = TypeVar("T")

JITTER_DISTRIBUTIONS = ("normal", "uniform", "pareto")
_NOTHING: list[Any] = []  # returned when nothing is due; callers only read it
_PHI = NormalDist().cdf

DELAY_MAX_MS = 60_000.0
JITTER_MAX_MS = 10_000.0
RATE_MIN_KBPS = 1.0
RATE_MAX_KBPS = 1e7
QUEUE_LIMIT_MAX = 1_000_000
MAX_QUEUE_MS_MAX = 60_000.0

ALLOWED: dict[str, str] = {
    "delay_ms": f"a finite number in [0, {DELAY_MAX_MS:g}] ms",
    "jitter_ms": f"a finite number in [0, {JITTER_MAX_MS:g}] ms",
    "jitter_dist": "one of " + ", ".join(JITTER_DISTRIBUTIONS),
    "jitter_corr": "a finite number in [0, 1)",
    "loss": "a finite number in [0, 1]",
    "loss_corr": "a finite number in [0, 1)",
    "duplicate": "a finite number in [0, 1]",
    "reorder": "a finite number in [0, 1]",
    "rate_kbps": f"0 (unlimited) or a finite number in [{RATE_MIN_KBPS:g}, {RATE_MAX_KBPS:.0f}]"
    " kbit/s",
    "queue_limit": f"an integer in [1, {QUEUE_LIMIT_MAX}] (messages)",
    "max_queue_ms": f"a finite number in [0, {MAX_QUEUE_MS_MAX:g}] ms",
}
"""What each link setting allows, as the error messages say it: `key = value: must be ...`."""

_SHAPING = (
    "delay_ms",
    "jitter_ms",
    "jitter_dist",
    "jitter_corr",
    "loss",
    "loss_corr",
    "duplicate",
    "reorder",
    "rate_kbps",
)


def show_value(v: object) -> str:
    """repr of a user's value, one line and short."""
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def _bad(name: str, v: object) -> ValueError:
    return ValueError(f"{name} = {show_value(v)}: must be {ALLOWED[name]}")


def _check(name: str, v: object) -> object:
    """The value of link setting `name` if allowed (a whole-number float becomes an int for
    queue_limit), else a ValueError naming the key, the value and what is allowed. A bool is
    never a number."""
    if name == "jitter_dist":
        if not isinstance(v, str) or v not in JITTER_DISTRIBUTIONS:
            raise _bad(name, v)
        return v
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _bad(name, v)
    if isinstance(v, float) and not math.isfinite(v):
        raise _bad(name, v)
    if name in ("delay_ms", "jitter_ms", "max_queue_ms"):
        hi = {"delay_ms": DELAY_MAX_MS, "jitter_ms": JITTER_MAX_MS}.get(name, MAX_QUEUE_MS_MAX)
        ok = 0 <= v <= hi
    elif name in ("loss", "duplicate", "reorder"):
        ok = 0 <= v <= 1
    elif name in ("jitter_corr", "loss_corr"):
        ok = 0 <= v < 1
    elif name == "rate_kbps":
        ok = v == 0 or RATE_MIN_KBPS <= v <= RATE_MAX_KBPS
    elif name == "queue_limit":
        ok = (isinstance(v, int) or v.is_integer()) and 1 <= v <= QUEUE_LIMIT_MAX
        if ok and isinstance(v, float):
            return int(v)
    else:  # pragma: no cover - every field is listed above
        raise AssertionError(name)
    if not ok:
        raise _bad(name, v)
    return v


@dataclass(frozen=True)
class LinkSettings:
    """Every value is checked on construction (and so by `replace`): a bad one raises
    ValueError naming the key, the value and what is allowed (`ALLOWED`)."""

    delay_ms: float = 0.0
    """Constant one-way delay, 0 to 60000 ms."""
    jitter_ms: float = 0.0
    """Standard deviation of the delay's variation (uniform: the same std; pareto: the same
    mean excess), 0 to 10000 ms. The delay is never below 0."""
    jitter_dist: str = "normal"
    jitter_corr: float = 0.0
    """0 to below 1: correlation of successive jitter samples."""
    loss: float = 0.0
    """0 to 1: probability a message is dropped."""
    loss_corr: float = 0.0
    """0 to below 1: correlation of successive loss decisions (losses come in runs)."""
    duplicate: float = 0.0
    """0 to 1: probability a message is sent twice (the copy with its own delay)."""
    reorder: float = 0.0
    """0 to 1: probability a message skips the delay (overtaking those before it)."""
    rate_kbps: float = 0.0
    """Link rate in kbit/s, 1 to 1e7; 0: unlimited."""
    queue_limit: int = 100_000
    """Most messages in flight (sent, not yet due), 1 to 1e6; past it the one due soonest is
    dropped. A 1 kHz stream at the largest delay (60 s) holds 60000; the default leaves room
    for jitter and duplicates, and bounds the memory to some tens of MB."""
    max_queue_ms: float = 50.0
    """Behind a rate limit, the longest a message may wait for the link (0 to 60000 ms):
    a message that would wait longer drops the oldest waiting ones, so the queueing delay
    stays below max_queue_ms plus one message's transmission time. 50 ms is 50 periods of
    the master's 1 kHz stream, far beyond what a link that keeps up needs, and well below
    what makes a command stale."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            x = _check(f.name, v)
            if x is not v:
                object.__setattr__(self, f.name, x)

    def replace(self, **changes: Any) -> LinkSettings:
        """A validated copy with some fields changed (unknown names raise ValueError; values
        are checked by `__post_init__`, so they may come straight from a user)."""
        names = {f.name for f in dataclasses.fields(self)}
        bad = set(changes) - names
        if bad:
            raise ValueError(
                f"unknown link setting(s) {', '.join(sorted(bad))}; allowed: "
                f"{', '.join(sorted(names))}"
            )
        return dataclasses.replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def passthrough(self) -> bool:
        """Nothing to shape: no delay, jitter, loss, duplication, reordering or rate (the
        queue bounds do not count: with nothing to shape, nothing queues)."""
        return all(getattr(self, n) == getattr(_PASSTHROUGH, n) for n in _SHAPING)


_PASSTHROUGH = LinkSettings()


class _Slot(Generic[T]):
    """A message waiting for the rate-limited link (its transmission starts after `now`).
    Times are stored plus the shim's `_shift` at the time: dropping the oldest waiting
    message moves every later one earlier by its transmission time, which is then one
    addition to `_shift`. `copies` are (offset after the transmission ends, seq, message)."""

    __slots__ = ("seq", "start", "end", "tx", "copies")

    def __init__(self, seq: int, start: int, end: int, tx: int) -> None:
        self.seq = seq
        self.start = start
        self.end = end
        self.tx = tx
        self.copies: list[tuple[int, int, T]] = []


class LinkShim(Generic[T]):
    """One direction of the link. Not thread-safe: one owner (or a lock) calls it.

    Counters: sent + duplicated = delivered + dropped (loss) + queue_dropped (queue_limit)
    + rate_dropped (max_queue_ms) + in_flight."""

    def __init__(self, settings: LinkSettings | None = None, seed: int | None = 0) -> None:
        self.rng = random.Random(seed)
        self._heap: list[tuple[int, int, T]] = []  # (release time, seq, message): final
        self._ready: list[tuple[int, int, T]] = []  # due, moved out when the queue was full
        self._waiting: deque[_Slot[T]] = deque()  # rate queue, oldest first
        self._wheap: list[tuple[int, int]] = []  # (earliest release + shift, slot seq)
        self._n_waiting = 0  # copies in the waiting slots
        self._shift = 0
        self._slot_seq = 0
        self._n = 0
        self._z = self.rng.gauss(0.0, 1.0)  # stationary start of the AR(1) processes
        self._z_loss = self.rng.gauss(0.0, 1.0)
        self._busy_until = 0
        self.sent = self.dropped = self.duplicated = self.reordered = self.delivered = 0
        self.queue_dropped = self.rate_dropped = 0
        self.settings = settings or LinkSettings()

    @property
    def settings(self) -> LinkSettings:
        return self._s

    @settings.setter
    def settings(self, s: LinkSettings) -> None:
        self._s = s
        self._delay_ns = int(round(s.delay_ms * 1e6))
        self._limit = s.queue_limit
        self._max_wait_ns = int(round(s.max_queue_ms * 1e6))
        self._fast = (
            s.jitter_ms == 0
            and s.loss == 0
            and s.duplicate == 0
            and s.reorder == 0
            and s.rate_kbps == 0
        )
        self.passthrough = self._fast and s.delay_ms == 0

    def _jitter_ns(self) -> float:
        s, rng = self._s, self.rng
        if s.jitter_dist == "normal":
            e = rng.gauss(0.0, 1.0)
        elif s.jitter_dist == "uniform":
            e = (rng.random() - 0.5) * math.sqrt(12.0)
        else:  # pareto, shape 3, shifted to zero mean and scaled to unit std
            a = 3.0
            e = (rng.paretovariate(a) - a / (a - 1)) / math.sqrt(a / ((a - 1) ** 2 * (a - 2)))
        rho = s.jitter_corr
        self._z = rho * self._z + math.sqrt(1.0 - rho * rho) * e
        return self._z * s.jitter_ms * 1e6

    def _lost(self) -> bool:
        s = self._s
        rho = s.loss_corr
        if rho == 0:
            return self.rng.random() < s.loss
        self._z_loss = rho * self._z_loss + math.sqrt(1.0 - rho * rho) * self.rng.gauss(0, 1)
        return _PHI(self._z_loss) < s.loss

    # ------------------------------------------------------------------ bounded queue

    def _full(self, pending: int) -> bool:
        return len(self._heap) + self._n_waiting + pending >= self._limit

    def _make_room(self, now: int, pending: int, keep: _Slot[T] | None) -> bool:
        """Drop the oldest in flight until one more message fits (`pending` copies of the
        message being sent are not counted in the queue yet). False if nothing could go."""
        h = self._heap
        while h and h[0][0] <= now:  # due by now: no longer in flight
            heapq.heappush(self._ready, heapq.heappop(h))
        while self._full(pending):
            if h:
                heapq.heappop(h)
                self.queue_dropped += 1
            elif self._waiting and self._waiting[0] is not keep:
                self.queue_dropped += self._drop_oldest_waiting()
            else:
                return False
        return True

    def _retire(self, t_ns: int) -> None:
        """Waiting messages whose transmission has started by t_ns: their release times are
        final, into the release heap."""
        w, shift = self._waiting, self._shift
        while w and w[0].start - shift <= t_ns:
            slot = w.popleft()
            end = slot.end - shift
            for off, n, msg in slot.copies:
                heapq.heappush(self._heap, (end + off, n, msg))
            self._n_waiting -= len(slot.copies)
        if not w:
            self._shift = 0
            self._wheap.clear()

    def _drop_oldest_waiting(self) -> int:
        """Drop the oldest waiting message (its transmission had not started): every later
        one starts its transmission tx earlier. Returns the copies dropped."""
        slot = self._waiting.popleft()
        self._n_waiting -= len(slot.copies)
        self._busy_until -= slot.tx
        self._shift += slot.tx
        if not self._waiting:
            self._shift = 0
            self._wheap.clear()
        return len(slot.copies)

    # ------------------------------------------------------------------ send / release

    def send(self, t_ns: int, msg: T, size: int = 64) -> None:
        """Hand a message to the link at time t_ns (size in bytes, for the rate limit)."""
        self.sent += 1
        if self._waiting:
            self._retire(t_ns)
        if self._fast:
            full = len(self._heap) + self._n_waiting >= self._limit
            if full and not self._make_room(t_ns, 0, None):
                self.queue_dropped += 1  # pragma: no cover - queue_limit >= 1
                return
            self._n += 1
            heapq.heappush(self._heap, (t_ns + self._delay_ns, self._n, msg))
            return
        s = self._s
        if s.loss and self._lost():
            self.dropped += 1
            return
        copies = 2 if s.duplicate and self.rng.random() < s.duplicate else 1
        if copies == 2:
            self.duplicated += 1
        t0 = t_ns
        slot: _Slot[T] | None = None
        if s.rate_kbps:
            while self._waiting and self._busy_until - t_ns > self._max_wait_ns:
                self.rate_dropped += self._drop_oldest_waiting()
            start = max(t_ns, self._busy_until)
            self._busy_until = start + int(size * 8 / (s.rate_kbps * 1e3) * 1e9)
            t0 = self._busy_until
            if start > t_ns:  # waits for the link: may still be dropped by a later send
                self._slot_seq += 1
                sh = self._shift
                slot = _Slot(self._slot_seq, start + sh, t0 + sh, t0 - start)
                self._waiting.append(slot)
        for _ in range(copies):
            if s.reorder and self.rng.random() < s.reorder:
                self.reordered += 1
                off = 0
            else:
                d = self._delay_ns + (self._jitter_ns() if s.jitter_ms else 0.0)
                off = max(0, int(d))
            pending = len(slot.copies) if slot is not None else 0
            if self._full(pending) and not self._make_room(t_ns, pending, slot):
                self.queue_dropped += 1
                continue
            self._n += 1
            if slot is None:
                heapq.heappush(self._heap, (t0 + off, self._n, msg))
            else:
                slot.copies.append((off, self._n, msg))
        if slot is not None:  # still the newest waiting one (make_room keeps it)
            if slot.copies:
                self._n_waiting += len(slot.copies)
                first = slot.end + min(off for off, _, _ in slot.copies)
                heapq.heappush(self._wheap, (first, slot.seq))
                if len(self._wheap) > 2 * len(self._waiting) + 32:
                    self._compact_wheap()
            else:  # every copy was dropped (queue_limit): it does not hold the link
                self._waiting.pop()
                self._busy_until -= slot.tx

    def _compact_wheap(self) -> None:
        self._wheap = [
            (sl.end + min(off for off, _, _ in sl.copies), sl.seq) for sl in self._waiting
        ]
        heapq.heapify(self._wheap)

    def _next_waiting_ns(self) -> int | None:
        """Earliest release among the waiting messages (as things stand: a later send can
        only move it earlier)."""
        w, wh = self._waiting, self._wheap
        if not w:
            return None
        oldest = w[0].seq
        while wh and wh[0][1] < oldest:  # slots gone (retired or dropped)
            heapq.heappop(wh)
        return wh[0][0] - self._shift if wh else None

    @property
    def in_flight(self) -> int:
        """Messages held: in flight, waiting for the rate limit or due but not yet popped."""
        return len(self._heap) + len(self._ready) + self._n_waiting

    def next_due_ns(self) -> int | None:
        h = self._heap
        if not (self._ready or self._waiting):
            return h[0][0] if h else None
        times = [t for t in (h[0][0] if h else None, self._next_waiting_ns()) if t is not None]
        if self._ready:
            times.append(self._ready[0][0])
        return min(times) if times else None

    def pop_due(self, t_ns: int) -> list[T]:
        """Every message due by t_ns, in release order."""
        if self._ready or self._waiting:
            return self._pop_due_merged(t_ns)
        h = self._heap
        if not h or h[0][0] > t_ns:
            return _NOTHING
        out = []
        while h and h[0][0] <= t_ns:
            out.append(heapq.heappop(h)[2])
        self.delivered += len(out)
        return out

    def _pop_due_merged(self, t_ns: int) -> list[T]:
        if self._waiting:
            self._retire(t_ns)  # a waiting message due by t_ns has started by then
        h, r = self._heap, self._ready
        out = []
        while True:
            if r and (not h or r[0] < h[0]):
                if r[0][0] > t_ns:
                    break
                out.append(heapq.heappop(r)[2])
            elif h and h[0][0] <= t_ns:
                out.append(heapq.heappop(h)[2])
            else:
                break
        self.delivered += len(out)
        return out or _NOTHING

    def counters(self) -> dict[str, int]:
        return {
            "sent": self.sent,
            "dropped": self.dropped,
            "duplicated": self.duplicated,
            "reordered": self.reordered,
            "delivered": self.delivered,
            "in_flight": self.in_flight,
            "queue_dropped": self.queue_dropped,
            "rate_dropped": self.rate_dropped,
        }
