"""`ammt demo` on a busy machine against the same machine quiet (issue 24).

Runs the demo (master and slave services over Zenoh on 127.0.0.1, simulated drivers, 50 ms
each way, recording on) `--starts` times with `--busy` busy processes beside it
(`bridge.app.load.busy_load`: `python3 -c 'while True: pass'` at normal priority) and as
many times without, alternating, so that the machine's drift hits both alike. For each run:
whether the task completed, pair losses and re-pairs, stalls of either process, one-way
delays p50/p99 each way, and the master's 1 kHz loop lateness p99 and overruns. Then the
issue's verdict for each busy run: task completed, the pair never lost, both delays' p50
within 2 ms of the shim's delay, the loop's p99 within 1.5x the quiet runs' median p99.

    python benchmarks/busy_demo.py [--starts 5] [--busy 4] [--delay-ms 50] [--keep DIR]

Exit 0 when every busy run meets the verdict, 1 otherwise. The machine's load average is
printed with each run: other jobs on it count as load too.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from bridge.app.load import busy_load


def demo(out: Path, delay_ms: float) -> dict:
    p = subprocess.run(
        [sys.executable, "-m", "bridge", "demo", "--json", "--delay-ms", f"{delay_ms:g}"]
        + ["-o", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    try:
        s = json.loads(p.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        return {"error": (p.stderr or p.stdout).strip().splitlines()[-1:], "exit": p.returncode}
    s["exit"] = p.returncode
    return s


def row(kind: str, k: int, s: dict, load: float) -> str:
    if "error" in s:
        return f"  {kind:5s} {k}  load {load:5.1f}  failed (exit {s['exit']}): {s['error']}"
    return (
        f"  {kind:5s} {k}  load {load:5.1f}  exit {s['exit']}  task "
        f"{'done' if s.get('task_completed') else 'NOT done'}  pair losses "
        f"{s.get('pair_losses')} (longest {s.get('pair_loss_longest_s')} s)  re-pairs "
        f"{s.get('re_pairs')}  stalls net {s.get('network_stalls')} servo "
        f"{s.get('servo_stalls')}  m2s p50/p99 {s.get('delay_m2s_ms_p50'):.2f}/"
        f"{s.get('delay_m2s_ms_p99'):.1f} ms  s2m p50/p99 {s.get('delay_s2m_ms_p50'):.2f}/"
        f"{s.get('delay_s2m_ms_p99'):.1f} ms  loop p99 {s.get('master_lateness_us_p99'):.2f} us"
        f"  overruns {s.get('master_overruns')}"
    )


def verdict(s: dict, delay_ms: float, quiet_p99: float) -> list[str]:
    """What a busy run misses of the issue's criteria (empty: meets them all)."""
    if "error" in s:
        return ["no summary"]
    miss = []
    if not s.get("task_completed"):
        miss.append("task not completed")
    if s.get("pair_losses"):
        miss.append(f"pair lost {s['pair_losses']} times")
    for d in ("m2s", "s2m"):
        p50 = s.get(f"delay_{d}_ms_p50")
        if p50 is None or abs(p50 - delay_ms) > 2.0:
            miss.append(f"{d} p50 {p50} ms")
    p99 = s.get("master_lateness_us_p99")
    if p99 is None or p99 > 1.5 * quiet_p99:
        miss.append(f"loop p99 {p99} us > 1.5 x {quiet_p99:.2f} us")
    return miss


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--starts", type=int, default=5, help="runs of each kind")
    ap.add_argument("--busy", type=int, default=4, help="busy processes beside a busy run")
    ap.add_argument("--delay-ms", type=float, default=50.0, help="the shim's one-way delay")
    ap.add_argument("--keep", help="keep the demos' outputs in this folder")
    args = ap.parse_args()
    runs: dict[str, list[dict]] = {"quiet": [], "busy": []}
    with tempfile.TemporaryDirectory(prefix="ammt-busy-") as tmp_dir:
        tmp = Path(args.keep or tmp_dir)
        for k in range(args.starts):
            for kind in ("quiet", "busy"):
                load = os.getloadavg()[0]
                out = tmp / f"{kind}-{k}"
                if kind == "busy":
                    with busy_load(args.busy):
                        s = demo(out, args.delay_ms)
                else:
                    s = demo(out, args.delay_ms)
                runs[kind].append(s)
                print(row(kind, k, s, load), flush=True)
    quiet = [s["master_lateness_us_p99"] for s in runs["quiet"] if "error" not in s]
    if not quiet:
        print("no quiet run completed: no reference")
        return 1
    ref = statistics.median(quiet)
    print(f"quiet runs' median loop p99: {ref:.2f} us (the reference of the 1.5x criterion)")
    met = 0
    for k, s in enumerate(runs["busy"]):
        miss = verdict(s, args.delay_ms, ref)
        met += not miss
        print(f"  busy {k}: {'meets the criteria' if not miss else 'misses: ' + '; '.join(miss)}")
    print(f"{met} of {len(runs['busy'])} busy starts meet the criteria")
    return 0 if met == len(runs["busy"]) else 1


if __name__ == "__main__":
    sys.exit(main())
