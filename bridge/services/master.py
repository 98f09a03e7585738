"""The master service: the haptic loop on the wall clock, talking to the slave over Zenoh.

Each period: poll the device, take the newest slave message, step `MasterController` (the
simulator's object, unchanged), scale its force by the arrival watchdog, render, and every
m2s period send the state to the slave through the egress link shim.

`[master] isolation`: "process" (default) runs that loop in a servo process of its own
(`bridge.services.servo`); this process keeps Zenoh, the inbox, pairing, the clock
estimate, the link shim, signing, the recorder, status queries and the summary, and gets
each period's record and message through shared memory. "thread" runs the loop here, in a
thread beside those (the loop before issue 14).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bridge.control.metrics import compute_metrics
from bridge.control.params import along
from bridge.control.station import MasterStation
from bridge.control.tasks import NO_PHASE, TASKS, ForceDisplay, TaskProgress
from bridge.net.endpoint import Endpoint
from bridge.net.pairing import PairingError, PairRequest, request_pairing, wait_paired
from bridge.net.transport import TransportError
from bridge.services.common import ServiceBase
from bridge.services.config import MasterServiceConfig
from bridge.services.loop import MasterForceGate
from bridge.services.servo import FINISHED, STATE_NAMES, LoopView, Servo, ServoError
from bridge.services.spool import RowSpool
from bridge.wire.messages import SlaveToMaster
from bridge.wire.units import F_TARGET
from devices.interfaces import HapticDevice

log = logging.getLogger("ammt.master")

COLUMNS = (
    "t_s",
    "x_m",
    "f_m",
    "f_md",
    "k_md",
    "x_ref",
    "E_m",
    "master_mode",
    "phase",
    "window",
    "watchdog_scale",
    "f_e",
    "x_s",
    "slave_mode",
)


class MasterService(ServiceBase):
    role = "master"
    rx_topic = "/s2m/state"
    tx_topic = "/m2s/state"
    tick_topic = "/master/tick"

    def __init__(
        self,
        cfg: MasterServiceConfig,
        make_device: Callable[[], HapticDevice],
        out: Path | None = None,
        log_path: Path | None = None,
    ) -> None:
        """`make_device` builds the (unopened) haptic device; the app's registry knows which
        (`bridge.app.registry.make_haptic`)."""
        self.make_device = make_device
        self._done = threading.Event()
        super().__init__(
            cfg,
            out,
            log_path,
            cfg.master.rate_hz,
            MasterStation,
            SlaveToMaster,
            spin_us=cfg.master.spin_us,
            send_every=max(1, int(round(cfg.master.rate_hz / cfg.master.m2s_rate_hz))),
        )
        self.rows = RowSpool(len(COLUMNS))
        self.s2m_log = RowSpool(5)
        """(t_send, t_arrival, f_e, x_s, slave mode) of every accepted s2m message."""
        self.inbox.listeners.append(self._record_s2m)
        self.t0_ns: int | None = None
        self.task_done = False
        """The simulated operator finished its task (a real device: unknown, False)."""
        self.f_target = TASKS[cfg.sim.task]().f_target if cfg.sim.task in TASKS else F_TARGET
        self.limits = cfg.limits.make(self.f_target, (0.0, 0.0, 0.0), cfg.control.normal)
        self.ctrl.set_limits(self.limits)
        self.servo: Servo | None = None
        """isolation = "process": the servo process's handle (None before and after)."""
        self.servo_report: dict = {}
        """What the servo reported last (pid, scheduling, affinity, gc, why it ended)."""
        self._servo_status: tuple | None = None
        self._t0_row: int | None = None

    def _record_s2m(self, msg: SlaveToMaster, t_arrival: int) -> None:
        self.s2m_log.append(
            (
                msg.t_send_ns,
                t_arrival,
                msg.f_e,
                along(self.cfg.control.normal, msg.x_s),
                msg.slave_mode,
            )
        )

    def status(self, full: bool = False) -> dict:
        c = self.ctrl
        out = self.base_status(full)
        out.update(
            {
                "f_m": c.f_m * self.wd.scale,
                "f_md": c.f_md,
                "k_md": c.model.k,
                "model_updates": len(self.station.jumps),
                "t0_ns": self.t0_ns,
                "isolation": self.cfg.master.isolation,
            }
        )
        if self.cfg.master.isolation == "process":
            self._servo_overlay(out)
        return out

    def _servo_overlay(self, out: dict) -> None:
        """Status fields the servo process owns, from its status slot (the last one read
        once it has stopped)."""
        servo = self.servo
        if servo is not None:
            v = servo.status()
            if v is not None:
                self._servo_status = v
            self.servo_report = servo.ch.read_extras() or self.servo_report
        v = self._servo_status
        if v is not None:
            from bridge.control.master import MasterMode

            out.update(
                {
                    "servo_state": STATE_NAMES[int(v[0])],
                    "f_m": v[1],
                    "f_md": v[2],
                    "k_md": v[3],
                    "mode": MasterMode(int(v[4])).name,
                    "stale": v[9],
                    "watchdog": {"tripped": bool(v[6]), "events": v[7], "scale": v[8]},
                    "t0_ns": v[13] or None,
                    "ring_dropped": v[16],
                }
            )
            out["model_updates"] = len(self.station.jumps)
        rep = dict(self.servo_report)
        if "limits" in rep:
            out["limits"] = rep.pop("limits")
        out["servo"] = rep

    def _slave_tripped(self) -> bool:
        if self.servo is not None:
            v = self.servo.status()
            return bool(v[6]) if v is not None else False
        return self.wd.tripped

    def _next_seq(self) -> int:
        if self.servo is not None:
            v = self.servo.status()
            if v is not None:
                return int(v[5]) + 1
        return self.ctrl.seq + 1

    def _run(self, stop: threading.Event) -> dict:
        if self.cfg.master.isolation == "process":
            return self._run_process(stop)
        cfg = self.cfg
        device = self.make_device()
        try:
            # the device first: a missing device is reported at once, not after the wait
            # for the slave; its forces stay off until the loop runs
            with (
                device,
                Endpoint(
                    self.role,
                    cfg.transport,
                    f"ammt/{cfg.transport.pair}/m2s/state",
                    cfg.link,
                    self.status,
                    seed=cfg.sim.seed,
                ) as ep,
            ):
                self.endpoint = ep
                self.last_pump = ep.pump
                try:
                    ep.refuse_if_running("master")
                    ep.subscribe(ep.keys.s2m, self.inbox.on_sample)
                    log.info("waiting for the slave on %s", ep.keys.alive("slave"))
                    ep.wait_peer("slave", cfg.master.wait_peer_s, stop)
                    if not self._pair(ep, cfg.master.wait_peer_s, stop):
                        if stop.is_set():
                            return self.finish()
                        raise TransportError(
                            f"the slave on {ep.keys.root} did not answer the pairing request "
                            f"within {cfg.master.wait_peer_s:g} s"
                        )
                    pairer = threading.Thread(
                        target=self._repair, args=(ep, stop), name="master-pairing", daemon=True
                    )
                    pairer.start()
                    device.enable_force(True)
                    try:
                        self._loop(device, ep, stop)
                    finally:
                        device.enable_force(False)
                        self._done.set()
                        pairer.join(timeout=2.0)
                finally:
                    self.endpoint = None
        finally:
            self.state = "stopped"
        return self.finish()

    def _run_process(self, stop: threading.Event) -> dict:
        """The run with the loop in the servo process: start it (it opens the device, forces
        off: a missing device is reported before the wait for the slave), then Zenoh, the
        pairing, go; then relay messages in and records out until the servo ends."""
        cfg = self.cfg
        servo = self.servo = Servo(
            "master", self._layout(), cfg, self.boot, self.make_device, self._on_rows
        )
        view = self.loop = LoopView(cfg.master.rate_hz)  # type: ignore[assignment]
        self.inbox.listeners.append(servo.offer)
        try:
            servo.wait_ready()
            with Endpoint(
                self.role,
                cfg.transport,
                f"ammt/{cfg.transport.pair}/m2s/state",
                cfg.link,
                self.status,
                seed=cfg.sim.seed,
            ) as ep:
                self.endpoint = ep
                self.last_pump = ep.pump
                try:
                    ep.refuse_if_running("master")
                    ep.subscribe(ep.keys.s2m, self.inbox.on_sample)
                    log.info("waiting for the slave on %s", ep.keys.alive("slave"))
                    ep.wait_peer("slave", cfg.master.wait_peer_s, stop)
                    if not self._pair(ep, cfg.master.wait_peer_s, stop):
                        if stop.is_set():
                            return self.finish()
                        raise TransportError(
                            f"the slave on {ep.keys.root} did not answer the pairing request "
                            f"within {cfg.master.wait_peer_s:g} s"
                        )
                    pairer = threading.Thread(
                        target=self._repair, args=(ep, stop), name="master-pairing", daemon=True
                    )
                    pairer.start()
                    slog = self.slog
                    if slog is not None:
                        slog.rec.metadata("link", ep.pump.settings.as_dict())
                    self.log_limits(self.limits, None)
                    self.state = "running"
                    log.info(
                        "running %s at %g Hz in servo process %d, link %s",
                        cfg.control.scheme.value,
                        cfg.master.rate_hz,
                        servo.pid,
                        ep.pump.settings.as_dict(),
                    )
                    servo.go()
                    try:
                        servo.wait(stop, idle=view.sample_steal)
                    finally:
                        self._done.set()
                        pairer.join(timeout=2.0)
                finally:
                    self.endpoint = None
            self._servo_overlay({})
            if servo.error is not None:
                raise ServoError(servo.error)
            v = self._servo_status
            if v is not None and int(v[0]) == FINISHED:
                self.task_done = bool(v[11])
            log.info("the servo ended: %s", self.servo_report.get("end", "?"))
        finally:
            self.state = "stopped"
            self._servo_overlay({})
            self.servo = None  # status queries from now on: the last figures read
            servo.close()
            self.loop.end()  # type: ignore[attr-defined]
        return self.finish()

    @staticmethod
    def _layout():
        from bridge.services.servo import master_layout

        return master_layout()

    def _on_rows(self, rows: list) -> None:
        """The servo's rows (on the drain thread): sign, submit and log each period's
        message, log its tick record, keep the series, the model updates and the loop's
        timing."""
        from bridge.control.station import MasterTick

        ep = self.endpoint
        st = self.station
        t_ns, late, over = [], [], []
        for vals, payload in rows:
            t = vals[0]
            tk = MasterTick(t, vals[1:4], vals[4:7], *vals[7:19])
            if ep is not None:
                self.publish_encoded(ep, t, tk, payload, vals[27])
            if self._t0_row is None:
                self._t0_row = self.t0_ns = t
            if tk.jump == tk.jump:  # not NaN: a model update
                st.jumps.append(((t - self._t0_row) * 1e-9, tk.jump))
            elif vals[23] == vals[23]:
                st.resets.append(((t - self._t0_row) * 1e-9, vals[23]))
            if vals[26]:
                self.rows.append(
                    (
                        t,
                        vals[19],
                        tk.f_m * tk.scale,
                        tk.f_md,
                        tk.k_md,
                        tk.x_ref,
                        tk.E_m,
                        tk.mode,
                        tk.phase,
                        tk.window,
                        tk.scale,
                        vals[20],
                        vals[21],
                        vals[22],
                    )
                )
            t_ns.append(t)
            late.append(vals[24])
            over.append(vals[25])
        self.loop.add(t_ns, late, over)  # type: ignore[attr-defined]

    def _pair(self, ep: Endpoint, timeout_s: float, stop: threading.Event) -> bool:
        """Handshake with the slave (`bridge.net.pairing`); True once paired. A refusal (a
        slave paired with another live master, another scheme) ends the run with its
        reason."""
        scheme = self.cfg.control.scheme.value
        auth_request, auth_reply = self.auth("pair-request"), self.auth("pair-reply")
        try:
            # a request afresh each attempt: it names the next sequence number as of now
            # (a request made before seconds of retries names one the slave would take
            # the master's next messages to jump far past)
            reply = wait_paired(
                lambda: request_pairing(
                    ep.session,
                    ep.keys.root,
                    PairRequest(self.boot, scheme, self.params_digest, self._next_seq()),
                    auth_request,
                    auth_reply,
                ),
                timeout_s,
                stop,
            )
        except PairingError as e:
            raise TransportError(f"the slave on {ep.keys.root} refused to pair: {e}") from None
        if reply is None:
            return False
        self.inbox.pair(reply.slave_boot, reply.next_seq)
        if self.servo is not None:
            self.servo.clear()
        log.info("paired with slave %x", reply.slave_boot)
        return True

    def _repair(self, ep: Endpoint, stop: threading.Event) -> None:
        """While the run lasts: when the slave falls silent (a stall, a restart: a new
        incarnation), ask it to pair again, every 100 ms, until it answers."""
        while not (stop.is_set() or self._done.is_set()):
            if self._slave_tripped():
                try:
                    self._pair(ep, 0.0, self._done)
                except TransportError as e:
                    log.warning("%s", e)
                    time.sleep(1.0)
            time.sleep(0.1)

    def _loop(self, device: HapticDevice, ep: Endpoint, stop: threading.Event) -> None:
        cfg = self.cfg
        st, wd, inbox, loop = self.station, self.wd, self.inbox, self.loop
        ctrl = st.ctrl
        rec_every = max(1, int(round(cfg.master.rate_hz / cfg.master.record_rate_hz)))
        show = device.show if isinstance(device, ForceDisplay) else None
        progress = device if isinstance(device, TaskProgress) else None
        slog = self.slog
        if slog is not None:
            slog.rec.metadata("link", ep.pump.settings.as_dict())
        dur_ns = int(cfg.master.duration_s * 1e9)
        f_e = x_s = 0.0
        slave_mode = 0
        i = 0
        t_done = None
        gate = MasterForceGate(
            wd,
            cfg.watchdog.timeout_ms,
            cfg.watchdog.ramp_ms,
            cfg.watchdog.resume_ms,
            log,
            local_model=ctrl.local_model,
        )
        self.log_limits(self.limits, None)
        self.state = "running"
        log.info(
            "running %s at %g Hz, link %s",
            cfg.control.scheme.value,
            cfg.master.rate_hz,
            ep.pump.settings.as_dict(),
        )
        t0 = None
        while not stop.is_set():
            now = loop.wait()
            if t0 is None:
                t0 = self.t0_ns = now
            device.poll(now)
            msg = inbox.take()
            if msg is not None:
                f_e, slave_mode = msg.f_e, msg.slave_mode
                x_s = along(cfg.control.normal, msg.x_s)
                if show is not None:
                    show(msg.f_e)
            scale = gate.scale(now, inbox.last_arrival_ns, device.forces_enabled)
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
                arrival_ns=inbox.taken_arrival_ns,
            )
            device.set_force(st.force)
            self.publish(ep, now, tk)
            if i % rec_every == 0:
                self.rows.append(
                    (
                        now,
                        ctrl.x_m,
                        tk.f_m * scale,
                        tk.f_md,
                        tk.k_md,
                        tk.x_ref,
                        tk.E_m,
                        tk.mode,
                        phase,
                        window,
                        scale,
                        f_e,
                        x_s,
                        slave_mode,
                    )
                )
            i += 1
            if dur_ns and now - t0 >= dur_ns:
                break
            if progress is not None and progress.done:
                self.task_done = True
                t_done = t_done or now
                if cfg.master.stop_when_done and now - t_done > 500_000_000:
                    log.info("the simulated operator is done")
                    break

    def finish(self) -> dict:
        """Metrics and counters of the run; writes series.csv and summary.json to `out`."""
        summary = self.status(full=True)
        summary.pop("mode", None)
        rows = self.rows.array()
        if len(rows) < 2:
            return self.write_outputs(summary, COLUMNS, [])
        t_ns = rows[:, 0]
        series = {c: rows[:, j] for j, c in enumerate(COLUMNS)}
        series["t_s"] = (t_ns - t_ns[0]) * 1e-9
        # f_e at the slave at the master's sample times, aligned by the slave's send time
        # taken on the master's clock through the clock estimate, so e_em compares the same
        # instants (eq. 37); with no estimate (no exchange completed), by the arrival time
        if len(self.s2m_log):
            s2m = self.s2m_log.array()
            est = self.clock.estimate()
            t_slave = np.asarray(est.to_own(s2m[:, 0]) if est is not None else s2m[:, 1])
            order = np.argsort(t_slave)
            series["f_e"] = np.interp(t_ns, t_slave[order], s2m[order, 2])
            series["x_s"] = np.interp(t_ns, t_slave[order], s2m[order, 3])
            summary["aligned_by"] = "clock estimate" if est is not None else "arrival"
        jumps = np.array(self.station.jumps, dtype=float).reshape(-1, 2)
        resets = np.array(self.station.resets, dtype=float).reshape(-1, 2)
        m = compute_metrics(
            series,
            jumps,
            resets,
            f_target=self.f_target,
            f_sn=self.cfg.control.f_sn,
            completed=self.task_done,
        )
        summary["metrics"] = m.as_dict()
        return self.write_outputs(summary, COLUMNS, series)
