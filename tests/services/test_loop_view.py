"""LoopView: the servo's loop timing from its rows, folded in batches off the message
path; what it reports does not depend on how the rows came in or when they were folded."""

from __future__ import annotations

import random

from bridge.services.servo import LoopView

S = 1_000_000_000


def rows(seconds: float, seed: int) -> tuple[list[int], list[int], list[int]]:
    rng = random.Random(seed)
    t = list(range(0, int(seconds * S), 1_000_000))
    late = [rng.choice((1_000, 20_000, 400_000, 3_000_000)) for _ in t]
    over, n = [], 0
    for v in late:
        n += v > 1_000_000
        over.append(n)
    return t, late, over


def strip(st: dict) -> dict:
    """The timing figures, without the steal time (read from /proc at each call)."""
    out = {k: v for k, v in st.items() if k not in ("run", "worst_second")}
    for k in ("run", "worst_second"):
        out[k] = {a: b for a, b in (st.get(k) or {}).items() if not a.startswith("steal")}
    return out


def test_rows_one_at_a_time_folded_now_and_then_report_as_one_batch():
    t, late, over = rows(3.3, 7)
    whole = LoopView(1000.0)
    whole.add(t, late, over)
    whole.end()
    parts = LoopView(1000.0)
    rng = random.Random(3)
    i = 0
    while i < len(t):
        k = rng.choice((1, 1, 2, 64))
        parts.add(t[i : i + k], late[i : i + k], over[i : i + k])
        i += k
        if rng.random() < 0.02:  # the main thread's `idle`, now and then
            parts.idle()
    parts.end()
    a, b = strip(whole.stats(None)), strip(parts.stats(None))
    assert a["worst_second"]["ticks"] > 0 and a["run"]["overruns"] > 0
    assert a == b


def test_rows_nobody_folds_are_folded_by_the_drain_past_the_bound():
    """A starved main thread: the drain folds the rows itself, so the pending lists stay
    bounded."""
    view = LoopView(1000.0)
    t, late, over = rows(5.0, 1)
    for j in range(len(t)):
        view.add(t[j : j + 1], late[j : j + 1], over[j : j + 1])
        assert len(view._pending[0]) < LoopView.PENDING_MAX
    assert view.run_stats.ticks + len(view._pending[0]) == len(t)
