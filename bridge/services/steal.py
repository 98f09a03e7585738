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
    clock (`sample(t_ns)`); `between(t0, t1)` is the steal of each CPU over a window."""

    def __init__(self, path: Path = PROC_STAT, every_ns: int = SAMPLE_EVERY_NS) -> None:
        self.path = path
        self.every_ns = every_ns
        self.t_ns: list[int] = []
        self.steal_ms: list[tuple[float, ...]] = []
        self.available = read_steal_ms(path) is not None

    def sample(self, t_ns: int, force: bool = False) -> None:
        if not self.available or (not force and self.t_ns and t_ns - self.t_ns[-1] < self.every_ns):
            return
        v = read_steal_ms(self.path)
        if v is None or (self.steal_ms and len(v) != len(self.steal_ms[0])):
            return  # unreadable now, or CPUs came or went: keep what was measured
        if len(self.t_ns) >= MAX_SAMPLES:
            del self.t_ns[: MAX_SAMPLES // 2], self.steal_ms[: MAX_SAMPLES // 2]
        self.t_ns.append(t_ns)
        self.steal_ms.append(v)

    def between(self, t0_ns: int, t1_ns: int) -> tuple[float, ...] | None:
        """Per-CPU steal (ms) from the last sample at or before t0 to the first at or after
        t1; None when no two samples bracket the window."""
        i = bisect_right(self.t_ns, t0_ns) - 1
        j = bisect_left(self.t_ns, t1_ns)
        if i < 0 or j >= len(self.t_ns) or j <= i:
            return None
        a, b = self.steal_ms[i], self.steal_ms[j]
        return tuple(round(y - x, 3) for x, y in zip(a, b, strict=True))

    def whole(self) -> tuple[float, ...] | None:
        """Per-CPU steal (ms) from the first sample to the last."""
        if len(self.t_ns) < 2:
            return None
        return self.between(self.t_ns[0], self.t_ns[-1])
