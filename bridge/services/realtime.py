"""Real-time set-up of a process's threads: SCHED_FIFO and CPU affinity (`realtime`),
threads started at a priority (`start_realtime_threads`), drivers' I/O threads raised below
the servo (`raise_io_threads`), and back (`leave_realtime`); memory locked (`lock_memory`).
Each returns what was applied, or why not, for the run's summary."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence


def realtime(rt_priority: int, cpu: int) -> dict[str, str]:
    """Ask for SCHED_FIFO at `rt_priority` (0: not asked) and pin to `cpu` (-1: the last
    allowed CPU, -2: not pinned); what was applied, or why not, for the summary."""
    out: dict[str, str] = {}
    if cpu == -2:
        out["affinity"] = "not pinned (servo_cpu = -2)"
    else:
        try:
            allowed = sorted(os.sched_getaffinity(0))
            target = allowed[-1] if cpu == -1 else cpu
            os.sched_setaffinity(0, {target})
            out["affinity"] = f"CPU {target} of {len(allowed)}"
        except (OSError, ValueError, AttributeError) as e:
            out["affinity"] = f"refused: {e}"
    if rt_priority <= 0:
        out["sched"] = "SCHED_OTHER (servo_rt_priority = 0)"
    else:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            out["sched"] = f"SCHED_FIFO {rt_priority}"
        except (OSError, AttributeError) as e:
            out["sched"] = f"SCHED_OTHER: SCHED_FIFO refused ({e})"
    return out


def start_realtime_threads(start: Callable[[], object], rt_priority: int) -> str:
    """Call `start`, which starts threads, at SCHED_FIFO `rt_priority` (0: not asked): a
    thread inherits its creator's policy, so those threads run at it; the calling thread
    then goes back to SCHED_OTHER. Not pinned. What was applied, or why not."""
    if rt_priority <= 0:
        start()
        return "SCHED_OTHER (not asked)"
    sched = realtime(rt_priority, cpu=-2)["sched"]
    try:
        start()
    finally:
        leave_realtime()
    return sched


def raise_io_threads(
    rt_priority: int, threads: Sequence[threading.Thread]
) -> tuple[str, list[threading.Thread]]:
    """The drivers' I/O threads (`devices.interfaces`' `io_threads()`: FRI's
    receive-and-answer, Net F/T's receive, which block on their sockets between datagrams)
    at SCHED_FIFO `rt_priority`, on any CPU; no other thread of the process. At normal
    priority they starve when the machine is loaded, and the servo reads their last sample
    again (measured in `ammt demo` with the FRI and Net F/T stand-ins and a test suite on
    both cores: 574-767 of about 6 700 periods with a repeated position or force; in one run
    1031 FRI answers over 50 ms late). What was applied, or why not, and the threads raised
    (for `leave_realtime`)."""
    me = threading.get_ident()
    raised: list[str] = []
    refused: list[str] = []
    done: list[threading.Thread] = []
    for t in threads:
        if t.ident == me or t.native_id is None or not t.is_alive() or t in done:
            continue
        try:
            os.sched_setscheduler(t.native_id, os.SCHED_FIFO, os.sched_param(rt_priority))
            raised.append(t.name)
            done.append(t)
        except (OSError, AttributeError) as e:
            refused.append(f"{t.name} ({e})")
    out = [f"SCHED_FIFO {rt_priority}: {', '.join(raised)}"] if raised else []
    out += [f"refused: {', '.join(refused)}"] if refused else []
    return "; ".join(out) or "none", done


def leave_realtime(threads: Sequence[threading.Thread] = ()) -> None:
    """Back to SCHED_OTHER once the loop is over (forces off, robot holding), this thread
    and those of `threads` still running (the I/O threads `raise_io_threads` raised; a
    thread that ended is skipped: its id may be another process's by now): what the servo
    does next (closing the device, writing its report, the interpreter's exit, tens of
    milliseconds) must not hold the other servo off its CPU (measured: the slave's loop
    19-33 ms late when the master's servo ended at FIFO 80)."""
    ids = [0] + [
        t.native_id
        for t in threads
        if t.native_id is not None
        and t.is_alive()
        and os.path.exists(f"/proc/self/task/{t.native_id}")
    ]
    for tid in ids:
        try:
            if os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except (OSError, AttributeError):
            pass  # not granted, gone already, or not Linux: nothing to leave


def lock_memory() -> str:
    """mlockall(MCL_CURRENT | MCL_FUTURE): no page of the servo is paged out, and memory it
    maps later is faulted in when mapped, not when the tick first touches it."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(3) != 0:
            return f"refused: {os.strerror(ctypes.get_errno())}"
        return "yes"
    except (OSError, AttributeError) as e:
        return f"refused: {e}"
