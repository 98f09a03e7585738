"""A load generator to run beside a job: busy processes, and optionally memory and disk
pressure (`ammt load`, and `busy_load` for benchmarks and tests).

Each busy process is `python3 -c 'while True: pass'` at normal priority (SCHED_OTHER, the
niceness it inherits), with `memory_mib` MiB of its own allocated and every page touched
(again every few tens of milliseconds, so the pages stay resident). `disk` adds one writer
process that writes and fsyncs 1 MiB at a time into a file in a fresh temporary directory,
rewriting it from the start every `DISK_FILE_MIB` MiB.

Cleanup, on any end: leaving the context (or `Load.stop`) sends SIGTERM to every child,
waits, then SIGKILL; the writer removes its file and its directory, and the parent removes
the directory as well. When the parent dies without cleaning up (SIGKILL), the children get
SIGTERM from the kernel (`PR_SET_PDEATHSIG`, Linux; elsewhere they notice that their parent
changed within a fraction of a second), so nothing keeps running. The kernel sends that
signal when the *thread* that started them ends: start a load from a thread that outlives it
(the main thread, in the CLI and the tests).

    with busy_load(n=2):
        run_the_benchmark()
"""

from __future__ import annotations

import contextlib
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

from bridge.wire.config import ConfigError

MAX_BUSY = 64
"""Busy processes at most (a typo of 1000 would make the machine unusable)."""
MAX_MEMORY_MIB = 1 << 20
"""Per process, before the check against the machine's available memory."""
MEMORY_SHARE = 0.8
"""The busy processes together may take this share of MemAvailable at most."""
DISK_FILE_MIB = 64
"""The writer's file is rewritten from its start at this size: disk traffic, bounded space."""
READY_TIMEOUT_S = 60.0
"""How long the children may take to start (an interpreter each; a loaded machine)."""
STOP_TIMEOUT_S = 5.0
"""SIGTERM, then this long, then SIGKILL."""

# PR_SET_PDEATHSIG = 1: the kernel signals the child when the thread that forked it ends.
# A parent that died before the prctl is caught by comparing os.getppid() with its pid.
_PRELUDE = r"""
import os, signal, sys
ppid = int(sys.argv[1])
try:
    import ctypes
    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)
except Exception:
    pass
if os.getppid() != ppid:
    sys.exit(0)
try:  # normal priority, also under a parent that runs at a real-time one
    if os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
except (AttributeError, OSError):
    pass
"""

BUSY_CODE = (
    _PRELUDE
    + r"""
signal.signal(signal.SIGINT, signal.SIG_DFL)  # Ctrl-C in the terminal: end, no traceback
mib = int(sys.argv[2])
buf = bytearray(mib << 20)
pages = len(range(0, len(buf), 4096))
buf[::4096] = b"\x01" * pages  # every page touched: resident
os.write(1, b"r")
os.close(1)
i = v = 0
while True:
    i += 1
    if not i & 0xFFFFF:
        if os.getppid() != ppid:
            break
        if pages:
            v = v % 255 + 1
            buf[::4096] = bytes((v,)) * pages
"""
)
"""A busy process: argv = parent pid, MiB to hold."""

DISK_CODE = (
    _PRELUDE
    + r"""
path, cap = sys.argv[2], int(sys.argv[3]) << 20


def end(signum, frame):
    raise SystemExit(0)


for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
    signal.signal(s, end)
chunk = bytes(range(256)) * 4096  # 1 MiB
try:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.write(1, b"r")
    os.close(1)
    size = 0
    while os.getppid() == ppid:
        size += os.write(fd, chunk)
        os.fsync(fd)
        if size >= cap:
            os.lseek(fd, 0, os.SEEK_SET)
            os.ftruncate(fd, 0)
            size = 0
finally:
    for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(s, signal.SIG_IGN)  # a second signal must not skip the cleanup
    for f in (lambda: os.unlink(path), lambda: os.rmdir(os.path.dirname(path))):
        try:
            f()
        except OSError:
            pass
"""
)
"""The disk writer: argv = parent pid, file, MiB at which it starts the file again."""


class LoadError(RuntimeError):
    """A child of the load ended, or never started."""


def mem_available_mib() -> int | None:
    """MemAvailable of /proc/meminfo in MiB (None where there is none)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) // 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def cpu_seconds(pid: int) -> float | None:
    """User plus system CPU time of a process (/proc/<pid>/stat), None when it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    # after the command: state is field 3, utime and stime fields 14 and 15
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def check_load(n: int, memory_mib: int = 0, disk: bool = False) -> None:
    """ConfigError (one line: exit 2 in `ammt load`) when the load cannot or must not run."""
    if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= MAX_BUSY:
        raise ConfigError(f"--busy {n!r}: must be a whole number in [0, {MAX_BUSY}]")
    if (
        isinstance(memory_mib, bool)
        or not isinstance(memory_mib, int)
        or not 0 <= memory_mib <= MAX_MEMORY_MIB
    ):
        raise ConfigError(
            f"--memory-mib {memory_mib!r}: must be a whole number of MiB in [0, {MAX_MEMORY_MIB}]"
        )
    if n == 0 and not disk:
        raise ConfigError("--busy 0 without --disk: nothing to run")
    if memory_mib and n == 0:
        raise ConfigError("--memory-mib: the memory is held by the busy processes; give --busy")
    avail = mem_available_mib()
    if memory_mib and avail is not None and n * memory_mib > MEMORY_SHARE * avail:
        raise ConfigError(
            f"--memory-mib {memory_mib} x --busy {n} = {n * memory_mib} MiB: more than "
            f"{MEMORY_SHARE:.0%} of the {avail} MiB this machine has available"
        )


class Load:
    """The running children of a load. `stop()` ends them and removes the files (again:
    nothing); `ended()` says which child is gone while it should run."""

    def __init__(
        self, busy: list[subprocess.Popen], disk: subprocess.Popen | None, tmp: Path | None
    ):
        self.busy = busy
        self.disk = disk
        self.dir = tmp
        self.disk_file = tmp / "disk.bin" if tmp is not None else None
        self.memory_mib = 0

    @property
    def pids(self) -> list[int]:
        """Every child's pid: the busy ones, then the writer."""
        return [p.pid for p in self.children]

    @property
    def children(self) -> list[subprocess.Popen]:
        return [*self.busy, *([self.disk] if self.disk is not None else [])]

    def ended(self) -> str | None:
        """ "busy process 123 ended (exit -9)" for the first child that is gone, else None."""
        for p in self.children:
            rc = p.poll()
            if rc is not None:
                what = "the disk writer" if p is self.disk else "busy process"
                return f"{what} {p.pid} ended (exit {rc})"
        return None

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> None:
        for p in self.children:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout_s
        for p in self.children:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    p.kill()
                p.wait()
        for p in self.children:
            if p.stdout is not None:
                p.stdout.close()
        if self.dir is not None:
            shutil.rmtree(self.dir, ignore_errors=True)


def _spawn(code: str, *args: object) -> subprocess.Popen:
    # -I: no user site, no PYTHON* variables; -S: no site import (a quick start)
    return subprocess.Popen(
        [sys.executable, "-I", "-S", "-c", code, str(os.getpid()), *map(str, args)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        close_fds=True,
    )


def start_load(
    n: int,
    memory_mib: int = 0,
    disk: bool = False,
    disk_dir: str | os.PathLike[str] | None = None,
    ready_timeout_s: float = READY_TIMEOUT_S,
) -> Load:
    """Start the load and return once every child runs (its memory touched, its file open).
    ConfigError for arguments that cannot or must not run (`check_load`), LoadError when a
    child does not start; in both cases nothing is left running."""
    check_load(n, memory_mib, disk)
    if disk_dir is not None and not Path(disk_dir).is_dir():
        raise ConfigError(f"--disk-dir {os.fspath(disk_dir)!r}: not a directory")
    load = Load([], None, None)
    load.memory_mib = memory_mib
    try:
        for _ in range(n):
            load.busy.append(_spawn(BUSY_CODE, memory_mib))
        if disk:
            load.dir = Path(tempfile.mkdtemp(prefix="ammt-load-", dir=disk_dir))
            load.disk_file = load.dir / "disk.bin"
            load.disk = _spawn(DISK_CODE, load.disk_file, DISK_FILE_MIB)
        _wait_ready(load, ready_timeout_s)
    except BaseException:
        load.stop()
        raise
    return load


def _wait_ready(load: Load, timeout_s: float) -> None:
    waiting = {p.stdout.fileno(): p for p in load.children if p.stdout is not None}
    deadline = time.monotonic() + timeout_s
    while waiting:
        left = deadline - time.monotonic()
        if left <= 0:
            raise LoadError(
                f"{len(waiting)} of the load's processes did not start in {timeout_s:g} s"
            )
        r, _, _ = select.select(list(waiting), [], [], left)
        for fd in r:
            p = waiting.pop(fd)
            if not os.read(fd, 1):
                what = "the disk writer" if p is load.disk else "a busy process"
                raise LoadError(f"{what} ended before it ran (exit {p.wait()})")


@contextlib.contextmanager
def busy_load(
    n: int = 2,
    memory_mib: int = 0,
    disk: bool = False,
    disk_dir: str | os.PathLike[str] | None = None,
) -> Iterator[Load]:
    """`n` busy processes (and memory, disk pressure) for the duration of the `with`
    block; all gone, and the disk file removed, when it ends (see the module docstring)."""
    load = start_load(n, memory_mib, disk, disk_dir)
    try:
        yield load
    finally:
        load.stop()
