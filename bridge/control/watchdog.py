"""Watchdog on message arrival (pure: times in, a verdict out).

It watches the gap since the last *arrival*, not the messages' age: under a 250 ms delay
messages are old but still arrive every few milliseconds, and that is healthy.
"""

from __future__ import annotations


class ArrivalWatchdog:
    """`step(now, last_arrival, render_through)` returns the output scale in [0, 1].

    Silent once no message has arrived for `timeout_ns` (and, before the first message,
    always): `tripped` is set, `events` counts the trips. The scale then holds for
    `render_ns` more (`rendering_through`: the master keeps rendering its local model, which
    is what model mediation is for), then ramps down to 0 over `ramp_ns`. When messages
    arrive again the scale ramps back up over `resume_ns`.

    The scale ramps down at the timeout, with no render-through, when `render_through` is
    False (the caller has no local model to render: direct force reflection renders the
    last f_e, a force that does not depend on the handle's position) or `last_arrival_ns`
    is None after the first message (the network side is gone: nothing will arrive). A
    render-through that was going on ends there and then. With `render_ns` 0 (the default)
    the watchdog is the plain timeout-then-ramp one.
    """

    __slots__ = (
        "timeout_ns",
        "ramp_ns",
        "resume_ns",
        "render_ns",
        "scale",
        "tripped",
        "rendering_through",
        "events",
        "_t_last",
        "_seen",
    )

    def __init__(self, timeout_ns: int, ramp_ns: int, resume_ns: int, render_ns: int = 0) -> None:
        if timeout_ns <= 0 or ramp_ns <= 0 or resume_ns <= 0:
            raise ValueError("watchdog times must be > 0")
        if render_ns < 0:
            raise ValueError("the watchdog's render-through time must be >= 0")
        self.timeout_ns, self.ramp_ns, self.resume_ns = timeout_ns, ramp_ns, resume_ns
        self.render_ns = render_ns
        self.scale = 0.0
        self.tripped = False
        self.rendering_through = False
        """Silent, and the scale holds (it has not started ramping down)."""
        self.events = 0
        self._t_last: int | None = None
        self._seen = False

    @property
    def seen(self) -> bool:
        """Whether a message has ever arrived (before the first, nothing is rendered and
        the watchdog does not trip: there is nothing to fail from)."""
        return self._seen

    def step(self, now_ns: int, last_arrival_ns: int | None, render_through: bool = True) -> float:
        dt = 0 if self._t_last is None else now_ns - self._t_last
        self._t_last = now_ns
        silent = last_arrival_ns is None or now_ns - last_arrival_ns > self.timeout_ns
        if silent:
            trips = self._seen and not self.tripped
            if trips:
                self.events += 1
            self.tripped = self._seen
            # the scale holds from the trip on, while the silence is within render_ns of
            # the timeout and the caller may render through; a ramp that has begun goes on
            self.rendering_through = (
                (trips or self.rendering_through)
                and render_through
                and last_arrival_ns is not None
                and now_ns - last_arrival_ns <= self.timeout_ns + self.render_ns
            )
            if not self.rendering_through:
                self.scale = max(0.0, self.scale - dt / self.ramp_ns)
        else:
            if not self._seen:
                self._seen = True
                self.scale = 1.0  # nothing was rendered before the first message anyway
            self.tripped = False
            self.rendering_through = False
            self.scale = min(1.0, self.scale + dt / self.resume_ns)
        return self.scale
