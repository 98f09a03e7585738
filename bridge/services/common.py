"""What the master and slave services share: signals, logging, the session log, the
service base (incarnation, loop, station, watchdog, inbox, status), writing the run's
summary. The Zenoh side is `bridge.net.endpoint.Endpoint`."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bridge.net.endpoint import Endpoint
from bridge.net.pairing import MESSAGE_RATE_CAP_HZ, PeerFilter, new_boot_id
from bridge.services.lograte import limit_repeats
from bridge.services.stall import End, PeerLosses
from bridge.wire.auth import Authenticator, PairKeyError, load_key
from bridge.wire.clock import SHIFT_NS
from bridge.wire.config import ConfigError
from bridge.wire.control import ControlAuth
from bridge.wire.timesync import ClockSync

STATS_WINDOW = 2000
"""Status queries and telemetry look at the newest samples only."""
CLOCK_LOG_NS = 500_000_000
"""The clock estimate goes into the log twice a second (/clock)."""


def setup_logging(role: str, verbose: bool = False) -> logging.Logger:
    """Log lines to stderr, repeating warnings rate-limited (`lograte`). A process whose
    root logger has handlers already keeps them as they are (`basicConfig`)."""
    root = logging.getLogger()
    before = list(root.handlers)
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        stream=sys.stderr,
        format=f"ammt-{role} %(asctime)s %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
    )
    for h in root.handlers:
        if h not in before:
            limit_repeats(h)
    return logging.getLogger(f"ammt.{role}")


def stop_on_signals() -> threading.Event:
    """SIGINT and SIGTERM set the returned event; the loop then shuts down cleanly."""
    stop = threading.Event()

    def handler(signum, frame):  # noqa: ARG001
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def open_session_log(path: Path | None, role: str, cfg, boot: int):
    """(Recorder, SessionLog) for a service, with the run's metadata, or (None, None)."""
    if path is None:
        return None, None
    import platform

    from bridge import __version__
    from bridge.logs.session import SessionLog, jsonable
    from bridge.logs.writer import Recorder

    rec = Recorder(path)
    rec.metadata(
        "run",
        {
            "role": role,
            "pair": cfg.transport.pair,
            "scheme": cfg.control.scheme.value,
            "seed": cfg.sim.seed,
            "boot": boot,
            "ammt": __version__,
            "python": platform.python_version(),
            "zenoh": zenoh_version(),
        },
    )
    rec.metadata("config", {"json": json.dumps(jsonable(cfg))})
    return rec, SessionLog(rec, role)


def zenoh_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("eclipse-zenoh")
    except PackageNotFoundError:
        return "unknown"


def default_log_path(role: str) -> Path:
    return Path("runs") / f"{role}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.mcap"


class ServiceBase:
    """What both services hold: incarnation, loop, controller, watchdog, inbox, endpoint,
    the session log, and the status fields they share."""

    role = ""
    rx_topic = ""
    """The wire topic this role receives (/s2m/state for the master, /m2s/state for the
    slave)."""
    tx_topic = ""
    """The wire topic this role sends."""
    tick_topic = ""
    """This role's tick channel (/master/tick, /slave/tick)."""

    def __init__(
        self,
        cfg,
        out: Path | None,
        log_path: Path | None,
        rate_hz: float,
        station_cls,
        rx_cls,
        spin_us: float = 200.0,
        send_every: int = 1,
    ) -> None:
        from bridge.net.inbox import Inbox
        from bridge.services.loop import PeriodicLoop

        self.cfg, self.out, self.log_path = cfg, out, log_path
        self.boot = new_boot_id()
        self.loop = PeriodicLoop(rate_hz, spin_us=spin_us)
        self.station = station_cls(
            cfg.control, 1.0 / rate_hz, boot=self.boot, send_every=send_every
        )
        self.ctrl = self.station.ctrl
        self.send_every = send_every
        self.wd = cfg.watchdog.make()
        pair = cfg.transport.pair
        if cfg.transport.security.enabled:
            from bridge.net.security import check_identity

            try:  # a certificate of another role would be refused by every peer's rules
                check_identity(cfg.transport.security, pair, self.role)
            except ValueError as e:
                raise ConfigError(f"[security] {e}") from None
        key = self.key = self._load_key(cfg)
        if key is None and not cfg.transport.security.enabled:
            logging.getLogger(f"ammt.{self.role}").warning(
                "the pair is unauthenticated (no pair key, no TLS): any process that reaches "
                "its endpoint can read its status, change its link and pair in place of "
                "the %s; give both services --key FILE (`ammt key -o FILE`)",
                "slave" if self.role == "master" else "master",
            )
        rx_dir, tx_dir = self.rx_topic.split("/")[1], self.tx_topic.split("/")[1]
        self.tx_auth = Authenticator(key, pair, tx_dir) if key else None
        from bridge.logs.session import jsonable
        from bridge.net.pairing import status_digest

        self.params_digest = status_digest(jsonable(cfg.control))
        """What both sides' control parameters must agree on (checked by the handshake)."""
        self.peer = PeerFilter(MESSAGE_RATE_CAP_HZ[rx_cls], int(cfg.pairing.max_age_ms * 1e6))
        self.clock = ClockSync(tx_dir)
        """The peer's clock against this one, from the clock echoes (`bridge.wire.timesync`)."""
        self.inbox: Inbox[Any] = Inbox(
            rx_cls,
            rx_dir,
            auth=Authenticator(key, pair, rx_dir) if key else None,
            peer=self.peer,
            sync=self.clock,
        )
        self._clock_logged_ns = 0
        self.sent = 0
        self.sent_seq = 0
        """The sequence number of the last message sent (0: none yet)."""
        self.state = "starting"
        self.endpoint: Endpoint | None = None
        self.last_pump: Any = None
        """The egress shim of the last endpoint: its counters go into the summary."""
        self.rate_hz = rate_hz
        self.rec = self.slog = None
        self.servo_report: dict = {}
        """What the servo reported last (pid, scheduling, affinity, gc, why it ended)."""
        self.servo_row: Callable[[tuple[Any, ...]], Any] | None = None
        """Builds a ring row's records (the tick and its extras) from its values."""
        self.pairings = 0
        """Handshakes completed (more than one: the pair was lost and re-formed)."""
        self.new_peers = 0
        """Handshakes with another peer incarnation than the one paired before (a
        restarted peer, or on an unkeyed pair possibly someone else)."""
        self.servo_stalls: dict[str, Any] = {}
        """The servo's stalls as this process saw them (`Servo.stalls`)."""
        self.losses = PeerLosses()
        """The pair's losses, from the servo's rows (`_on_rows`)."""
        self.end: End | None = None
        """Why the run ended (`ended_by`); None while it runs or when it failed."""
        self.max_age_ns = int(cfg.pairing.max_age_ms * 1e6)
        self.unsent_stale = 0
        """Messages not sent because they were older than `[pairing] max_age_ms` by the time
        this process could send them (it was stalled): the peer would take them as
        silence."""
        self.rtpath: Any = None
        """The message path's real-time setup (`bridge.services.rtpath`), once running."""

    def run(self, stop) -> dict:
        """Open the log, run the service, close the log whatever happens (a device or
        transport that fails at start leaves a complete, if short, log)."""
        from bridge.logs.session import control_metadata

        cfg = self.cfg
        try:
            self.rec, self.slog = open_session_log(self.log_path, self.role, cfg, self.boot)
            if self.slog is not None:
                control_metadata(
                    self.rec,
                    self.role,
                    cfg.control,
                    1.0 / self.rate_hz,
                    self.boot,
                    send_every=self.send_every,
                )
                self.inbox.taps.append(
                    self.slog.tap(self.rx_topic, f"ammt/{cfg.transport.pair}{self.rx_topic}")
                )
            return self._run(stop)
        finally:
            self.state = "stopped"
            if self.rec is not None:
                self.rec.close()

    def _run(self, stop) -> dict:
        raise NotImplementedError

    peer_left = False
    """The peer's liveliness token went away (it stopped, died or its session closed), set
    by `watch_peer`'s subscriber; a peer that comes back clears it."""

    def watch_peer(self, ep: Endpoint, servo: Any) -> None:
        """Follow the peer's liveliness token: `peer_left`, and the servo told (a dead peer's
        silence is not rendered through). A token proves nothing: its going only makes this
        side fail safe sooner. The peer's presence is its messages (with a key, each one
        authenticated, a heartbeat at the loop's rate); so with a key a token's coming back
        does not count the peer as back, its next accepted message does (an outsider's
        token, declared after the real peer left, kept the render-through on)."""
        peer = "slave" if self.role == "master" else "master"
        keyed = self.key is not None

        def on_token(sample) -> None:
            left = str(getattr(sample, "kind", "")).upper().endswith("DELETE")
            if keyed and not left:
                return
            self.peer_left = left
            servo.peer_gone(left)

        def on_message(msg: Any, t_arrival: int) -> None:
            if self.peer_left:
                self.peer_left = False
                servo.peer_gone(False)

        if keyed:
            self.inbox.listeners.append(on_message)
            self._peer_msg_listener = on_message

        try:
            self._peer_token_sub = ep.session.liveliness().declare_subscriber(
                ep.keys.alive(peer), on_token
            )
        except Exception as e:  # without it, a dead peer is a silence like any other
            logging.getLogger(f"ammt.{self.role}").debug(
                "cannot watch the %s's liveliness token: %s", peer, e
            )

    def unwatch_peer(self) -> None:
        sub = self.__dict__.pop("_peer_token_sub", None)
        if sub is not None:
            sub.undeclare()
        f = self.__dict__.pop("_peer_msg_listener", None)
        if f in self.inbox.listeners:
            self.inbox.listeners.remove(f)

    def ended_by(self, stop: threading.Event) -> End:
        """Why the servo ended (its report), as the run's end."""
        rep = self.servo_report
        if stop.is_set():  # the servo was told to stop: its reason is "stopped by the network"
            self.end = End("stop", "stopped by a signal")
        else:
            self.end = End(rep.get("end_kind") or "gone", str(rep.get("end", "the servo ended")))
        log = logging.getLogger(f"ammt.{self.role}")
        log.info("the servo ended: %s", self.end.why)
        return self.end

    @staticmethod
    def _load_key(cfg: Any) -> bytes | None:
        if not cfg.pairing.key_file:
            return None
        try:
            return load_key(cfg.pairing.key_file)
        except PairKeyError as e:
            raise ConfigError(str(e)) from None

    def auth(self, direction: str) -> Authenticator | None:
        """The authenticator of `direction` with this pair's key (None without a key)."""
        return Authenticator(self.key, self.cfg.transport.pair, direction) if self.key else None

    def control_auth(self) -> ControlAuth | None:
        """The control plane's seals with this pair's key (None without a key)."""
        return ControlAuth(self.key, self.cfg.transport.pair) if self.key else None

    def log_limits(self, limits: Any, p0: Any) -> None:
        """The receive-side limits in force (and the slave's start position, the box's
        centre) into the log's metadata: re-simulation applies the same."""
        if self.rec is not None:
            self.rec.metadata(
                f"limits.{self.role}",
                {
                    "limits": json.dumps(dataclasses.asdict(limits)),
                    "p0": json.dumps(list(p0) if p0 is not None else None),
                },
            )

    def pairing_status(self) -> dict:
        return {
            "peer": None if self.peer.peer_boot is None else f"{self.peer.peer_boot:x}",
            "authenticated": self.key is not None,
        }

    def publish(self, ep: Endpoint, now: int, tick: Any) -> None:
        """After a station's tick: send its message (if the schedule had one) through the
        egress shim, and log the message and the tick record."""
        out = self.station.sent
        if out is None:
            self.publish_encoded(ep, now, tick, b"", 0)
        else:
            self.publish_encoded(ep, now, tick, out.to_wire(), out.seq)

    def publish_encoded(self, ep: Endpoint, now: int, tick: Any, payload: bytes, seq: int) -> None:
        """`publish` with the period's message already encoded (`payload`, empty: none),
        as the servo process hands it over (`bridge.services.servo`)."""
        slog = self.slog
        if payload:
            if time.monotonic_ns() + SHIFT_NS - now > self.max_age_ns:
                self.unsent_stale += 1  # a backlog after a stall: the peer takes it as silence
            else:
                ep.pump.submit(payload if self.tx_auth is None else self.tx_auth.sign(payload))
                self.sent += 1
                self.sent_seq = seq
                if slog is not None:
                    slog.tx(self.tx_topic, now, payload, seq)
        if slog is not None:
            slog.tick(self.tick_topic, tick)
            if now - self._clock_logged_ns >= CLOCK_LOG_NS:
                self._clock_logged_ns = now
                slog.clock(now, self.clock.report())

    def base_status(self, full: bool = False) -> dict:
        """full: statistics over the whole run (the end-of-run summary), else over a recent
        window (cheap enough for status queries and telemetry)."""
        w = {"window": None} if full else {}
        out = {
            "role": self.role,
            "pair": self.cfg.transport.pair,
            "state": self.state,
            "scheme": self.cfg.control.scheme.value,
            "boot": self.boot,
            "mode": self.ctrl.mode.name,
            "loop": self.loop.stats(**w),
            "sent": self.sent,
            "sent_seq": self.sent_seq,
            "unsent_stale": self.unsent_stale,
            self.inbox.name: self.inbox.stats(**w),
            "stale": self.ctrl.rejected_stale,
            "pair_losses": self.losses.report(),
            "pairings": self.pairings,
            "new_peers": self.new_peers,
            "servo_stalls": self.servo_stalls,
            "pairing": self.pairing_status(),
            "clock": dataclasses.asdict(self.clock.report(None if full else STATS_WINDOW)),
            "limits": self.ctrl.limit_counts(),
            "watchdog": {
                "tripped": self.wd.tripped,
                "events": self.wd.events,
                "scale": self.wd.scale,
            },
        }
        if self.rtpath is not None:
            out["net_rt"] = self.rtpath.report()
        pump = self.endpoint.pump if self.endpoint is not None else self.last_pump
        if pump is not None:
            out["link"] = pump.settings.as_dict()
            out["link_counters"] = pump.counters()
        return out

    def write_outputs(self, summary: dict, columns: tuple[str, ...], series) -> dict:
        """series.csv (columns from `series`, a dict or a row list) and summary.json."""
        if self.log_path is not None:
            summary["log"] = str(self.log_path)
        if self.out is None:
            return summary
        import csv

        self.out.mkdir(parents=True, exist_ok=True)
        rows = (
            zip(*(series[c] for c in columns), strict=True) if isinstance(series, dict) else series
        )
        with open(self.out / "series.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(columns)
            for row in rows:
                w.writerow([f"{float(v):.9g}" for v in row])
        write_json(self.out / "summary.json", summary)
        return summary


def final_line(summary: dict, end: End | None) -> str:
    """A service's last line: how it ended and the run's verdict (every stall of either
    process, pair loss, re-pair, watchdog event and missed period)."""
    servo = summary.get("servo", {})
    net = servo.get("network_stalls", {})
    own = summary.get("servo_stalls", {})
    losses = summary.get("pair_losses", {})
    loop = summary.get("loop", {})
    wd = summary.get("watchdog", {})
    parts = [
        f"network stalls {net.get('count', 0)} (longest {net.get('longest_s', 0):g} s)",
        f"servo stalls {own.get('count', 0)} (longest {own.get('longest_s', 0):g} s)",
        f"pair losses {losses.get('count', 0)} (longest {losses.get('longest_s', 0):g} s)",
        f"short silences {losses.get('blips', 0)}",
        f"re-pairs {max(0, summary.get('pairings', 0) - 1)}"
        f" (with a new peer {summary.get('new_peers', 0)})",
        f"watchdog events {wd.get('events', 0)}",
        f"overruns {loop.get('overruns', 0)}",
    ]
    head = "stopped cleanly" if end is not None and end.clean else "ended"
    why = end.why if end is not None else "?"
    return f"{head} ({why}): " + ", ".join(parts)


def write_json(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2) + "\n")
