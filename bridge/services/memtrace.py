"""A diagnostic for memory growth: with `AMMT_TRACEMALLOC=DIR` in its environment, a service's
network process (`ammt master`, `ammt slave`; not its servo process) appends a report to
`DIR/<role>-<pid>.txt` every `AMMT_TRACEMALLOC_S` seconds (default 30), each against a
baseline taken `AMMT_TRACEMALLOC_WARMUP_S` seconds after start (default 20):

- its RSS; the interpreter's allocated blocks (`sys.getallocatedblocks`); glibc's heap
  (`mallinfo2`: bytes in use and free inside its arenas: free bytes growing while in-use
  ones do not is fragmentation, not a leak);
- the object census: the types whose live count (`gc.get_objects`) grew most;
- with `AMMT_TRACEMALLOC_FRAMES=N` (N > 0), tracemalloc from the baseline on, N frames a
  site: the allocation sites that grew most. Only what is allocated after the warm-up is
  traced, and tracing slows every allocation: on a loaded machine a traced network process
  can fall silent for its servo (`benchmarks/soak.py --watchdog-ms`).

    AMMT_TRACEMALLOC=/tmp/mt python benchmarks/soak.py --minutes 5

Off (nothing traced, no thread) without the variable. The census costs a walk of the heap
per report (tens of ms, on its own thread, holding the interpreter lock): a diagnostic, not
for production runs. RSS growing while all of these stay flat points at memory Python does
not allocate (Zenoh's own, in its threads' malloc arenas)."""

from __future__ import annotations

import ctypes
import gc
import os
import sys
import threading
import time
import tracemalloc
from collections import Counter
from pathlib import Path
from typing import Any

ENV_DIR = "AMMT_TRACEMALLOC"
ENV_EVERY = "AMMT_TRACEMALLOC_S"
ENV_WARMUP = "AMMT_TRACEMALLOC_WARMUP_S"
ENV_FRAMES = "AMMT_TRACEMALLOC_FRAMES"
TOP = 15
"""Types and allocation sites per report."""


def rss_kb(pid: int | str = "self") -> int:
    """The resident set of process `pid` in kB (0 when the kernel does not say)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


class _MallInfo2(ctypes.Structure):
    _fields_ = [
        (n, ctypes.c_size_t)
        for n in (
            "arena",
            "ordblks",
            "smblks",
            "hblks",
            "hblkhd",
            "usmblks",
            "fsmblks",
            "uordblks",
            "fordblks",
            "keepcost",
        )
    ]


def malloc_info() -> tuple[int, int, int] | None:
    """glibc's heap: (bytes in use, bytes free inside the arenas, bytes mmapped for large
    blocks); None where there is no `mallinfo2` (not glibc, or glibc < 2.33)."""
    try:
        f = ctypes.CDLL(None).mallinfo2
    except (OSError, AttributeError):
        return None
    f.restype = _MallInfo2
    m = f()
    return int(m.uordblks), int(m.fordblks), int(m.hblkhd)


def census() -> Counter[str]:
    """Live objects the garbage collector tracks, by type name."""
    return Counter(type(o).__name__ for o in gc.get_objects())


def _env_float(name: str, default: float) -> float:
    try:
        return float(os.environ.get(name, default))
    except ValueError:
        return default


def start_from_env(role: str) -> threading.Thread | None:
    """Start the reporting thread when `AMMT_TRACEMALLOC` is set (else None, nothing done)."""
    out = os.environ.get(ENV_DIR)
    if not out:
        return None
    every = max(1.0, _env_float(ENV_EVERY, 30.0))
    warmup = max(0.0, _env_float(ENV_WARMUP, 20.0))
    frames = int(max(0.0, _env_float(ENV_FRAMES, 0.0)))
    path = Path(out) / f"{role}-{os.getpid()}.txt"
    path.parent.mkdir(parents=True, exist_ok=True)
    t = threading.Thread(
        target=_run, args=(path, every, warmup, frames), name="ammt-memtrace", daemon=True
    )
    t.start()
    return t


def _mb(b: float) -> str:
    return f"{b / 2**20:.2f}"


def _run(path: Path, every: float, warmup: float, frames: int) -> None:
    t0 = time.monotonic()
    time.sleep(warmup)
    rss0, blocks0, mi0, types0 = rss_kb(), sys.getallocatedblocks(), malloc_info(), census()
    base: Any = None
    filters = [tracemalloc.Filter(False, tracemalloc.__file__)]
    if frames:
        tracemalloc.start(frames)
        base = tracemalloc.take_snapshot().filter_traces(filters)
    with open(path, "a") as fh:
        fh.write(
            f"# baseline at {time.monotonic() - t0:.0f} s: rss {rss0 / 1024:.1f} MB, "
            f"blocks {blocks0}, malloc (in use, free, mmapped) MB "
            f"{tuple(_mb(x) for x in mi0) if mi0 else None}\n"
        )
        fh.flush()
        while True:
            time.sleep(every)
            rss, blocks, mi, types = rss_kb(), sys.getallocatedblocks(), malloc_info(), census()
            fh.write(
                f"\n## t {time.monotonic() - t0:.0f} s: rss {rss / 1024:.1f} MB "
                f"({(rss - rss0) / 1024:+.2f}), blocks {blocks} ({blocks - blocks0:+d})"
            )
            if mi and mi0:
                parts = zip(("in use", "free", "mmapped"), mi, mi0, strict=True)
                fh.write(
                    ", malloc MB "
                    + " ".join(f"{k} {_mb(v)} ({(v - v0) / 2**20:+.2f})" for k, v, v0 in parts)
                )
            fh.write("\n")
            grown = [(n - types0.get(k, 0), k) for k, n in types.items()]
            grown.sort(reverse=True)
            fh.write(
                "  objects grown: "
                + ", ".join(f"{k} {d:+d}" for d, k in grown[:TOP] if d > 0)
                + "\n"
            )
            if base is not None:
                snap = tracemalloc.take_snapshot().filter_traces(filters)
                traced, _peak = tracemalloc.get_traced_memory()
                fh.write(f"  traced {traced / 2**20:.2f} MB since the baseline; grown most:\n")
                for s in snap.compare_to(base, "traceback")[:TOP]:
                    if s.size_diff <= 0:
                        break
                    where = " <- ".join(
                        x.strip() for x in s.traceback.format(limit=frames) if x.startswith("  F")
                    )
                    fh.write(f"  {s.size_diff / 1024:+9.1f} kB {s.count_diff:+7d}  {where}\n")
            fh.flush()
