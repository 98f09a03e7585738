"""Watchdog on message arrival (pure: times in, a verdict out).

It watches the gap since the last *arrival*, not the messages' age: under a 250 ms delay
messages are old but still arrive every few milliseconds, and that is healthy.
"""

from __future__ import annotations


class ArrivalWatchdog:
    """`step(now, last_arrival)` returns the output scale in [0, 1].

    Silent once no message has arrived for `timeout_ns` (and, before the first message,
    always): the scale ramps down to 0 over `ramp_ns`. When messages arrive again the scale
    ramps back up over `resume_ns`. `events` counts trips; `tripped` is the current state.
    """

    __slots__ = (
        "timeout_ns",
        "ramp_ns",
        "resume_ns",
        "scale",
        "tripped",
        "events",
        "_t_last",
        "_seen",
    )

    def __init__(self, timeout_ns: int, ramp_ns: int, resume_ns: int) -> None:
        if timeout_ns <= 0 or ramp_ns <= 0 or resume_ns <= 0:
            raise ValueError("watchdog times must be > 0")
        self.timeout_ns, self.ramp_ns, self.resume_ns = timeout_ns, ramp_ns, resume_ns
        self.scale = 0.0
        self.tripped = False
        self.events = 0
        self._t_last: int | None = None
        self._seen = False

    def step(self, now_ns: int, last_arrival_ns: int | None) -> float:
        dt = 0 if self._t_last is None else now_ns - self._t_last
        self._t_last = now_ns
        silent = last_arrival_ns is None or now_ns - last_arrival_ns > self.timeout_ns
        if silent:
            if self._seen and not self.tripped:
                self.events += 1
            self.tripped = self._seen
            self.scale = max(0.0, self.scale - dt / self.ramp_ns)
        else:
            if not self._seen:
                self._seen = True
                self.scale = 1.0  # nothing was rendered before the first message anyway
            self.tripped = False
            self.scale = min(1.0, self.scale + dt / self.resume_ns)
        return self.scale
