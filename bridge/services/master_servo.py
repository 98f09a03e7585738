"""The master's haptic loop in the servo process (`MasterServo`), and what it shares with
the network process: its status record and its ring row (the `MasterTick` and
`MasterRowExtras`), generated into shared memory by `bridge.services.shm`."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from bridge.control.station import MasterTick
from bridge.services.servo_proc import (
    EXTRAS_EVERY_NS,
    RUNNING,
    STATUS_EVERY,
    NetworkView,
    ServoRole,
    ServoSpec,
    log,
)
from bridge.services.shm import Channel, Layout
from bridge.services.stall import End
from bridge.wire.messages import SlaveToMaster


@dataclasses.dataclass
class MasterServoStatus:
    """The master servo's live figures, for status queries (written every `STATUS_EVERY`
    ticks)."""

    state: int
    f_m: float
    """The rendered force, scaled by the watchdog."""
    f_md: float
    k_md: float
    mode: int
    seq: int
    tripped: bool
    events: int
    scale: float
    stale: int
    model_updates: int
    task_done: bool
    forces_enabled: bool
    t0_ns: int
    ticks: int
    overruns: int
    dropped: int
    """Rows the ring had no room for (the network process stalled longer than it holds)."""
    net_stalls: int
    """The network process's stalls so far (`bridge.services.stall`)."""


@dataclasses.dataclass(slots=True)
class MasterRowExtras:
    """What a master ring row carries besides its `MasterTick`."""

    x_m: float
    f_e: float
    x_s: float
    slave_mode: int
    lateness_ns: int
    overruns: int
    record: bool
    """This period is one of the series' rows (`record_rate_hz`)."""
    sent_seq: int
    """The sequence number of this period's message (0: none)."""
    peer_silent: bool
    """The arrival watchdog's verdict: the peer silent longer than its timeout."""


def master_layout() -> Layout:
    return Layout(SlaveToMaster, MasterServoStatus, (MasterTick, MasterRowExtras))


class MasterServo(ServoRole):
    """The master's haptic loop (the only one): the device, `MasterStation.tick` (the
    control laws of `bridge.control`, as the simulator runs them), the `PeriodicLoop`, and
    the arrival watchdog through `MasterForceGate` (render-through, then the ramp)."""

    def __init__(self, spec: ServoSpec, ch: Channel, wake_fd: int, stop: dict) -> None:
        from bridge.control.station import MasterStation
        from bridge.control.tasks import TASKS
        from bridge.services.loop import PeriodicLoop
        from bridge.wire.units import F_TARGET

        super().__init__(spec, ch, wake_fd, stop)
        cfg = self.cfg
        m = cfg.master
        self.send_every = max(1, int(round(m.rate_hz / m.m2s_rate_hz)))
        self.loop = PeriodicLoop(m.rate_hz, spin_us=m.spin_us, run_stats=False)
        self.station = MasterStation(
            cfg.control, 1.0 / m.rate_hz, boot=spec.boot, send_every=self.send_every
        )
        self.wd = cfg.watchdog.make()
        f_target = TASKS[cfg.sim.task]().f_target if cfg.sim.task in TASKS else F_TARGET
        limits = cfg.limits.make(f_target, (0.0, 0.0, 0.0), cfg.control.normal)
        self.station.ctrl.set_limits(limits)
        self.task_done = False
        self.forces_enabled = True
        self.net_stalls = 0

    layout = staticmethod(master_layout)

    def write_status(self, state: int) -> None:
        c, wd = self.station.ctrl, self.wd
        self.ch.status.write(
            MasterServoStatus(
                state,
                c.f_m * wd.scale,
                c.f_md,
                c.model.k,
                int(c.mode),
                c.seq,
                wd.tripped,
                wd.events,
                wd.scale,
                c.rejected_stale,
                len(self.station.jumps),
                self.task_done,
                self.forces_enabled,
                self.t0_ns,
                self.loop.ticks,
                self.loop.overruns,
                self.ch.ring.dropped,
                self.net_stalls,
            )
        )

    safe_state = "forces off"

    def open_devices(self) -> list[Any]:
        return [self.spec.make_device()]

    def loop_config(self) -> Any:
        return self.cfg.master

    def start(self, devices: list[Any]) -> None:
        devices[0].enable_force(True)

    def make_safe(self, devices: list[Any]) -> None:
        device = devices[0]
        try:
            device.set_force((0.0, 0.0, 0.0))
        finally:  # forces off even when the device refused the zero
            device.enable_force(False)

    def _loop(self, device: Any) -> End:
        from bridge.control.params import along
        from bridge.control.tasks import NO_PHASE, ForceDisplay, TaskProgress
        from bridge.services.loop import MasterForceGate

        cfg = self.cfg
        st, wd, loop, ch = self.station, self.wd, self.loop, self.ch
        ctrl = st.ctrl
        normal = cfg.control.normal
        rec_every = max(1, int(round(cfg.master.rate_hz / cfg.master.record_rate_hz)))
        show = device.show if isinstance(device, ForceDisplay) else None
        progress = device if isinstance(device, TaskProgress) else None
        dur_ns = int(cfg.master.duration_s * 1e9)
        ring = ch.ring
        push, wake, row = ring.push, self.wake_fd, ch.row.values
        f_e = x_s = 0.0
        slave_mode = 0
        net = self.net = NetworkView(self, "ramping the force to zero")
        gate = MasterForceGate(
            wd,
            cfg.watchdog.timeout_ms,
            cfg.watchdog.ramp_ms,
            cfg.watchdog.resume_ms,
            log,
            local_model=ctrl.local_model,
        )
        stalls = net.stalls
        t_done = None
        t_extras = 0
        i = 0
        t0 = None
        while True:
            now = loop.wait()
            if t0 is None:
                t0 = self.t0_ns = now
            device.poll(now)
            why, msg, arrival = net.poll(i, now)
            if why is not None:
                return why
            self.net_stalls = stalls.count + (stalls.stalled_since is not None)
            if msg is not None:
                f_e, slave_mode = msg.f_e, msg.slave_mode
                x_s = along(normal, msg.x_s)
                if show is not None:
                    show(msg.f_e)
            scale = gate.scale(
                now,
                net.last_heard(),
                device.forces_enabled,
                net.cut_off,
            )
            self.forces_enabled = not gate.forces_off
            phase, window = (
                (int(progress.phase), bool(progress.in_task_window))
                if progress is not None
                else (NO_PHASE, False)
            )
            tk = st.tick(
                now,
                device.position(),
                device.velocity(),
                msg,
                scale,
                phase,
                window,
                arrival_ns=arrival or None,
            )
            device.set_force(st.force)
            out = st.sent
            payload = out.to_wire() if out is not None else b""
            push(
                row(
                    tk,
                    MasterRowExtras(
                        ctrl.x_m,
                        f_e,
                        x_s,
                        slave_mode,
                        loop.lateness_ns[-1],
                        loop.overruns,
                        i % rec_every == 0,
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
                    pass  # the network is behind (it drains all rows) or gone
            if i % STATUS_EVERY == 0:
                self.write_status(RUNNING)
            if now - t_extras >= EXTRAS_EVERY_NS:
                t_extras = now
                self._write_extras()
            i += 1
            gone = net.gone(safe=wd.scale == 0.0)
            if gone is not None:
                return gone
            if dur_ns and now - t0 >= dur_ns:
                return End("task", "duration reached")
            if progress is not None and progress.done:
                self.task_done = True
                t_done = t_done or now
                if cfg.master.stop_when_done and now - t_done > 500_000_000:
                    return End("task", "the simulated operator is done")
