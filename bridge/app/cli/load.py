"""`ammt load`: busy processes (and memory, disk pressure) beside a job (`bridge.app.load`)."""

from __future__ import annotations

import argparse
import re
import signal
import sys
import threading
import time
from typing import TYPE_CHECKING

from bridge.app.cli.common import finite_float, integer

if TYPE_CHECKING:
    from bridge.app.cli.common import Subparsers

MAX_DURATION_S = 7 * 86400.0
"""A week: a load is for beside a job, not for good."""
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def cmd_load(args: argparse.Namespace) -> int:
    from bridge.app import load as loadgen

    loadgen.check_load(args.busy, args.memory_mib, args.disk)
    stop = threading.Event()
    why: list[str] = []

    def on_signal(signum, frame):  # noqa: ARG001
        why.append(signal.Signals(signum).name)
        stop.set()

    # set before the children start (a SIGTERM during the start stops it), given back after
    old = {s: signal.signal(s, on_signal) for s in _STOP_SIGNALS}
    try:
        load = loadgen.start_load(args.busy, args.memory_mib, args.disk, args.disk_dir)
        try:
            return _run(load, args, stop, why)
        finally:
            load.stop()
            print("ammt load: stopped; its processes and files are gone", file=sys.stderr)
    except loadgen.LoadError as e:
        print(f"ammt load: {e}", file=sys.stderr)
        return 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _run(load, args: argparse.Namespace, stop: threading.Event, why: list[str]) -> int:
    parts = [f"{len(load.busy)} busy processes"]
    if load.busy:
        parts[0] += f" (pids {' '.join(str(p.pid) for p in load.busy)})"
    if args.memory_mib:
        parts.append(f"{args.memory_mib} MiB each")
    if load.disk is not None:
        parts.append(f"a disk writer (pid {load.disk.pid}) on {load.disk_file}")
    until = f"for {args.duration:g} s" if args.duration else "until Ctrl-C or SIGTERM"
    print(f"ammt load: {', '.join(parts)}; {until}", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    end = t0 + args.duration if args.duration else None
    while True:
        left = 0.5 if end is None else min(0.5, end - time.monotonic())
        if left <= 0:
            reason = f"{args.duration:g} s"
            break
        if stop.wait(left):
            reason = why[0] if why else "asked"
            break
        gone = load.ended()
        if gone:  # the OOM killer, someone's kill: a load that is not running says so
            print(f"ammt load: {gone}", file=sys.stderr)
            return 1
    from bridge.app.load import cpu_seconds

    used = sum(c or 0.0 for c in map(cpu_seconds, (p.pid for p in load.busy)))
    print(
        f"ammt load: ending ({reason}) after {time.monotonic() - t0:.1f} s; "
        f"the busy processes used {used:.1f} CPU s",
        file=sys.stderr,
        flush=True,
    )
    return 0


PIDS = re.compile(r"pids ([0-9 ]+)\)")
"""The busy processes' pids in the first line `ammt load` writes (for tests and scripts)."""


def add_parsers(sub: Subparsers) -> None:
    """ammt load."""
    from bridge.app.load import MAX_BUSY, MAX_MEMORY_MIB

    lo = sub.add_parser(
        "load",
        help="busy processes (and memory, disk pressure) beside a job",
        description="Load the machine the way other programs do, to run the tests, a "
        "benchmark or `ammt demo` beside it: N processes at normal priority that burn "
        "CPU (`python3 -c 'while True: pass'`), optionally each holding M MiB it keeps "
        "touching, and a process writing and fsyncing a file in a temporary directory. "
        "Runs for --duration or until Ctrl-C / SIGTERM / SIGHUP, then ends its processes "
        "and removes the file (exit 0); they also end when this process is killed. Exit 1 "
        "when one of them ends by itself (the OOM killer).",
    )
    lo.add_argument(
        "--busy",
        required=True,
        type=integer(0, MAX_BUSY),
        metavar="N",
        help=f"busy processes, 0 to {MAX_BUSY} (0: with --disk only)",
    )
    lo.add_argument(
        "--memory-mib",
        dest="memory_mib",
        type=integer(0, MAX_MEMORY_MIB),
        default=0,
        metavar="M",
        help="MiB each busy process allocates and keeps touching (default 0; all together "
        "at most 80%% of the machine's available memory)",
    )
    lo.add_argument(
        "--disk",
        action="store_true",
        help="also write and fsync a file (1 MiB at a time, rewritten every 64 MiB)",
    )
    lo.add_argument(
        "--disk-dir",
        dest="disk_dir",
        metavar="DIR",
        help="where --disk makes its temporary directory (default the system's, $TMPDIR)",
    )
    lo.add_argument(
        "--duration",
        type=finite_float(0, MAX_DURATION_S, lo_open=True, of="seconds"),
        metavar="S",
        help="seconds to run, at most a week (default: until Ctrl-C or SIGTERM)",
    )
    lo.set_defaults(func=cmd_load)
