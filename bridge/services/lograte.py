"""Rate limiting of repeating log lines: a loaded machine must not also flood the terminal.

`RepeatFilter` is a `logging.Filter` for a handler. The first record of a message (per
logger) passes at once and opens a window (`DEFAULT_WINDOW_S`); repeats of that message
inside the window are counted, not written. When the window has closed, one line says how
many there were,

    ... 240 more in 5 s: slave silent for %g ms: ramping the force to zero over %g ms

and the next repeat passes and opens a new window. So a flood of one message costs two lines
per window, and nothing is dropped without a count. The count comes out at the first log
call (of any logger through the handler) after the window has closed, or at the latest when
the process exits (`atexit`; then it may come after the process's last line): no timer
thread, so a real-time process that logs gets no extra thread from this.

What counts as a repeat: for WARNING and above, the same template (the record's `msg`
before formatting: "heartbeat 612 ms old" and "heartbeat 640 ms old" are one condition);
for INFO, the same message with the same arguments ("paired with slave 3f2a" eleven times
while a pair flaps under load), so an INFO line that says something new ("paired with
slave 77c1", "link settings changed: ...") always passes, as every one-off line does. DEBUG
(`-v`) is not limited. Different messages, and the same message from different loggers, are
independent.

`limit_repeats(handler)` installs one on a handler (the services' stderr handler,
`bridge.services.common.setup_logging`; the servo's pipe handler,
`bridge.services.servo_entry.servo_main`), so every logger that reaches the handler benefits.
"""

from __future__ import annotations

import atexit
import logging
import math
import threading
import time
import weakref
from collections.abc import Callable

DEFAULT_WINDOW_S = 5.0
"""How long repeats of a template are counted after one passed."""
MAX_TEMPLATES = 1024
"""Windows kept at most; past it, closed windows are dropped, and a new template that finds
the table full of open ones passes uncounted (a message built with an f-string is a new
template each time: it must not grow the table without bound)."""
SUMMARY_ATTR = "ammt_repeat_summary"
"""Set on the summary records, which the filter itself always lets through."""


class _Window:
    __slots__ = ("args", "end", "level", "lineno", "pathname", "start", "suppressed")

    def __init__(self, start: float, end: float, args: object) -> None:
        self.start = start
        self.end = end
        self.args = args  # None: counted by template; else the arguments of the message
        self.suppressed = 0
        self.level = logging.WARNING
        self.pathname = ""
        self.lineno = 0


def _seconds(s: float) -> str:
    return f"{round(s, 1):g}"


def _text(msg: object, args: object) -> str:
    """The template (args None), else the message as its record formatted it."""
    text = str(msg)
    if args:
        try:
            text = text % args
        except (TypeError, ValueError, KeyError):  # as logging would fail: the template
            pass
    return text


ONCE_ATTR = "logged_once"
"""A record with this attribute true (`log.warning(..., extra={"logged_once": True})`) is
one its caller logs once per kind already (the inbox's first reject of each kind): it
always passes, so that distinct kinds of one template are not counted as repeats."""


class RepeatFilter(logging.Filter):
    """Lets the first record of each (logger, message) through, counts its repeats for
    `window_s` seconds, then writes one "... N more in W s: <message>" line (see the module
    docstring): records at `template_level` and above are the same message when their
    template is, records from `level` up to it when their formatted text is; records below
    `level` pass. Thread-safe; `clock` (seconds, monotonic) is injectable for tests; `emit`
    receives the summary records (`limit_repeats` sets the handler's `handle`; without one
    they go to the logger they came from)."""

    def __init__(
        self,
        window_s: float = DEFAULT_WINDOW_S,
        *,
        level: int = logging.INFO,
        template_level: int = logging.WARNING,
        clock: Callable[[], float] = time.monotonic,
        emit: Callable[[logging.LogRecord], object] | None = None,
    ) -> None:
        super().__init__()
        if not (math.isfinite(window_s) and window_s > 0):
            raise ValueError(f"window_s must be a finite number of seconds > 0, got {window_s}")
        self.window_s = float(window_s)
        self.level = level
        self.template_level = template_level
        self.clock = clock
        self.emit = emit
        self.suppressed = 0
        """Records held back so far (each one is in a summary line, written or pending)."""
        self._lock = threading.Lock()
        self._windows: dict[tuple[object, ...], _Window] = {}
        # the earliest end of a window that holds repeats: one comparison per call until then
        self._due = math.inf
        _LIVE.add(self)

    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, SUMMARY_ATTR, False) or getattr(record, ONCE_ATTR, False):
            return True
        now = self.clock()
        if record.levelno < self.level:
            if now >= self._due:  # an unlocked read: rechecked under the lock
                self._write(self._take(now, closed_only=True))
            return True
        by_template = record.levelno >= self.template_level
        args = None if by_template else (record.args or ())
        key = (record.name, record.msg) if by_template else (record.name, record.msg, args)
        try:
            hash(key)
        except TypeError:  # an unhashable msg or argument (a dict, a list): not limited
            return True
        with self._lock:
            summaries = self._take_locked(now, closed_only=True) if now >= self._due else []
            w = self._windows.get(key)
            if w is None or now >= w.end:
                if len(self._windows) >= MAX_TEMPLATES:
                    self._prune_locked(now)
                if len(self._windows) < MAX_TEMPLATES:  # else: too many to count, passes
                    self._windows[key] = _Window(now, now + self.window_s, args)
                passes = True
            else:
                w.suppressed += 1
                # the summary at the level of the worst repeat it counts
                w.level = record.levelno if w.suppressed == 1 else max(w.level, record.levelno)
                w.pathname, w.lineno = record.pathname, record.lineno
                self.suppressed += 1
                self._due = min(self._due, w.end)
                passes = False
        # the summary of the window that closed goes before the record that opens the next
        self._write(summaries)
        return passes

    def flush(self) -> None:
        """Write the summary of every window holding repeats now, closed or not (at exit:
        "... 12 more in 2.3 s: ..."); their windows stay open, their counts restart."""
        self._write(self._take(self.clock(), closed_only=False))

    def _take(self, now: float, closed_only: bool) -> list[logging.LogRecord]:
        with self._lock:
            return self._take_locked(now, closed_only)

    def _take_locked(self, now: float, closed_only: bool) -> list[logging.LogRecord]:
        out = []
        due = math.inf
        for key, w in list(self._windows.items()):
            closed = now >= w.end
            if w.suppressed and (closed or not closed_only):
                span = self.window_s if closed else now - w.start
                rec = logging.LogRecord(
                    str(key[0]),
                    w.level,
                    w.pathname,
                    w.lineno,
                    "... %d more in %s s: %s",
                    (w.suppressed, _seconds(span), _text(key[1], w.args)),
                    None,
                )
                setattr(rec, SUMMARY_ATTR, True)
                out.append(rec)
                w.suppressed = 0
            if closed:
                del self._windows[key]
            elif w.suppressed:
                due = min(due, w.end)
        self._due = due
        return out

    def _prune_locked(self, now: float) -> None:
        for key, w in list(self._windows.items()):
            if now >= w.end and not w.suppressed:
                del self._windows[key]

    def _write(self, records: list[logging.LogRecord]) -> None:
        for rec in records:
            if self.emit is not None:
                self.emit(rec)
            else:
                logging.getLogger(rec.name).handle(rec)


def limit_repeats(
    handler: logging.Handler,
    window_s: float = DEFAULT_WINDOW_S,
    *,
    level: int = logging.INFO,
    template_level: int = logging.WARNING,
    clock: Callable[[], float] = time.monotonic,
) -> logging.Handler:
    """`handler` with a `RepeatFilter` whose summaries it writes (one filter only: a
    second call leaves the first as it is); returns the handler, so a set-up line can wrap
    it."""
    if not any(isinstance(f, RepeatFilter) for f in handler.filters):
        handler.addFilter(
            RepeatFilter(
                window_s,
                level=level,
                template_level=template_level,
                clock=clock,
                emit=handler.handle,
            )
        )
    return handler


_LIVE: weakref.WeakSet[RepeatFilter] = weakref.WeakSet()


@atexit.register
def _flush_at_exit() -> None:
    # registered after `logging`'s own atexit hook, so it runs first: the handlers are
    # still open (atexit runs in reverse order)
    for f in list(_LIVE):
        try:
            f.flush()
        except Exception:  # noqa: BLE001 - a closed stream at exit: nothing more to say
            pass
