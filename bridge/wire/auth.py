"""Message authentication: a pair key, and a MAC on every wire message.

With a pair key (32 random bytes, kept in a file both hosts hold: `ammt demo` makes a fresh
one per run), every message carries HMAC-SHA256(key, context || payload) truncated to
`MAC_BYTES`, appended to the msgpack payload. The context names the pair and the direction
(`m2s`, `s2m`, `telemetry`, `pair-request`, `pair-reply`, and the control plane's requests
and replies), so a message of one direction or pair cannot be replayed as another. A
receiver with a key drops every message without a valid MAC before decoding it: nothing
unauthenticated reaches a controller. What the MAC does not stop (a replay of a valid
message of the same direction) the pairing and sequence rules do (`bridge.net.pairing`).

Logs hold the payloads without the MAC (the MAC is the transport's envelope).
"""

from __future__ import annotations

import hashlib
import hmac
import importlib
import os
import secrets
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bridge.wire.messages import WireError

KEY_BYTES = 32
MAC_BYTES = 16
"""128 bits: the truncation HMAC-SHA256 is commonly used at (RFC 4868 uses 128 for
HMAC-SHA-256-128); a forgery needs about 2^128 tries."""
DIRECTIONS = (
    "m2s",
    "s2m",
    "telemetry",
    "pair-request",
    "pair-reply",
    "status-request",
    "status-reply",
    "link-request",
    "link-reply",
)
"""The contexts a MAC is made for; the control plane's are `bridge.wire.control`'s."""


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


def hmac_states(key: bytes) -> tuple[Any, Any]:
    """HMAC-SHA256's (inner, outer) SHA-256 states for `key` (at most one block long):
    they have absorbed the key XOR ipad and XOR opad (RFC 2104)."""
    if len(key) > _BLOCK:
        raise ValueError(f"an HMAC key of at most {_BLOCK} bytes, got {len(key)}")
    padded = key.ljust(_BLOCK, b"\0")
    inner = _SHA256(bytes(b ^ 0x36 for b in padded))
    outer = _SHA256(bytes(b ^ 0x5C for b in padded))
    return inner, outer


def key_file_is_private(path: str | Path) -> bool:
    """False when group or others may read the key file."""
    return not (Path(path).stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO))


def _sha256_builtin() -> Callable[[bytes], Any]:
    """CPython's own SHA-256 (`_sha2` from 3.12, `_sha256` on 3.10 and 3.11; HACL*'s verified code
    from 3.12), else hashlib's (OpenSSL's).

    Why not OpenSSL's: in the services a MAC is computed once a message, between the
    network's and the interpreter's work, and OpenSSL 3's digest calls (provider dispatch,
    context copies) are slow from a cold cache: measured in `benchmarks/latency.py`, the
    MAC added 10 % to the services' one-way p50 through `hmac` on OpenSSL, 5-6 % through
    this one (a MAC that costs nothing: 1 %). Warm, both take 1.5-2 us."""
    for name in ("_sha2", "_sha256"):
        try:
            ctor: Callable[[bytes], Any] = importlib.import_module(name).sha256
            return ctor
        except (ImportError, AttributeError):
            continue
    return hashlib.sha256


_SHA256 = _sha256_builtin()
_BLOCK = 64
"""SHA-256's block size: HMAC pads the key to it (RFC 2104)."""


class Authenticator:
    """Signs and verifies the messages of one pair and one direction.

    HMAC-SHA256 (RFC 2104) from two SHA-256 states made once per key: the inner one has
    absorbed (key XOR ipad) and the context, the outer one (key XOR opad); a message's MAC
    is outer(inner(payload)) truncated, the same bytes as `hmac.new(key, context +
    payload, sha256)` (tests check it against `hmac` and RFC 4231's vectors)."""

    __slots__ = ("context", "_inner", "_outer")

    def __init__(self, key: bytes, pair: str, direction: str) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"a pair key has {KEY_BYTES} bytes, got {len(key)}")
        if direction not in DIRECTIONS:
            raise ValueError(f"unknown direction {direction!r}; one of {', '.join(DIRECTIONS)}")
        self.context = f"ammt/1/{pair}/{direction}\0".encode()
        self._inner, self._outer = hmac_states(key)
        self._inner.update(self.context)

    def mac(self, payload: bytes) -> bytes:
        inner = self._inner.copy()
        inner.update(payload)
        outer = self._outer.copy()
        outer.update(inner.digest())
        tag: bytes = outer.digest()[:MAC_BYTES]
        return tag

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
