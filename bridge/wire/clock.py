"""One clock abstraction: monotonic integer nanoseconds, wall or virtual.

The simulator's delay lines and the link shim take the time as an argument and the receive
inbox reads it through a `Clock`, so a run on virtual time is bit-reproducible. The services'
wall-clock loop (`bridge.services.loop.PeriodicLoop`) reads `time.monotonic_ns` itself: it
must also sleep until the next period.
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
