"""The master loop's real per-tick work without a network: simulated device, controller,
message encoding and, optionally, the records the service writes. Shared by the benchmarks
that time the loop."""

from __future__ import annotations

import math
import time

from bridge.control.master import MasterController
from bridge.control.params import ControlParams
from bridge.control.station import MasterTick
from bridge.logs.session import SessionLog
from bridge.logs.writer import Recorder
from bridge.services.loop import PeriodicLoop
from sim_backends.drivers import SimHapticStation


def run_master_loop(
    rate_hz: float,
    seconds: float,
    record: Recorder | None = None,
    work: list[int] | None = None,
    spin_us: float | None = None,
) -> PeriodicLoop:
    """Run for `seconds`; returns the loop (its lateness samples and stats). `work`, when
    given, collects each tick's time from wake-up to the end of its work (ns). The loop
    spins as the master service's does (`[master] spin_us`) unless `spin_us` is given."""
    station = SimHapticStation("press")
    ctrl = MasterController(ControlParams(), 1.0 / rate_hz)
    slog = SessionLog(record, "master") if record else None
    from bridge.services.config import MasterLoopConfig

    loop = PeriodicLoop(rate_hz, spin_us=MasterLoopConfig().spin_us if spin_us is None else spin_us)
    station.open()
    station.enable_force(True)
    t_end = time.monotonic_ns() + int(seconds * 1e9)
    while True:
        now = loop.wait()
        if now > t_end:
            break
        station.poll(now)
        p, v = station.position(), station.velocity()
        station.set_force(ctrl.step(p, v, None))
        out = ctrl.message(now)
        payload = out.to_wire()
        if slog is not None:
            slog.tx("/m2s/state", now, payload, out.seq)
            slog.tick(
                "/master/tick",
                MasterTick(
                    now,
                    p,
                    v,
                    -1,
                    -1,
                    1.0,
                    ctrl.f_m,
                    ctrl.f_md,
                    math.nan,
                    int(ctrl.mode),
                    0,
                    False,
                    0.0,
                    0.0,
                    0.0,
                ),
            )
        if work is not None:
            work.append(time.monotonic_ns() - now)
    return loop
