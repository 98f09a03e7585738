"""A service's Zenoh endpoint: its session, keys, egress shim and queryables."""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from bridge.net.security import tls_diagnosis
from bridge.net.transport import (
    ConfigHook,
    Keys,
    RoleEndpoints,
    ShimPump,
    TransportConfig,
    TransportError,
    control_publisher,
    open_session,
    query_control,
)
from bridge.wire.control import ControlAuth
from bridge.wire.link import LinkSettings

log = logging.getLogger("ammt.endpoint")


class Endpoint:
    """One service's Zenoh side: session, egress publisher behind the link shim, the
    liveliness token and the status and link queryables. A context manager: leaving the
    `with` block (or `close()`) undeclares everything and closes the session, which a
    process with callback subscribers must do to exit.

    The liveliness token is declared by `refuse_if_running` once it has found no other
    process of the role (or by `announce()`): asked before this process's own token exists,
    every answer is another's. (Asked after, a client's own token came back once or twice,
    locally and echoed by its router, so counting "answers - 1" refused a lone master.)"""

    def __init__(
        self,
        role: str,
        tc: TransportConfig,
        out_key: str,
        link: LinkSettings,
        status,
        seed: int | None = None,
        configure: ConfigHook | None = None,
        control: ControlAuth | None = None,
    ) -> None:
        self.role = role
        self.tc = tc
        self.keys = Keys(tc.pair)
        self.session = open_session(tc, configure)  # configure: TLS and access control
        if tc.mode == "peer" and any(True for _ in self.session.info.routers_zid()):
            # measured (zenoh 1.10): a router routes for its clients, not between two peers
            log.warning(
                "the %s is a Zenoh peer connected to a router (%s): a router does not route "
                "between peers, so the other side may never hear it; use mode client",
                role,
                ", ".join(tc.connect),
            )
        self.subscribers: list = []
        self._closed = False
        self._announced = False
        try:
            self.publisher = control_publisher(self.session, out_key)
            self.pump = ShimPump(self.publisher.put, link, seed=seed, name=f"{role}-link")
            self.roles = RoleEndpoints(
                self.session, self.keys, role, status, self.pump, control=control
            )
            self.roles.declare(token=False)
        except zenoh.ZError as e:
            self.session.close()
            raise TransportError(
                f"cannot declare the {role}'s keys under {self.keys.root}: {e}"
            ) from None
        except Exception:
            self.session.close()
            raise

    def subscribe(self, key: str, callback) -> None:
        self.subscribers.append(self.session.declare_subscriber(key, callback))

    def peer_alive(self, peer: str) -> bool:
        replies = self.session.liveliness().get(self.keys.alive(peer), timeout=0.5)
        return any(r.ok is not None for r in replies)

    def announce(self) -> None:
        """Declare this process's liveliness token (idempotent)."""
        if not self._announced:
            self._announced = True
            self.roles.declare_token()

    def refuse_if_running(self, role: str) -> None:
        """A second process of this role for the same pair is refused at start: one line,
        before it touches anything. Then this one's liveliness token is declared.

        With the pair key, presence is proven: another process of the role counts only if
        it answers a sealed status query with a sealed reply (otherwise an outsider's bare
        liveliness token would keep the real master from starting). A token
        without such an answer is logged and ignored. Without a key there is nothing to
        prove with, and a token counts."""

        def tokens() -> int:
            replies = self.session.liveliness().get(self.keys.alive(role), timeout=0.3)
            return sum(r.ok is not None for r in replies)

        def others() -> int:
            if self.roles.control is None:
                return tokens()
            mine = self.roles.status().get("boot")
            key = self.keys.status(role)
            answers = query_control(self.session, key, "status", self.roles.control, 1.0)
            return sum(
                ok and got == key and isinstance(v, dict) and v.get("boot") != mine
                for got, ok, v in answers
            )

        if not self._announced:
            # the peers' tokens and queryables reach a new session within a few hundred ms:
            # ask again
            n = others()
            for _ in range(2 if self.roles.control is not None else 1):
                if n >= 1:
                    break
                time.sleep(0.3)
                n = others()
            if n >= 1:
                raise TransportError(
                    f"another {role} is already running on {self.keys.root}: refusing to start "
                    f"a second one (stop it, or use another --pair)"
                )
            if self.roles.control is not None and tokens() >= 1:
                log.warning(
                    "a liveliness token of a %s is declared on %s, but nothing answers with "
                    "the pair key: not a %s of this pair; starting",
                    role,
                    self.keys.root,
                    role,
                )
        self.announce()

    def wait_peer(self, peer: str, timeout_s: float, stop: threading.Event) -> None:
        self.announce()  # the peer may be waiting for this one's token too
        t_end = time.monotonic() + timeout_s
        while not stop.is_set():
            if self.peer_alive(peer):
                return
            if time.monotonic() > t_end:
                tls = tls_diagnosis(self.tc.connect, self.tc.security)
                raise TransportError(
                    f"no {peer} answered on {self.keys.alive(peer)} within {timeout_s:g} s"
                    + (tls or f" (is `ammt {peer}` running with the same pair and endpoints?)")
                )
            time.sleep(0.05)

    def query_status(self, peer: str) -> dict | None:
        key = self.keys.status(peer)
        for got, ok, value in query_control(self.session, key, "status", self.roles.control):
            if ok and got == key and isinstance(value, dict):
                return value
        return None

    def __enter__(self) -> Endpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the shim pump, undeclare every key and close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.pump.close()
        for h in self.subscribers + self.roles.handles:
            try:
                h.undeclare()
            except zenoh.ZError:
                pass
        self.session.close()
