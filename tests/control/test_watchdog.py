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


# ---------------------------------------------------------------------- render-through

RENDER = 2000 * MS


def silent_after(w: ArrivalWatchdog, t_last: int, until: int, **kw) -> list[tuple[int, float]]:
    """Steps every ms from t_last + 1 ms to `until` with the last arrival at t_last."""
    out = []
    for t in range(t_last + MS, until + 1, MS):
        out.append((t, w.step(t, t_last, **kw)))
    return out


def test_render_through_holds_the_scale_then_ramps_over_ramp_ns():
    """Tripped at the timeout (an event, as without render-through), the scale stays 1
    until the silence is `render_ns` past the timeout, then it ramps as before."""
    w = ArrivalWatchdog(TIMEOUT, RAMP, RESUME, RENDER)
    w.step(0, 0)
    steps = silent_after(w, 0, TIMEOUT + RENDER + RAMP + 10 * MS)
    by_t = dict(steps)
    assert by_t[TIMEOUT] == 1.0
    assert w.events == 1 and w.tripped
    held = [s for t, s in steps if t <= TIMEOUT + RENDER]
    assert held and all(s == 1.0 for s in held)
    ramp = [s for t, s in steps if TIMEOUT + RENDER < t <= TIMEOUT + RENDER + RAMP]
    for i, s in enumerate(ramp, start=1):
        assert s == pytest.approx(1.0 - i * MS / RAMP, abs=1e-9)
    assert by_t[TIMEOUT + RENDER + RAMP + 10 * MS] == 0.0
    assert not w.rendering_through


def test_rendering_through_is_set_from_the_trip_to_the_ramp():
    w = ArrivalWatchdog(TIMEOUT, RAMP, RESUME, RENDER)
    w.step(0, 0)
    w.step(TIMEOUT, 0)
    assert not w.tripped and not w.rendering_through
    w.step(TIMEOUT + 1, 0)
    assert w.tripped and w.rendering_through
    w.step(TIMEOUT + RENDER, 0)
    assert w.rendering_through
    w.step(TIMEOUT + RENDER + 1, 0)
    assert w.tripped and not w.rendering_through


def test_a_return_within_the_render_through_never_lowered_the_scale():
    """A 2 s silence with 2 s of render-through beyond the timeout: the scale is 1 all
    along, and a message ends the trip."""
    w = ArrivalWatchdog(TIMEOUT, RAMP, RESUME, RENDER)
    w.step(0, 0)
    steps = silent_after(w, 0, 2000 * MS)
    assert all(s == 1.0 for _, s in steps) and w.tripped
    assert w.step(2001 * MS, 2001 * MS) == 1.0
    assert not w.tripped and not w.rendering_through and w.events == 1


def test_no_render_through_without_a_local_model():
    """`render_through=False` (direct reflection): the plain ramp at the timeout."""
    plain = ArrivalWatchdog(TIMEOUT, RAMP, RESUME)
    w = ArrivalWatchdog(TIMEOUT, RAMP, RESUME, RENDER)
    plain.step(0, 0)
    w.step(0, 0)
    a = silent_after(plain, 0, 400 * MS)
    b = silent_after(w, 0, 400 * MS, render_through=False)
    assert a == b
    assert not w.rendering_through and w.tripped


def test_no_render_through_when_the_network_side_is_gone():
    """`last_arrival_ns` None after the first message: nothing will arrive; ramp now, and a
    render-through going on ends at once."""
    w = ArrivalWatchdog(TIMEOUT, RAMP, RESUME, RENDER)
    w.step(0, 0)
    silent_after(w, 0, 500 * MS)
    assert w.rendering_through and w.scale == 1.0
    s = w.step(501 * MS, None)
    assert not w.rendering_through and s == pytest.approx(1.0 - MS / RAMP)
    # and it does not come back for the rest of this silence
    assert w.step(502 * MS, 0) == pytest.approx(1.0 - 2 * MS / RAMP)
    assert not w.rendering_through


def test_a_ramp_that_began_is_not_taken_back():
    w = ArrivalWatchdog(TIMEOUT, RAMP, RESUME, RENDER)
    w.step(0, 0)
    w.step(TIMEOUT + MS, 0, render_through=False)
    assert w.scale < 1.0
    s = w.scale
    assert w.step(TIMEOUT + 2 * MS, 0) < s  # render_through=True again: still ramping


def test_negative_render_through_raises():
    with pytest.raises(ValueError):
        ArrivalWatchdog(TIMEOUT, RAMP, RESUME, -1)


@settings(max_examples=300, deadline=None)
@given(
    timeout=st.integers(min_value=1, max_value=200 * MS),
    ramp=st.integers(min_value=1, max_value=500 * MS),
    resume=st.integers(min_value=1, max_value=500 * MS),
    render=st.integers(min_value=0, max_value=3000 * MS),
    t_start=st.integers(min_value=0, max_value=10**12),
    run=runs,
)
def test_render_through_scale_bounded_rate_limited_and_never_below_plain(
    timeout, ramp, resume, render, t_start, run
):
    """With render-through the scale is in [0, 1], changes no faster than the ramps, never
    falls while the silence is within `render_ns` of the timeout, and is never below the
    plain watchdog's on the same arrivals (it only ever delays a ramp-down)."""
    w = ArrivalWatchdog(timeout, ramp, resume, render)
    plain = ArrivalWatchdog(timeout, ramp, resume)
    t = t_start
    last: int | None = None
    prev = w.scale
    first = True
    for dt, arrived in run:
        if not first:
            t += dt
        if arrived:
            last = t
        s = w.step(t, last)
        p = plain.step(t, last)
        step_dt = 0 if first else dt
        assert 0.0 <= s <= 1.0
        assert s >= p - 1e-12
        assert w.tripped == plain.tripped and w.events == plain.events
        assert prev - s <= step_dt / ramp + 1e-12
        assert s - prev <= max(step_dt / resume, 1.0 if first or w.events == 0 else 0) + 1e-12
        if w.rendering_through:
            assert s == prev or first
            assert last is not None and t - last <= timeout + render
        prev = s
        first = False
