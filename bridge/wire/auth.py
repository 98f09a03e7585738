"""Message authentication: a pair key, and a MAC on every wire message.

With a pair key (32 random bytes, kept in a file both hosts hold: `ammt demo` makes a fresh
one per run), every message carries HMAC-SHA256(key, context || payload) truncated to
`MAC_BYTES`, appended to the msgpack payload. The context names the pair and the direction
(`m2s`, `s2m`, `telemetry`, `pair-request`, `pair-reply`), so a message of one direction or
pair cannot be replayed as another. A receiver with a key drops every message without a
valid MAC before decoding it: nothing unauthenticated reaches a controller. What the MAC does
not stop (a replay of a valid message of the same direction) the pairing and sequence rules
do (`bridge.net.pairing`).

Logs hold the payloads without the MAC (the MAC is the transport's envelope).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from pathlib import Path

from bridge.wire.messages import WireError

KEY_BYTES = 32
MAC_BYTES = 16
"""128 bits: the truncation HMAC-SHA256 is commonly used at (RFC 4868 uses 128 for
HMAC-SHA-256-128); a forgery needs about 2^128 tries."""
DIRECTIONS = ("m2s", "s2m", "telemetry", "pair-request", "pair-reply")


class PairKeyError(ValueError):
    """A key file that cannot be used (missing, wrong size, not hex)."""


def generate_key(path: str | Path) -> Path:
    """Write a fresh random key (hex) to `path`, readable by its owner only."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(secrets.token_hex(KEY_BYTES) + "\n")
    return p


def load_key(path: str | Path) -> bytes:
    """The key in `path`: 64 hex digits (surrounding white space ignored)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="ascii").strip()
    except FileNotFoundError:
        raise PairKeyError(f"pair key {p}: no such file (make one: ammt key -o {p})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise PairKeyError(f"pair key {p}: cannot read it ({e})") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise PairKeyError(f"pair key {p}: expected {2 * KEY_BYTES} hex digits") from None
    if len(key) != KEY_BYTES:
        raise PairKeyError(f"pair key {p}: expected {KEY_BYTES} bytes, found {len(key)}")
    return key


def key_file_is_private(path: str | Path) -> bool:
    """False when group or others may read the key file."""
    return not (Path(path).stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO))


class Authenticator:
    """Signs and verifies the messages of one pair and one direction."""

    __slots__ = ("context", "_base")

    def __init__(self, key: bytes, pair: str, direction: str) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"a pair key has {KEY_BYTES} bytes, got {len(key)}")
        if direction not in DIRECTIONS:
            raise ValueError(f"unknown direction {direction!r}; one of {', '.join(DIRECTIONS)}")
        self.context = f"ammt/1/{pair}/{direction}\0".encode()
        base = hmac.new(key, digestmod=hashlib.sha256)
        base.update(self.context)
        self._base = base

    def mac(self, payload: bytes) -> bytes:
        h = self._base.copy()
        h.update(payload)
        return h.digest()[:MAC_BYTES]

    def sign(self, payload: bytes) -> bytes:
        """The payload with its MAC appended."""
        return payload + self.mac(payload)

    def verify(self, data: bytes) -> bytes:
        """The payload of `data` if its MAC is valid; else `WireError` (kind "mac")."""
        if len(data) <= MAC_BYTES:
            raise WireError("mac", f"{len(data)} bytes: too short to carry a MAC")
        payload, tag = data[:-MAC_BYTES], data[-MAC_BYTES:]
        if not hmac.compare_digest(self.mac(payload), tag):
            raise WireError("mac", "the MAC does not match (wrong key, pair or direction)")
        return payload
