"""Repeating warnings are rate-limited with a count (issue 24, item 7): `RepeatFilter` with a
fake clock, and `setup_logging`'s stderr under a flood."""

from __future__ import annotations

import logging
import os
import re
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from bridge.services import lograte
from bridge.services.lograte import RepeatFilter, limit_repeats

REPO = Path(__file__).resolve().parents[2]


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Lines(logging.Handler):
    """Keeps each record it writes, formatted."""

    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)
        self.lines.append(f"{record.levelname} {record.name} {record.getMessage()}")


@pytest.fixture
def setup(request):
    """(logger, handler, clock, filter): a logger of its own whose one handler is limited."""
    clock = FakeClock()
    h = Lines()
    limit_repeats(h, 5.0, clock=clock)
    (f,) = h.filters
    lg = logging.getLogger(f"test.lograte.{request.node.name}")
    lg.handlers[:] = [h]
    lg.propagate = False
    lg.setLevel(logging.DEBUG)
    yield lg, h, clock, f
    lg.handlers[:] = []


def test_first_passes_repeats_are_counted_and_summarised(setup):
    lg, h, clock, f = setup
    lg.warning("slave silent for %g ms", 50)
    assert h.lines == [f"WARNING {lg.name} slave silent for 50 ms"]
    for i in range(240):
        clock.t += 0.01
        lg.warning("slave silent for %g ms", 50 + i)
    assert len(h.lines) == 1 and f.suppressed == 240
    clock.t = 100.0 + 5.0  # the window has closed: the next one passes after the count
    lg.warning("slave silent for %g ms", 7)
    assert h.lines[1:] == [
        f"WARNING {lg.name} ... 240 more in 5 s: slave silent for %g ms",
        f"WARNING {lg.name} slave silent for 7 ms",
    ]
    # and a new window is counting
    lg.warning("slave silent for %g ms", 8)
    assert len(h.lines) == 3 and f.suppressed == 241


def test_a_closed_window_is_summarised_by_any_later_line(setup):
    lg, h, clock, f = setup
    for _ in range(4):
        lg.warning("rejected a message (%s)", "range")
    clock.t += 4.9
    lg.info("one-off")
    assert h.lines[-1] == f"INFO {lg.name} one-off"  # not yet: the window is open
    clock.t += 0.2
    lg.info("another one-off")
    assert h.lines[1:] == [
        f"INFO {lg.name} one-off",
        f"WARNING {lg.name} ... 3 more in 5 s: rejected a message (%s)",
        f"INFO {lg.name} another one-off",
    ]


def test_no_repeat_no_summary_and_one_off_lines_are_unaffected(setup):
    lg, h, clock, f = setup
    lg.warning("once")
    for i in range(5):
        lg.info("paired with slave %x", 0xA0 + i)  # something new each time
    lg.info("link settings changed: %s", "delay_ms 50 -> 100")
    lg.info("link settings changed: %s", "delay_ms 100 -> 50")
    for _ in range(5):
        lg.debug("not limited (-v)")
    clock.t += 60
    lg.warning("once")
    lg.error("an error, once")
    assert h.lines == [
        f"WARNING {lg.name} once",
        *(f"INFO {lg.name} paired with slave {0xA0 + i:x}" for i in range(5)),
        f"INFO {lg.name} link settings changed: delay_ms 50 -> 100",
        f"INFO {lg.name} link settings changed: delay_ms 100 -> 50",
        *[f"DEBUG {lg.name} not limited (-v)"] * 5,
        f"WARNING {lg.name} once",
        f"ERROR {lg.name} an error, once",
    ]
    assert f.suppressed == 0


def test_info_repeats_of_the_same_text_are_counted(setup):
    """A pair flapping under load: "paired with slave X" again and again is one line and a
    count with the text it had; a new slave's line passes at once."""
    lg, h, clock, f = setup
    for _ in range(11):
        lg.info("paired with slave %x", 0xFF01)
        lg.info("the network process is back")
    lg.info("paired with slave %x", 0x77C1)
    assert h.lines == [
        f"INFO {lg.name} paired with slave ff01",
        f"INFO {lg.name} the network process is back",
        f"INFO {lg.name} paired with slave 77c1",
    ]
    clock.t += 5
    lg.info("paired with slave %x", 0xFF01)
    assert sorted(h.lines[3:-1]) == [
        f"INFO {lg.name} ... 10 more in 5 s: paired with slave ff01",
        f"INFO {lg.name} ... 10 more in 5 s: the network process is back",
    ]
    assert h.lines[-1] == f"INFO {lg.name} paired with slave ff01"


def test_templates_and_loggers_are_independent(setup):
    lg, h, clock, f = setup
    other = logging.getLogger(lg.name + ".other")  # propagates to lg's handler
    for _ in range(3):
        lg.warning("heartbeat %d ms late", 600)
        lg.warning("overrun %d", 1)
        other.warning("heartbeat %d ms late", 600)
    assert h.lines == [
        f"WARNING {lg.name} heartbeat 600 ms late",
        f"WARNING {lg.name} overrun 1",
        f"WARNING {other.name} heartbeat 600 ms late",
    ]
    clock.t += 5
    lg.info("tick")
    assert sorted(h.lines[3:-1]) == [
        f"WARNING {lg.name} ... 2 more in 5 s: heartbeat %d ms late",
        f"WARNING {lg.name} ... 2 more in 5 s: overrun %d",
        f"WARNING {other.name} ... 2 more in 5 s: heartbeat %d ms late",
    ]
    assert h.lines[-1] == f"INFO {lg.name} tick"


def test_summary_has_the_worst_level_and_flush_gives_the_elapsed_time(setup):
    lg, h, clock, f = setup
    lg.warning("link lost")
    lg.warning("link lost")
    lg.error("link lost")
    clock.t += 2.34
    f.flush()
    assert h.lines[-1] == f"ERROR {lg.name} ... 2 more in 2.3 s: link lost"
    assert h.records[-1].levelno == logging.ERROR
    f.flush()  # nothing new: nothing written
    assert len(h.lines) == 2


def test_flush_at_exit_writes_what_is_pending(setup):
    lg, h, clock, f = setup
    lg.warning("x %d", 1)
    lg.warning("x %d", 2)
    lograte._flush_at_exit()
    assert h.lines[-1] == f"WARNING {lg.name} ... 1 more in 0 s: x %d"


def test_limit_repeats_installs_one_filter():
    h = Lines()
    assert limit_repeats(limit_repeats(h)) is h
    assert sum(isinstance(f, RepeatFilter) for f in h.filters) == 1


def test_bad_window_is_refused():
    for w in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="window_s"):
            RepeatFilter(w)


def test_unhashable_msg_or_args_pass(setup):
    lg, h, clock, f = setup
    lg.warning({"a": 1})
    lg.warning({"a": 1})
    lg.info("%s", [1])
    lg.info("%s", [1])
    assert len(h.lines) == 4


def test_the_table_is_bounded(setup, monkeypatch):
    lg, h, clock, f = setup
    monkeypatch.setattr(lograte, "MAX_TEMPLATES", 8)
    for i in range(20):
        lg.warning(f"built with an f-string {i}")
    assert len(f._windows) == 8 and len(h.lines) == 20  # the extra ones pass uncounted
    clock.t += 5
    lg.warning("new")
    assert len(f._windows) == 1


def test_thread_safety_every_record_is_written_or_counted():
    """8 threads x 2000 warnings of 4 templates with the real clock and a short window:
    every record is either written or in a summary's count, exactly once."""
    h = Lines()
    limit_repeats(h, 0.005)
    lg = logging.getLogger("test.lograte.threads")
    lg.handlers[:] = [h]
    lg.propagate = False
    n_threads, n = 8, 2000
    go = threading.Barrier(n_threads)

    def flood(k: int) -> None:
        go.wait()
        for i in range(n):
            lg.warning("template %d", (k + i) % 4)

    threads = [threading.Thread(target=flood, args=(k,)) for k in range(n_threads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    (f,) = h.filters
    f.flush()
    lg.handlers[:] = []
    passed = sum(1 for ln in h.lines if "more in" not in ln)
    counted = sum(int(m.group(1)) for ln in h.lines if (m := re.search(r"\.\.\. (\d+) more", ln)))
    assert passed + counted == n_threads * n
    assert counted == f.suppressed > 0  # the flood was limited
    assert passed < n_threads * n // 2


FLOOD = """
import logging, sys
from bridge.services.common import setup_logging
setup_logging("master")
log = logging.getLogger("ammt.loop")
for _ in range(1000):
    log.warning("slave silent for %g ms: ramping the force to zero over %g ms", 300, 50)
log.info("paired with slave %x", 0xABC)
for _ in range(100):
    logging.getLogger("ammt.servo").info("the network process is back")
"""


def test_a_service_stderr_under_a_flood_shows_the_count(tmp_path):
    """`setup_logging` (what `ammt master` / `ammt slave` call) in a fresh process: 1000
    "slave silent" warnings and 100 identical INFO lines in a burst reach stderr as the
    first of each and "... N more" lines, the last ones written when the process exits;
    the one-off INFO line passes."""
    r = subprocess.run(
        [sys.executable, "-c", FLOOD],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert r.returncode == 0, r.stderr
    err = r.stderr.splitlines()
    text = "WARNING slave silent for 300 ms: ramping the force to zero over 50 ms"
    assert err[0].startswith("ammt-master ") and err[0].endswith(text), err
    assert any(ln.endswith("INFO paired with slave abc") for ln in err), err
    counts = [
        int(m.group(1))
        for ln in err
        if (m := re.search(r"WARNING \.\.\. (\d+) more in [0-9.]+ s: slave silent for %g ms", ln))
    ]
    written = sum(ln.endswith(text) for ln in err)
    assert counts and written + sum(counts) == 1000, err
    back = [ln for ln in err if ln.endswith("INFO the network process is back")]
    info_counts = [
        int(m.group(1))
        for ln in err
        if (m := re.search(r"INFO \.\.\. (\d+) more in [0-9.]+ s: the network process", ln))
    ]
    assert back and len(back) + sum(info_counts) == 100, err
    # nothing else, and few lines
    assert len(err) == written + len(counts) + 1 + len(back) + len(info_counts) < 20, err


def test_a_line_its_caller_logs_once_per_kind_always_passes(setup):
    """The inbox logs its first reject of each kind once (one template, the kind its
    argument): each kind's line is written, none is counted as a repeat of another."""
    lg, h, clock, f = setup
    for kind in ("shape", "range", "type"):
        lg.warning("s2m: rejected a message (%s)", kind, extra={lograte.ONCE_ATTR: True})
    lg.warning("s2m: rejected a message (%s)", "nonfinite")  # without it: a repeat
    lg.warning("s2m: rejected a message (%s)", "size")
    assert [x.split("(")[1] for x in h.lines] == ["shape)", "range)", "type)", "nonfinite)"]
