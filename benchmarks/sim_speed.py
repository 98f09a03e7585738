"""Real-time factor of the lockstep simulator.

Runs a 10 s press (adaptive scheme, quadratic object) at 4 kHz master / 450 Hz slave with
100 ms one-way delay, several times, and a bare reference loop in the same process that
steps the same two clocks with a trivial body (one float update per tick). Prints the median
real-time factor of both and their ratio (simulator time / bare-loop time).

Targets (issue 14): at least 80x real time without a log (issue 2 asked 50x), and with
its default MCAP log at least 50x; each repetition also runs the logged simulation (its
wall time includes writing the last batches and finishing the file), and the median
factors of both and their ratio are printed (`--no-logged` skips it).

`--against REV` also times the simulator of another revision of this repository (say the
one an issue's figures were measured with), interleaved with this one's, each repetition
in a child process running that revision's code (`git archive` into a temporary
directory), and this checkout's the same way, in a child process of its own: the machine's
speed drifts by tens of per cent between runs, so a figure measured another day is no
baseline. Both are timed alike, around the whole `simulate` call (set-up, metrics and,
logged, closing the file included), after one warm-up call of each kind.

It says first which simulator it times. Run from the checkout, the checkout's pure-Python
modules; run by the interpreter of a regular install from outside the checkout
(`cd /tmp && python ~/ammt/benchmarks/sim_speed.py`), the installed ones, compiled by mypyc
where the install could (setup.py), and `--against` then times the installed ammt as
"this" in its child processes too: `--against HEAD` is compiled against pure Python.

    python benchmarks/sim_speed.py [--repeat 5] [--no-logged] [--against e946e60]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import bridge.sim.simulator as sim_module
from bridge.sim import SimConfig, simulate
from bridge.wire.units import NS_PER_S

HERE = Path(__file__).resolve().parent


def bare_loop(duration_s: float, master_hz: float, slave_hz: float) -> float:
    """The simulator's event loop with nothing in it: its cost floor in CPython."""
    dt_m = int(round(NS_PER_S / master_hz))
    dt_s = int(round(NS_PER_S / slave_hz))
    end = int(round(duration_s * NS_PER_S))
    t_m = t_s = 0
    acc = 0.0
    w0 = time.perf_counter()
    while t_m < end:
        if t_s <= t_m:
            acc += 1e-9
            t_s += dt_s
            continue
        acc -= 1e-9
        t_m += dt_m
    return time.perf_counter() - w0


CFG = dict(
    scheme="adaptive", task="press", env="quadratic", delay_ms=100.0, duration_s=10.0, seed=0
)

CHILD = """
import json, sys, time
from bridge.sim import SimConfig, simulate
cfg, log = json.loads(sys.argv[1]), sys.argv[2]
# imports and first-call costs out of the figures (the logged call's too: mcap, the writer)
simulate(SimConfig(**cfg))
if log:
    simulate(SimConfig(**cfg), log_path=log + ".warm")
w0 = time.perf_counter()
simulate(SimConfig(**cfg))
w1 = time.perf_counter()
if log:
    simulate(SimConfig(**cfg), log_path=log)
w2 = time.perf_counter()
print(json.dumps([w1 - w0, w2 - w1 if log else None]))
"""


def checkout(rev: str, into: Path) -> Path:
    """The tree of `rev` (this repository's) extracted under `into`."""
    repo = HERE.parent
    tar = subprocess.run(
        [
            "git",
            "-C",
            str(repo),
            "archive",
            "--format=tar",
            rev,
            "bridge",
            "sim_backends",
            "devices",
        ],
        capture_output=True,
        check=False,
    )
    if tar.returncode != 0:
        sys.exit(f"sim_speed: cannot read revision {rev!r}: {tar.stderr.decode().strip()}")
    dest = Path(tempfile.mkdtemp(prefix="rev-", dir=into))  # a rev may hold a slash
    tar_path = into / "rev.tar"
    tar_path.write_bytes(tar.stdout)
    with tarfile.open(tar_path) as tf:
        tf.extractall(dest, filter="data")
    return dest


def time_revision(tree: Path | None, log: Path | None) -> tuple[float, float | None]:
    """(no-log, logged) wall time of one `simulate` call each, by the code in `tree`
    (None: the installed ammt this interpreter imports, compiled or not)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    if tree is not None:
        env["PYTHONPATH"] = str(tree)
    out = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps(CFG), str(log or "")],
        capture_output=True,
        text=True,
        env=env,
        cwd=tree if tree is not None else tempfile.gettempdir(),
        check=False,
    )
    if out.returncode != 0:
        sys.exit(f"sim_speed: the other revision failed: {out.stderr.strip()[-2000:]}")
    a, b = json.loads(out.stdout.strip().splitlines()[-1])
    return a, b


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-logged", dest="logged", action="store_false")
    ap.add_argument(
        "--against",
        metavar="REV",
        help="also time this git revision's simulator, interleaved (see above)",
    )
    args = ap.parse_args()
    cfg = CFG
    # run from outside the checkout (python path/to/benchmarks/sim_speed.py) this times the
    # installed ammt: a regular install's compiled modules (setup.py), this checkout's else
    installed = Path(sim_module.__file__).resolve().parents[2] != HERE.parent
    compiled = Path(sim_module.__file__).suffix != ".py"
    print(
        f"simulator: {'compiled by mypyc' if compiled else 'pure Python'}"
        f" ({'installed' if installed else 'this checkout'}: {sim_module.__file__})",
        flush=True,
    )
    sim_walls, bare_walls = [], []
    log_walls: list[float] = []
    tmp = tempfile.TemporaryDirectory()
    tree = checkout(args.against, Path(tmp.name)) if args.against else None
    # whole calls, ours and the other revision's: {no-log, logged} -> walls
    ours: dict[str, list[float]] = {"no-log": [], "logged": []}
    theirs: dict[str, list[float]] = {"no-log": [], "logged": []}
    for i in range(args.repeat):
        r = simulate(SimConfig(**cfg))
        sim_walls.append(r.wall_s)
        bare_walls.append(bare_loop(10.0, 4000.0, 450.0))
        if args.logged:
            log = Path(tmp.name) / f"run{i}.mcap"
            log_walls.append(simulate(SimConfig(**cfg), log_path=log).wall_s)
            size_mb = log.stat().st_size / 1e6
            print(f"  logged sim {log_walls[-1]:.3f} s, {size_mb:.2f} MB", flush=True)
        print(
            f"run {i + 1}/{args.repeat}: sim {r.wall_s:.3f} s, bare loop {bare_walls[-1]:.4f} s",
            flush=True,
        )
        if tree is not None:
            log = Path(tmp.name) / f"other{i}.mcap" if args.logged else None
            a, b = time_revision(tree, log)
            # this revision measured the same way: a child process of its own
            mine = Path(tmp.name) / f"ours{i}.mcap" if args.logged else None
            c, d = time_revision(None if installed else HERE.parent, mine)
            theirs["no-log"].append(a)
            ours["no-log"].append(c)
            if b is not None and d is not None:
                theirs["logged"].append(b)
                ours["logged"].append(d)
            print(
                f"  whole calls: this {c:.3f} s, {args.against} {a:.3f} s"
                + (
                    f"; logged this {d:.3f} s, {args.against} {b:.3f} s"
                    if b is not None and d is not None
                    else ""
                ),
                flush=True,
            )
    sim = statistics.median(sim_walls)
    bare = statistics.median(bare_walls)
    print("simulated 10.0 s at 4 kHz (40000 master + 4500 slave ticks), 100 ms delay")
    print(f"simulator real-time factor (median): {10.0 / sim:.1f}x  (target >= 80x, issue 14)")
    print(f"bare loop real-time factor (median): {10.0 / bare:.1f}x")
    print(f"ratio simulator / bare loop wall time: {sim / bare:.1f}")
    print(f"per master tick: {sim / 40000 * 1e6:.2f} us (bare {bare / 40000 * 1e6:.3f} us)")
    if log_walls:
        logged = statistics.median(log_walls)
        print(
            f"logged simulator real-time factor (median): {10.0 / logged:.1f}x  (target >= 50x);"
            f" no-log / logged factor: {logged / sim:.2f}"
        )
        print(
            f"log cost: {(logged - sim) * 1e3:.0f} ms per run, "
            f"{(logged - sim) / (44500 + 29000) * 1e6:.2f} us per record "
            "(44 500 tick + 29 000 wire)"
        )
    if tree is not None:
        print(f"against {args.against}, whole simulate calls, medians (same run, interleaved):")
        for k in ("no-log", "logged"):
            if ours[k]:
                me, them = statistics.median(ours[k]), statistics.median(theirs[k])
                print(
                    f"  {k:7s} this {10.0 / me:.1f}x, {args.against} {10.0 / them:.1f}x real time:"
                    f" {them / me:.2f} times as fast"
                )
    tmp.cleanup()


if __name__ == "__main__":
    main()
