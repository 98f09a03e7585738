"""PeriodicLoop against a fake clock: no wall-clock timing is asserted anywhere here.

The module's `time` is replaced by a fake whose `monotonic_ns()` returns the fake time (and
advances it by `read_ns` per read, so the spin loop ends) and whose `sleep(s)` advances it by
`s` plus a scripted oversleep.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.services import loop as loop_mod
from bridge.services.loop import PeriodicLoop

T0 = 7_000_000_000  # a non-zero start: the fake time is never 0
P = 1_000_000  # 1 kHz


class FakeTime:
    def __init__(self, t0: int = T0, read_ns: int = 0) -> None:
        self.t = t0
        self.read_ns = read_ns
        self.reads = 0
        self.sleeps: list[float] = []
        self.oversleep: deque[int] = deque()

    def monotonic_ns(self) -> int:
        t = self.t
        self.t += self.read_ns
        self.reads += 1
        return t

    def sleep(self, s: float) -> None:
        assert s > 0
        self.sleeps.append(s)
        self.t += int(round(s * 1e9)) + (self.oversleep.popleft() if self.oversleep else 0)

    def advance(self, ns: int) -> None:
        """Work done between two wait() calls."""
        self.t += ns


@pytest.fixture
def clock(monkeypatch) -> FakeTime:
    fake = FakeTime()
    monkeypatch.setattr(loop_mod, "time", fake)
    return fake


def test_wait_returns_period_boundaries(clock):
    loop = PeriodicLoop(1000.0, spin_us=0)
    woke = []
    for i in range(20):
        woke.append(loop.wait())
        clock.advance(100_000 + 37_000 * (i % 5))  # some work, always under a period
    assert woke == [T0 + i * P for i in range(20)]
    assert loop.t0_ns == T0
    assert loop.ticks == 20 and loop.overruns == 0
    assert list(loop.lateness_ns) == [0] * 20
    # it slept exactly the rest of each period (the first wait returns at once)
    expected = [(P - 100_000 - 37_000 * (i % 5)) * 1e-9 for i in range(19)]
    assert clock.sleeps == pytest.approx(expected, abs=1e-12)


def test_wait_sleeps_then_spins_the_last_spin_us(monkeypatch):
    fake = FakeTime(read_ns=1_000)  # each clock read costs 1 us
    monkeypatch.setattr(loop_mod, "time", fake)
    loop = PeriodicLoop(1000.0, spin_us=200.0)
    assert loop.spin_ns == 200_000
    loop.wait()
    deadline = loop.next_ns
    assert deadline == T0 + P
    fake.t = deadline - 700_000  # called 700 us before the boundary
    reads = fake.reads
    woke = loop.wait()
    # asked to sleep 700 us - 200 us of spin; then spun on the clock up to the boundary
    assert fake.sleeps == pytest.approx([500e-6], abs=1e-12)
    assert woke == deadline
    assert loop.lateness_ns[-1] == 0
    spin_reads = fake.reads - reads - 1  # minus the read on entry
    assert 195 <= spin_reads <= 201


def test_no_sleep_when_less_than_spin_is_left(clock):
    loop = PeriodicLoop(1000.0, spin_us=200.0)
    clock.read_ns = 1_000
    loop.wait()
    deadline = loop.next_ns
    clock.t = deadline - 150_000  # inside the spin window
    woke = loop.wait()
    assert clock.sleeps == []
    assert deadline <= woke <= deadline + clock.read_ns


@pytest.mark.parametrize(
    "rate, spin_us, spin_ns",
    [
        (1000.0, 200.0, 200_000),
        (10_000.0, 200.0, 50_000),  # period 100 us: spin capped at 50 us
        (3000.0, 1e6, 333_333 // 2),
        (4000.0, 0.0, 0),
    ],
)
def test_spin_is_capped_at_half_the_period(rate, spin_us, spin_ns):
    loop = PeriodicLoop(rate, spin_us=spin_us)
    assert loop.period_ns == int(round(1e9 / rate))
    assert loop.spin_ns == spin_ns


def test_capped_spin_shortens_the_sleep_by_half_a_period(clock):
    clock.read_ns = 500
    loop = PeriodicLoop(10_000.0, spin_us=200.0)  # period 100 us
    loop.wait()
    clock.sleeps.clear()
    t_call = clock.t
    loop.wait()
    # sleep = deadline - now - spin, with spin = 50 us (not 200 us, which would be no sleep)
    assert clock.sleeps == pytest.approx([(T0 + 100_000 - t_call - 50_000) * 1e-9], abs=1e-12)


def test_falling_behind_skips_missed_periods_and_counts_overruns(clock):
    loop = PeriodicLoop(1000.0, spin_us=0)
    assert loop.wait() == T0
    clock.advance(3 * P + P // 2)  # the tick's work overran: now T0 + 3.5 P
    # the T0 + P boundary is served late; T0 + 2P is skipped
    assert loop.wait() == T0 + 3 * P + P // 2
    assert loop.lateness_ns[-1] == 2 * P + P // 2
    assert loop.overruns == 1
    assert loop.next_ns == T0 + 3 * P  # still on the T0 + k P grid
    # the boundary T0 + 3P has passed: served at once, no sleep
    assert loop.wait() == T0 + 3 * P + P // 2
    assert clock.sleeps == []
    assert loop.lateness_ns[-1] == P // 2
    # and the loop is back in step
    assert loop.wait() == T0 + 4 * P
    assert loop.wait() == T0 + 5 * P
    assert loop.overruns == 1 and loop.ticks == 5
    assert list(loop.lateness_ns) == [0, 2 * P + P // 2, P // 2, 0, 0]


def test_a_long_stall_is_skipped_in_one_go(clock):
    loop = PeriodicLoop(1000.0, spin_us=0)
    loop.wait()
    clock.advance(1000 * P + 123)  # a one-second stall
    loop.wait()
    assert loop.overruns == 998  # every boundary before the last one is skipped
    assert loop.next_ns == T0 + 1000 * P
    assert loop.wait() == T0 + 1000 * P + 123  # the last boundary passed is served once
    assert loop.wait() == T0 + 1001 * P
    assert loop.ticks == 4
    assert loop.ticks + loop.overruns == 1002  # boundaries T0 .. T0 + 1001 P


def test_late_by_less_than_two_periods_is_not_an_overrun(clock):
    loop = PeriodicLoop(1000.0, spin_us=0)
    loop.wait()
    clock.advance(P + P // 2)  # late by half a period: no boundary missed but this one
    loop.wait()
    clock.advance(P + P // 2)
    loop.wait()
    assert loop.overruns == 0


def test_oversleep_is_recorded_as_lateness(clock):
    loop = PeriodicLoop(1000.0, spin_us=0)
    late = [0, 10_000, 250_000, 3_000, 0, 999_000]
    clock.oversleep.extend(late[1:])
    woke = [loop.wait() for _ in late]
    assert list(loop.lateness_ns) == late
    assert woke == [T0 + i * P + d for i, d in enumerate(late)]
    assert loop.overruns == 0  # late, but never more than a period behind


def test_stats_report_lateness_percentiles_in_us(clock):
    loop = PeriodicLoop(1000.0, spin_us=0)
    rng = np.random.default_rng(4)
    late = [0] + [int(x) for x in rng.integers(0, 400_000, 199)]
    clock.oversleep.extend(late[1:])
    for _ in late:
        loop.wait()
    clock.advance(P)  # stats read one period after the last tick: 200 ticks over 200 periods
    s = loop.stats(window=None)
    lat_us = np.array(late, dtype=float) / 1e3
    assert s["ticks"] == 200 and s["overruns"] == 0
    assert s["rate_hz_set"] == 1000.0
    assert s["lateness_us_p50"] == pytest.approx(np.percentile(lat_us, 50))
    assert s["lateness_us_p99"] == pytest.approx(np.percentile(lat_us, 99))
    assert s["lateness_us_max"] == pytest.approx(lat_us.max())
    # elapsed from the first tick to the stats read: 200 periods and the last tick's lateness
    assert s["rate_hz"] == pytest.approx(200 / (200 * P * 1e-9 + late[-1] * 1e-9))


def test_stats_window_uses_only_the_last_ticks(clock):
    loop = PeriodicLoop(1000.0, spin_us=0)
    late = [0] + [500_000] * 49 + [1_000] * 50  # big lateness first, then small
    clock.oversleep.extend(late[1:])
    for _ in late:
        loop.wait()
    recent = loop.stats(window=50)
    assert recent["lateness_us_max"] == pytest.approx(1.0)
    assert recent["lateness_us_p50"] == pytest.approx(1.0)
    full = loop.stats(window=None)
    assert full["lateness_us_max"] == pytest.approx(500.0)
    assert full["lateness_us_p50"] == pytest.approx(np.percentile(np.array(late) / 1e3, 50))
    # a window larger than the run is the whole run
    assert loop.stats(window=10_000)["lateness_us_p99"] == full["lateness_us_p99"]


def test_stats_before_any_tick(clock):
    s = PeriodicLoop(500.0).stats()
    assert s == {"rate_hz_set": 500.0, "ticks": 0, "rate_hz": 0.0, "overruns": 0}


def test_lateness_history_is_bounded_by_keep(clock):
    loop = PeriodicLoop(1000.0, spin_us=0, keep=10)
    clock.oversleep.extend(range(1, 30))
    for _ in range(30):
        loop.wait()
    assert list(loop.lateness_ns) == list(range(20, 30))
    assert loop.ticks == 30


@pytest.mark.parametrize("rate", [0.0, -1.0, -1e-9, math.nan, -math.inf])
def test_invalid_rate_raises(rate):
    with pytest.raises(ValueError, match="rate"):
        PeriodicLoop(rate)


@settings(max_examples=200, deadline=None)
@given(
    rate=st.sampled_from([250.0, 1000.0, 4000.0]),
    work=st.lists(st.integers(min_value=0, max_value=5_000_000), min_size=1, max_size=60),
    oversleep=st.lists(st.integers(min_value=0, max_value=3_000_000), max_size=60),
)
def test_the_loop_stays_on_its_grid(rate, work, oversleep):
    fake = FakeTime()
    fake.oversleep.extend(oversleep)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(loop_mod, "time", fake)
        _run_on_grid(rate, work, fake)


def _run_on_grid(rate: float, work: list[int], fake: FakeTime) -> None:
    loop = PeriodicLoop(rate, spin_us=0)
    period = loop.period_ns
    prev = None
    for w in work:
        deadline = T0 if loop.next_ns is None else loop.next_ns
        woke = loop.wait()
        assert woke >= deadline  # never early
        assert loop.lateness_ns[-1] == woke - deadline
        assert prev is None or woke >= prev
        # every boundary is either served once or skipped once
        assert loop.next_ns == T0 + (loop.ticks + loop.overruns) * period
        # after a wait, the next boundary is at most one period in the past
        assert loop.next_ns >= woke - period
        assert loop.next_ns <= woke + period
        prev = woke
        fake.advance(w)
    assert loop.ticks == len(work)


def _gate():
    from bridge.services.config import WatchdogConfig
    from bridge.services.loop import MasterForceGate

    cfg = WatchdogConfig()
    lines: list[str] = []

    class Log:
        def warning(self, fmt, *a):
            lines.append("W " + fmt % a)

        def info(self, fmt, *a):
            lines.append("I " + fmt % a)

    return MasterForceGate(cfg.make(), cfg.timeout_ms, cfg.ramp_ms, cfg.resume_ms, Log()), lines


def test_force_gate_zero_while_the_device_has_its_forces_off_logged_once():
    gate, lines = _gate()
    ms = 1_000_000
    assert gate.scale(0, 0, True) == 1.0
    assert [gate.scale(t * ms, t * ms, False) for t in range(1, 4)] == [0.0, 0.0, 0.0]
    assert gate.forces_off
    assert gate.scale(4 * ms, 4 * ms, True) == 1.0 and not gate.forces_off
    assert lines == [
        "W the device turned its forces off: rendering and commanding zero force",
        "I the device's forces are on again",
    ]


def test_force_gate_ramps_to_zero_on_silence_and_logs_unless_quiet():
    for quiet in (False, True):
        gate, lines = _gate()
        ms = 1_000_000
        gate.scale(0, 0, True)
        scales = [gate.scale(t * ms, 0, True, quiet) for t in range(0, 200, 5)]
        assert scales[0] == 1.0 and scales[-1] == 0.0
        assert all(a >= b for a, b in zip(scales, scales[1:], strict=False))
        tripped = [ln for ln in lines if ln.startswith("W slave silent")]
        assert tripped == (
            [] if quiet else ["W slave silent for 50 ms: ramping the force to zero over 50 ms"]
        )


def test_force_gate_renders_a_local_model_through_then_ramps_and_says_so():
    from bridge.services.config import WatchdogConfig
    from bridge.services.loop import MasterForceGate

    cfg = WatchdogConfig()
    lines: list[str] = []

    class Log:
        def warning(self, fmt, *a):
            lines.append("W " + fmt % a)

        def info(self, fmt, *a):
            lines.append("I " + fmt % a)

    ms = 1_000_000
    gate = MasterForceGate(
        cfg.make(), cfg.timeout_ms, cfg.ramp_ms, cfg.resume_ms, Log(), local_model=True
    )
    gate.scale(0, 0, True)
    # a 2 s silence: the scale stays 1, and the return is logged as such
    assert all(gate.scale(t * ms, 0, True) == 1.0 for t in range(1, 2000))
    assert gate.scale(2000 * ms, 2000 * ms, True) == 1.0
    # a silence past the render-through: 1 until timeout + render_ms, then the ramp
    t0 = 2000
    end = t0 + int(cfg.timeout_ms + cfg.render_ms + cfg.ramp_ms) + 10
    scales = {t: gate.scale(t * ms, t0 * ms, True) for t in range(t0 + 1, end)}
    assert scales[t0 + int(cfg.timeout_ms + cfg.render_ms)] == 1.0
    assert scales[end - 1] == 0.0
    assert lines == [
        "W slave silent for 50 ms: rendering the local model for up to 5000 ms, "
        "then ramping the force to zero over 50 ms",
        "I slave is back: the local model was rendered throughout",
        "W slave silent for 50 ms: rendering the local model for up to 5000 ms, "
        "then ramping the force to zero over 50 ms",
        "W slave silent for 5050 ms: ramping the force to zero over 50 ms",
    ]
