"""Pairing: which incarnation of the other side this side listens to, and the handshake
that decides it.

Each process has an incarnation id (`boot`, random at start). Before anything is commanded
the master asks the slave to pair (`ammt/<pair>/slave/pair`, a queryable): the request
carries the master's incarnation, its scheme, a digest of its control parameters and the
sequence number of its next m2s message; the reply, the slave's incarnation and next s2m
sequence number, or a refusal with its reason. From then on each side accepts data only
from the incarnation it paired with (`PeerFilter`):

- another incarnation (a second master or slave, a replayed log, a forged sender) is
  rejected and counted ("foreign");
- a sequence number must advance, and by no more than the elapsed time allows at the
  peer's highest send rate ("stale", "seq-jump"): one forged packet with a huge sequence
  number cannot lock the real peer out. A message overtaken by a newer one (jitter
  reorders) is dropped as "overtaken", counted apart: it is the network's doing;
- a message that waited much longer than the pair's fastest ones is treated as silence
  ("old"): a queue seconds deep is an outage, not traffic. The age is measured against the
  smallest (arrival - send) time seen since pairing, so it needs no common clock; that
  reference may creep up by `DRIFT_ALLOWANCE` of the time since it was seen (two hosts'
  clocks drift apart by tens of ppm), and a handshake again with the same incarnation (the
  master re-pairs after every silence) keeps it, so a queue that built up during an outage
  cannot become the new reference.

The slave refuses a new master while its paired master is alive (heard within a pair
loss, `PAIR_LOSS_NS`); once that master is gone, a new handshake replaces it, and the new
master gets the robot as at a fresh start (`bridge.control.slave`). The master
re-pairs when its slave falls silent (a restarted slave is a new incarnation). With a pair
key, requests and replies carry a MAC of their own direction (`bridge.wire.auth`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import random
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import msgpack
import zenoh

from bridge.wire.auth import Authenticator
from bridge.wire.messages import INT_MAX, MasterToSlave, SlaveTelemetry, SlaveToMaster, WireError

log = logging.getLogger("ammt.pairing")

PAIR_VERSION = 1
REJECT_KINDS = ("unpaired", "before-pairing", "foreign", "overtaken", "stale", "seq-jump", "old")
QUIET_KINDS = frozenset({"unpaired", "before-pairing", "overtaken"})
"""Rejects that are expected (around a handshake, or a reordering link): logged at INFO,
not WARNING, and not in the `rejected_total` that telemetry reports."""
OVERTAKEN_WINDOW_NS = 250_000_000
"""A message behind the newest accepted one by no more than this much send time is
"overtaken" (reordered by jitter), beyond it "stale"."""
DRIFT_ALLOWANCE = 200e-6
"""How fast the age reference (the smallest delay seen) may creep up: 200 ppm, several
times two ordinary clocks' drift, far below any queue's growth (1 s per s)."""
BEFORE_PAIRING_NS = 1_000_000_000
"""For this long after a handshake, a message numbered before the one the handshake named
is one that was in flight (kind "before-pairing"); later it is "stale"."""


def params_digest(params_json: str) -> str:
    """A short digest of the control parameters both sides must share."""
    return hashlib.sha256(params_json.encode()).hexdigest()[:16]


def new_boot_id() -> int:
    """This process's incarnation on the wire (see `MasterToSlave.boot`)."""
    return random.SystemRandom().getrandbits(62) ^ os.getpid()


class PeerFilter:
    """Accepts the messages of one peer incarnation whose sequence numbers advance
    plausibly and whose age is bounded. Not thread-safe: the inbox calls it under its lock.

    `max_rate_hz`: the peer's highest send rate; a sequence number may advance by at most
    `slack + 2 * max_rate_hz * elapsed` since the last accepted one. `max_age_ns`: how much
    longer than the fastest message since pairing a message may have taken (0: no bound).
    """

    def __init__(self, max_rate_hz: float, max_age_ns: int, slack: int = 64) -> None:
        if not max_rate_hz > 0 or max_age_ns < 0 or slack < 1:
            raise ValueError("max_rate_hz must be > 0, max_age_ns >= 0 and slack >= 1")
        self.max_rate_hz = max_rate_hz
        self.max_age_ns = max_age_ns
        self.slack = slack
        self.peer_boot: int | None = None
        self.last_seq = -1
        self.last_accept_ns: int | None = None
        self.paired_seq = 0
        self.paired_ns = 0
        self.min_delay_ns: int | None = None
        self.min_delay_at_ns = 0
        self.last_t_send_ns = 0
        self.rejected: Counter[str] = Counter()

    def pair(self, boot: int, next_seq: int, now_ns: int) -> None:
        """Listen to incarnation `boot` from now on, whose next message is `next_seq`. The
        same incarnation again keeps its age reference, and what was accepted from it: a
        request that waited (a stalled receiver answers the queued ones) names a number
        below messages already taken, which must not become acceptable again, and the
        sequence allowance still counts from the last message accepted, so the messages
        sent while the request waited are not a "seq-jump"."""
        same = boot == self.peer_boot and self.last_accept_ns is not None
        if not same:
            self.min_delay_ns = None
        self.peer_boot = boot
        self.paired_seq = next_seq
        self.paired_ns = now_ns
        if same and self.last_seq >= next_seq - 1:
            return
        self.last_seq = next_seq - 1
        if not same:
            self.last_accept_ns = now_ns

    def unpair(self) -> None:
        self.peer_boot = None

    def check(self, boot: int, seq: int, t_send_ns: int, now_ns: int) -> str | None:
        """None to accept (and advance), else the kind of reject."""
        if self.peer_boot is None:
            return "unpaired"
        if boot != self.peer_boot:
            return "foreign"
        d = now_ns - t_send_ns
        ref = self.min_delay_ns
        if ref is not None:
            ref += int(DRIFT_ALLOWANCE * (now_ns - self.min_delay_at_ns))
        too_old = bool(self.max_age_ns and ref is not None and d - ref > self.max_age_ns)
        if seq <= self.last_seq:
            if seq < self.paired_seq and now_ns - self.paired_ns < BEFORE_PAIRING_NS:
                return "before-pairing"
            if (
                seq < self.last_seq
                and not too_old
                and 0 <= self.last_t_send_ns - t_send_ns <= OVERTAKEN_WINDOW_NS
            ):
                return "overtaken"
            return "stale"
        last = self.last_accept_ns
        elapsed = 0.0 if last is None else max(0, now_ns - last) * 1e-9
        if seq - self.last_seq > self.slack + 2.0 * self.max_rate_hz * elapsed:
            return "seq-jump"
        if too_old:
            return "old"
        if ref is None or d < ref:
            self.min_delay_ns, self.min_delay_at_ns = d, now_ns
        self.last_seq = seq
        self.last_t_send_ns = t_send_ns
        self.last_accept_ns = now_ns
        return None


# ------------------------------------------------------------------------------ handshake


def _int(name: str, v: object, lo: int = 0, hi: int = INT_MAX) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
        raise WireError("range", f"{name} must be an integer in [{lo}, {hi}], got {v!r}")
    return v


def _str(name: str, v: object, n: int = 64) -> str:
    if not isinstance(v, str) or len(v) > n:
        raise WireError("type", f"{name} must be a string of at most {n} characters")
    return v


@dataclass(frozen=True)
class PairRequest:
    """The master's request: who it is, what it runs, its next m2s sequence number."""

    master_boot: int
    scheme: str
    params: str
    next_seq: int

    def to_wire(self) -> bytes:
        return msgpack.packb(
            [PAIR_VERSION, self.master_boot, self.scheme, self.params, self.next_seq]
        )

    @classmethod
    def from_wire(cls, data: bytes) -> PairRequest:
        try:
            v = msgpack.unpackb(data)
        except Exception:
            raise WireError("undecodable", "not a pair request") from None
        if not isinstance(v, list) or len(v) != 5 or v[0] != PAIR_VERSION:
            raise WireError("shape", "not a pair request of this version")
        return cls(
            _int("master_boot", v[1]),
            _str("scheme", v[2]),
            _str("params", v[3]),
            _int("next_seq", v[4]),
        )


@dataclass(frozen=True)
class PairReply:
    """The slave's answer: accepted with its incarnation and next s2m sequence number, or
    refused with a reason."""

    accepted: bool
    slave_boot: int
    next_seq: int
    reason: str = ""

    def to_wire(self) -> bytes:
        return msgpack.packb(
            [PAIR_VERSION, self.accepted, self.slave_boot, self.next_seq, self.reason]
        )

    @classmethod
    def from_wire(cls, data: bytes) -> PairReply:
        try:
            v = msgpack.unpackb(data)
        except Exception:
            raise WireError("undecodable", "not a pair reply") from None
        if (
            not isinstance(v, list)
            or len(v) != 5
            or v[0] != PAIR_VERSION
            or not isinstance(v[1], bool)
        ):
            raise WireError("shape", "not a pair reply of this version")
        return cls(
            v[1], _int("slave_boot", v[2]), _int("next_seq", v[3]), _str("reason", v[4], 200)
        )


def pair_key(root: str) -> str:
    return f"{root}/slave/pair"


class PairingServer:
    """The slave's side of the handshake (a queryable on `ammt/<pair>/slave/pair`).

    `peer_alive()` says whether the currently paired master still counts as alive (the
    slave's watchdog has not tripped); `on_paired(master_boot, next_seq)` is called when a
    master is accepted; `next_seq()` gives the slave's next s2m sequence number."""

    def __init__(
        self,
        session: zenoh.Session,
        root: str,
        slave_boot: int,
        scheme: str,
        params: str,
        peer_alive: Callable[[], bool],
        on_paired: Callable[[int, int], None],
        next_seq: Callable[[], int],
        auth_request: Authenticator | None = None,
        auth_reply: Authenticator | None = None,
    ) -> None:
        self.slave_boot, self.scheme, self.params = slave_boot, scheme, params
        self.peer_alive, self.on_paired, self.next_seq = peer_alive, on_paired, next_seq
        self.auth_request, self.auth_reply = auth_request, auth_reply
        self.master_boot: int | None = None
        self.refused: Counter[str] = Counter()
        self._lock = threading.Lock()
        self.key = pair_key(root)
        self.handle = session.declare_queryable(self.key, self._on_query)

    def _refuse(self, query: zenoh.Query, why: str, kind: str) -> None:
        with self._lock:
            self.refused[kind] += 1
            first = self.refused[kind] == 1
        (log.warning if first else log.debug)("refused a pairing request: %s", why)
        # a refusal names what was wrong in words, and nothing of this slave: no
        # incarnation, sequence number or parameter digest (with the digest of a refusal an
        # outsider made its next request match, then paired once the link was cut)
        self._reply(query, PairReply(False, 0, 0, why))

    def _reply(self, query: zenoh.Query, reply: PairReply) -> None:
        data = reply.to_wire()
        if self.auth_reply is not None:
            data = self.auth_reply.sign(data)
        # its own key and encoding, as every reply of ours
        query.reply(self.key, data, encoding=zenoh.Encoding("application/msgpack"))

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            data = query.payload.to_bytes() if query.payload is not None else b""
            try:
                if self.auth_request is not None:
                    data = self.auth_request.verify(data)
                req = PairRequest.from_wire(data)
            except WireError as e:
                self._refuse(query, f"invalid request ({e})", e.kind)
                return
            if req.scheme != self.scheme:
                self._refuse(
                    query, f"the master runs {req.scheme}, this slave {self.scheme}", "mismatch"
                )
                return
            if req.params != self.params:
                log.info(
                    "the refused master's control parameters %s, this slave's %s",
                    req.params,
                    self.params,
                )
                self._refuse(
                    query,
                    "the master's control parameters differ from this slave's (both sides "
                    "need the same [control] settings)",
                    "mismatch",
                )
                return
            with self._lock:
                current = self.master_boot
                if current is not None and current != req.master_boot and self.peer_alive():
                    busy = True
                else:
                    busy = False
                    self.master_boot = req.master_boot
            if busy:
                self._refuse(
                    query, "this slave is paired with another master that is alive", "busy"
                )
                return
            self.on_paired(req.master_boot, req.next_seq)
            if current != req.master_boot:
                log.info("paired with master %x", req.master_boot)
            self._reply(query, PairReply(True, self.slave_boot, self.next_seq()))
        except Exception as e:  # never let a query kill the service
            log.warning("pairing query failed: %s", e)

    def undeclare(self) -> None:
        try:
            self.handle.undeclare()
        except zenoh.ZError:
            pass


class PairingError(RuntimeError):
    """The slave refused to pair (the reason says why)."""


def request_pairing(
    session: zenoh.Session,
    root: str,
    req: PairRequest,
    auth_request: Authenticator | None = None,
    auth_reply: Authenticator | None = None,
    timeout_s: float = 0.5,
) -> PairReply | None:
    """Ask the slave to pair: its reply, or None when no (valid) reply came in time.
    Raises `PairingError` when the slave refused."""
    data = req.to_wire()
    if auth_request is not None:
        data = auth_request.sign(data)
    refused: PairReply | None = None
    for r in session.get(pair_key(root), payload=data, timeout=timeout_s):
        if r.ok is None:
            continue
        raw = r.ok.payload.to_bytes()
        try:
            if auth_reply is not None:
                raw = auth_reply.verify(raw)
            reply = PairReply.from_wire(raw)
        except WireError as e:
            log.debug("ignored a pair reply: %s", e)
            continue
        if reply.accepted:
            return reply
        refused = reply
    if refused is not None:
        raise PairingError(refused.reason)
    return None


def status_digest(params: object) -> str:
    """`params_digest` of a JSON-able parameter record (sorted keys)."""
    return params_digest(json.dumps(params, sort_keys=True))


MESSAGE_RATE_CAP_HZ = {MasterToSlave: 4000.0, SlaveToMaster: 4000.0, SlaveTelemetry: 100.0}
"""The highest rate each message type may be sent at (the loops' caps)."""


def wait_paired(
    pair: Callable[[], PairReply | None], timeout_s: float, stop: threading.Event
) -> PairReply | None:
    """Call `pair` every 50 ms until it returns a reply, the timeout passes or `stop`."""
    t_end = time.monotonic() + timeout_s
    while not stop.is_set():
        reply = pair()
        if reply is not None:
            return reply
        if time.monotonic() > t_end:
            return None
        time.sleep(0.05)
    return None
