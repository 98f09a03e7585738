"""What the master and slave services share: signals, logging, the session and its
endpoints, waiting for the peer, writing the run's summary."""

from __future__ import annotations

import json
import logging
import os
import random
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from bridge.net.transport import (
    Keys,
    RoleEndpoints,
    ShimPump,
    TransportConfig,
    TransportError,
    control_publisher,
    open_session,
)
from bridge.wire.link import LinkSettings


def setup_logging(role: str, verbose: bool = False) -> logging.Logger:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, stream=sys.stderr,
                        format=f"ammt-{role} %(asctime)s %(levelname)s %(message)s",
                        datefmt="%H:%M:%S")
    return logging.getLogger(f"ammt.{role}")


def stop_on_signals() -> threading.Event:
    """SIGINT and SIGTERM set the returned event; the loop then shuts down cleanly."""
    stop = threading.Event()

    def handler(signum, frame):  # noqa: ARG001
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def new_boot_id() -> int:
    """This process's incarnation on the wire (see `MasterToSlave.boot`)."""
    return random.SystemRandom().getrandbits(62) ^ os.getpid()


class Endpoint:
    """One service's Zenoh side: session, egress publisher behind the link shim, the
    liveliness token and the status and link queryables."""

    def __init__(self, role: str, tc: TransportConfig, out_key: str, link: LinkSettings,
                 status, seed: int | None = None) -> None:
        self.role = role
        self.keys = Keys(tc.pair)
        self.session = open_session(tc)
        self.subscribers: list = []
        try:
            self.publisher = control_publisher(self.session, out_key)
            self.pump = ShimPump(self.publisher.put, link, seed=seed, name=f"{role}-link")
            self.roles = RoleEndpoints(self.session, self.keys, role, status, self.pump)
            self.roles.declare()
        except zenoh.ZError as e:
            self.session.close()
            raise TransportError(f"cannot declare the {role}'s keys under "
                                 f"{self.keys.root}: {e}") from None
        except Exception:
            self.session.close()
            raise

    def subscribe(self, key: str, callback) -> None:
        self.subscribers.append(self.session.declare_subscriber(key, callback))

    def peer_alive(self, peer: str) -> bool:
        replies = self.session.liveliness().get(self.keys.alive(peer), timeout=0.5)
        return any(r.ok is not None for r in replies)

    def wait_peer(self, peer: str, timeout_s: float, stop: threading.Event) -> None:
        t_end = time.monotonic() + timeout_s
        while not stop.is_set():
            if self.peer_alive(peer):
                return
            if time.monotonic() > t_end:
                raise TransportError(
                    f"no {peer} answered on {self.keys.alive(peer)} within {timeout_s:g} s "
                    f"(is `ammt {peer}` running with the same pair and endpoints?)")
            time.sleep(0.05)

    def query_status(self, peer: str) -> dict | None:
        for r in self.session.get(self.keys.status(peer), timeout=2.0):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
        return None

    def close(self) -> None:
        self.pump.close()
        for h in self.subscribers + self.roles.handles:
            try:
                h.undeclare()
            except zenoh.ZError:
                pass
        self.session.close()


def open_session_log(path: Path | None, role: str, cfg, boot: int):
    """(Recorder, SessionLog) for a service, with the run's metadata, or (None, None)."""
    if path is None:
        return None, None
    import platform

    from bridge import __version__
    from bridge.logs.session import SessionLog, jsonable
    from bridge.logs.writer import Recorder

    rec = Recorder(path)
    rec.metadata("run", {
        "role": role, "pair": cfg.transport.pair, "scheme": cfg.control.scheme.value,
        "seed": cfg.sim.seed, "boot": boot, "ammt": __version__,
        "python": platform.python_version(), "zenoh": zenoh_version()})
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

    def __init__(self, cfg, out: Path | None, log_path: Path | None, rate_hz: float,
                 controller_cls, rx_cls, spin_us: float = 200.0) -> None:
        from bridge.net.transport import Inbox
        from bridge.services.loop import PeriodicLoop

        self.cfg, self.out, self.log_path = cfg, out, log_path
        self.boot = new_boot_id()
        self.loop = PeriodicLoop(rate_hz, spin_us=spin_us)
        self.ctrl = controller_cls(cfg.control, 1.0 / rate_hz, boot=self.boot)
        self.wd = cfg.watchdog.make()
        self.inbox = Inbox(rx_cls, self.rx_topic.split("/")[1])
        self.rows: list[tuple] = []
        self.sent = 0
        self.state = "starting"
        self.endpoint: Endpoint | None = None
        self.rate_hz = rate_hz
        self.rec = self.slog = None

    def run(self, stop) -> dict:
        """Open the log, run the service, close the log whatever happens (a device or
        transport that fails at start leaves a complete, if short, log)."""
        from bridge.logs.session import control_metadata

        cfg = self.cfg
        try:
            self.rec, self.slog = open_session_log(self.log_path, self.role, cfg, self.boot)
            if self.slog is not None:
                control_metadata(self.rec, self.role, cfg.control, 1.0 / self.rate_hz,
                                 self.boot)
                self.inbox.taps.append(self.slog.tap(
                    self.rx_topic, f"ammt/{cfg.transport.pair}{self.rx_topic}"))
            return self._run(stop)
        finally:
            self.state = "stopped"
            if self.rec is not None:
                self.rec.close()

    def _run(self, stop) -> dict:
        raise NotImplementedError

    def base_status(self, full: bool = False) -> dict:
        """full: statistics over the whole run (the end-of-run summary), else over a recent
        window (cheap enough for status queries and telemetry)."""
        w = {"window": None} if full else {}
        out = {"role": self.role, "pair": self.cfg.transport.pair, "state": self.state,
               "scheme": self.cfg.control.scheme.value, "boot": self.boot,
               "mode": self.ctrl.mode.name, "loop": self.loop.stats(**w), "sent": self.sent,
               self.inbox.name: self.inbox.stats(**w), "stale": self.ctrl.rejected_stale,
               "watchdog": {"tripped": self.wd.tripped, "events": self.wd.events,
                            "scale": self.wd.scale}}
        if self.endpoint is not None:
            out["link"] = self.endpoint.pump.settings.as_dict()
            out["link_counters"] = self.endpoint.pump.counters()
        return out

    def write_outputs(self, summary: dict, columns: tuple[str, ...], series) -> dict:
        """series.csv (columns from `series`, a dict or a row list) and summary.json."""
        if self.log_path is not None:
            summary["log"] = str(self.log_path)
        if self.out is None:
            return summary
        import csv

        self.out.mkdir(parents=True, exist_ok=True)
        rows = (zip(*(series[c] for c in columns), strict=True) if isinstance(series, dict)
                else series)
        with open(self.out / "series.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(columns)
            for row in rows:
                w.writerow([f"{float(v):.9g}" for v in row])
        write_json(self.out / "summary.json", summary)
        return summary


def write_json(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=2) + "\n")
