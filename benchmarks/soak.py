"""Soak: a master and a slave service (two processes, simulated drivers, recording on) for
10 minutes; prints each process's resident memory slope after warm-up.

    python benchmarks/soak.py                    # 10 min, warm-up 60 s
    python benchmarks/soak.py --minutes 2 --warmup-s 30

Target: under 1 MB per minute for each process. The operator presses, holds and lets go
once; the pair then keeps running (its loops, messages, watchdogs and logs) until the end.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bridge.app.demo import free_port  # noqa: E402


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for {pid}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the run (min)")
    ap.add_argument(
        "--warmup-s", type=float, default=60.0, help="seconds left out of the slope at the start"
    )
    args = ap.parse_args()
    if not (args.minutes > 0 and 0 <= args.warmup_s < args.minutes * 60):
        ap.error("--minutes must be > 0 and --warmup-s shorter than the run")
    duration = args.minutes * 60
    port = free_port()
    pair = f"soak{os.getpid()}"
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "master.toml"
        cfg.write_text("[master]\nstop_when_done = false\n")
        common = ["--pair", pair, "--delay-ms", "50"]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        slave = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "bridge.cli",
                "slave",
                *common,
                "--listen",
                f"tcp/127.0.0.1:{port}",
                "--log",
                f"{tmp}/slave.mcap",
            ],
            stdout=open(f"{tmp}/slave.log", "w"),
            stderr=subprocess.STDOUT,
            env=env,
        )
        time.sleep(2.0)
        master = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "bridge.cli",
                "master",
                "-c",
                str(cfg),
                *common,
                "--connect",
                f"tcp/127.0.0.1:{port}",
                "--duration",
                str(duration),
                "--log",
                f"{tmp}/master.mcap",
            ],
            stdout=open(f"{tmp}/master.log", "w"),
            stderr=subprocess.STDOUT,
            env=env,
        )
        samples: list[tuple[float, float, float]] = []
        t0 = time.monotonic()
        try:
            while master.poll() is None and slave.poll() is None:
                t = time.monotonic() - t0
                samples.append((t, rss_mb(master.pid), rss_mb(slave.pid)))
                if int(t) % 30 == 0 and (not samples[:-1] or int(samples[-2][0]) % 30 != 0):
                    print(
                        f"\r{t:5.0f} s / {duration:.0f} s  master {samples[-1][1]:6.1f} MB  "
                        f"slave {samples[-1][2]:6.1f} MB",
                        end="",
                        file=sys.stderr,
                        flush=True,
                    )
                time.sleep(1.0)
        finally:
            print(file=sys.stderr)
            master.wait(timeout=60) if master.poll() is None else None
            slave.send_signal(signal.SIGINT)
            slave.wait(timeout=30)
        if master.returncode != 0:
            print((Path(tmp) / "master.log").read_text()[-2000:], file=sys.stderr)
            return 1
    a = np.array(samples)
    keep = a[:, 0] >= args.warmup_s
    if keep.sum() < 10:
        print("too few samples after the warm-up", file=sys.stderr)
        return 1
    print(f"soak: {duration:.0f} s, samples after {args.warmup_s:.0f} s warm-up: {keep.sum()}")
    for j, role in ((1, "master"), (2, "slave")):
        slope = np.polyfit(a[keep, 0] / 60.0, a[keep, j], 1)[0]
        print(
            f"  {role:6s} RSS {a[keep, j][0]:6.1f} -> {a[keep, j][-1]:6.1f} MB, "
            f"slope {slope:+.3f} MB/min  (target < 1 MB/min)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
