"""A periodic wall-clock loop with lateness statistics over the whole run and its worst
second (`LoopStats`)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import numpy.typing as npt

from bridge.wire.clock import SHIFT_NS  # the clock test hook; `time` stays fakeable
from bridge.wire.ring import IntRing

WINDOW_NS = 1_000_000_000
"""The worst-second windows: one second each, aligned to the loop's first tick."""
HIST_BIN_NS = 1000
"""The whole-run lateness histogram's resolution: 1 us."""
HIST_BINS = 100_000
"""... up to 100 ms; later ticks fall into the last bin (the maximum is kept exactly)."""
FEED_BATCH = 256
"""`PeriodicLoop` hands its ticks to its `LoopStats` in batches of this many, in the slack
before a period's sleep (never between the wake-up and the tick's work)."""


def _is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _lateness(lat_us: npt.NDArray[np.float64]) -> dict[str, float]:
    p50, p99 = np.percentile(lat_us, [50, 99])
    return {
        "lateness_us_p50": float(p50),
        "lateness_us_p99": float(p99),
        "lateness_us_max": float(lat_us.max()),
    }


def _rank(w: dict[str, float]) -> tuple[float, float]:
    """The worst second's order: most overruns, then highest lateness p99."""
    return (w["overruns"], w["lateness_us_p99"])


class LoopStats:
    """Lateness and overruns over the whole run and over its worst second, fed in batches
    of ticks (wake time, lateness, overruns so far).

    Whole run: a 1-us histogram (constant memory however long the run; percentiles to the
    microsecond, the maximum exact). Worst second: the run is cut into 1-s windows from the
    first tick; the worst is the window with the most overruns, ties (most often: none)
    going to the one with the highest lateness p99. Overruns first because a stall of
    several periods is one tick of 1000-4000 in its window: it hides below the window's p99
    but is what an operator feels. The window still open counts once it is half a second
    long (or when no window has closed yet)."""

    def __init__(self, period_ns: int) -> None:
        self.period_ns = period_ns
        self.hist = np.zeros(HIST_BINS, dtype=np.int64)
        self.ticks = 0
        self.max_ns = 0
        self.overruns = 0
        self.t0_ns: int | None = None
        self.t_last_ns: int | None = None
        self._win_k = 0
        self._win_lat: list[npt.NDArray[np.int64]] = []
        self._win_over0 = 0
        self.worst: dict[str, float] | None = None
        self.windows = 0
        self.overruns_max_per_s = 0

    def add(
        self,
        t_ns: npt.ArrayLike,
        lateness_ns: npt.ArrayLike,
        overruns: npt.ArrayLike,
    ) -> None:
        """Ticks in time order: their wake times, lateness and the loop's overrun count
        after each."""
        t = np.asarray(t_ns, dtype=np.int64)
        lat = np.asarray(lateness_ns, dtype=np.int64)
        over = np.asarray(overruns, dtype=np.int64)
        if len(t) == 0:
            return
        if self.t0_ns is None:
            self.t0_ns = int(t[0])
        b = np.bincount(np.clip(lat // HIST_BIN_NS, 0, HIST_BINS - 1))
        self.hist[: len(b)] += b  # as long as the batch's latest tick, not 100k bins
        self.ticks += len(t)
        self.max_ns = max(self.max_ns, int(lat.max()))
        self.t_last_ns = int(t[-1])
        k = (t - self.t0_ns) // WINDOW_NS
        start = 0
        if int(k[0]) != self._win_k:  # this batch starts a new window
            self._close(self.overruns)
            self._win_k = int(k[0])
        # each change of window closes the one before
        for j in np.flatnonzero(np.diff(k)) + 1:
            self._win_lat.append(lat[start:j])
            self._close(int(over[j - 1]))
            self._win_k = int(k[j])
            start = int(j)
        self._win_k = int(k[-1])
        self._win_lat.append(lat[start:])
        self.overruns = int(over[-1])

    def _window(self, overruns_end: int) -> dict[str, float] | None:
        if not self._win_lat:
            return None
        lat = np.concatenate(self._win_lat)
        if not len(lat):
            return None
        out = {
            "t_s": float(self._win_k),
            "ticks": len(lat),
            "overruns": overruns_end - self._win_over0,
        }
        out.update(_lateness(lat.astype(float) / 1e3))
        return out

    def _better(self, w: dict[str, float]) -> bool:
        b = self.worst
        return b is None or _rank(w) > _rank(b)

    def _close(self, overruns_end: int) -> None:
        w = self._window(overruns_end)
        self._win_lat = []
        self._win_over0 = overruns_end
        if w is None:
            return
        self.windows += 1
        self.overruns_max_per_s = max(self.overruns_max_per_s, int(w["overruns"]))
        if self._better(w):
            self.worst = w

    def _percentile(self, q: float) -> float:
        """The q-th percentile (us) from the histogram: the bin where the cumulative count
        reaches q % of the ticks (the bin's upper edge: never optimistic)."""
        c = np.cumsum(self.hist)
        i = int(np.searchsorted(c, q / 100.0 * self.ticks, side="left"))
        return min((i + 1) * HIST_BIN_NS, self.max_ns) / 1e3

    def summary(self) -> dict[str, object]:
        """{"run": {...}, "worst_second": {...} or None}: ticks, overruns, overrun fraction
        (of periods: ticks plus the skipped ones) and lateness p50/p99/max (us)."""
        if not self.ticks:
            return {"run": None, "worst_second": None}
        periods = self.ticks + self.overruns
        run: dict[str, float] = {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "overrun_fraction": self.overruns / periods,
            "lateness_us_p50": self._percentile(50),
            "lateness_us_p99": self._percentile(99),
            "lateness_us_max": self.max_ns / 1e3,
            "overruns_max_per_s": self.overruns_max_per_s,
        }
        worst = self.worst
        open_w = self._window(self.overruns)
        if open_w is not None and (
            self.windows == 0 or open_w["ticks"] * self.period_ns >= WINDOW_NS // 2
        ):
            run["overruns_max_per_s"] = max(self.overruns_max_per_s, int(open_w["overruns"]))
            if worst is None or _rank(open_w) > _rank(worst):
                worst = open_w
        if worst is not None:
            worst = dict(worst)
            worst["overrun_fraction"] = worst["overruns"] / (worst["ticks"] + worst["overruns"])
        return {"run": run, "worst_second": worst}


class PeriodicLoop:
    """`wait()` returns at the next period boundary (sleeping, then spinning the last
    `spin_us` for precision) and records how late it woke. A loop that falls more than one
    period behind skips the missed periods (counted in `overruns`) instead of racing.

    `run_stats` (a `LoopStats`, unless `run_stats=False`) gets every tick, in batches
    handed over at the start of a `wait()`, that is after the previous period's work."""

    def __init__(
        self,
        rate_hz: float,
        spin_us: float = 200.0,
        keep: int = 400_000,
        run_stats: bool = True,
    ) -> None:
        # the period is a whole number of nanoseconds: from 1 us to 1000 s
        if not (_is_number(rate_hz) and 1e-3 <= rate_hz <= 1e6):
            raise ValueError(f"loop rate must be a number in [0.001, 1e6] Hz, got {rate_hz!r}")
        if not (_is_number(spin_us) and 0 <= spin_us <= 1e9):
            raise ValueError(f"loop spin_us must be a number in [0, 1e9] us, got {spin_us!r}")
        if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
            raise ValueError(f"loop keep must be an integer >= 1, got {keep!r}")
        self.period_ns = int(round(1e9 / rate_hz))
        self.spin_ns = min(int(spin_us * 1e3), self.period_ns // 2)
        self.next_ns: int | None = None
        self.lateness_ns = IntRing(keep)
        self.ticks = 0
        self.overruns = 0
        self.t0_ns: int | None = None
        self.run_stats: LoopStats | None = LoopStats(self.period_ns) if run_stats else None
        self._feed = np.zeros((3, FEED_BATCH), dtype=np.int64)
        self._fed = 0

    def feed(self) -> None:
        """Hand the ticks not yet counted to `run_stats` (`wait` does it every
        `FEED_BATCH` ticks; call it before reading the statistics)."""
        n = self._fed
        if n and self.run_stats is not None:
            f = self._feed
            self.run_stats.add(f[0, :n], f[1, :n], f[2, :n])
        self._fed = 0

    def wait(self) -> int:
        if self._fed >= FEED_BATCH:
            self.feed()
        now = time.monotonic_ns() + SHIFT_NS
        if self.next_ns is None:
            self.next_ns = self.t0_ns = now
        deadline = self.next_ns
        sleep_ns = deadline - now - self.spin_ns
        if sleep_ns > 0:
            time.sleep(sleep_ns * 1e-9)
        while (now := time.monotonic_ns() + SHIFT_NS) < deadline:
            pass
        self.lateness_ns.append(now - deadline)
        self.ticks += 1
        self.next_ns = deadline + self.period_ns
        if now - self.next_ns > self.period_ns:
            missed = (now - self.next_ns) // self.period_ns
            self.overruns += int(missed)
            self.next_ns += missed * self.period_ns
        if self.run_stats is not None:
            f, n = self._feed, self._fed
            f[0, n] = now
            f[1, n] = now - deadline
            f[2, n] = self.overruns
            self._fed = n + 1
        return now

    def stats(self, window: int | None = 5000) -> dict[str, Any]:
        """Rate and overruns over the run; lateness percentiles over the last `window`
        ticks (None: every tick kept, for the end-of-run summary); with `run_stats`, the
        whole run's and the worst second's figures (`LoopStats.summary`) under "run" and
        "worst_second"."""
        lat = self.lateness_ns.last(window or None).astype(float) / 1e3
        now = time.monotonic_ns() + SHIFT_NS
        elapsed = (now - self.t0_ns) * 1e-9 if self.t0_ns else 0.0
        out: dict[str, Any] = {
            "rate_hz_set": 1e9 / self.period_ns,
            "ticks": self.ticks,
            "rate_hz": self.ticks / elapsed if elapsed > 0 else 0.0,
            "overruns": self.overruns,
        }
        if len(lat):
            out.update(_lateness(lat))
        if self.run_stats is not None and self.ticks:
            self.feed()
            out.update(self.run_stats.summary())
            exact_run(out, lat, window)
        return out


def exact_run(out: dict[str, Any], lat_us: npt.NDArray[np.float64], window: int | None) -> None:
    """When every tick of the run is kept (`window` None and the ring not yet full), the
    run's percentiles are taken from them, not the 1-us histogram."""
    run = out.get("run")
    if run and window is None and len(lat_us) == run["ticks"]:
        run.update(_lateness(lat_us))
        run["percentiles"] = "exact"
    elif run:
        run["percentiles"] = "1-us histogram"


class MasterForceGate:
    """The master's scale on its rendered force each period: the arrival watchdog's
    (`bridge.control.watchdog`), and zero while the device has its forces off (a force the
    operator no longer feels is never commanded at the slave either). Each change is logged
    once. One implementation for the loop in the service's process and in the servo's.

    While the slave is silent the master renders its local model through for the
    watchdog's `render_ns` (`[watchdog] render_ms`) before the ramp, when `local_model` is
    True: the scheme's model is a spring of the handle's position (adaptive, mmt, mmt-fmu;
    `MasterController.local_model`). False (direct reflection, or a caller that does not
    say) ramps at the timeout."""

    def __init__(
        self,
        wd: Any,
        timeout_ms: float,
        ramp_ms: float,
        resume_ms: float,
        log: Any,
        local_model: bool = False,
    ):
        self.wd = wd
        self.timeout_ms, self.ramp_ms, self.resume_ms = timeout_ms, ramp_ms, resume_ms
        self.log = log
        self.local_model = local_model
        self.forces_off = False

    def scale(
        self, now: int, last_arrival_ns: int | None, forces_enabled: bool, quiet: bool = False
    ) -> float:
        """This period's scale. `last_arrival_ns`: the last accepted message's arrival (None:
        none, or the network side is gone: no render-through); `quiet`: the watchdog's
        change is not logged (the caller has said why already)."""
        wd = self.wd
        was_tripped, was_through, was_scale = wd.tripped, wd.rendering_through, wd.scale
        s = wd.step(now, last_arrival_ns, self.local_model)
        if not forces_enabled:
            if not self.forces_off:
                self.forces_off = True
                self.log.warning(
                    "the device turned its forces off: rendering and commanding zero force"
                )
            s = 0.0
        elif self.forces_off:
            self.forces_off = False
            self.log.info("the device's forces are on again")
        if not quiet and (wd.tripped != was_tripped or wd.rendering_through != was_through):
            if wd.tripped and wd.rendering_through and not was_tripped:
                self.log.warning(
                    "slave silent for %g ms: rendering the local model for up to %g ms, "
                    "then ramping the force to zero over %g ms",
                    self.timeout_ms,
                    wd.render_ns / 1e6,
                    self.ramp_ms,
                )
            elif wd.tripped and not wd.rendering_through:
                self.log.warning(
                    "slave silent for %g ms: ramping the force to zero over %g ms",
                    self.timeout_ms + (wd.render_ns / 1e6 if was_through else 0.0),
                    self.ramp_ms,
                )
            elif not wd.tripped and was_through and was_scale == 1.0:
                self.log.info("slave is back: the local model was rendered throughout")
            elif not wd.tripped:
                self.log.info("slave is back: ramping the force up over %g ms", self.resume_ms)
        return float(s)
