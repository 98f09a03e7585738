"""The master service: the haptic loop on the wall clock, talking to the slave over Zenoh.

The haptic loop (poll the device, take the newest slave message, `MasterStation.tick`,
scale by the arrival watchdog, render, every m2s period a message) runs in a servo process
of its own (`bridge.services.master_servo`); this process keeps Zenoh, the inbox, pairing,
the clock estimate, the link shim, signing, the recorder, status queries and the summary,
and gets each period's record and message through shared memory (`bridge.services.servo`).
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
from bridge.control.tasks import TASKS
from bridge.logs.session import ALIGNMENT_KEY, alignment_metadata
from bridge.net.endpoint import Endpoint
from bridge.net.pairing import PairingError, PairRequest, request_pairing, wait_paired
from bridge.net.transport import TransportError
from bridge.services.common import ServiceBase
from bridge.services.config import MasterServiceConfig
from bridge.services.master_servo import MasterServoStatus, master_layout
from bridge.services.rtpath import start_message_path
from bridge.services.servo import FINISHED, STATE_NAMES, LoopView, Servo, ServoError
from bridge.services.spool import RowSpool
from bridge.services.stall import PAIR_LOSS_NS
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
        """The servo process's handle (None before and after the run)."""
        self._servo_status: MasterServoStatus | None = None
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
                "isolation": "process",
            }
        )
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
                    "servo_state": STATE_NAMES[v.state],
                    "f_m": v.f_m,
                    "f_md": v.f_md,
                    "k_md": v.k_md,
                    "mode": MasterMode(v.mode).name,
                    "stale": v.stale,
                    "watchdog": {"tripped": v.tripped, "events": v.events, "scale": v.scale},
                    "t0_ns": v.t0_ns or None,
                    "ring_dropped": v.dropped,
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
            return bool(v.tripped) if v is not None else False
        return self.wd.tripped

    def _next_seq(self) -> int:
        if self.servo is not None:
            v = self.servo.status()
            if v is not None:
                return int(v.seq) + 1
        return self.ctrl.seq + 1

    def _run(self, stop: threading.Event) -> dict:
        """The run with the loop in the servo process: start it (it opens the device, forces
        off: a missing device is reported before the wait for the slave), then Zenoh, the
        pairing, go; then relay messages in and records out until the servo ends."""
        cfg = self.cfg
        servo = self.servo = Servo(
            "master", master_layout(), cfg, self.boot, self.make_device, self._on_rows
        )
        self.servo_row = servo.ch.row.build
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
                control=self.control_auth(),
            ) as ep:
                self.endpoint = ep
                self.last_pump = ep.pump
                try:
                    ep.refuse_if_running("master")
                    ep.subscribe(ep.keys.s2m, self.inbox.on_sample)
                    # memory locked before pairing: mlockall stalls this process ~0.2 s
                    # (more on a loaded machine), which right after the handshake was a
                    # silence the slave saw
                    self.rtpath = start_message_path(
                        cfg.master.net_rt_priority, self.inbox.listeners
                    )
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
                    self.watch_peer(ep, servo)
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
                    self.rtpath.apply()  # and the drain thread go() started
                    try:
                        servo.wait(stop, idle=view.idle)
                    finally:
                        self.servo_stalls = servo.stalls.report()
                        self.unwatch_peer()
                        self._done.set()
                        pairer.join(timeout=2.0)
                finally:
                    if self.rtpath is not None:
                        self.rtpath.close()
                    self.endpoint = None
            self._servo_overlay({})
            if servo.error is not None:
                raise ServoError(servo.error)
            v = self._servo_status
            if v is not None and v.state == FINISHED:
                self.task_done = bool(v.task_done)
            self.ended_by(stop)
        finally:
            self.state = "stopped"
            self._servo_overlay({})
            self.servo = None  # status queries from now on: the last figures read
            servo.close()
            self.loop.end()  # type: ignore[attr-defined]
        return self.finish()

    def _on_rows(self, rows: list) -> None:
        """The servo's rows (on the drain thread): sign, submit and log each period's
        message, log its tick record, keep the series, the model updates and the loop's
        timing."""
        ep = self.endpoint
        st = self.station
        build = self.servo_row
        assert build is not None
        losses = self.losses
        t_ns, late, over = [], [], []
        for vals, payload in rows:
            tk, ex = build(vals)
            t = tk.t_ns
            losses.step(t, ex.peer_silent)
            if ep is not None:
                self.publish_encoded(ep, t, tk, payload, ex.sent_seq)
            if self._t0_row is None:
                self._t0_row = self.t0_ns = t
            if tk.jump == tk.jump:  # not NaN: a model update
                st.jumps.append(((t - self._t0_row) * 1e-9, tk.jump))
            elif tk.reset_jump == tk.reset_jump:
                st.resets.append(((t - self._t0_row) * 1e-9, tk.reset_jump))
            if ex.record:
                self.rows.append(
                    (
                        t,
                        ex.x_m,
                        tk.f_m * tk.scale,
                        tk.f_md,
                        tk.k_md,
                        tk.x_ref,
                        tk.E_m,
                        tk.mode,
                        tk.phase,
                        tk.window,
                        tk.scale,
                        ex.f_e,
                        ex.x_s,
                        ex.slave_mode,
                    )
                )
            t_ns.append(t)
            late.append(ex.lateness_ns)
            over.append(ex.overruns)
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
        last = self.peer.peer_boot
        self.inbox.pair(reply.slave_boot, reply.next_seq)
        self.pairings += 1
        if self.servo is not None:
            self.servo.clear()
        if last is not None and last != reply.slave_boot:
            self.new_peers += 1
            log.warning("re-paired with another slave (%x, was %x)", reply.slave_boot, last)
        else:
            log.info("paired with slave %x", reply.slave_boot)
        return True

    def _repair(self, ep: Endpoint, stop: threading.Event) -> None:
        """While the run lasts: when the slave has been silent for `PAIR_LOSS_NS` (a stall,
        a restart: a new incarnation), ask it to pair again, every 100 ms, until it answers.
        Not at every watchdog trip: a handshake drops the messages in flight ("before
        pairing"), which made a 50 ms blip on a loaded machine a longer silence."""
        silent_since: int | None = None
        while not (stop.is_set() or self._done.is_set()):
            now = time.monotonic_ns()
            if not self._slave_tripped():
                silent_since = None
            elif silent_since is None:
                silent_since = now
            elif now - silent_since >= PAIR_LOSS_NS:
                try:
                    if self._pair(ep, 0.0, self._done):
                        silent_since = None
                except TransportError as e:
                    log.warning("%s", e)
                    time.sleep(1.0)
            time.sleep(0.1)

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
            if self.rec is not None:  # `ammt report` aligns the log's messages the same way
                self.rec.metadata(ALIGNMENT_KEY, alignment_metadata(est))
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
