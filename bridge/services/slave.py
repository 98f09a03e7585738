"""The slave service: the robot's control loop on the wall clock.

The control loop (poll the robot and the sensor, take the newest master message,
`SlaveStation.tick`, command the robot, the slave's state to the master) runs in a servo
process of its own (`bridge.services.slave_servo`); this process keeps Zenoh, the inbox, the
pairing server, telemetry, the link shim, signing, the recorder and the summary
(`bridge.services.servo`). When the master falls silent (no arrival for the watchdog
timeout) the robot holds where it is until messages return.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from pathlib import Path

from bridge.control.params import along
from bridge.control.station import SlaveStation
from bridge.control.tasks import TASKS
from bridge.net.endpoint import Endpoint
from bridge.net.pairing import PairingServer
from bridge.net.transport import control_publisher
from bridge.services.common import ServiceBase
from bridge.services.config import SlaveServiceConfig
from bridge.services.rtpath import start_message_path
from bridge.services.servo import STATE_NAMES, LoopView, Servo, ServoError
from bridge.services.slave_servo import SlaveServoStatus, slave_layout
from bridge.services.spool import RowSpool
from bridge.services.stall import PAIR_LOSS_NS
from bridge.wire.messages import MasterToSlave, SlaveTelemetry
from bridge.wire.units import F_TARGET
from devices.interfaces import ForceSensor, Robot

log = logging.getLogger("ammt.slave")

COLUMNS = ("t_s", "x_s", "x_sd", "f_e", "slave_mode", "k", "segment", "holding")


class SlaveService(ServiceBase):
    role = "slave"
    rx_topic = "/m2s/state"
    tx_topic = "/s2m/state"
    tick_topic = "/slave/tick"

    def __init__(
        self,
        cfg: SlaveServiceConfig,
        make_devices: Callable[[], tuple[Robot, ForceSensor]],
        out: Path | None = None,
        log_path: Path | None = None,
    ) -> None:
        """`make_devices` builds the (unopened) robot and the force sensor on it; the app's
        registry knows which (`bridge.app.registry.make_robot_and_sensor`)."""
        self.make_devices = make_devices
        self.pairing: PairingServer | None = None
        self.rows = RowSpool(len(COLUMNS))
        self.t0_ns: int | None = None
        self.f_target = TASKS[cfg.sim.task]().f_target if cfg.sim.task in TASKS else F_TARGET
        super().__init__(
            cfg,
            out,
            log_path,
            cfg.slave.rate_hz,
            SlaveStation,
            MasterToSlave,
            spin_us=cfg.slave.spin_us,
        )
        self.telemetry_sent = 0
        self.servo: Servo | None = None
        self._servo_status: SlaveServoStatus | None = None
        self._rows_seen = 0
        self._was_holding = False
        self.repeated_samples = 0
        """Periods whose position or force reading was its device's previous one again
        (the estimators skipped them: `SlaveController.step`'s fresh)."""

    def status(self, full: bool = False) -> dict:
        c = self.ctrl
        out = self.base_status(full)
        out.update(
            {
                "f_e": c.f_e,
                "k": c.k,
                "segment": c.segment,
                "episode": c.episode,
                "holding": self.station.holding,
                "telemetry_sent": self.telemetry_sent,
                "repeated_samples": self.repeated_samples,
                "t0_ns": self.t0_ns,
                "pair_refused": dict(self.pairing.refused) if self.pairing else {},
                "isolation": "process",
            }
        )
        self._servo_overlay(out)
        return out

    def _servo_overlay(self, out: dict) -> None:
        """Status fields the servo process owns, from its status slot."""
        servo = self.servo
        if servo is not None:
            v = servo.status()
            if v is not None:
                self._servo_status = v
            self.servo_report = servo.ch.read_extras() or self.servo_report
        v = self._servo_status
        if v is not None:
            from bridge.control.slave import SlaveMode

            out.update(
                {
                    "servo_state": STATE_NAMES[v.state],
                    "f_e": v.f_e,
                    "k": v.k,
                    "segment": v.segment,
                    "episode": v.episode,
                    "holding": v.holding,
                    "mode": SlaveMode(v.mode).name,
                    "watchdog": {"tripped": v.tripped, "events": v.events, "scale": v.scale},
                    "stale": v.stale,
                    "t0_ns": v.t0_ns or None,
                    "ring_dropped": v.dropped,
                }
            )
        rep = dict(self.servo_report)
        if "limits" in rep:
            out["limits"] = rep.pop("limits")
        out["servo"] = rep

    def _master_holds_the_pair(self) -> bool:
        """Whether the paired master still holds the pair against another's request: heard
        since the pair formed, its liveliness token there, and not silent for a pair loss
        (`PAIR_LOSS_NS`). A watchdog trip alone is not enough: on a loaded machine a 50 ms
        silence of the real master let a second master pair (test_faults)."""
        pl = self.losses
        if not pl.heard or self.peer_left:
            return False
        return pl.since_ns is None or pl.last_ns - pl.since_ns < PAIR_LOSS_NS

    def _next_seq(self) -> int:
        if self.servo is not None:
            v = self.servo.status()
            if v is not None:
                return int(v.seq) + 1
        return self.ctrl.seq + 1

    def _on_paired(self, boot: int, next_seq: int) -> None:
        last = self.peer.peer_boot
        self.inbox.pair(boot, next_seq)
        self.pairings += 1
        if last is not None and boot != last:
            self.new_peers += 1
            log.warning(
                "re-paired with another master (%x, was %x): the robot starts it as at a fresh "
                "start (held, then free motion; force once its own model is built)%s",
                boot,
                last,
                ""
                if self.key is not None
                else "; the pair is unauthenticated, and any session that reaches this "
                "slave can pair like this once its master falls silent",
            )
        if self.servo is not None:
            self.servo.clear()

    def _run(self, stop: threading.Event) -> dict:
        """The run with the loop in the servo process: start it (it opens the robot and the
        sensor), then Zenoh and the pairing server, go; then relay messages in and records
        out (and send telemetry) until the servo ends."""
        cfg = self.cfg
        servo = self.servo = Servo(
            "slave", slave_layout(), cfg, self.boot, self.make_devices, self._on_rows
        )
        self.servo_row = servo.ch.row.build
        view = self.loop = LoopView(cfg.slave.rate_hz)  # type: ignore[assignment]
        self.inbox.listeners.append(servo.offer)
        self._tele_every = max(1, int(round(cfg.slave.rate_hz / cfg.slave.telemetry_hz)))
        self._tele_auth = self.auth("telemetry")
        try:
            servo.wait_ready()
            with Endpoint(
                self.role,
                cfg.transport,
                f"ammt/{cfg.transport.pair}/s2m/state",
                cfg.link,
                self.status,
                seed=cfg.sim.seed + 1,
                control=self.control_auth(),
            ) as ep:
                self.endpoint = ep
                self.last_pump = ep.pump
                ep.refuse_if_running("slave")
                self._tele = control_publisher(ep.session, ep.keys.telemetry)
                self.pairing = PairingServer(
                    ep.session,
                    ep.keys.root,
                    self.boot,
                    cfg.control.scheme.value,
                    self.params_digest,
                    peer_alive=self._master_holds_the_pair,
                    on_paired=self._on_paired,
                    next_seq=self._next_seq,
                    auth_request=self.auth("pair-request"),
                    auth_reply=self.auth("pair-reply"),
                )
                try:
                    ep.subscribe(ep.keys.m2s, self.inbox.on_sample)
                    self.watch_peer(ep, servo)
                    if self.slog is not None:
                        self.slog.rec.metadata("link", ep.pump.settings.as_dict())
                    self.state = "running"
                    # memory locked before the loop runs: mlockall stalls this process ~0.2 s
                    self.rtpath = start_message_path(
                        cfg.slave.net_rt_priority, self.inbox.listeners
                    )
                    servo.go()
                    self.rtpath.apply()  # and the drain thread go() started
                    log.info(
                        "ready on ammt/%s (%s, %g Hz in servo process %d, link %s)",
                        cfg.transport.pair,
                        cfg.control.scheme.value,
                        cfg.slave.rate_hz,
                        servo.pid,
                        ep.pump.settings.as_dict(),
                    )
                    try:
                        servo.wait(stop, idle=view.idle)
                    finally:
                        self.servo_stalls = servo.stalls.report()
                    if self._silent_since is not None:  # its line not logged yet
                        self._log_silent(cfg.watchdog.timeout_ms)
                        self._silent_since = None
                finally:
                    if self.rtpath is not None:
                        self.rtpath.close()
                    self.pairing.undeclare()
                    self._tele.undeclare()
                    self.unwatch_peer()
                    self.endpoint = None
            self._servo_overlay({})
            if servo.error is not None:
                raise ServoError(servo.error)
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
        message, log its tick record, log the master's silence, send telemetry, keep the
        series."""
        cfg = self.cfg
        ep = self.endpoint
        n = cfg.control.normal
        build = self.servo_row
        assert build is not None
        losses = self.losses
        t_ns, late, over = [], [], []
        for vals, payload in rows:
            tk, ex = build(vals)
            t = tk.t_ns
            losses.step(t, ex.peer_silent)
            if self._rows_seen == 0:  # the box is around where the robot started
                self.t0_ns = t
                self.log_limits(cfg.limits.make(self.f_target, tk.p_s, n), tk.p_s)
            if ep is not None:
                self.publish_encoded(ep, t, tk, payload, ex.sent_seq)
            if tk.holding:
                if not self._was_holding:
                    self._silent_since = t
                if self._silent_since is not None and (
                    self.peer_left or t - self._silent_since >= self.SILENT_LOG_DELAY_NS
                ):
                    self._log_silent(cfg.watchdog.timeout_ms)
                    self._silent_since = None
            elif self._was_holding:
                if self._silent_since is not None:
                    self._log_silent(cfg.watchdog.timeout_ms)
                    self._silent_since = None
                log.info("master is back")
            self._was_holding = tk.holding
            self.repeated_samples += not tk.fresh
            if self._rows_seen % self._tele_every == 0 and ep is not None:
                self._telemetry(t, tk)
            self.rows.append(
                (
                    (t - self.t0_ns) * 1e-9,
                    along(n, tk.p_s),
                    along(n, tk.x_sd),
                    tk.f_e,
                    tk.mode,
                    tk.k,
                    tk.segment,
                    tk.holding,
                )
            )
            self._rows_seen += 1
            t_ns.append(t)
            late.append(ex.lateness_ns)
            over.append(ex.overruns)
        self.loop.add(t_ns, late, over)  # type: ignore[attr-defined]

    def _telemetry(self, now: int, tk) -> None:
        stats = self.inbox.stats()
        ls = self.loop.stats()
        v = self._servo_status
        t_msg = SlaveTelemetry(
            self.telemetry_sent + 1,
            now,
            ls["rate_hz"],
            ls.get("lateness_us_p99", 0.0),
            stats["rejected_total"],
            tk.holding if v is None else bool(v.tripped),
            stats["delay_ms_p50"] or 0.0,
            self.boot,
        )
        payload = t_msg.to_wire()
        self._tele.put(payload if self._tele_auth is None else self._tele_auth.sign(payload))
        self.telemetry_sent += 1
        if self.slog is not None:
            self.slog.tx("/s2m/telemetry", now, payload, t_msg.seq)

    _silent_since: int | None = None
    """When the watchdog tripped, while its line is not logged yet."""
    SILENT_LOG_DELAY_NS = 1_000_000_000
    """The watchdog's "master silent" line waits this long for the master's token to go: a
    master that stopped is logged at INFO, one that is silent but there at WARNING."""

    def _log_silent(self, timeout_ms: float) -> None:
        if self.peer_left:
            log.info("master stopped (its liveliness token is gone): holding position")
        else:
            log.warning("master silent for %g ms: holding position", timeout_ms)

    def finish(self) -> dict:
        return self.write_outputs(self.status(full=True), COLUMNS, self.rows.array())
