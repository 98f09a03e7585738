"""CPU time the hypervisor gave to other guests while this machine's CPUs had work to run.

On a virtual machine a loop can be late with nothing on the machine in its way: the host
ran another guest on the CPU. Linux counts that time per CPU, the "steal" column of
/proc/stat (in USER_HZ ticks, 10 ms on most kernels). `StealMeter` samples the column
during a run so that a loop's summary can say how much of it fell in the loop's worst
second: a late second with tens of milliseconds of steal is the host's doing, one without
is this machine's (another process, an interrupt storm, the loop's own work).

On bare metal, in a container without /proc/stat, or on a kernel that does not count steal,
the meter reports nothing (None), never zero it did not measure.
"""

from __future__ import annotations

import os
from bisect import bisect_left, bisect_right
from pathlib import Path

PROC_STAT = Path("/proc/stat")
SAMPLE_EVERY_NS = 200_000_000
"""`sample` reads the file at most this often; a window's steal is taken between the
samples that bracket it, so about this much wider on each side (plus the caller's own
period)."""
MAX_SAMPLES = 100_000
"""5.5 hours at one sample per 200 ms; beyond it the oldest half is dropped."""


def read_steal_ms(path: Path = PROC_STAT) -> tuple[float, ...] | None:
    """Steal time of each CPU since boot (ms), or None where it cannot be read."""
    try:
        text = path.read_text()
        hz = os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError):
        return None
    out = []
    for line in text.splitlines():
        if line.startswith("cpu") and line[3:4].isdigit():
            cols = line.split()
            if len(cols) < 9:
                return None  # a kernel older than the steal column
            try:
                out.append(int(cols[8]) * 1000.0 / hz)
            except ValueError:
                return None
    return tuple(out) or None


class StealMeter:
    """Samples of the per-CPU steal time at most every `SAMPLE_EVERY_NS` of the caller's
    clock (`sample(t_ns)`); `between(t0, t1)` is the steal of each CPU over a window.

    One thread samples, others may read at the same time without a lock: a sample is one
    (time, values) tuple appended to a list (one atomic step), and trimming replaces the
    list instead of cutting it in place, so a reader works on a whole list either way."""

    def __init__(self, path: Path = PROC_STAT, every_ns: int = SAMPLE_EVERY_NS) -> None:
        self.path = path
        self.every_ns = every_ns
        self.samples: list[tuple[int, tuple[float, ...]]] = []
        self.available = read_steal_ms(path) is not None

    def newest_ns(self) -> int | None:
        samples = self.samples
        return samples[-1][0] if samples else None

    def sample(self, t_ns: int, force: bool = False) -> None:
        samples = self.samples
        if not self.available or (not force and samples and t_ns - samples[-1][0] < self.every_ns):
            return
        v = read_steal_ms(self.path)
        if v is None or (samples and len(v) != len(samples[0][1])):
            return  # unreadable now, or CPUs came or went: keep what was measured
        if len(samples) >= MAX_SAMPLES:
            samples = self.samples = samples[MAX_SAMPLES // 2 :]
        samples.append((t_ns, v))

    def between(self, t0_ns: int, t1_ns: int) -> tuple[float, ...] | None:
        """Per-CPU steal (ms) from the last sample at or before t0 to the first at or after
        t1; None when no two samples bracket the window."""
        samples = self.samples
        i = bisect_right(samples, t0_ns, key=_time) - 1
        j = bisect_left(samples, t1_ns, key=_time)
        if i < 0 or j >= len(samples) or j <= i:
            return None
        a, b = samples[i][1], samples[j][1]
        return tuple(round(y - x, 3) for x, y in zip(a, b, strict=True))


def _time(sample: tuple[int, tuple[float, ...]]) -> int:
    return sample[0]
