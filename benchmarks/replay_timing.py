"""How faithfully `ammt replay` reproduces recorded timing.

A 4 s simulator log (the slave's 450 Hz s2m stream) is republished over Zenoh on
127.0.0.1 at --rate 1 and 2; a subscriber in this process timestamps each arrival. The
error of a gap = (arrival gap) - (recorded gap / rate), at the publisher (what replay
controls) and at the subscriber (what a user sees, transport jitter included).

Target (issue 4): within 1 ms at p99 at rate 1; rate 2 halves the gaps.

    python benchmarks/replay_timing.py
"""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bridge.app.demo import free_port
from bridge.logs.reader import read_log
from bridge.logs.replay import republish, select
from bridge.net.transport import TransportConfig, open_session
from bridge.sim import SimConfig, simulate
from bridge.wire.messages import SlaveToMaster


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "sim.mcap"
        simulate(SimConfig(duration_s=4.0, delay_ms=50), log_path=path)
        msgs, _, _ = read_log(path)
    sel = select(msgs, ["/s2m/state"])
    rec_t = np.array([m.log_time for m in sel])
    ep = f"tcp/127.0.0.1:{free_port()}"
    rx = open_session(TransportConfig(pair="bench", listen=(ep,)))
    tx = open_session(TransportConfig(pair="bench", connect=(ep,)))
    try:
        for rate in (1.0, 2.0):
            got: list[tuple[int, int]] = []
            put: list[int] = []
            sub = rx.declare_subscriber(
                "ammt/bench/s2m/state",
                lambda s, got=got: got.append(
                    (time.monotonic_ns(), SlaveToMaster.from_wire(s.payload.to_bytes()).seq)
                ),
            )
            time.sleep(0.5)
            t = threading.Thread(
                target=republish,
                args=(tx, sel, "bench", rate),
                kwargs={"on_put": lambda m, t, put=put: put.append(t)},
            )
            t.start()
            t.join()
            time.sleep(0.2)
            sub.undeclare()
            a = np.array(got)
            t_rec = rec_t[a[:, 1] - a[0, 1]]  # seq -> its recorded time
            e_rx = np.abs(np.diff(a[:, 0]) - np.diff(t_rec) / rate) / 1e6
            e_tx = np.abs(np.diff(np.array(put)) - np.diff(rec_t) / rate) / 1e6
            gap = np.median(np.diff(a[:, 0])) / 1e6
            print(
                f"rate {rate:g}: {len(a)}/{len(sel)} received, median gap {gap:.3f} ms "
                f"(recorded {np.median(np.diff(rec_t)) / 1e6:.3f} ms / {rate:g})"
            )
            print(
                f"  gap error at the publisher  p50 {np.percentile(e_tx, 50):.3f} ms  "
                f"p99 {np.percentile(e_tx, 99):.3f} ms  max {e_tx.max():.3f} ms"
            )
            print(
                f"  gap error at the subscriber p50 {np.percentile(e_rx, 50):.3f} ms  "
                f"p99 {np.percentile(e_rx, 99):.3f} ms  max {e_rx.max():.3f} ms "
                "(target p99 <= 1 ms)"
            )
    finally:
        tx.close()
        rx.close()


if __name__ == "__main__":
    main()
