"""The hypervisor's steal time in a loop's summary (`bridge.services.steal`)."""

from __future__ import annotations

import time

from bridge.services import steal as steal_mod
from bridge.services.servo import LoopView
from bridge.services.steal import StealMeter, read_steal_ms

S = 1_000_000_000


def stat_text(steal_ticks: list[int]) -> str:
    """A /proc/stat with one line per CPU whose steal column holds `steal_ticks`."""
    lines = [f"cpu  10 0 10 100 0 0 0 {sum(steal_ticks)} 0 0"]
    lines += [f"cpu{i} 5 0 5 50 0 0 0 {v} 0 0" for i, v in enumerate(steal_ticks)]
    return "\n".join(lines + ["intr 1 2 3", "ctxt 99"]) + "\n"


def test_the_steal_column_of_each_cpu_in_ms(tmp_path, monkeypatch):
    monkeypatch.setattr(steal_mod.os, "sysconf", lambda name: 100)  # USER_HZ: 10 ms a tick
    p = tmp_path / "stat"
    p.write_text(stat_text([3, 7]))
    assert read_steal_ms(p) == (30.0, 70.0)


def test_no_steal_column_or_no_file_is_not_measured(tmp_path):
    p = tmp_path / "stat"
    p.write_text("cpu  1 2 3 4\ncpu0 1 2 3 4\n")  # a kernel without the column
    assert read_steal_ms(p) is None
    assert read_steal_ms(tmp_path / "missing") is None
    m = StealMeter(tmp_path / "missing")
    m.sample(0)
    m.sample(S, force=True)
    assert not m.available and m.samples == [] and m.between(0, S) is None


def test_a_window_is_taken_between_the_samples_that_bracket_it(tmp_path, monkeypatch):
    monkeypatch.setattr(steal_mod.os, "sysconf", lambda name: 100)
    p = tmp_path / "stat"
    p.write_text(stat_text([0, 0]))
    m = StealMeter(p, every_ns=200_000_000)
    for t_ms, ticks in ((0, [0, 0]), (1000, [0, 1]), (1200, [0, 5]), (2000, [2, 5])):
        p.write_text(stat_text(ticks))
        m.sample(t_ms * 1_000_000)
    m.sample(2100 * 1_000_000)  # sooner than every_ns after the last: not read
    assert [t for t, _ in m.samples] == [0, 1000 * 10**6, 1200 * 10**6, 2000 * 10**6]
    assert m.between(1000 * 10**6, 1200 * 10**6) == (0.0, 40.0)
    assert m.between(1100 * 10**6, 1900 * 10**6) == (20.0, 40.0)  # widened to 1.0-2.0 s
    assert m.between(0, 2000 * 10**6) == (20.0, 50.0)  # first to last
    assert m.between(1500 * 10**6, 2500 * 10**6) is None  # no sample after 2.5 s


def test_the_loop_summary_gives_the_worst_seconds_steal(tmp_path, monkeypatch):
    """A loop view whose second second had overruns: the steal measured in that second is
    its `steal_ms`, the run's in `run`."""
    monkeypatch.setattr(steal_mod.os, "sysconf", lambda name: 100)
    p = tmp_path / "stat"
    view = LoopView(1000.0)
    t0 = time.monotonic_ns() - 3 * S  # three seconds of ticks that just ended
    p.write_text(stat_text([0, 0]))
    view.steal = StealMeter(p)
    for k, steal in enumerate(([0, 0], [0, 0], [0, 4], [1, 4])):
        p.write_text(stat_text(steal))
        view.steal.sample(t0 + k * S, force=True)
    ticks = list(range(t0, t0 + 3 * S, 1_000_000))
    overruns, n = [], 0
    for t in ticks:
        if t0 + S <= t < t0 + 2 * S and (t - t0) % (100 * 1_000_000) == 0:
            n += 1  # ten overruns, all in the second second
        overruns.append(n)
    view.add(ticks, [5_000] * len(ticks), overruns)
    live = view.stats(None)  # `ammt status` while running: up to the newest reading
    assert live["run"]["steal_ms"] == 50.0
    view.end()
    st = view.stats(None)
    assert st["worst_second"]["t_s"] == 1.0 and st["worst_second"]["overruns"] == 10
    assert st["worst_second"]["steal_ms"] == 40.0
    assert st["worst_second"]["steal_ms_by_cpu"] == [0.0, 40.0]
    assert st["run"]["steal_ms"] == 50.0


def test_without_a_steal_column_the_summary_says_nothing_of_it(tmp_path, monkeypatch):
    view = LoopView(1000.0)
    view.steal = StealMeter(tmp_path / "missing")
    view.add(list(range(0, S, 1_000_000)), [5_000] * 1000, [0] * 1000)
    view.end()
    st = view.stats(None)
    assert "steal_ms" not in st["run"] and "steal_ms" not in (st["worst_second"] or {})


def test_a_worst_second_cut_short_by_the_runs_end_still_gets_its_steal(tmp_path, monkeypatch):
    monkeypatch.setattr(steal_mod.os, "sysconf", lambda name: 100)
    p = tmp_path / "stat"
    view = LoopView(1000.0)
    t0 = time.monotonic_ns() - 2 * S - S // 2  # 2.5 s of ticks that just ended
    p.write_text(stat_text([0, 0]))
    view.steal = StealMeter(p)
    view.steal.sample(t0, force=True)
    view.steal.sample(t0 + 2 * S, force=True)
    ticks = list(range(t0, t0 + 2 * S + S // 2, 1_000_000))
    overruns = [5 if t >= t0 + 2 * S + S // 4 else 0 for t in ticks]  # late in the last 0.5 s
    p.write_text(stat_text([3, 0]))  # the host took 30 ms of CPU 0 in that half second
    view.add(ticks, [5_000] * len(ticks), overruns)  # the rows arrive after their ticks
    # while running, the run's steal is reported up to the newest reading (2 s)
    assert view.stats(None)["run"]["steal_ms"] == 0.0
    view.end()
    st = view.stats(None)
    assert st["worst_second"]["t_s"] == 2.0
    assert st["worst_second"]["steal_ms"] == 30.0
