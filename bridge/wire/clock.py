"""One clock abstraction: monotonic integer nanoseconds, wall or virtual.

Loops, the delay line and the link shim read time only through a `Clock`, so a run on a
`VirtualClock` is bit-reproducible.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now_ns(self) -> int: ...


class WallClock:
    """`time.monotonic_ns`, for the services."""

    def now_ns(self) -> int:
        return time.monotonic_ns()


class VirtualClock:
    """Time that moves only when the simulator advances it."""

    def __init__(self, start_ns: int = 0) -> None:
        self._t = int(start_ns)

    def now_ns(self) -> int:
        return self._t

    def advance_to(self, t_ns: int) -> None:
        if t_ns < self._t:
            raise ValueError(f"virtual time cannot go back: {t_ns} < {self._t}")
        self._t = int(t_ns)
