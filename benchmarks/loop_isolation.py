"""The master's haptic loop in the real job (issue 14), in one run.

1. `ammt demo` (master and slave as two processes on 127.0.0.1, recording on, the
   simulated operator's press, 50 ms each way), the loop in its servo process
   (`bridge.services.servo`), at 1 kHz and 4 kHz. The reference it was first measured
   against, the loop as a thread beside Zenoh, the shim and the recorder (`isolation =
   "thread"`), was removed in issue 24; its figures are in docs/architecture.md. For each:
   the master's lateness p50/p99/max over the whole run, its overrun fraction (of
   periods), the worst second (the 1-s window with the most overruns, then the highest
   lateness p99) and what the servo was granted (SCHED_FIFO, CPU).
2. The transport part of benchmarks/latency.py: raw zenoh-python against the services'
   path, with and without the MAC, at p50 (target: services + MAC <= 1.3x raw).

Targets (issue 14, in the demo with recording on): 1 kHz p99 <= 50 us, no overrun; 4 kHz
p99 <= 50 us, overruns < 0.1 % of periods.

    python benchmarks/loop_isolation.py [--duration 14] [--rounds 1] [--messages 2000]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent


def demo(out: Path, isolation: str, rate_hz: float, duration_s: float) -> dict:
    cfg = out / "config.toml"
    out.mkdir(parents=True, exist_ok=True)
    cfg.write_text(f'[master]\nisolation = "{isolation}"\n')
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "bridge",
            "demo",
            "--json",
            "-c",
            str(cfg),
            "--rate-hz",
            f"{rate_hz:g}",
            "--duration",
            f"{duration_s:g}",
            "-o",
            str(out / "run"),
        ],
        capture_output=True,
        text=True,
        timeout=duration_s + 180,
    )
    try:
        merged = json.loads(p.stdout.strip().splitlines()[-1])
        master = json.loads((out / "run" / "master" / "summary.json").read_text())
    except (IndexError, ValueError, OSError):
        return {"error": (p.stderr or p.stdout).strip().splitlines()[-1:]}
    return {"demo": merged, "loop": master["loop"], "servo": master.get("servo", {})}


def line(isolation: str, rate_hz: float, r: dict) -> str:
    if "error" in r:
        return f"  {rate_hz:5.0f} Hz {isolation:7s}  failed: {r['error']}"
    lp = r["loop"]
    run = lp.get("run") or {}
    w = lp.get("worst_second") or {}
    frac = run.get("overrun_fraction", 0.0) or 0.0
    target_ok = (lp.get("lateness_us_p99") or 1e9) <= 50.0 and (
        lp.get("overruns", 1) == 0 if rate_hz <= 1000 else frac < 0.001
    )
    sched = r["servo"].get("sched", "-") if r["servo"] else "-"
    return (
        f"  {rate_hz:5.0f} Hz {isolation:7s}  lateness p50 {lp.get('lateness_us_p50', 0):7.2f}"
        f"  p99 {lp.get('lateness_us_p99', 0):8.2f}  max {lp.get('lateness_us_max', 0):8.0f} us"
        f"  overruns {lp.get('overruns', 0):4d} ({frac:.3%})"
        f"  | worst second (t={w.get('t_s', 0):.0f} s) p99 {w.get('lateness_us_p99', 0):8.2f}"
        f"  max {w.get('lateness_us_max', 0):7.0f} us  overruns {w.get('overruns', 0):3d}"
        + (f"  steal {w['steal_ms']:.0f} ms" if "steal_ms" in w else "")
        + (f" (run {run['steal_ms']:.0f} ms)" if "steal_ms" in run else "")
        + "  "
        f"| {'meets' if target_ok else 'misses'} target"
        f"  | watchdog events {r['demo'].get('watchdog_events')}  [{sched}]"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=14.0, help="each demo's longest run, s")
    ap.add_argument("--rounds", type=int, default=1, help="runs of each setting")
    ap.add_argument("--messages", type=int, default=2000, help="round trips (transport)")
    ap.add_argument("--no-transport", action="store_true")
    ap.add_argument("--keep", help="keep the demos' outputs in this folder")
    args = ap.parse_args()
    print("master loop in `ammt demo` (two processes, recording on, 50 ms each way)")
    with tempfile.TemporaryDirectory(prefix="ammt-bench-") as tmp_dir:
        tmp = args.keep or tmp_dir
        for rate in (1000.0, 4000.0):
            for k in range(args.rounds):
                for iso in ("process",):
                    r = demo(Path(tmp) / f"{iso}-{rate:.0f}-{k}", iso, rate, args.duration)
                    print(line(iso, rate, r), flush=True)
    if not args.no_transport:
        print("transport (benchmarks/latency.py's first part)")
        p = subprocess.run(
            [
                sys.executable,
                str(HERE / "latency.py"),
                "--messages",
                str(args.messages),
                "--loop-seconds",
                "0",
            ],
            capture_output=True,
            text=True,
            timeout=600,
        )
        for ln in p.stdout.splitlines():
            if ln.startswith(("one-way", "  raw", "  services", "  ratio", "MAC")):
                print("  " + ln.strip())


if __name__ == "__main__":
    main()
