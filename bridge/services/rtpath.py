"""The network process's message path at real-time priority (SCHED_FIFO below the servo).

With the servo at SCHED_FIFO a loaded machine no longer delays the control loop, but the
network process at normal priority starved instead (measured under load 14: one-way delays
84-97 ms for a 50 ms shim, the servo's heartbeat 600 ms late). The threads that carry a
message between the wire and the servo's shared memory are raised here; nothing else is.

Which threads, found in running services (docs/architecture.md, "Threads and priorities"):
- Zenoh's own (Rust, tokio; `zenoh_runtime`'s pools, thread names `<pool>-<n>`): `rx-*`
  read the sockets and decode the batches, `tx-*` write them, `acc-*` (the listening side)
  and `net-*` (the connecting side) run the I/O reactor that wakes the rx and tx tasks of
  the links they opened: their CPU time grows with the message rate, and only theirs and
  the callback's. `app-*` does not carry samples and stays at normal priority.
- The subscriber's callback thread (zenoh-python runs each Python callback in a Python
  thread of its own, "Thread-N (pyo3-closure)"): `Inbox.on_sample` (MAC, decode, pairing
  rules) and `Servo.offer`. Queryables (status, link, pairing) get such threads too, so the
  callback's is the one that delivers an accepted message (`MessagePath.mark`, an Inbox
  listener), not every pyo3 thread.
- `servo-drain` (the servo's ring: sign, submit, record the rows, the heartbeat) and the
  link shim's thread (`ammt-<role>-link`, which publishes each delayed message when due).

They all block between messages (sockets, a condition variable, a pipe): none spins, so at
SCHED_FIFO they take the CPU only for the work a message needs. Everything else stays at
SCHED_OTHER: the main thread, the recorder's writer, logging, the status, link and pairing
queryables; a thread of those found at FIFO (inherited from a raised creator) is put back.

Zenoh creates threads lazily (a runtime on its first use, tokio's blocking threads when
needed, which also take over a worker's role after `block_in_place`), so a thread re-checks
every `RECHECK_S` and raises new ones. The policy is process-wide: in a test process that
runs two services, each raises the other's path too.
"""

from __future__ import annotations

import logging
import os
import re
import threading
from collections.abc import Callable
from typing import Any

from bridge.services.realtime import lock_memory

log = logging.getLogger("ammt.rtpath")

RECHECK_S = 0.5
"""How often new threads are looked for (listing ~25 threads: well under a millisecond)."""
ZENOH_PATH = re.compile(r"^(rx|tx|acc|net)-\d+$")
"""Zenoh's threads that carry messages (`zenoh_runtime`: rx, tx, acc, net pools)."""
PY_PATH_NAMES = ("servo-drain",)
PY_LINK = re.compile(r"^ammt-.+-link$")
"""The link shim's thread (`bridge.net.transport.ShimPump`, named after the role)."""

Tasks = Callable[[], dict[int, str]]


def own_tasks() -> dict[int, str]:
    """This process's threads: kernel thread id -> name (`/proc/self/task/*/comm`)."""
    out: dict[int, str] = {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for t in tids:
        try:
            with open(f"/proc/self/task/{t}/comm") as fh:
                out[int(t)] = fh.read().strip()
        except (OSError, ValueError):
            pass  # ended meanwhile
    return out


def _policy(tid: int) -> int | None:
    try:
        return os.sched_getscheduler(tid)
    except (OSError, AttributeError):
        return None


class MessagePath:
    """Raises the message-path threads of this process to SCHED_FIFO `rt_priority` (0: not
    asked) and keeps the rest at SCHED_OTHER; `start()` locks memory first and re-checks
    for new threads until `close()`, which puts the raised ones back. `report()`: what was
    applied, for the service's status and summary."""

    def __init__(self, rt_priority: int, tasks: Tasks = own_tasks) -> None:
        self.rt_priority = rt_priority
        self._tasks = tasks
        self._callbacks: frozenset[int] = frozenset()
        self._last_callback = 0
        self._raised: dict[int, str] = {}
        self._normal: dict[int, str] = {}
        self._lowered: set[str] = set()
        self.refused: str | None = None
        self.mlockall = "not asked"
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False

    def mark(self, msg: Any, t_arrival: int) -> None:  # noqa: ARG002
        """An Inbox listener: notes the thread that delivers accepted messages (the
        subscriber's callback thread). A comparison per message; a new thread is raised
        at the next re-check."""
        tid = threading.get_native_id()
        if tid != self._last_callback:
            self._last_callback = tid
            if tid not in self._callbacks:
                self._callbacks = self._callbacks | {tid}  # replaced whole: no lock

    def classify(self) -> tuple[dict[int, str], dict[int, str]]:
        """(message path, the rest) of this process's threads now: thread id -> name
        (Python's name for a Python thread, the kernel's otherwise)."""
        py = {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}
        main = threading.main_thread().native_id
        path: dict[int, str] = {}
        rest: dict[int, str] = {}
        for tid, comm in self._tasks().items():
            name = py.get(tid, comm)
            if tid == main:
                on_path = False
            elif tid in py:
                on_path = (
                    name in PY_PATH_NAMES or bool(PY_LINK.match(name)) or tid in self._callbacks
                )
                if tid in self._callbacks:
                    name = f"{name} [subscriber]"
            else:
                on_path = bool(ZENOH_PATH.match(comm))
            (path if on_path else rest)[tid] = name
        return path, rest

    def apply(self) -> dict[str, Any]:
        """One pass: raise the path's threads not raised yet, put back any other thread
        found at FIFO/RR. Returns `report()`."""
        if self.rt_priority <= 0 or self.refused is not None or self._closed:
            return self.report()
        path, rest = self.classify()
        with self._lock:
            for tid in [t for t in self._raised if t not in path]:
                del self._raised[tid]  # ended
            for tid, name in path.items():
                if tid in self._raised and _policy(tid) == os.SCHED_FIFO:
                    continue
                try:
                    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(self.rt_priority))
                except PermissionError as e:
                    self.refused = f"SCHED_FIFO refused ({e.strerror or e})"
                    log.warning(
                        "the network process may not take SCHED_FIFO (%s: needs root, "
                        "cap_sys_nice or an rtprio limit): its message path runs at normal "
                        "priority",
                        e.strerror or e,
                    )
                    self._raised.clear()
                    break
                except (OSError, AttributeError):
                    continue  # ended meanwhile, or not Linux
                self._raised[tid] = name
            for tid, name in rest.items():
                if _policy(tid) in (os.SCHED_FIFO, os.SCHED_RR):
                    try:
                        os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                        self._lowered.add(name)
                    except (OSError, AttributeError):
                        pass
            self._normal = rest
        return self.report()

    def start(self) -> MessagePath:
        """Lock memory (at normal priority: faulting every page in at FIFO would hold a
        CPU), raise the path, and re-check every `RECHECK_S` on a thread of normal
        priority. Not asked (0): nothing at all."""
        if self.rt_priority <= 0:
            return self
        self.mlockall = lock_memory()
        self.apply()
        if self.refused is None:
            self._thread = threading.Thread(target=self._run, name="ammt-rtpath", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(RECHECK_S):
            self.apply()
            if self.refused is not None:
                return

    def close(self) -> None:
        """Stop re-checking and put the raised threads still running back to SCHED_OTHER:
        what the process does after its run (closing the session, the summary) competes
        like any other work, and a process that runs services one after another (a test)
        keeps no FIFO thread of a service that ended."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        with self._lock:
            alive = self._tasks()
            for tid in self._raised:
                if tid not in alive:
                    continue  # gone: its id may be another thread's by now
                try:
                    if _policy(tid) == os.SCHED_FIFO:
                        os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                except (OSError, AttributeError):
                    pass
            self._closed = True

    def report(self) -> dict[str, Any]:
        """What was applied: `sched`, `mlockall`, the raised threads and the ones kept at
        normal priority (name -> thread id), and any put back from FIFO. After `close()`
        the threads of the run (they are back at normal priority then)."""
        if self.rt_priority <= 0:
            return {"sched": "SCHED_OTHER (net_rt_priority = 0)"}
        with self._lock:
            out: dict[str, Any] = {
                "sched": f"SCHED_OTHER: {self.refused}"
                if self.refused
                else f"SCHED_FIFO {self.rt_priority}",
                "mlockall": self.mlockall,
                "raised": {n: t for t, n in sorted(self._raised.items())},
                "normal": {n: t for t, n in sorted(self._normal.items())},
            }
            if self._lowered:
                out["put_back"] = sorted(self._lowered)
        return out


def start_message_path(rt_priority: int, listeners: list | None = None) -> MessagePath:
    """`MessagePath(rt_priority).start()`, its `mark` appended to `listeners` (the Inbox's)
    so the subscriber's callback thread is found."""
    mp = MessagePath(rt_priority)
    if listeners is not None and rt_priority > 0:
        listeners.append(mp.mark)
    return mp.start()


def brief(report: dict[str, Any] | None) -> str | None:
    """`report()` in one line for a summary: the policy and the threads raised."""
    if not report:
        return None
    raised = report.get("raised")
    return report["sched"] + (f": {', '.join(raised)}" if raised else "")
