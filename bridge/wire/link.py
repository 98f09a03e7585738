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
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import random
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any, Generic, TypeVar

T = TypeVar("T")

JITTER_DISTRIBUTIONS = ("normal", "uniform", "pareto")
_NOTHING: list[Any] = []  # returned when nothing is due; callers only read it
_PHI = NormalDist().cdf


@dataclass(frozen=True)
class LinkSettings:
    delay_ms: float = 0.0
    """Constant one-way delay."""
    jitter_ms: float = 0.0
    """Standard deviation of the delay's variation (uniform: the same std; pareto: the same
    mean excess). The delay is never below 0."""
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
    """Link rate in kbit/s; 0: unlimited."""

    def __post_init__(self) -> None:
        for name in ("delay_ms", "jitter_ms", "rate_kbps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"link {name} must be a number >= 0, got {v!r}")
        for name in ("loss", "duplicate", "reorder"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"link {name} must be in [0, 1], got {v!r}")
        for name in ("jitter_corr", "loss_corr"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v < 1.0):
                raise ValueError(f"link {name} must be in [0, 1), got {v!r}")
        if self.jitter_dist not in JITTER_DISTRIBUTIONS:
            raise ValueError(
                f"link jitter_dist must be one of {', '.join(JITTER_DISTRIBUTIONS)},"
                f" got {self.jitter_dist!r}"
            )
        if self.delay_ms > 60_000:
            raise ValueError(f"link delay_ms must be at most 60000, got {self.delay_ms}")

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
        """Nothing to shape: no delay, jitter, loss, duplication, reordering or rate."""
        return self == _PASSTHROUGH


_PASSTHROUGH = LinkSettings()


class LinkShim(Generic[T]):
    """One direction of the link. Not thread-safe: one owner (or a lock) calls it."""

    def __init__(self, settings: LinkSettings | None = None, seed: int | None = 0) -> None:
        self.rng = random.Random(seed)
        self._heap: list[tuple[int, int, T]] = []
        self._n = 0
        self._z = self.rng.gauss(0.0, 1.0)  # stationary start of the AR(1) processes
        self._z_loss = self.rng.gauss(0.0, 1.0)
        self._busy_until = 0
        self.sent = self.dropped = self.duplicated = self.reordered = self.delivered = 0
        self.settings = settings or LinkSettings()

    @property
    def settings(self) -> LinkSettings:
        return self._s

    @settings.setter
    def settings(self, s: LinkSettings) -> None:
        self._s = s
        self._delay_ns = int(round(s.delay_ms * 1e6))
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

    def _push(self, t_ns: int, msg: T) -> None:
        self._n += 1
        heapq.heappush(self._heap, (t_ns, self._n, msg))

    def send(self, t_ns: int, msg: T, size: int = 64) -> None:
        """Hand a message to the link at time t_ns (size in bytes, for the rate limit)."""
        self.sent += 1
        if self._fast:
            self._push(t_ns + self._delay_ns, msg)
            return
        s = self._s
        if s.loss and self._lost():
            self.dropped += 1
            return
        copies = 2 if s.duplicate and self.rng.random() < s.duplicate else 1
        if copies == 2:
            self.duplicated += 1
        t0 = t_ns
        if s.rate_kbps:
            start = max(t_ns, self._busy_until)
            self._busy_until = start + int(size * 8 / (s.rate_kbps * 1e3) * 1e9)
            t0 = self._busy_until
        for _ in range(copies):
            if s.reorder and self.rng.random() < s.reorder:
                self.reordered += 1
                self._push(t0, msg)
                continue
            d = self._delay_ns + (self._jitter_ns() if s.jitter_ms else 0.0)
            self._push(t0 + max(0, int(d)), msg)

    @property
    def in_flight(self) -> int:
        return len(self._heap)

    def next_due_ns(self) -> int | None:
        return self._heap[0][0] if self._heap else None

    def pop_due(self, t_ns: int) -> list[T]:
        """Every message due by t_ns, in release order."""
        h = self._heap
        if not h or h[0][0] > t_ns:
            return _NOTHING
        out = []
        while h and h[0][0] <= t_ns:
            out.append(heapq.heappop(h)[2])
        self.delivered += len(out)
        return out

    def counters(self) -> dict[str, int]:
        return {
            "sent": self.sent,
            "dropped": self.dropped,
            "duplicated": self.duplicated,
            "reordered": self.reordered,
            "delivered": self.delivered,
            "in_flight": len(self._heap),
        }
