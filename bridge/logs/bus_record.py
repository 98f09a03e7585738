"""`ammt record --pair P -o FILE`: record everything published under ammt/<pair>/** into
MCAP, as `ros2 bag record` does for ROS. Channels are marked direction "bus".

The recorder sees what the node it is connected to routes to it: as a Zenoh client (the
default of `ammt record`) of the slave's listening peer or of a router, both directions
(m2s and s2m). As a peer on the slave's endpoint it got only the slave's s2m: a peer does
not route between two other peers."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Collection
from pathlib import Path

from bridge.logs.session import WIRE_TOPICS, SessionLog
from bridge.logs.writer import Recorder
from bridge.net.transport import TransportConfig, open_session
from bridge.wire.messages import WireError


def record(
    pair: str,
    out: Path,
    tc: TransportConfig,
    stop: threading.Event,
    duration_s: float = 0.0,
    quiet: bool = False,
    topics: Collection[str] | None = None,
) -> dict:
    """Record until `stop` (or `duration_s`); `topics` (e.g. {"/s2m/state"}): only those,
    else every key under ammt/<pair>/. Returns the message count per topic."""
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
        },
    )
    slog = SessionLog(rec, "bus")
    prefix = f"ammt/{pair}/"
    counts: dict[str, int] = {}
    lock = threading.Lock()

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
            slog.rejected(key, now, data, "unknown-key")
            return
        try:
            msg = cls.from_wire(data)
        except WireError as e:
            slog.rejected(key, now, data, e.kind)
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
