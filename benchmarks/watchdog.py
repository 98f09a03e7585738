"""The master's watchdog when the slave dies: kill -9 the slave in mid-contact, measure
how soon the master notices and how long its force takes to reach zero, then restart the
slave and measure how soon the force is back, without restarting the master.

Configured: timeout 50 ms, ramp 50 ms, resume 200 ms (the defaults).

    python benchmarks/watchdog.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from pairs import Pair  # noqa: E402


def once(tmp: Path) -> dict:
    pair = Pair(tmp, delay_ms=20.0, duration_s=40.0)
    try:
        pair.start_slave()
        pair.start_master()
        pair.wait_master_state(lambda s: s["f_m"] > 1.5, 30, "contact")
        t_kill = time.monotonic_ns()
        os.kill(pair.slave.pid, signal.SIGKILL)
        pair.slave.wait()
        pair.wait_master_state(lambda s: s["f_m"] == 0.0, 5, "zero force")
        time.sleep(0.5)
        t_restart = time.monotonic_ns()
        pair.start_slave()
        pair.wait_master_state(
            lambda s: not s["watchdog"]["tripped"] and s["f_m"] > 1.0, 30, "force again"
        )
        pair.stop("master")
        pair.stop("slave")
        summary = json.loads((tmp / "master" / "summary.json").read_text())
    finally:
        pair.close()
    data = np.genfromtxt(tmp / "master" / "series.csv", delimiter=",", names=True)
    t = data["t_s"] * 1e9 + summary["t0_ns"]
    after = t > t_kill
    i_trip = int(np.argmax(after & (data["watchdog_scale"] < 1.0)))
    i_zero = int(np.argmax(after & (data["f_m"] == 0.0)))
    back = (t > t_restart) & (data["watchdog_scale"] > 0.0)
    i_back = int(np.argmax(back))
    i_full = int(np.argmax((t > t_restart) & (data["watchdog_scale"] >= 1.0)))
    return {
        "detect_ms": (t[i_trip] - t_kill) / 1e6,
        "ramp_ms": (t[i_zero] - t[i_trip]) / 1e6,
        "kill_to_zero_ms": (t[i_zero] - t_kill) / 1e6,
        "restart_to_first_message_ms": (t[i_back] - t_restart) / 1e6,
        "resume_ms": (t[i_full] - t[i_back]) / 1e6,
        "force_before_kill_N": float(data["f_m"][max(0, i_trip - 1)]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rows = []
    for i in range(args.repeat):
        with tempfile.TemporaryDirectory() as d:
            r = once(Path(d))
        rows.append(r)
        print(f"run {i + 1}: " + ", ".join(f"{k} {v:.1f}" for k, v in r.items()), flush=True)
    for k in rows[0]:
        v = np.array([r[k] for r in rows])
        print(f"{k:30s} median {np.median(v):8.1f}  max {v.max():8.1f}")
    print("configured: timeout 50 ms, ramp 50 ms, resume 200 ms")


if __name__ == "__main__":
    main()
