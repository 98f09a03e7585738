"""A service's Zenoh endpoint: its session, keys, egress shim and queryables."""

from __future__ import annotations

import json
import threading
import time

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


class Endpoint:
    """One service's Zenoh side: session, egress publisher behind the link shim, the
    liveliness token and the status and link queryables. A context manager: leaving the
    `with` block (or `close()`) undeclares everything and closes the session, which a
    process with callback subscribers must do to exit."""

    def __init__(
        self,
        role: str,
        tc: TransportConfig,
        out_key: str,
        link: LinkSettings,
        status,
        seed: int | None = None,
    ) -> None:
        self.role = role
        self.keys = Keys(tc.pair)
        self.session = open_session(tc)
        self.subscribers: list = []
        self._closed = False
        try:
            self.publisher = control_publisher(self.session, out_key)
            self.pump = ShimPump(self.publisher.put, link, seed=seed, name=f"{role}-link")
            self.roles = RoleEndpoints(self.session, self.keys, role, status, self.pump)
            self.roles.declare()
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

    def refuse_if_running(self, role: str) -> None:
        """A second process of this role for the same pair is refused at start: one line,
        before it touches anything. (Its own liveliness token is one of the answers.)"""

        def others() -> int:
            replies = self.session.liveliness().get(self.keys.alive(role), timeout=0.3)
            return sum(r.ok is not None for r in replies) - 1

        # the peers' tokens reach a new session within a few hundred ms: ask twice
        n = others()
        if n < 1:
            time.sleep(0.3)
            n = others()
        if n >= 1:
            raise TransportError(
                f"another {role} is already running on {self.keys.root}: refusing to start a "
                f"second one (stop it, or use another --pair)"
            )

    def wait_peer(self, peer: str, timeout_s: float, stop: threading.Event) -> None:
        t_end = time.monotonic() + timeout_s
        while not stop.is_set():
            if self.peer_alive(peer):
                return
            if time.monotonic() > t_end:
                raise TransportError(
                    f"no {peer} answered on {self.keys.alive(peer)} within {timeout_s:g} s "
                    f"(is `ammt {peer}` running with the same pair and endpoints?)"
                )
            time.sleep(0.05)

    def query_status(self, peer: str) -> dict | None:
        for r in self.session.get(self.keys.status(peer), timeout=2.0):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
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
