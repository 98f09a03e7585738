"""`ammt record --pair P -o FILE`: record everything published under ammt/<pair>/** into
MCAP, as `ros2 bag record` does for ROS. Channels are marked direction "bus".

The recorder sees what the node it is connected to routes to it: as a Zenoh client (the
default of `ammt record`) of the slave's listening peer or of a router, both directions
(m2s and s2m). As a peer on the slave's endpoint it got only the slave's s2m: a peer does
not route between two other peers.

On a keyed pair every message carries a MAC: with the pair key (`key`) the recorder checks
it and keeps the payload without it, as the services' own logs do, and a message whose MAC
does not match is kept as rejected ("mac"); without the key, each is kept as rejected
("undecodable"), and `Recording.hint` says to give the key."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Collection
from pathlib import Path

from bridge.logs.session import MAC_DIRECTION, WIRE_TOPICS, SessionLog
from bridge.logs.writer import Recorder
from bridge.net.transport import TransportConfig, open_session
from bridge.wire.auth import Authenticator
from bridge.wire.messages import WireError


def record(
    pair: str,
    out: Path,
    tc: TransportConfig,
    stop: threading.Event,
    duration_s: float = 0.0,
    quiet: bool = False,
    topics: Collection[str] | None = None,
    key: bytes | None = None,
    rejected: dict[str, int] | None = None,
) -> dict:
    """Record until `stop` (or `duration_s`); `topics` (e.g. {"/s2m/state"}): only those,
    else every key under ammt/<pair>/; `key`: the pair key of a keyed pair. Returns the
    message count per topic; `rejected`, when given, is filled with the count of each
    kind of message kept as rejected (not a wire message of its topic, or a MAC that does
    not match)."""
    auths = {t: Authenticator(key, pair, d) for t, d in MAC_DIRECTION.items()} if key else {}
    session = open_session(tc)  # first: a transport error leaves no half-written file
    rec = Recorder(out)
    rec.metadata(
        "run",
        {
            "role": "recorder",
            "pair": pair,
            "mode": tc.mode,
            "connect": " ".join(tc.connect),
            "listen": " ".join(tc.listen),
            "authenticated": str(key is not None).lower(),
        },
    )
    slog = SessionLog(rec, "bus")
    prefix = f"ammt/{pair}/"
    counts: dict[str, int] = {}
    why: dict[str, int] = rejected if rejected is not None else {}
    lock = threading.Lock()

    def reject(key_expr: str, now: int, data: bytes, kind: str) -> None:
        with lock:
            why[kind] = why.get(kind, 0) + 1
        slog.rejected(key_expr, now, data, kind)

    def on_sample(sample) -> None:
        now = time.monotonic_ns()
        key = str(sample.key_expr)
        topic = "/" + key[len(prefix) :] if key.startswith(prefix) else "/" + key
        if topics is not None and topic not in topics:
            return
        data = sample.payload.to_bytes()
        with lock:  # the main thread sums the counts for the progress line
            counts[topic] = counts.get(topic, 0) + 1
        cls = WIRE_TOPICS.get(topic)
        if cls is None:
            reject(key, now, data, "unknown-key")
            return
        try:
            auth = auths.get(topic)
            if auth is not None:
                data = auth.verify(data)
            msg = cls.from_wire(data)
        except WireError as e:
            reject(key, now, data, e.kind)
            return
        slog.rec.write(slog.wire_channel(topic, "bus"), now, data, msg.t_send_ns, msg.seq)

    try:
        sub = session.declare_subscriber(f"{prefix}**", on_sample)
        t0 = time.monotonic()
        last = t0
        while not stop.is_set():
            time.sleep(0.1)
            now = time.monotonic()
            if not quiet and now - last >= 1.0:
                with lock:
                    total = sum(counts.values())
                print(
                    f"\rrecording {out}: {total} messages, {now - t0:.0f} s",
                    end="",
                    file=sys.stderr,
                    flush=True,
                )
                last = now
            if duration_s and now - t0 >= duration_s:
                break
        sub.undeclare()
    finally:
        session.close()
        rec.close()
    if not quiet:
        print(file=sys.stderr)
    with lock:
        return dict(counts)
