"""A sibling process's liveness, as one service process sees the other (the servo sees the
network process's heartbeat, the network process sees the servo's ticks): a stall is
silence, never a reason to end the run, until it lasts longer than a configured bound.

`StallWatch` is pure (time in, verdict out) so both processes and the tests use the same
rules."""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

STALLS_KEPT = 32
"""The newest stalls kept with their times (the count and the longest cover all of them)."""
PAIR_LOSS_NS = 500_000_000
"""A silence of the peer that lasts this long past the watchdog's timeout is a pair loss:
the master asks the slave to pair again (`MasterService._repair`), the services' final
lines count it and `ammt demo` fails. A shorter one is a watchdog event only: the master
renders its model through it (`[watchdog] render_ms`), the slave holds, and a suite on
both cores of a 2-core machine has them (50-100 ms, several a run)."""


@dataclasses.dataclass
class End:
    """Why a run ended. `kind`: "stop" (the operator: a signal, `ammt ... stop`), "task"
    (the task's end: duration reached, the simulated operator done), "stall" (a sibling
    silent past the bound), "gone" (a sibling process died), "device" (a device fault).
    Only "stop" and "task" are a clean end (exit 0)."""

    kind: str
    why: str

    CLEAN = ("stop", "task")

    @property
    def clean(self) -> bool:
        return self.kind in self.CLEAN

    @property
    def exit_code(self) -> int:
        return 0 if self.clean else 1


class StallWatch:
    """`step(now_ns, progress_ns)`: `progress_ns` is when the watched process last showed
    progress. It is stalled once that is more than `silent_ns` ago (logged once, at
    WARNING), back when it progresses again (the stall's length logged and recorded), and
    `step` returns True once a stall is longer than `limit_ns` (the caller ends the run,
    naming `describe()`)."""

    def __init__(self, what: str, silent_ns: int, limit_ns: int, log: Any = None) -> None:
        if silent_ns <= 0 or limit_ns < silent_ns:
            raise ValueError("need 0 < silent_ns <= limit_ns")
        self.what = what
        self.silent_ns, self.limit_ns = silent_ns, limit_ns
        self.log = log or logging.getLogger("ammt.stall")
        self.t0_ns: int | None = None
        self.stalled_since: int | None = None
        """When the current stall began (the last progress), None when not stalled."""
        self.count = 0
        self.longest_s = 0.0
        self.recent: list[tuple[float, float]] = []
        """(start from the first step, length) of the newest `STALLS_KEPT` stalls, s."""

    def step(self, now_ns: int, progress_ns: int) -> bool:
        if self.t0_ns is None:
            self.t0_ns = now_ns
        quiet = now_ns - progress_ns
        if self.stalled_since is None:
            if quiet > self.silent_ns:
                self.stalled_since = progress_ns
                self.log.warning(
                    "the %s is stalled (%.0f ms without progress): failing safe",
                    self.what,
                    quiet / 1e6,
                )
        elif quiet <= self.silent_ns:
            self._record(progress_ns)
            self.log.warning(
                "the %s is back after a %.2f s stall: resuming", self.what, self.recent[-1][1]
            )
        return self.stalled_since is not None and quiet > self.limit_ns

    def _record(self, progress_ns: int) -> None:
        assert self.stalled_since is not None and self.t0_ns is not None
        d = (progress_ns - self.stalled_since) * 1e-9
        self.count += 1
        self.longest_s = max(self.longest_s, d)
        self.recent.append((round((self.stalled_since - self.t0_ns) * 1e-9, 3), round(d, 3)))
        del self.recent[:-STALLS_KEPT]
        self.stalled_since = None

    def current_s(self, now_ns: int) -> float:
        """How long the current stall has lasted (0 when none)."""
        return 0.0 if self.stalled_since is None else (now_ns - self.stalled_since) * 1e-9

    def describe(self, now_ns: int) -> str:
        """The line that names a stall past the bound."""
        return (
            f"the {self.what} was stalled for {self.current_s(now_ns):.1f} s, longer than "
            f"[watchdog] stall_limit_s = {self.limit_ns * 1e-9:g}"
        )

    def report(self, now_ns: int | None = None) -> dict[str, Any]:
        out: dict[str, Any] = {
            "count": self.count,
            "longest_s": round(self.longest_s, 3),
            "recent": [list(r) for r in self.recent],
        }
        if now_ns is not None and self.stalled_since is not None:
            out["current_s"] = round(self.current_s(now_ns), 3)
        return out


class PeerLosses:
    """The pair's losses as one side's rows show them: `step(t_ns, silent)` each period,
    `silent` the arrival watchdog's verdict (the peer silent longer than its timeout). A
    silence counts from the first period the peer was heard (before that the pair is still
    forming) until it is heard again; one of at least `min_ns` is a loss (`count`,
    `recent`), a shorter one a `blip`; one still open at the end is `open_s`."""

    def __init__(self, min_ns: int = PAIR_LOSS_NS) -> None:
        self.min_ns = min_ns
        self.blips = 0
        self.t0_ns: int | None = None
        self.heard = False
        self.since_ns: int | None = None
        self.last_ns = 0
        self.count = 0
        self.longest_s = 0.0
        self.recent: list[tuple[float, float]] = []
        """(start from the first period heard, length) of the newest `STALLS_KEPT`, s."""

    def step(self, t_ns: int, silent: bool) -> None:
        self.last_ns = t_ns
        if not self.heard:
            if not silent:
                self.heard, self.t0_ns = True, t_ns
            return
        if silent:
            if self.since_ns is None:
                self.since_ns = t_ns
        elif self.since_ns is not None:
            assert self.t0_ns is not None
            d = (t_ns - self.since_ns) * 1e-9
            if t_ns - self.since_ns < self.min_ns:
                self.blips += 1
                self.since_ns = None
                return
            self.count += 1
            self.longest_s = max(self.longest_s, d)
            self.recent.append((round((self.since_ns - self.t0_ns) * 1e-9, 3), round(d, 3)))
            del self.recent[:-STALLS_KEPT]
            self.since_ns = None

    @property
    def open_s(self) -> float:
        """How long the loss still open at the last period has lasted (0: none, or a
        silence shorter than a loss)."""
        if self.since_ns is None or self.last_ns - self.since_ns < self.min_ns:
            return 0.0
        return (self.last_ns - self.since_ns) * 1e-9

    def report(self) -> dict[str, Any]:
        return {
            "blips": self.blips,
            "count": self.count,
            "longest_s": round(self.longest_s, 3),
            "recent": [list(r) for r in self.recent],
            "open_s": round(self.open_s, 3),
        }
