"""Authenticated control-plane exchanges (status and link queries) of a keyed pair.

With a pair key a service answers a status or link query only when the request is sealed
with the key, and seals its reply, so that nobody outside the pair can read its state or
change its link (an outsider's `loss=1` on s2m would otherwise take the slave's news
from the master), and a tool knows it talks to the real service.

A request is msgpack `[1, purpose, t_ns, nonce, body]` with the MAC of context
`<purpose>-request` (`bridge.wire.auth`); `t_ns` is the sender's wall clock and `nonce` 16
random bytes. The receiver takes a request only within `WINDOW_NS` of its own wall clock
(two lab hosts' clocks: within seconds of each other; a 3.7 s offset is tested) and only
once (`Nonces` remembers the nonces of the window), so a captured request cannot be
replayed. A reply is msgpack `[nonce, body]` with the MAC of context `<purpose>-reply`:
bound to the one request it answers. The bodies are JSON (the link changes asked; the
status or link settings answered).

Why a request was refused ("mac", "window", "replay", "shape") is counted by the service and
never told in detail: the refusal says only that the pair's control plane needs its key.
"""

from __future__ import annotations

import collections
import os
from dataclasses import dataclass

import msgpack

from bridge.wire.auth import Authenticator
from bridge.wire.messages import WireError

PURPOSES = ("status", "link")
VERSION = 1
NONCE_BYTES = 16
WINDOW_NS = 30_000_000_000
"""A request older or newer than this, by the receiver's wall clock, is refused."""
NONCES_KEPT = 100_000
"""At most this many nonces remembered (a flood of valid requests, which needs the key,
cannot grow the memory without bound; past it the oldest are forgotten early)."""
REFUSAL = (
    "refused: this pair's {purpose} queries need the pair key "
    "(give it with --key FILE, or [pairing] key_file)"
)
"""What an unauthenticated querier is told, whatever was wrong: nothing of the service."""


@dataclass(frozen=True)
class ControlRequest:
    purpose: str
    t_ns: int
    nonce: bytes
    body: bytes


class Nonces:
    """The nonces of requests taken within the window: each is taken once."""

    def __init__(self, window_ns: int = WINDOW_NS, kept: int = NONCES_KEPT) -> None:
        self.window_ns = window_ns
        self.kept = kept
        self._seen: collections.OrderedDict[bytes, int] = collections.OrderedDict()

    def take(self, nonce: bytes, now_ns: int) -> bool:
        """True the first time `nonce` is seen within the window, False after."""
        seen = self._seen
        while seen:
            t = next(iter(seen.values()))
            if now_ns - t <= 2 * self.window_ns and len(seen) < self.kept:
                break
            seen.popitem(last=False)
        if nonce in seen:
            return False
        seen[nonce] = now_ns
        return True


class ControlAuth:
    """Seals and opens the control-plane requests and replies of one pair (`PURPOSES`)."""

    def __init__(self, key: bytes, pair: str, window_ns: int = WINDOW_NS) -> None:
        self.window_ns = window_ns
        self._request = {p: Authenticator(key, pair, f"{p}-request") for p in PURPOSES}
        self._reply = {p: Authenticator(key, pair, f"{p}-reply") for p in PURPOSES}
        self.nonces = Nonces(window_ns)

    # the querier's side

    def request(self, purpose: str, body: bytes, now_ns: int) -> tuple[bytes, bytes]:
        """(the sealed request, its nonce: `open_reply` needs it)."""
        nonce = os.urandom(NONCE_BYTES)
        packed = msgpack.packb([VERSION, purpose, now_ns, nonce, body], use_bin_type=True)
        return self._request[purpose].sign(packed), nonce

    def open_reply(self, purpose: str, nonce: bytes, data: bytes) -> bytes:
        """The body of a reply to the request of `nonce`; `WireError` ("mac": not from a
        key holder, "shape", "replay": a reply to another request)."""
        payload = self._reply[purpose].verify(data)
        try:
            got_nonce, body = msgpack.unpackb(payload, raw=False)
        except (ValueError, TypeError, msgpack.ExtraData) as e:
            raise WireError("shape", f"a reply that does not decode: {e}") from None
        if not isinstance(body, bytes) or got_nonce != nonce:
            raise WireError("replay", "a reply to another request")
        return body

    # the service's side

    def open_request(self, purpose: str, data: bytes, now_ns: int) -> ControlRequest:
        """The request in `data` if sealed with the key, for `purpose`, within the window
        and not seen before; else `WireError` ("mac", "shape", "window", "replay")."""
        payload = self._request[purpose].verify(data)
        try:
            fields = msgpack.unpackb(payload, raw=False)
        except (ValueError, TypeError, msgpack.ExtraData) as e:
            raise WireError("shape", f"a request that does not decode: {e}") from None
        if not (isinstance(fields, list) and len(fields) == 5):
            raise WireError("shape", "a request is [version, purpose, t_ns, nonce, body]")
        version, got_purpose, t_ns, nonce, body = fields
        if (
            version != VERSION
            or got_purpose != purpose
            or not isinstance(t_ns, int)
            or not isinstance(nonce, bytes)
            or len(nonce) != NONCE_BYTES
            or not isinstance(body, bytes)
        ):
            raise WireError("shape", "a request of another version, purpose or layout")
        if abs(now_ns - t_ns) > self.window_ns:
            raise WireError("window", f"sent {(now_ns - t_ns) * 1e-9:.1f} s from now")
        if not self.nonces.take(nonce, now_ns):
            raise WireError("replay", "a request already taken")
        return ControlRequest(purpose, t_ns, nonce, body)

    def reply(self, purpose: str, nonce: bytes, body: bytes) -> bytes:
        """The sealed reply to the request of `nonce`."""
        return self._reply[purpose].sign(msgpack.packb([nonce, body], use_bin_type=True))
