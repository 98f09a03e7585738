"""Real-time factor of the lockstep simulator.

Runs a 10 s press (adaptive scheme, quadratic object) at 4 kHz master / 450 Hz slave with
100 ms one-way delay, several times, and a bare reference loop in the same process that
steps the same two clocks with a trivial body (one float update per tick). Prints the median
real-time factor of both and their ratio (simulator time / bare-loop time).

Targets (issue 14): at least 80x real time without a log (issue 2 asked 50x), and with
its default MCAP log at least 50x; each repetition also runs the logged simulation (its
wall time includes writing the last batches and finishing the file), and the median
factors of both and their ratio are printed (`--no-logged` skips it).

    python benchmarks/sim_speed.py [--repeat 5] [--no-logged]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from bridge.sim import SimConfig, simulate
from bridge.wire.units import NS_PER_S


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-logged", dest="logged", action="store_false")
    args = ap.parse_args()
    cfg = dict(
        scheme="adaptive", task="press", env="quadratic", delay_ms=100.0, duration_s=10.0, seed=0
    )
    sim_walls, bare_walls = [], []
    log_walls: list[float] = []
    tmp = tempfile.TemporaryDirectory()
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
    tmp.cleanup()


if __name__ == "__main__":
    main()
