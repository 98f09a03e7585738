"""ArrivalWatchdog: silent before the first message and after `timeout_ns` without one; the
scale ramps down over `ramp_ns` and back up over `resume_ns`."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.control.watchdog import ArrivalWatchdog

MS = 1_000_000
TIMEOUT, RAMP, RESUME = 50 * MS, 100 * MS, 200 * MS


def make() -> ArrivalWatchdog:
    return ArrivalWatchdog(TIMEOUT, RAMP, RESUME)


def test_scale_is_zero_before_the_first_message():
    w = make()
    for t in range(0, 500 * MS, MS):
        assert w.step(t, None) == 0.0
    assert w.scale == 0.0
    # silence before anything arrived is not a trip
    assert not w.tripped and w.events == 0


def test_scale_jumps_to_one_at_the_first_arrival():
    w = make()
    w.step(0, None)
    w.step(MS, None)
    # the first arrival does not ramp up over resume_ns: it jumps straight to 1
    assert w.step(2 * MS, 2 * MS) == 1.0
    assert not w.tripped and w.events == 0


def test_first_arrival_on_the_very_first_step_gives_one():
    w = make()
    assert w.step(10 * MS, 10 * MS) == 1.0


def test_message_exactly_timeout_old_is_not_silent_one_ns_more_is():
    w = make()
    w.step(0, 0)
    assert w.step(TIMEOUT, 0) == 1.0  # now - last == timeout: still healthy (strict >)
    assert not w.tripped and w.events == 0
    s = w.step(TIMEOUT + 1, 0)
    assert w.tripped and w.events == 1
    assert s == pytest.approx(1.0 - 1 / RAMP)  # one nanosecond of ramp


def test_old_messages_that_keep_arriving_are_healthy():
    """The watchdog looks at arrivals, not at the messages' age (250 ms delay is fine)."""
    w = make()
    for t in range(0, 2000 * MS, MS):
        assert w.step(t, t - MS) == 1.0
    assert w.events == 0


def test_scale_ramps_down_linearly_over_ramp_ns_and_stops_at_zero():
    w = make()
    dt = MS
    for t in range(0, TIMEOUT + dt, dt):  # arrival at 0, then silence
        w.step(t, 0)
    assert w.scale == 1.0 and not w.tripped
    t0 = TIMEOUT  # last healthy step
    scales = []
    t = t0
    while t < t0 + RAMP + 20 * dt:
        t += dt
        scales.append(w.step(t, 0))
    n_ramp = RAMP // dt
    for i, s in enumerate(scales[:n_ramp], start=1):
        assert s == pytest.approx(1.0 - i * dt / RAMP, abs=1e-9)
    assert scales[n_ramp - 1] == pytest.approx(0.0, abs=1e-9)
    # never below zero, stays at zero while silent
    assert min(scales) >= 0.0
    assert all(s == 0.0 for s in scales[n_ramp + 1 :])
    assert w.tripped


def test_events_count_each_trip_once():
    w = make()
    t = 0
    last = 0
    for trip in range(3):
        # healthy for 100 ms
        for _ in range(100):
            t += MS
            last = t
            w.step(t, last)
        assert not w.tripped
        assert w.events == trip
        # silent for 300 ms: one trip, however many silent steps
        for _ in range(300):
            t += MS
            w.step(t, last)
        assert w.tripped
        assert w.events == trip + 1
    assert w.events == 3


def test_scale_ramps_back_up_over_resume_ns_when_messages_return():
    w = make()
    w.step(0, 0)
    t = 0
    while w.scale > 0.0:  # silence long enough to reach 0
        t += MS
        w.step(t, 0)
    assert w.tripped and w.events == 1
    for _ in range(10):
        t += MS
        w.step(t, 0)
    ups = []
    for _ in range(RESUME // MS + 10):
        t += MS
        ups.append(w.step(t, t))
    assert not w.tripped and w.events == 1
    n = RESUME // MS
    for i, s in enumerate(ups[:n], start=1):
        assert s == pytest.approx(i * MS / RESUME, abs=1e-9)
    assert ups[n - 1] == pytest.approx(1.0)
    assert all(s == 1.0 for s in ups[n:])


def test_a_return_mid_ramp_goes_back_up_from_where_it_was():
    w = make()
    w.step(0, 0)
    t = TIMEOUT
    w.step(t, 0)
    for _ in range(30):  # 30 ms of ramp-down
        t += MS
        w.step(t, 0)
    assert w.scale == pytest.approx(1.0 - 30 * MS / RAMP)
    t += MS
    s = w.step(t, t)
    assert s == pytest.approx(1.0 - 30 * MS / RAMP + MS / RESUME)
    assert not w.tripped


@pytest.mark.parametrize(
    "args",
    [
        (0, RAMP, RESUME),
        (TIMEOUT, 0, RESUME),
        (TIMEOUT, RAMP, 0),
        (-1, RAMP, RESUME),
        (TIMEOUT, -5, RESUME),
        (TIMEOUT, RAMP, -MS),
    ],
)
def test_invalid_times_raise(args):
    with pytest.raises(ValueError):
        ArrivalWatchdog(*args)


# A run: a list of (dt since the previous step, message arrived at this step?).
runs = st.lists(
    st.tuples(st.integers(min_value=0, max_value=80 * MS), st.booleans()),
    min_size=1,
    max_size=300,
)


@settings(max_examples=300, deadline=None)
@given(
    timeout=st.integers(min_value=1, max_value=200 * MS),
    ramp=st.integers(min_value=1, max_value=500 * MS),
    resume=st.integers(min_value=1, max_value=500 * MS),
    t_start=st.integers(min_value=0, max_value=10**12),
    run=runs,
)
def test_scale_bounded_and_rate_limited(timeout, ramp, resume, t_start, run):
    w = ArrivalWatchdog(timeout, ramp, resume)
    t = t_start
    last: int | None = None
    prev = w.scale
    seen = False
    was_tripped = False
    trips = 0
    first = True
    for dt, arrived in run:
        if not first:
            t += dt
        if arrived:
            last = t
        s = w.step(t, last)
        assert 0.0 <= s <= 1.0
        assert s == w.scale
        step_dt = 0 if first else dt
        silent = last is None or t - last > timeout
        if not silent and not seen:
            assert s == 1.0  # the documented first-arrival jump
            seen = True
        elif silent:
            assert s <= prev
            assert prev - s <= step_dt / ramp + 1e-12
            assert w.tripped == seen
            if seen and not was_tripped:
                trips += 1
        else:
            assert s >= prev
            assert s - prev <= step_dt / resume + 1e-12
            assert not w.tripped
        assert math.isfinite(s)
        assert w.events == trips  # one event per healthy -> silent transition
        was_tripped = w.tripped
        prev = s
        first = False
