"""Recorder throughput, and what recording costs the master loop.

1. Messages per second the recorder sustains: a producer writes N 48-byte messages as fast
   as it can; the rate is N over the time until close() returns (everything on disk).
2. Master loop lateness at 1 kHz, with and without recording: the master's real per-tick
   work (simulated device, MasterController, message encoding) and, when recording, the
   tx and tick records the service writes each tick. Alternating blocks, same process.

Targets (issue 4): >= 100,000 messages/s; recording changes the loop lateness p99 by at most
10 %.

    python benchmarks/recorder.py [--messages 300000] [--block-seconds 3] [--blocks 4]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from master_work import run_master_loop

from bridge.logs.session import SessionLog
from bridge.logs.writer import Recorder
from bridge.wire.messages import MasterToSlave


def throughput(n: int, d: Path) -> float:
    rec = Recorder(d / "tp.mcap")
    slog = SessionLog(rec, "master")
    payload = MasterToSlave(1, 1, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0), 1.0, True, 1).to_wire()
    t0 = time.perf_counter()
    for i in range(n):
        slog.tx("/m2s/state", i, payload, i)
    rec.close()
    return n / (time.perf_counter() - t0)


def loop_block(seconds: float, record: Recorder | None, work: list[int] | None = None) -> list[int]:
    loop = run_master_loop(1000.0, seconds, record, work)
    return list(loop.lateness_ns)[50:]  # without the first ticks' warm-up


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=300_000)
    ap.add_argument("--block-seconds", type=float, default=3.0)
    ap.add_argument("--blocks", type=int, default=4)
    ap.add_argument(
        "--switch-interval-us",
        type=float,
        default=None,
        help="sys.setswitchinterval for this run (default: Python's, 5000 us)",
    )
    args = ap.parse_args()
    if args.switch_interval_us:
        import sys

        sys.setswitchinterval(args.switch_interval_us * 1e-6)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        rates = [throughput(args.messages, d) for _ in range(3)]
        print(
            f"recorder throughput: {np.median(rates):,.0f} messages/s (median of 3 runs of "
            f"{args.messages:,}; target >= 100,000)"
        )
        plain, rec, ratios = [], [], []
        w_plain: list[int] = []
        w_rec: list[int] = []
        for b in range(args.blocks):
            a = loop_block(args.block_seconds, None, w_plain)
            r = Recorder(d / f"loop{b}.mcap")
            c = loop_block(args.block_seconds, r, w_rec)
            r.close()
            plain += a
            rec += c
            pa, pc = np.percentile(a, 99) / 1e3, np.percentile(c, 99) / 1e3
            ratios.append(pc / pa)
            print(
                f"block {b + 1}/{args.blocks}: p99 without {pa:6.1f} us, with {pc:6.1f} us",
                flush=True,
            )
        p = np.array(plain) / 1e3
        q = np.array(rec) / 1e3
    for name, a in (("without recording", p), ("with recording   ", q)):
        print(
            f"master loop 1 kHz {name}: lateness p50 {np.percentile(a, 50):6.1f} us, "
            f"p99 {np.percentile(a, 99):6.1f} us, max {a.max():7.0f} us ({len(a)} ticks)"
        )
    for name, w in (("without recording", w_plain), ("with recording   ", w_rec)):
        w = np.array(w) / 1e3
        print(
            f"work per tick {name}: p50 {np.percentile(w, 50):5.1f} us, "
            f"p99 {np.percentile(w, 99):6.1f} us"
        )
    ratio = np.percentile(q, 99) / np.percentile(p, 99)
    print(
        f"p99 with / without recording, all ticks: {ratio:.2f}; median of the per-block "
        f"ratios: {np.median(ratios):.2f} (target <= 1.10; the spread between blocks "
        "shows the machine's own noise)"
    )


if __name__ == "__main__":
    main()
