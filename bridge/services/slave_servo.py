"""The slave's control loop in the servo process (`SlaveServo`), and what it shares with
the network process: its status record and its ring row (the `SlaveTick` and
`SlaveRowExtras`), generated into shared memory by `bridge.services.shm`."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from bridge.control.station import SlaveTick
from bridge.services.servo_proc import (
    EXTRAS_EVERY_NS,
    RUNNING,
    STATUS_EVERY,
    NetworkView,
    ServoRole,
    ServoSpec,
)
from bridge.services.shm import Channel, Layout
from bridge.services.stall import End
from bridge.wire.messages import MasterToSlave
from devices.interfaces import SlaveReadings


@dataclasses.dataclass
class SlaveServoStatus:
    """The slave servo's live figures, for status queries (written every `STATUS_EVERY`
    ticks)."""

    state: int
    f_e: float
    k: float
    segment: int
    episode: int
    holding: bool
    mode: int
    seq: int
    tripped: bool
    events: int
    scale: float
    stale: int
    t0_ns: int
    ticks: int
    overruns: int
    dropped: int
    """Rows the ring had no room for (the network process stalled longer than it holds)."""
    net_stalls: int
    """The network process's stalls so far (`bridge.services.stall`)."""


@dataclasses.dataclass(slots=True)
class SlaveRowExtras:
    """What a slave ring row carries besides its `SlaveTick`."""

    lateness_ns: int
    overruns: int
    sent_seq: int
    """The sequence number of this period's message (0: none)."""
    peer_silent: bool
    """The arrival watchdog's verdict: the peer silent longer than its timeout."""


def slave_layout() -> Layout:
    return Layout(MasterToSlave, SlaveServoStatus, (SlaveTick, SlaveRowExtras))


class SlaveServo(ServoRole):
    """The slave's control loop (the only one): the robot and its force sensor,
    `SlaveStation.tick` (as the simulator runs it), the `PeriodicLoop` at the robot's rate
    and the arrival watchdog (silence: the robot holds); telemetry and the log lines about
    the master's silence stay in the network process."""

    def __init__(self, spec: ServoSpec, ch: Channel, wake_fd: int, stop: dict) -> None:
        from bridge.control.station import SlaveStation
        from bridge.control.tasks import TASKS
        from bridge.services.loop import PeriodicLoop
        from bridge.wire.units import F_TARGET

        super().__init__(spec, ch, wake_fd, stop)
        cfg = self.cfg
        sl = cfg.slave
        self.loop = PeriodicLoop(sl.rate_hz, spin_us=sl.spin_us, run_stats=False)
        self.station = SlaveStation(cfg.control, 1.0 / sl.rate_hz, boot=spec.boot)
        self.wd = cfg.watchdog.make()
        self.f_target = TASKS[cfg.sim.task]().f_target if cfg.sim.task in TASKS else F_TARGET
        self.net_stalls = 0

    layout = staticmethod(slave_layout)

    def write_status(self, state: int) -> None:
        c, wd = self.station.ctrl, self.wd
        self.ch.status.write(
            SlaveServoStatus(
                state,
                c.f_e,
                c.k,
                c.segment,
                c.episode,
                self.station.holding,
                int(c.mode),
                c.seq,
                wd.tripped,
                wd.events,
                wd.scale,
                c.rejected_stale,
                self.t0_ns,
                self.loop.ticks,
                self.loop.overruns,
                self.ch.ring.dropped,
                self.net_stalls,
            )
        )

    safe_state = "the robot holds"

    def open_devices(self) -> list[Any]:
        return list(self.spec.make_device())  # the robot, then its sensor

    def loop_config(self) -> Any:
        return self.cfg.slave

    def make_safe(self, devices: list[Any]) -> None:
        devices[0].hold()

    def _loop(self, robot: Any, sensor: Any) -> End:
        from bridge.control.params import along

        cfg = self.cfg
        st, wd, loop, ch = self.station, self.wd, self.loop, self.ch
        ctrl = st.ctrl
        n = cfg.control.normal
        dur_ns = int(cfg.slave.duration_s * 1e9)
        push, wake, row = ch.ring.push, self.wake_fd, ch.row.values
        net = self.net = NetworkView(self, "holding position")
        readings = SlaveReadings(robot, sensor)
        t_extras = 0
        i = 0
        t0 = None
        while True:
            now = loop.wait()
            if t0 is None:
                t0 = self.t0_ns = now
            robot.poll(now)
            sensor.poll(now)
            if i == 0:  # the workspace box is around where the robot starts
                p0 = robot.position()
                ctrl.set_limits(cfg.limits.make(self.f_target, p0, n), p0)
            why, msg, arrival = net.poll(i, now)
            if why is not None:
                return why
            self.net_stalls = net.stalls.count + (net.stalls.stalled_since is not None)
            wd.step(now, net.last_heard())
            was_holding = st.holding
            p_s, f, fresh = readings()
            tk = st.tick(
                now,
                p_s,
                along(n, f),
                msg,
                master_silent=wd.tripped,
                arrival_ns=arrival or None,
                fresh=fresh,
            )
            if tk.holding:
                if not was_holding:
                    robot.hold()
            else:
                robot.command(tk.x_sd)
            out = st.sent
            payload = out.to_wire() if out is not None else b""
            push(
                row(
                    tk,
                    SlaveRowExtras(
                        loop.lateness_ns[-1],
                        loop.overruns,
                        out.seq if out is not None else 0,
                        wd.tripped,
                    ),
                ),
                payload,
            )
            if payload:
                try:
                    os.write(wake, b"\0")
                except (BlockingIOError, BrokenPipeError):
                    pass
            if i % STATUS_EVERY == 0:
                self.write_status(RUNNING)
            if now - t_extras >= EXTRAS_EVERY_NS:
                t_extras = now
                self._write_extras()
            i += 1
            # safe: holding, or never commanded (a watchdog that never heard a master does
            # not trip, and such a servo, its network process killed, ran on orphaned at
            # SCHED_FIFO for over an hour); `make_safe` holds the robot on the way out
            gone = net.gone(safe=wd.tripped or tk.holding or not wd.seen)
            if gone is not None:
                return gone
            if dur_ns and now - t0 >= dur_ns:
                return End("task", "duration reached")
