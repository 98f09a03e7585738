"""Soak: an `ammt master` / `ammt slave` pair (simulated drivers, loopback, a private pair
name, a free port) for minutes; samples the resident memory of all four processes (each
service's network process and its servo process) and prints each one's growth in MB/min
after the warm-up (least-squares line), with a verdict against the target.

    python benchmarks/soak.py                        # 10 min, recording on, warm-up 60 s
    python benchmarks/soak.py --minutes 5 --no-log   # the same without the MCAP recorders
    AMMT_TRACEMALLOC=/tmp/mt python benchmarks/soak.py --minutes 5 --keep /tmp/soak
        # + tracemalloc reports of every process (bridge/services/memtrace.py)

The simulated operator presses, holds and lets go once (`stop_when_done = false`: the pair
keeps running its loops, messages, watchdogs and recorders until `--minutes` is up). Exit 0
when every process grew less than `--target` MB/min and both services ended cleanly, else 1.
Files (configs, logs, MCAPs) in a temporary directory, or in `--keep DIR`.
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


def rss_mb(pid: int) -> float | None:
    """VmRSS of `pid` in MB, None once it has gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def servo_child(pid: int) -> int | None:
    """The servo process of service `pid`: its child started by `multiprocessing`'s spawn
    (not the resource tracker, which shares that parent)."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid != pid:
                continue
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ")
        except (OSError, IndexError, ValueError):
            continue
        if b"spawn_main" in cmd:
            return int(d.name)
    return None


def slope_mb_per_min(t_s: np.ndarray, mb: np.ndarray) -> float:
    """The least-squares line's slope through (t, RSS), in MB per minute."""
    return float(np.polyfit(t_s / 60.0, mb, 1)[0])


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the run (min)")
    ap.add_argument(
        "--warmup",
        "--warmup-s",
        type=float,
        default=60.0,
        help="seconds left out of the fit at the start (default 60)",
    )
    ap.add_argument("--every", type=float, default=3.0, help="sampling period, s (default 3)")
    ap.add_argument(
        "--target", type=float, default=1.0, help="largest growth allowed, MB/min (default 1)"
    )
    ap.add_argument("--no-log", action="store_true", help="run both services without recording")
    ap.add_argument("--delay-ms", type=float, default=50.0, help="link shim delay each way")
    ap.add_argument(
        "--watchdog-ms",
        type=float,
        help="both sides' [watchdog] timeout_ms (default: the config's 50 ms). A servo ends "
        "its run when its network process is silent for this + ramp + 0.5 s: at load 20-30 "
        "on 2 cores the network processes stalled for over 10 s, and 30000 kept the pair "
        "running (the stalls are issue 24's item 2, not memory)",
    )
    ap.add_argument("--keep", metavar="DIR", help="keep configs, logs and MCAPs in DIR")
    args = ap.parse_args(argv)
    duration = args.minutes * 60
    if not (duration > 0 and 0 <= args.warmup < duration and args.every > 0):
        ap.error("--minutes must be > 0, --warmup shorter than the run, --every > 0")
    if args.keep:
        Path(args.keep).mkdir(parents=True, exist_ok=True)
        return run(args, Path(args.keep))
    with tempfile.TemporaryDirectory(prefix="ammt-soak-") as tmp:
        return run(args, Path(tmp))


def run(args: argparse.Namespace, tmp: Path) -> int:
    duration = args.minutes * 60
    port = free_port()
    pair = f"soak{os.getpid()}"
    cfg = tmp / "master.toml"
    cfg.write_text("[master]\nstop_when_done = false\n")
    scfg = tmp / "slave.toml"
    scfg.write_text("")
    if args.watchdog_ms is not None:
        for f in (cfg, scfg):
            f.write_text(f.read_text() + f"[watchdog]\ntimeout_ms = {args.watchdog_ms}\n")
    common = ["--pair", pair, "--delay-ms", str(args.delay_ms)]
    # this checkout's bridge whether installed or not (after a PYTHONPATH given: another)
    path = [p for p in (os.environ.get("PYTHONPATH"), str(ROOT)) if p]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": os.pathsep.join(path)}
    cli = [sys.executable, "-m", "bridge.cli"]

    def log_args(role: str) -> list[str]:
        return ["--no-log"] if args.no_log else ["--log", str(tmp / f"{role}.mcap")]

    print(
        f"soak: {args.minutes:g} min, recording {'off' if args.no_log else 'on'}, "
        f"warm-up {args.warmup:g} s, files in {tmp}, load average {loadavg()}",
        flush=True,
    )
    logs = {r: open(tmp / f"{r}.log", "w") for r in ("master", "slave")}
    slave = subprocess.Popen(
        [
            *cli,
            "slave",
            "-c",
            str(scfg),
            *common,
            "--listen",
            f"tcp/127.0.0.1:{port}",
            *log_args("slave"),
        ],
        stdout=logs["slave"],
        stderr=subprocess.STDOUT,
        env=env,
        cwd=tmp,
    )
    master = subprocess.Popen(
        [
            *cli,
            "master",
            "-c",
            str(cfg),
            *common,
            "--connect",
            f"tcp/127.0.0.1:{port}",
            "--wait-peer",
            "60",
            "--duration",
            str(duration),
            *log_args("master"),
        ],
        stdout=logs["master"],
        stderr=subprocess.STDOUT,
        env=env,
        cwd=tmp,
    )
    names = ("master", "master-servo", "slave", "slave-servo")
    pids: dict[str, int | None] = {"master": master.pid, "slave": slave.pid}
    samples: list[tuple[float, ...]] = []  # (t, rss of each of `names`), NaN: not there
    t0 = time.monotonic()
    next_print = 0.0
    try:
        while master.poll() is None and slave.poll() is None:
            t = time.monotonic() - t0
            for role in ("master", "slave"):
                if pids.get(f"{role}-servo") is None:
                    pids[f"{role}-servo"] = servo_child(pids[role])  # type: ignore[arg-type]
            row = [t]
            for n in names:
                p = pids.get(n)
                v = rss_mb(p) if p is not None else None
                row.append(np.nan if v is None else v)
            samples.append(tuple(row))
            if t >= next_print:
                next_print = t + 30.0
                figs = "  ".join(f"{n} {v:5.1f}" for n, v in zip(names, row[1:], strict=True))
                print(
                    f"{t:5.0f} s / {duration:.0f} s  RSS MB: {figs}  (load {loadavg()})",
                    flush=True,
                )
            time.sleep(args.every)
        if slave.poll() is not None:  # the slave ended first: the master is not waited for
            master.send_signal(signal.SIGINT)
        master.wait(timeout=60)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        master.send_signal(signal.SIGINT)
        master.wait(timeout=30)
    finally:
        if master.poll() is None:
            master.kill()
            master.wait()
        if slave.poll() is None:
            slave.send_signal(signal.SIGINT)
        try:
            slave.wait(timeout=30)
        except subprocess.TimeoutExpired:
            slave.kill()
            slave.wait()
        for fh in logs.values():
            fh.close()
    codes = {"master": master.returncode, "slave": slave.returncode}
    ok = all(c == 0 for c in codes.values())
    for role, c in codes.items():
        if c != 0:
            print(f"{role} exited {c}; the end of its log:", file=sys.stderr)
            print((tmp / f"{role}.log").read_text()[-2000:], file=sys.stderr)
    a = np.array(samples, dtype=float).reshape(-1, 1 + len(names))
    t_end = float(a[-1, 0]) if len(a) else 0.0
    if t_end < duration - 2 * args.every:
        ok = False
        print(f"the pair ended after {t_end:.0f} s of {duration:.0f} s; the ends of its logs:")
        for role in ("master", "slave"):
            print("\n".join((tmp / f"{role}.log").read_text().splitlines()[-4:]))
    # after the warm-up, and before the master's end (its run lasts `duration` from its
    # loop's start, a few seconds after launch): a process shutting down frees memory
    keep = (a[:, 0] >= args.warmup) & (a[:, 0] <= duration)
    print(
        f"soak: {a[-1, 0] if len(a) else 0:.0f} s, {int(keep.sum())} samples after the "
        f"{args.warmup:g} s warm-up, every {args.every:g} s; exit codes master "
        f"{codes['master']} slave {codes['slave']}; load average {loadavg()}"
    )
    worst = 0.0
    for j, n in enumerate(names, start=1):
        col = a[keep, j]
        good = ~np.isnan(col)
        if good.sum() < 3:
            print(f"  {n:13s} too few samples")
            ok = False
            continue
        s = slope_mb_per_min(a[keep, 0][good], col[good])
        worst = max(worst, s)
        print(
            f"  {n:13s} RSS {col[good][0]:6.1f} -> {col[good][-1]:6.1f} MB, growth {s:+7.3f} MB/min"
        )
    passed = ok and worst < args.target
    print(
        f"verdict: {'PASS' if passed else 'FAIL'} (largest growth {worst:+.3f} MB/min, "
        f"target < {args.target:g} MB/min{'' if ok else '; a process failed or ended early'})"
    )
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
