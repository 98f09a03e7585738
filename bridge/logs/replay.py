"""`ammt replay`: republish a log on Zenoh with its timing (`ammt replay --resim`, the
re-simulation, is `bridge.logs.resim`).

Republishing takes the wire channels a process *sent* (direction tx) or saw on the bus
(`ammt record`), and puts each message on ammt/<pair>/<key> at its recorded log_time
(scaled by --rate), sleeping with the timer slack at its least and spinning only the
last `SPIN_NS` for sub-millisecond timing. `ammt replay`
publishes as a Zenoh client of the slave's endpoint or a router's (its default), which
routes the messages to every subscriber it knows, through other routers too.

A live master listens only to the slave incarnation it paired with (`bridge.net.pairing`):
recorded s2m messages carry the recorded slave's incarnation and are rejected as
"foreign". `AsSlave` (`ammt replay --as-slave`) stands in for the slave instead: it
declares the slave's liveliness token, answers the master's pairing request with an
incarnation of its own, and re-stamps every s2m message (incarnation, sequence number from
the one it announced, send time now, no clock echo), signed with the pair key if one is
set, so the master's `PeerFilter` accepts them.
"""

from __future__ import annotations

import dataclasses
import json
import re
import threading
import time
from collections.abc import Callable
from typing import Any

from bridge.logs.reader import LogMessage
from bridge.logs.session import KEY_SUFFIX, MAC_DIRECTION, WIRE_TOPICS
from bridge.wire.clock import monotonic_ns


def select(
    msgs: list[LogMessage],
    topics: list[str] | None = None,
    start_s: float = 0.0,
    end_s: float | None = None,
) -> list[LogMessage]:
    """The wire messages to republish: tx or bus channels, filtered by topic (a name or a
    regular expression) and by time offset from the first message."""
    wire = [
        m for m in msgs if m.topic in WIRE_TOPICS and m.metadata.get("direction") in ("tx", "bus")
    ]
    if topics:
        pats = [re.compile(t) for t in topics]
        wire = [
            m
            for m in wire
            if any(
                p.fullmatch(m.topic) or p.fullmatch(m.topic.strip("/")) or p.search(m.topic)
                for p in pats
            )
        ]
    if not wire:
        return []
    t0 = min(m.log_time for m in msgs if m.topic in WIRE_TOPICS)
    lo = t0 + int(start_s * 1e9)
    hi = t0 + int(end_s * 1e9) if end_s is not None else None
    wire = [m for m in wire if m.log_time >= lo and (hi is None or m.log_time <= hi)]
    wire.sort(key=lambda m: m.log_time)
    return wire


SPIN_NS = 50_000
"""How long before a message's time the replayer stops sleeping and spins. Short: beside
busy processes the scheduler preempts a process that spins (0.3 ms of spin per 1.1 ms gap
sent every other message late, in pairs), and with the timer slack at 1 ns a sleep ends
within tens of microseconds of its time on Linux."""


def least_timer_slack() -> None:
    """Ask Linux to end this thread's sleeps on time (PR_SET_TIMERSLACK, 1 ns) instead of
    up to 50 us late; a no-op where there is no prctl."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(29, 1)
    except (OSError, AttributeError):
        pass


def republish(
    session,
    msgs: list[LogMessage],
    pair: str,
    rate: float = 1.0,
    loop: bool = False,
    stop=None,
    on_put=None,
    transform: Callable[[LogMessage], bytes] | None = None,
    progress: Callable[[int], None] | None = None,
    lossless: bool = True,
) -> int:
    """Put each message on Zenoh at its recorded time / rate. Returns messages sent.
    `transform(m)` gives the payload to put instead of `m.data` (`AsSlave.restamp`);
    `progress(1)` is called after each message. `lossless`: congestion control BLOCK (a
    replay for tools: on a loaded machine 56% of a replay's messages were dropped with
    DROP); a stand-in for a live service passes False and drops as the service does."""
    from bridge.net.transport import control_publisher

    if rate <= 0:
        raise ValueError(f"--rate must be > 0, got {rate}")
    pubs = {}
    for m in msgs:
        if m.topic not in pubs:
            key = f"ammt/{pair}/{KEY_SUFFIX[m.topic]}"
            pubs[m.topic] = control_publisher(session, key, lossless=lossless)
    sent = 0
    least_timer_slack()
    try:
        while True:
            t_log0 = msgs[0].log_time
            t_wall0 = time.monotonic_ns() + 2_000_000
            for m in msgs:
                if stop is not None and stop.is_set():
                    return sent
                due = t_wall0 + int((m.log_time - t_log0) / rate)
                sleep_ns = due - time.monotonic_ns() - SPIN_NS
                if sleep_ns > 0:
                    time.sleep(sleep_ns * 1e-9)
                while time.monotonic_ns() < due:
                    pass
                pubs[m.topic].put(m.data if transform is None else transform(m))
                sent += 1
                if progress is not None:
                    progress(1)
                if on_put is not None:
                    on_put(m, time.monotonic_ns())
            if not loop:
                return sent
    finally:
        for p in pubs.values():
            p.undeclare()


class AsSlaveError(ValueError):
    """The log cannot stand in for a slave (not a slave's log, no s2m messages)."""


def check_slave_log(meta: dict[str, dict]) -> None:
    """Raise `AsSlaveError` unless the log is a slave service's (with its control
    parameters, which the master's pairing request must match)."""
    role = meta.get("run", {}).get("role")
    if role != "slave" or "control.slave" not in meta:
        raise AsSlaveError(
            "--as-slave replays a slave's log (`ammt slave --log`, or a demo's slave.mcap); "
            + (f"this one is the {role}'s" if role else "this one is no service's")
        )


class AsSlave:
    """Stand in for the recorded slave in front of a live master (see the module's
    docstring). A context manager: leaving it undeclares the token and the queryable."""

    def __init__(self, session, pair: str, meta: dict[str, dict], key: bytes | None) -> None:
        from bridge.net.pairing import PairingServer, new_boot_id, status_digest
        from bridge.net.transport import Keys
        from bridge.wire.auth import Authenticator

        check_slave_log(meta)
        run = meta["run"]
        self.scheme = run.get("scheme", "")
        self.params = status_digest(json.loads(meta["control.slave"]["params"]))
        self.boot = new_boot_id()
        self.pair = pair
        self._seq = {"/s2m/state": 0, "/s2m/telemetry": 0}
        self._lock = threading.Lock()
        self.paired = threading.Event()
        self.masters: list[int] = []
        self._auth = {
            t: Authenticator(key, pair, MAC_DIRECTION[t]) if key else None
            for t in ("/s2m/state", "/s2m/telemetry")
        }
        keys = Keys(pair)
        self.token = session.liveliness().declare_token(keys.alive("slave"))
        try:
            self.server = PairingServer(
                session,
                keys.root,
                self.boot,
                self.scheme,
                self.params,
                peer_alive=lambda: False,  # a log has no watchdog: a new master replaces
                on_paired=self._on_paired,
                next_seq=lambda: self._seq["/s2m/state"] + 1,
                auth_request=Authenticator(key, pair, "pair-request") if key else None,
                auth_reply=Authenticator(key, pair, "pair-reply") if key else None,
            )
        except Exception:
            self.token.undeclare()
            raise

    def _on_paired(self, master_boot: int, _next_seq: int) -> None:
        self.masters.append(master_boot)
        self.paired.set()

    @property
    def refused(self) -> dict[str, int]:
        return dict(self.server.refused)

    def restamp(self, m: LogMessage) -> bytes:
        """A recorded s2m message as this stand-in sends it now."""
        cls = WIRE_TOPICS[m.topic]
        msg: Any = cls.from_log(m.data)
        with self._lock:
            self._seq[m.topic] += 1
            seq = self._seq[m.topic]
        now = monotonic_ns()
        fields = {"seq": seq, "t_send_ns": now, "boot": self.boot}
        if m.topic == "/s2m/state":
            fields.update(t_echo_ns=0, t_echo_rx_ns=0)  # no master message was echoed
        data = dataclasses.replace(msg, **fields).to_wire()
        auth = self._auth.get(m.topic)
        return data if auth is None else auth.sign(data)

    def wait_paired(self, timeout_s: float, stop: threading.Event | None = None) -> bool:
        t_end = time.monotonic() + timeout_s
        while not self.paired.wait(0.05):
            if (stop is not None and stop.is_set()) or time.monotonic() > t_end:
                return False
        return True

    def close(self) -> None:
        self.server.undeclare()
        try:
            self.token.undeclare()
        except Exception:
            pass

    def __enter__(self) -> AsSlave:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def alive(session, pair: str, role: str, within_s: float = 0.6) -> bool:
    """Whether a process of `role` holds its liveliness token on `pair`, asked until
    `within_s` has passed (at least twice: a new session hears the tokens within a few
    hundred ms)."""
    from bridge.net.transport import Keys

    key = Keys(pair).alive(role)
    t_end = time.monotonic() + within_s
    for i in range(1 << 30):
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=0.3)):
            return True
        if i >= 1 and time.monotonic() >= t_end:
            return False
    return False
