"""The offset and drift between the two sides' clocks, estimated from the pair's own traffic.

Each side stamps its messages with its own monotonic clock, and two hosts (or two processes
with the test hook of `bridge.wire.clock`) never share one, so a time from the peer is
comparable with one's own only through an estimate. Every m2s and s2m message echoes the
newest message its sender has taken from the other side: `t_echo_ns` is that message's send
time (the receiver's own clock, as it was sent) and `t_echo_rx_ns` when it arrived (the
sender's clock). With the message's own send time and its arrival that is NTP's on-wire
exchange (RFC 5905 sec. 8), seen from the receiving side ("own", A) about its peer (B):

    t1 = t_echo_ns     A sent a message          (A's clock)
    t2 = t_echo_rx_ns  B received it             (B's clock)
    t3 = t_send_ns     B sent this one           (B's clock)
    t4 = arrival       A receives this one       (A's clock)

    offset = ((t2 - t1) + (t3 - t4)) / 2          B's clock minus A's
    rtt    = (t4 - t1) - (t3 - t2)                both ways, B's hold time taken out

An exchange's offset is off by half the difference of its two one-way delays, so the
estimate keeps, in each one-second bin, the exchanges with the lowest round trips (where
neither direction was held up) and takes their median offset; a line through the bins of the
last minute gives the offset now and the drift, leaving out the seconds whose best round trip
was well above the minute's best (a queue was filling, one way or both). With a symmetric
path the estimate is unbiased; an asymmetric one (a different fixed delay each way) biases
it by half the difference, which no two-way method can see. The one-way delays reported are
then t2 - t1 - offset (own to peer) and t4 - t3 + offset (peer to own).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from bridge.wire.ring import IntRing

BIN_NS = 1_000_000_000
"""One bin of exchanges per second of own time."""
FIT_BINS = 60
"""The offset line goes through the bins of the last minute."""
LOW_FRACTION = 0.1
"""Within a bin, the exchanges whose round trip is among the lowest tenth."""
MIN_SAMPLES = 5
"""No estimate before this many exchanges."""
MAX_RTT_NS = 10_000_000_000
"""An exchange that claims a longer round trip (or a negative one) is not one of ours."""
CONGESTED_RATIO, CONGESTED_SLACK_NS = 1.5, 2_000_000
"""A bin whose lowest round trip exceeds 1.5 x the window's lowest + 2 ms is congested."""
HOLD_SLACK_NS = 5_000_000
"""The peer's hold time (t3 - t2) may be slightly negative: it stamps t3 at its tick and
may take a message that arrived a moment after."""


@dataclass(frozen=True, slots=True)
class ClockEstimate:
    """The peer's clock against one's own: peer = own + offset_at(own)."""

    offset_ns: float
    """Peer's clock minus own at `t_ref_ns` (own clock)."""
    drift_ppm: float
    """How fast the offset changes, in parts per million of own time."""
    t_ref_ns: int
    samples: int
    """Exchanges the estimate rests on."""
    rtt_ms_min: float

    def offset_at(self, t_own_ns: np.ndarray | float) -> np.ndarray | float:
        return self.offset_ns + self.drift_ppm * 1e-6 * (t_own_ns - self.t_ref_ns)

    def to_own(self, t_peer_ns: np.ndarray | float) -> np.ndarray | float:
        """A time on the peer's clock on one's own (offset taken at that time)."""
        # offset_at(own) with own = peer - offset: one fixed-point step is within ppm^2
        first = t_peer_ns - self.offset_ns
        return t_peer_ns - self.offset_at(first)


class ClockSync:
    """Collects exchanges (`add`, any thread) and estimates the peer's clock (`estimate`).

    `out_name`: the direction of one's own messages, "m2s" (the master) or "s2m"."""

    def __init__(self, out_name: str, keep: int = 4096) -> None:
        if out_name not in ("m2s", "s2m"):
            raise ValueError(f"out_name must be m2s or s2m, got {out_name!r}")
        self.out_name = out_name
        self.in_name = "s2m" if out_name == "m2s" else "m2s"
        self._lock = threading.Lock()
        self._bins: deque[tuple[float, float, int, int]] = deque(maxlen=FIT_BINS)
        """Closed bins: (own time, offset, exchanges used, lowest rtt)."""
        self._cur: list[tuple[int, int, int, int]] = []
        """((t1 + t4) / 2, offset*2, rtt, t2 - t1) of the open bin's exchanges."""
        self._cur_start: int | None = None
        self._out_raw = IntRing(keep)
        """t2 - t1 of recent exchanges: the own-to-peer delay plus the offset."""
        self._in_raw = IntRing(keep)
        """t4 - t3: the peer-to-own delay minus the offset."""
        self._rtt = IntRing(keep)
        self.exchanges = 0
        self.rejected = 0
        self._est: ClockEstimate | None = None
        self._dirty = False

    def reset(self) -> None:
        """A new peer incarnation: start over."""
        with self._lock:
            self._bins.clear()
            self._cur, self._cur_start = [], None
            self._out_raw.clear()
            self._in_raw.clear()
            self._rtt.clear()
            self._est, self._dirty = None, False

    def add(self, t1: int, t2: int, t3: int, t4: int) -> bool:
        """One exchange (see the module's docstring); False (and counted) if it cannot be a
        real one: an echo of nothing (t1 = 0), a negative or huge round trip."""
        rtt = (t4 - t1) - (t3 - t2)
        if t1 <= 0 or t2 <= 0 or not 0 <= rtt <= MAX_RTT_NS or t3 - t2 < -HOLD_SLACK_NS:
            with self._lock:
                self.rejected += 1 if t1 > 0 else 0
            return False
        with self._lock:
            if self._cur_start is None:
                self._cur_start = t4
            elif t4 - self._cur_start >= BIN_NS:
                self._close_bin()
                self._cur_start = t4
            # the exchange's offset is the offset at the middle of t1 and t4 (own clock):
            # timed at t4, a drifting clock would bias the line by drift x rtt / 2
            self._cur.append(((t1 + t4) // 2, (t2 - t1) + (t3 - t4), rtt, t2 - t1))
            self._out_raw.append(t2 - t1)
            self._in_raw.append(t4 - t3)
            self._rtt.append(rtt)
            self.exchanges += 1
            self._dirty = True
        return True

    def _close_bin(self) -> None:
        if not self._cur:
            return
        a = np.array(self._cur, dtype=np.int64)
        self._bins.append(_bin(a))
        self._cur = []

    def estimate(self) -> ClockEstimate | None:
        """The current estimate, None before `MIN_SAMPLES` exchanges."""
        with self._lock:
            if self._dirty:
                self._est = self._fit()
                self._dirty = False
            return self._est

    def _fit(self) -> ClockEstimate | None:
        bins = list(self._bins)
        if self._cur:
            bins.append(_bin(np.array(self._cur, dtype=np.int64)))
        if self.exchanges < MIN_SAMPLES or not bins:
            return None
        # seconds whose best round trip was far above the best (a queue filled up: its
        # exchanges are lopsided) are left out of the fit
        best = min(b[3] for b in bins)
        bins = [b for b in bins if b[3] <= CONGESTED_RATIO * best + CONGESTED_SLACK_NS]
        n = sum(b[2] for b in bins)
        t = np.array([b[0] for b in bins])
        off = np.array([b[1] for b in bins])
        t_ref = int(t[-1])
        rtt_min = min(b[3] for b in bins) * 1e-6
        if len(bins) >= 3 and t[-1] - t[0] >= 2 * BIN_NS:
            x = (t - t_ref).astype(float)
            slope, at_ref = np.polyfit(x, off, 1)
            if _significant(x, off, slope, at_ref):
                return ClockEstimate(float(at_ref), float(slope * 1e6), t_ref, n, rtt_min)
        # too short for a drift, or a drift the bins cannot tell from none (beside busy
        # processes one machine's own clock came out at 203 ppm over 12 s): the median
        return ClockEstimate(float(np.median(off)), 0.0, t_ref, n, rtt_min)

    def report(self, window: int | None = 2000) -> ClockReport:
        """The estimate and the one-way delays (ms) of the recent exchanges, both ways."""
        est = self.estimate()
        with self._lock:
            out_raw = self._out_raw.last(window).astype(float)
            in_raw = self._in_raw.last(window).astype(float)
            rtt = self._rtt.last(window).astype(float)
            exchanges, rejected = self.exchanges, self.rejected
        if est is None or not len(rtt):
            return ClockReport(exchanges=exchanges, rejected=rejected)
        theta = est.offset_ns
        d_out = (out_raw - theta) * 1e-6
        d_in = (in_raw + theta) * 1e-6
        ways = {
            f"{self.out_name}_ms_p50": _r(np.median(d_out)),
            f"{self.out_name}_ms_p99": _r(np.percentile(d_out, 99)),
            f"{self.in_name}_ms_p50": _r(np.median(d_in)),
            f"{self.in_name}_ms_p99": _r(np.percentile(d_in, 99)),
        }
        return ClockReport(
            offset_ms=_r(theta * 1e-6),
            drift_ppm=round(est.drift_ppm, 3),
            rtt_ms_p50=_r(np.median(rtt) * 1e-6),
            rtt_ms_min=_r(est.rtt_ms_min),
            exchanges=exchanges,
            rejected=rejected,
            **ways,
        )


@dataclass(frozen=True, slots=True)
class ClockReport:
    """What status, summaries and the logs' /clock channel say of the two clocks, from one
    side: the peer's clock minus one's own (ms) and its drift (ppm), the round trip, and the
    one-way delays of each direction on one clock (ms). None before there is an estimate."""

    offset_ms: float | None = None
    drift_ppm: float | None = None
    rtt_ms_p50: float | None = None
    rtt_ms_min: float | None = None
    m2s_ms_p50: float | None = None
    m2s_ms_p99: float | None = None
    s2m_ms_p50: float | None = None
    s2m_ms_p99: float | None = None
    exchanges: int = 0
    rejected: int = 0


def _r(v: float | np.floating) -> float:
    return round(float(v), 4)


DRIFT_T = 2.0
"""A drift is fitted only when its slope is at least this many standard errors from 0."""


def _significant(x: np.ndarray, y: np.ndarray, slope: float, intercept: float) -> bool:
    """Whether the least-squares slope of y on x is `DRIFT_T` standard errors from zero."""
    resid = y - (slope * x + intercept)
    sxx = float(np.sum((x - x.mean()) ** 2))
    dof = len(x) - 2
    if sxx <= 0 or dof <= 0:
        return False
    se = float(np.sqrt(float(np.sum(resid * resid)) / dof / sxx))
    return abs(slope) >= DRIFT_T * se


def _bin(a: np.ndarray) -> tuple[float, float, int, int]:
    """(mean own time and median offset of the low-rtt exchanges, how many, the lowest rtt)
    of one bin's ((t1 + t4) / 2, 2*offset, rtt, t2 - t1) rows."""
    rtt = a[:, 2]
    k = max(1, int(np.ceil(LOW_FRACTION * len(a))))
    low = np.argpartition(rtt, k - 1)[:k] if k < len(a) else np.arange(len(a))
    return (
        float(a[low, 0].mean()),
        float(np.median(a[low, 1])) / 2.0,
        int(k),
        int(rtt.min()),
    )
