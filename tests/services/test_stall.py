"""A sibling's stalls and the pair's losses, in virtual time (`bridge.services.stall`)."""

from __future__ import annotations

import logging

import pytest

from bridge.services.stall import PAIR_LOSS_NS, STALLS_KEPT, End, PeerLosses, StallWatch

MS = 1_000_000
S = 1_000_000_000


def test_only_the_operators_stop_and_the_tasks_end_are_clean():
    assert [End(k, "x").exit_code for k in ("stop", "task", "stall", "gone", "device")] == [
        0,
        0,
        1,
        1,
        1,
    ]


def test_a_stall_is_silence_then_back_and_it_ends_the_run_only_past_the_bound(caplog):
    w = StallWatch("network process", 200 * MS, 60 * S, logging.getLogger("t.stall"))
    caplog.set_level(logging.WARNING, "t.stall")
    beat = 0
    for t in range(0, 1 * S, 2 * MS):  # beating every 2 ms
        beat = t
        assert not w.step(t, beat)
    assert w.stalled_since is None and w.count == 0
    t = beat
    while t < beat + 3 * S:  # 3 s without a beat: stalled, not over the bound
        t += 2 * MS
        assert not w.step(t, beat)
    assert w.stalled_since == beat and w.current_s(t) == pytest.approx(3.0, abs=0.01)
    assert not w.step(t + 2 * MS, t + 2 * MS)  # back
    assert w.count == 1 and w.longest_s == pytest.approx(3.0, abs=0.01)
    assert w.recent == [(pytest.approx(1.0, abs=0.01), pytest.approx(3.0, abs=0.01))]
    msgs = [r.getMessage() for r in caplog.records]
    assert any("is stalled" in m for m in msgs) and any("back after a 3.00 s" in m for m in msgs)
    # past the bound: True, and the line names it
    last = t
    assert not w.step(last + 60 * S, last)
    assert w.step(last + 60 * S + 1, last)
    assert "stalled for 60.0 s, longer than [watchdog] stall_limit_s = 60" in w.describe(
        last + 60 * S + 1
    )


def test_a_gap_shorter_than_the_notice_is_not_a_stall():
    w = StallWatch("servo process", 200 * MS, 60 * S)
    assert not w.step(0, 0)
    assert not w.step(199 * MS, 0)
    assert not w.step(200 * MS, 200 * MS)
    assert w.count == 0 and w.stalled_since is None


def test_the_newest_stalls_are_kept_and_all_are_counted():
    w = StallWatch("servo process", 10 * MS, 60 * S)
    t = 0
    for _ in range(STALLS_KEPT + 10):
        w.step(t, t)
        w.step(t + 50 * MS, t)  # stalled
        t += 100 * MS
        w.step(t, t)  # back after 100 ms
    assert w.count == STALLS_KEPT + 10 and len(w.recent) == STALLS_KEPT
    assert w.report()["count"] == STALLS_KEPT + 10


def test_bad_bounds_are_refused():
    with pytest.raises(ValueError):
        StallWatch("x", 0, S)
    with pytest.raises(ValueError):
        StallWatch("x", 2 * S, S)


def rows(losses: PeerLosses, t0: int, t1: int, silent: bool, step: int = MS) -> int:
    t = t0
    while t < t1:
        losses.step(t, silent)
        t += step
    return t


def test_a_loss_counts_from_the_first_period_heard_and_short_silences_are_blips():
    pl = PeerLosses()
    t = rows(pl, 0, 2 * S, True)  # before the pair formed: not a loss
    t = rows(pl, t, 3 * S, False)
    t = rows(pl, t, t + 100 * MS, True)  # a 100 ms trip: a short silence
    t = rows(pl, t, t + S, False)
    t = rows(pl, t, t + PAIR_LOSS_NS + 200 * MS, True)  # 0.7 s: a loss
    t = rows(pl, t, t + S, False)
    rep = pl.report()
    assert rep["blips"] == 1 and rep["count"] == 1
    assert rep["longest_s"] == pytest.approx(0.7, abs=0.002)
    assert rep["recent"][0][0] == pytest.approx(2.1, abs=0.002)  # from the first heard
    assert rep["open_s"] == 0.0


def test_a_silence_still_open_at_the_end_is_reported_open_once_it_is_a_loss():
    pl = PeerLosses()
    t = rows(pl, 0, S, False)
    t = rows(pl, t, t + 300 * MS, True)
    assert pl.open_s == 0.0  # shorter than a loss so far
    rows(pl, t, t + S, True)
    assert pl.open_s == pytest.approx(1.3, abs=0.002) and pl.count == 0
