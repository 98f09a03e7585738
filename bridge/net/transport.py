"""Transport over Eclipse Zenoh 1.x: session set-up, key expressions, receive inboxes and
the egress link shim pump.

Key expressions, all under `ammt/<pair>/` so two pairs on one network never cross-talk:
  m2s/state          MasterToSlave at the master's send rate
  s2m/state          SlaveToMaster at the slave's loop rate
  s2m/telemetry      SlaveTelemetry a few times a second
  <role>/alive       liveliness token of the master or slave service
  <role>/status      queryable: JSON with mode, loop statistics, link settings, counters
  <role>/link        queryable: JSON of the role's egress link settings; parameters
                     (`?delay_ms=100;jitter_ms=5`) or a JSON payload change them at run time
A reply carries its own key (`ammt/<pair>/<role>/status`, never the query's wildcard) and
encoding application/json, so one query on `ammt/<pair>/*/status` (`query_json`,
consolidation NONE) gets every role's answer and tells them apart.
Control traffic is express, REAL_TIME priority, congestion control DROP (a late control
message is worth less than the next one).

Topology (measured with eclipse-zenoh 1.10; `tests/net/test_topology.py`,
`tests/services/test_third_shell.py`): a Zenoh peer routes for the clients connected to it,
never between two other peers, and a router does not route between two peers either. So a
third process must be a *client* of a node that sees both services: the slave's listening
peer (peer set-up) or a router (`ammt router`), with master and slave as the router's
clients. A third *peer* on the slave's endpoint saw the
master only when gossip had let it connect to the master's own listener, a race it usually
lost. Nothing listens unless an endpoint says so (`listen/endpoints` is always written,
empty by default: Zenoh's peer default is tcp/[::]:0, every interface).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import re
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import zenoh

from bridge.net.security import SecurityConfig, apply_security, check_identity, tls_diagnosis
from bridge.wire.clock import Clock, WallClock
from bridge.wire.control import REFUSAL, ControlAuth
from bridge.wire.link import ALLOWED, LinkSettings, LinkShim, show_value
from bridge.wire.messages import MasterToSlave, SlaveTelemetry, SlaveToMaster, WireError
from bridge.wire.ring import IntRing

log = logging.getLogger("ammt.transport")
T = TypeVar("T", MasterToSlave, SlaveToMaster, SlaveTelemetry)

ENCODING = "application/msgpack"
JSON = zenoh.Encoding.APPLICATION_JSON
SEALED = zenoh.Encoding.APPLICATION_OCTET_STREAM
"""A reply sealed with the pair key (`bridge.wire.control`): msgpack and a MAC."""
"""The encoding of every query reply (status, link, router status, errors)."""
PAIR_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
MODES = ("peer", "client", "router")
TOOL_MODE = "client"
"""The mode of `ammt status`, `link`, `record` and `replay` (a peer, or a router, routes
everything it sees to its clients)."""
ENDPOINT_RE = re.compile(
    r"^(?P<proto>tcp|udp|tls|quic|ws)/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+)"
    r":(?P<port>[0-9]{1,5})(?P<rest>[?#].*)?$"
)
"""`tcp/127.0.0.1:7447`, `tls/[::1]:7447`, `tcp/slave.lab:7447#iface=eth1`, ..."""
STATS_WINDOW = 2000
"""Live statistics (status queries, telemetry) look at the newest samples only, so their cost
does not grow with the run."""


class TransportError(RuntimeError):
    """The transport could not start (bad endpoint, port in use, ...): one clear line."""


def check_endpoint(ep: object) -> str:
    """A Zenoh endpoint like tcp/127.0.0.1:7447 (port 0-65535; `unixsock-stream/PATH`
    too), else ValueError naming it."""
    if not isinstance(ep, str):
        raise ValueError(f"endpoint {ep!r} is not a string like tcp/127.0.0.1:7447")
    if ep.startswith("unixsock-stream/") and len(ep) > len("unixsock-stream/"):
        return ep
    m = ENDPOINT_RE.match(ep)
    if not m or int(m["port"]) > 65535:
        raise ValueError(
            f"endpoint {ep!r} is not like tcp/127.0.0.1:7447 (tcp, udp, tls, quic or ws; "
            f"HOST:PORT with a port 0-65535)"
        )
    return ep


def on_loopback(ep: str) -> bool:
    """Whether an endpoint stays on this host: 127.0.0.0/8, ::1, localhost, or a Unix
    socket. Any other address (a LAN address, 0.0.0.0, a host name) reaches others."""
    if ep.startswith("unixsock-stream/"):
        return True
    m = ENDPOINT_RE.match(ep)
    if m is None:
        return False
    host = m["host"].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: wherever it resolves


def listens_everywhere(ep: str) -> bool:
    """Whether an endpoint listens on every interface (0.0.0.0 or [::])."""
    m = ENDPOINT_RE.match(ep)
    return m is not None and m["host"] in ("0.0.0.0", "[::]", "[0:0:0:0:0:0:0:0]")


@dataclass
class TransportConfig:
    pair: str = "demo"
    """Names this master-slave pair: keys live under ammt/<pair>/."""
    mode: str = "peer"
    """peer (default: master and slave connected directly), client (through a router, or
    as a tool: a client sees everything the node it connects to routes) or router."""
    listen: tuple[str, ...] = ()
    """Zenoh endpoints to listen on, e.g. "tcp/127.0.0.1:7447"; none: listen nowhere (a
    client never listens)."""
    connect: tuple[str, ...] = ()
    """Zenoh endpoints to connect to (a client needs one: the slave's or a router's)."""
    multicast_scouting: bool = False
    """Off by default: explicit endpoints on 127.0.0.1 for one-machine runs."""
    lease_ms: int = 0
    """Link lease (how soon a frozen peer is declared gone); 0: Zenoh's default (10 s)."""
    security: SecurityConfig = field(default_factory=SecurityConfig)
    """The `[security]` table: mutual TLS and access control (`bridge.net.security`); off
    by default."""

    def __post_init__(self) -> None:
        if not PAIR_RE.match(self.pair):
            raise ValueError(f"pair {self.pair!r} must be 1-64 letters, digits, '-' or '_'")
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r}; allowed: {', '.join(MODES)}")
        self.listen = tuple(check_endpoint(ep) for ep in self.listen)
        self.connect = tuple(check_endpoint(ep) for ep in self.connect)
        if self.mode == "client" and self.listen:
            raise ValueError(
                f"mode = 'client' listens nowhere, but listen = {list(self.listen)}: set "
                f"listen = [] (a client reaches the others through what it connects to)"
            )
        if self.mode == "client" and not self.connect:
            raise ValueError(
                "mode = 'client' needs connect = [an endpoint of the slave or a router]"
            )
        if self.mode == "router" and not (self.listen or self.connect):
            raise ValueError("mode = 'router' needs listen (or connect) endpoints")
        if self.lease_ms < 0:
            raise ValueError(f"lease_ms must be >= 0, got {self.lease_ms}")
        if self.security.enabled:
            for ep in self.listen + self.connect:
                if not ep.startswith("tls/"):
                    raise ValueError(
                        f"endpoint {ep!r}: with [security] every endpoint is tls/HOST:PORT"
                    )
            # a router belongs to the pair its certificate names
            check_identity(self.security, None if self.mode == "router" else self.pair)


class Keys:
    def __init__(self, pair: str) -> None:
        root = f"ammt/{pair}"
        self.root = root
        self.m2s = f"{root}/m2s/state"
        self.s2m = f"{root}/s2m/state"
        self.telemetry = f"{root}/s2m/telemetry"

    def alive(self, role: str) -> str:
        return f"{self.root}/{role}/alive"

    def status(self, role: str) -> str:
        return f"{self.root}/{role}/status"

    def link(self, role: str) -> str:
        return f"{self.root}/{role}/link"


ConfigHook = Callable[[zenoh.Config], None]
"""Changes a session's Zenoh config after `zenoh_config` has built it (tests, tools)."""


def zenoh_config(tc: TransportConfig, configure: ConfigHook | None = None) -> zenoh.Config:
    """The Zenoh config of every session ammt opens (services, tools, `ammt router`): the one
    place to extend; TLS and access control come from `tc.security`, then `configure` runs
    last. Listening is explicit: with no
    `listen` endpoint nothing listens (Zenoh would otherwise listen on tcp/[::]:0 as a peer,
    tcp/[::]:7447 as a router)."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(tc.mode))
    c.insert_json5("scouting/multicast/enabled", json.dumps(tc.multicast_scouting))
    if tc.mode != "client":  # a client has no listen endpoints to configure
        c.insert_json5("listen/endpoints", json.dumps(list(tc.listen)))
    if tc.connect:
        c.insert_json5("connect/endpoints", json.dumps(list(tc.connect)))
        # a restarted peer is reconnected within about 0.2 s (Zenoh's default backs off from
        # 1 s to 4 s: a restarted slave got its first m2s 3.4 s after it was ready)
        c.insert_json5(
            "connect/retry",
            json.dumps({"period_init_ms": 100, "period_max_ms": 200, "period_increase_factor": 2}),
        )
    if tc.lease_ms:
        c.insert_json5("transport/link/tx/lease", str(tc.lease_ms))
    apply_security(
        c,
        tc.security,
        None if tc.mode == "router" else tc.pair,
        tc.listen,
        tc.connect,
    )
    if configure is not None:
        configure(c)
    return c


def open_session(tc: TransportConfig, configure: ConfigHook | None = None) -> zenoh.Session:
    try:
        return zenoh.open(zenoh_config(tc, configure))
    except zenoh.ZError as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        msg = re.sub(r"\s+at \S+\.rs:\d+\.?\s*$", "", msg)  # the Rust source location
        where = ", ".join(tc.listen) or ", ".join(tc.connect) or "default endpoints"
        if "in use" in msg.lower() or "addrinuse" in msg.lower():
            raise TransportError(f"cannot listen on {where}: address already in use") from None
        if tc.mode == "client" and "unable to connect" in msg.lower():
            tls = tls_diagnosis(tc.connect, tc.security)
            if tls:
                raise TransportError(f"cannot connect to {', '.join(tc.connect)}{tls}") from None
            raise TransportError(
                f"cannot connect to {', '.join(tc.connect)}: nothing answers there (is the "
                f"slave or the router running, and is that its endpoint?)"
            ) from None
        raise TransportError(f"cannot open a Zenoh session on {where}: {msg}") from None


def query_json(
    session: zenoh.Session,
    selector: str,
    timeout: float = 2.0,
    payload: bytes | None = None,
    raw: bool = False,
) -> list[tuple[str | None, bool, Any]]:
    """Every reply to a query, as (reply key, ok, decoded JSON), in arrival order. Target ALL
    and consolidation NONE: a wildcard (`ammt/<pair>/*/status`) gets one reply per answering
    queryable, not only the first. An error reply has no key (None) and ok False; a payload
    that is not JSON comes back as its text; `raw`: every payload as its bytes."""
    out: list[tuple[str | None, bool, Any]] = []
    replies = session.get(
        selector,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout,
        payload=payload,
    )
    for r in replies:
        sample = r.ok
        if sample is not None:
            key: str | None = str(sample.key_expr)
            data = sample.payload.to_bytes()
        elif r.err is not None:
            key, data = None, r.err.payload.to_bytes()
        else:
            continue
        out.append((key, sample is not None, data if raw else _json_or_text(data)))
    return out


def query_control(
    session: zenoh.Session,
    selector: str,
    purpose: str,
    control: ControlAuth | None,
    timeout: float = 2.0,
) -> list[tuple[str | None, bool, Any]]:
    """`query_json` for a status or link query (`purpose`): without `control`, the same;
    with it (the pair's key), the request sealed, the selector's link parameters
    (`?delay_ms=100`) moved into its sealed body (the service reads no unsigned ones), and
    every reply opened: a reply not sealed with the key for this request comes back as an
    error (None, False, {"error": ...}), so nothing an outsider answers is taken. A bad
    parameter raises ValueError (`parse_link_query`)."""
    if control is None:
        return query_json(session, selector, timeout)
    selector, _, params = selector.partition("?")
    body = json.dumps(parse_link_query(params, None)).encode() if params else b""
    sealed, nonce = control.request(purpose, body, time.time_ns())
    out: list[tuple[str | None, bool, Any]] = []
    for key, ok, value in query_json(session, selector, timeout, payload=sealed, raw=True):
        if not ok:
            out.append((key, ok, _json_or_text(value)))
            continue
        try:
            opened = control.open_reply(purpose, nonce, value)
        except WireError:
            out.append((None, False, {"error": f"{key}: a reply not sealed with the pair key"}))
            continue
        out.append((key, True, _json_or_text(opened)))
    return out


def _json_or_text(data: bytes) -> Any:
    try:
        return json.loads(data)
    except ValueError:
        return data.decode("utf-8", "replace")


def control_publisher(session: zenoh.Session, key: str, lossless: bool = False) -> zenoh.Publisher:
    """A publisher of control traffic: DROP under congestion, or BLOCK when `lossless` (a
    replay for tools: what was recorded arrives, late rather than not at all)."""
    return session.declare_publisher(
        key,
        encoding=zenoh.Encoding(ENCODING),
        express=True,
        priority=zenoh.Priority.REAL_TIME,
        congestion_control=zenoh.CongestionControl.BLOCK
        if lossless
        else zenoh.CongestionControl.DROP,
    )


class ShimPump:
    """Egress through a `LinkShim` on the wall clock: `submit` hands a payload to the shim,
    and a thread publishes each one when the shim releases it. With nothing to delay (the
    message is due at once) it is published in the caller's thread, with no hand-over.

    Nothing the shim computes may stop the egress: an exception from it (in `submit` or in
    the thread) is logged once and counted (`shim_errors`), the settings go back to the last
    ones that worked, and the thread carries on."""

    def __init__(
        self,
        put: Callable[[bytes], None],
        settings: LinkSettings | None = None,
        clock: Clock | None = None,
        seed: int | None = None,
        name: str = "link",
    ) -> None:
        self.put = put
        self.clock = clock or WallClock()
        self.shim: LinkShim[bytes] = LinkShim(settings, seed=seed)
        self._good = self.shim.settings  # the last settings a send went through with
        self._cv = threading.Condition()
        self._stop = False
        self.lateness_ns = IntRing(200_000)
        """How late each delayed message was published against its release time."""
        self.put_errors = 0
        self.shim_errors = 0
        self._thread = threading.Thread(target=self._run, name=f"ammt-{name}", daemon=True)
        self._thread.start()

    @property
    def settings(self) -> LinkSettings:
        return self.shim.settings

    def set_settings(self, s: LinkSettings) -> None:
        with self._cv:
            self.shim.settings = s
            self._cv.notify()

    def change_settings(self, **changes: Any) -> LinkSettings:
        """Validate and apply some changes at once (`LinkSettings.replace`: ValueError on a
        bad name or value, the settings unchanged); returns the new settings."""
        with self._cv:
            new = self.shim.settings.replace(**changes)
            self.shim.settings = new
            self._cv.notify()
            return new

    def _passthrough(self) -> bool:
        # nothing to shape and nothing still in flight (which a message must not overtake);
        # called with the lock held
        return self.shim.passthrough and not self.shim.in_flight

    def _publish(self, payload: bytes) -> None:
        try:
            self.put(payload)
        except Exception as e:  # a closed session at shutdown; never kill the loop for it
            self.put_errors += 1
            if self.put_errors == 1:
                log.warning("publish failed: %s", e)

    def _shim_failed(self, e: Exception, where: str) -> None:
        """Called with the lock held."""
        self.shim_errors += 1
        if self.shim_errors == 1:
            log.error(
                "link shim failed in %s (%s: %s); back to the settings %s",
                where,
                type(e).__name__,
                e,
                self._good.as_dict(),
                exc_info=e,
            )
        if self.shim.settings != self._good:
            self.shim.settings = self._good

    def submit(self, payload: bytes) -> None:
        # Messages are taken off the shim and published under one lock, by whichever thread
        # finds them due, so they leave in release order. A put with congestion control DROP
        # does not block, so holding the lock across it is short.
        with self._cv:
            if self._passthrough():
                self.shim.sent += 1
                self.shim.delivered += 1
                self._publish(payload)
                return
            try:
                now = self.clock.now_ns()
                first = self.shim.next_due_ns()
                try:
                    self.shim.send(now, payload, size=len(payload))
                except Exception as e:
                    failed = self.shim.settings
                    self._shim_failed(e, "send")
                    if self.shim.settings == failed:
                        return  # the message is lost, counted in shim_errors
                    self.shim.send(now, payload, size=len(payload))  # once more, as before
                self._good = self.shim.settings
                nxt = self.shim.next_due_ns()
                if nxt is not None and nxt <= now:
                    for p in self.shim.pop_due(now):
                        self._publish(p)
                elif nxt is not None and (first is None or nxt < first):
                    self._cv.notify()
            except Exception as e:  # never let the link stop the caller's loop
                self._shim_failed(e, "submit")

    def _run(self) -> None:
        with self._cv:
            while not self._stop:
                try:
                    self._step()
                except Exception as e:
                    self._shim_failed(e, "the pump thread")
                    self._cv.wait(0.01)  # no busy loop if it keeps failing

    def _step(self) -> None:
        """One turn of the thread: sleep towards the next release, or publish what is due.
        Called with the lock held."""
        nxt = self.shim.next_due_ns()
        now = self.clock.now_ns()
        if nxt is None:
            self._cv.wait(0.1)
            return
        if nxt > now:
            # capped: a release far away (a long delay) is re-checked now and then
            self._cv.wait(min((nxt - now) * 1e-9, 1.0))
            return
        ready = self.shim.pop_due(now)
        self.lateness_ns.append(now - nxt)
        for p in ready:
            self._publish(p)

    def counters(self) -> dict[str, int]:
        with self._cv:
            c = self.shim.counters()
            c["shim_errors"] = self.shim_errors
            c["put_errors"] = self.put_errors
            return c

    def close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=1.0)


def _one_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def parse_link_query(parameters: str, payload: bytes | None) -> dict[str, Any]:
    """Changes for `LinkSettings.replace` from a query's parameters (`a=1;b=2`, `&` works
    too) or JSON payload (the parameters win). Values are numbers except jitter_dist. Every
    name and value is checked here (against `LinkSettings`): a bad one raises ValueError
    with one line naming the key, the value and what is allowed."""
    changes: dict[str, Any] = {}
    if payload:
        try:
            obj = json.loads(payload)
        except ValueError:
            raise ValueError("link query payload is not JSON") from None
        if not isinstance(obj, dict):
            raise ValueError("link query payload must be a JSON object")
        changes.update(obj)
    for part in re.split(r"[;&]", parameters or ""):
        if not part.strip():
            continue
        k, _, v = part.partition("=")
        k = k.strip()
        if k == "jitter_dist":
            changes[k] = v.strip()
            continue
        if k not in ALLOWED:
            LinkSettings().replace(**{k: v})  # raises: unknown setting, and what is allowed
        try:
            changes[k] = float(v)
        except ValueError:
            raise ValueError(
                f"{k} = {show_value(v)} is not a number; must be {ALLOWED[k]}"
            ) from None
    base = LinkSettings()
    # one key at a time, so the error names it; the values come back as LinkSettings keeps
    # them (a whole-number queue_limit as an int)
    return {k: getattr(base.replace(**{k: v}), k) for k, v in changes.items()}


@dataclass
class RoleEndpoints:
    """What every service declares: liveliness, status and link queryables. With `control`
    (the pair's key) a query is answered only when sealed with the key, and the answer is
    sealed (`bridge.wire.control`); any other query gets `REFUSAL`, changes nothing and is
    counted in `refused` (by kind), which the status reports."""

    session: zenoh.Session
    keys: Keys
    role: str
    status: Callable[[], dict]
    pump: ShimPump
    control: ControlAuth | None = None
    handles: list = field(default_factory=list)
    refused: Counter[str] = field(default_factory=Counter)

    def declare(self, token: bool = True) -> None:
        """The status and link queryables, and the liveliness token unless `token` is False
        (then `declare_token()` later)."""
        s = self.session
        if token:
            self.declare_token()
        self.handles.append(s.declare_queryable(self.keys.status(self.role), self._on_status))
        self.handles.append(s.declare_queryable(self.keys.link(self.role), self._on_link))

    def declare_token(self) -> None:
        self.handles.append(self.session.liveliness().declare_token(self.keys.alive(self.role)))

    def _opened(self, query: zenoh.Query, purpose: str) -> tuple[bytes | None, bytes | None]:
        """(the request's body, its nonce): the payload as it came without a key; with one,
        the sealed request opened, or (None, None) once refused (answered, counted)."""
        payload = query.payload.to_bytes() if query.payload is not None else None
        if self.control is None:
            return payload, None
        try:
            req = self.control.open_request(purpose, payload or b"", time.time_ns())
        except WireError as e:
            self.refused[f"{purpose}:{e.kind}"] += 1
            if sum(self.refused.values()) == 1:
                log.warning("refused a %s query without the pair key (%s); counted", purpose, e)
            self._reply_err(query, REFUSAL.format(purpose=purpose))
            return None, None
        return req.body, req.nonce

    def _answer(self, query: zenoh.Query, purpose: str, key: str, value: object, nonce) -> None:
        if self.control is None:
            reply_json(query, key, value)
        else:
            sealed = self.control.reply(purpose, nonce, json.dumps(value).encode())
            query.reply(key, sealed, encoding=SEALED)

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            _, nonce = self._opened(query, "status")
            if self.control is not None and nonce is None:
                return
            value = self.status()
            if isinstance(value, dict):
                value = {
                    **value,
                    "control_plane": {
                        "authenticated": self.control is not None,
                        "refused": dict(self.refused),
                    },
                }
            self._answer(query, "status", self.keys.status(self.role), value, nonce)
        except Exception as e:  # never let a query kill the service
            log.warning("status query failed: %s", e)

    def _on_link(self, query: zenoh.Query) -> None:
        # A bad query gets an error reply, {"error": "<one line>"}, and changes nothing;
        # nothing raised here reaches the service. With a key the changes are in the sealed
        # body (the query's parameters, which nobody signs, are not read).
        try:
            body, nonce = self._opened(query, "link")
            if self.control is not None and nonce is None:
                return
            try:
                params = "" if self.control is not None else str(query.parameters)
                changes = parse_link_query(params, body)
                if changes:
                    old = self.pump.settings
                    new = self.pump.change_settings(**changes)
                    if new != old:
                        log.info("link settings changed: %s", changes)
            except (ValueError, TypeError) as e:
                log.info("link query refused: %s", _one_line(e))
                self._reply_err(query, _one_line(e))
                return
            value = self.pump.settings.as_dict()
            self._answer(query, "link", self.keys.link(self.role), value, nonce)
        except Exception as e:
            log.warning("link query failed: %s", _one_line(e))
            self._reply_err(query, f"link query failed: {_one_line(e)}")

    @staticmethod
    def _reply_err(query: zenoh.Query, message: str) -> None:
        try:
            query.reply_err(json.dumps({"error": message}), encoding=JSON)
        except Exception as e:  # the querier gone, the session closing
            log.warning("query error reply failed: %s", _one_line(e))


def reply_json(query: zenoh.Query, key: str, value: object) -> None:
    """Answer a query on the answerer's own key (not the query's, which may be a wildcard)
    with JSON, encoding application/json."""
    query.reply(key, json.dumps(value), encoding=JSON)
