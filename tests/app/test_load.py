"""The load generator (issue 24, item 8): `busy_load` / `start_load` and `ammt load` start
busy processes that burn CPU, hold memory, write a file; every one is gone, and the file
removed, after the context, after SIGTERM / SIGINT to `ammt load`, and after it is killed.

CPU is read from /proc/<pid>/stat here (not through the module's helper) and judged by order
only: a busy process's CPU time grows, and more than that of a sleeping process beside it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bridge.app import cli
from bridge.app import load as loadgen
from bridge.app.cli.load import PIDS
from bridge.app.load import busy_load, check_load, start_load
from bridge.wire.config import ConfigError

REPO = Path(__file__).resolve().parents[2]
SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
slow = pytest.mark.slow  # the tests that start processes


def stat(pid: int) -> list[str] | None:
    """The fields of /proc/<pid>/stat after the command (state first), None when gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def cpu_ticks(pid: int) -> int:
    f = stat(pid)
    assert f is not None, f"{pid} is gone"
    return int(f[11]) + int(f[12])  # utime + stime


def running(pid: int) -> bool:
    """Alive and not a zombie (a zombie whose parent died runs no more)."""
    f = stat(pid)
    return f is not None and f[0] not in ("Z", "X")


def wait_until(cond, timeout_s: float = 60.0, what: str = "") -> None:
    """Poll `cond` (a generous limit: it fails only when the thing never happens)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"never happened: {what}"
        time.sleep(0.05)


def assert_burning(pids: list[int]) -> None:
    """Each of `pids` gains CPU time, and more than a sleeping process over the same span."""
    sleeper = subprocess.Popen(
        [sys.executable, "-c", "import os, time; os.write(1, b'r'); time.sleep(600)"],
        stdout=subprocess.PIPE,
    )
    try:
        assert sleeper.stdout.read(1) == b"r"  # past its start-up (which costs CPU)
        start = {p: cpu_ticks(p) for p in [*pids, sleeper.pid]}
        for _ in range(60):  # windows of 0.5 s until each busy one has gained 3 ticks
            time.sleep(0.5)
            grown = {p: cpu_ticks(p) - t for p, t in start.items()}
            if all(grown[p] >= 3 for p in pids):
                break
        ref = grown.pop(sleeper.pid)
        assert all(g > ref for g in grown.values()), (grown, ref)
        assert all(g >= 3 for g in grown.values()), grown
    finally:
        sleeper.kill()
        sleeper.wait()
        sleeper.stdout.close()


@slow
def test_busy_load_burns_cpu_at_normal_priority_and_ends_with_the_context():
    with busy_load(n=2) as load:
        pids = load.pids
        assert len(pids) == 2 and len(set(pids)) == 2
        for p in pids:
            assert running(p)
            assert int(stat(p)[1]) == os.getpid()  # our children
            assert os.sched_getscheduler(p) == os.SCHED_OTHER
        assert_burning(pids)
        assert load.ended() is None
    assert not any(map(running, pids))
    assert all(p.poll() is not None for p in load.busy)


@slow
def test_memory_is_held_and_the_disk_file_is_written_then_removed(tmp_path):
    with busy_load(n=1, memory_mib=48, disk=True, disk_dir=tmp_path) as load:
        (busy,) = load.busy
        status = Path(f"/proc/{busy.pid}/status").read_text()
        rss_kib = int(next(ln for ln in status.splitlines() if ln.startswith("VmRSS:")).split()[1])
        assert rss_kib >= 48 * 1024, status
        f = load.disk_file
        assert f is not None and f.parent.parent == tmp_path
        wait_until(lambda: f.exists() and f.stat().st_size > 0, what="the disk file grows")
        first = f.stat().st_size
        wait_until(lambda: f.stat().st_size != first, what="the disk file changes")
        writer = load.disk.pid
    assert not running(busy.pid) and not running(writer)
    assert list(tmp_path.iterdir()) == []


@slow
def test_a_child_that_ends_is_named_and_the_rest_are_stopped(tmp_path):
    with busy_load(n=2) as load:
        victim = load.busy[1].pid
        os.kill(victim, signal.SIGKILL)
        wait_until(lambda: load.ended() is not None, what="the death is seen")
        assert load.ended() == f"busy process {victim} ended (exit -9)"
        other = load.busy[0].pid
    assert not running(other)


@slow
def test_disk_only_load(tmp_path):
    with busy_load(n=0, disk=True, disk_dir=tmp_path) as load:
        assert load.busy == [] and load.disk is not None
        wait_until(lambda: load.disk_file.exists(), what="the disk file")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"n": -1}, r"--busy -1: must be"),
        ({"n": loadgen.MAX_BUSY + 1}, r"--busy 65: must be"),
        ({"n": 1.5}, r"--busy 1.5"),
        ({"n": 0}, r"nothing to run"),
        ({"n": 0, "disk": True, "memory_mib": 8}, r"give --busy"),
        ({"n": 1, "memory_mib": -2}, r"--memory-mib -2"),
    ],
)
def test_bad_arguments_are_refused(kw, match):
    with pytest.raises(ConfigError, match=match):
        check_load(**kw)


@pytest.mark.parametrize("bad", [{"n": 0}, {"n": 1, "memory_mib": -1}])
def test_start_load_checks_before_it_starts(bad, monkeypatch):
    started = []
    monkeypatch.setattr(loadgen, "_spawn", lambda *a: started.append(a))
    with pytest.raises(ConfigError):
        start_load(**bad)
    assert started == []


def test_memory_beyond_the_machine_is_refused(monkeypatch, tmp_path):
    monkeypatch.setattr(loadgen, "mem_available_mib", lambda: 1000)
    check_load(2, 400)  # 800 MiB of 1000: allowed
    with pytest.raises(ConfigError, match=r"--memory-mib 500 x --busy 2 = 1000 MiB"):
        check_load(2, 500)
    with pytest.raises(ConfigError, match="--disk-dir"):
        start_load(1, disk=True, disk_dir=tmp_path / "nope")


def _ammt_load(*argv: str, cwd: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "load", *argv],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )


def _first_line(p: subprocess.Popen) -> tuple[str, list[int]]:
    line = p.stderr.readline()
    m = PIDS.search(line)
    assert m, line
    return line, [int(x) for x in m.group(1).split()]


@slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_ammt_load_ends_its_processes_on_a_signal(sig, tmp_path):
    work = tmp_path / "disk"
    work.mkdir()
    p = _ammt_load("--busy", "2", "--disk", "--disk-dir", str(work), cwd=tmp_path)
    try:
        line, pids = _first_line(p)
        assert len(pids) == 2 and "disk writer" in line and "until Ctrl-C" in line, line
        assert_burning(pids)
        (tmpdir,) = work.iterdir()
        p.send_signal(sig)
        rc = p.wait(120)
        err = p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()
    assert rc == 0, err
    assert f"ending ({signal.Signals(sig).name})" in err and "Traceback" not in err, err
    assert not any(map(running, pids))
    assert list(work.iterdir()) == [], tmpdir


@slow
def test_killed_ammt_load_leaves_nothing_running(tmp_path):
    """SIGKILL: no cleanup in `ammt load` itself; its children get SIGTERM from the kernel
    (parent death signal), and the disk writer removes its file and directory."""
    p = _ammt_load("--busy", "1", "--disk", "--disk-dir", str(tmp_path), cwd=tmp_path)
    try:
        line, pids = _first_line(p)
        writer = int(line.split("disk writer (pid ")[1].split(")")[0])
        wait_until(lambda: any(tmp_path.glob("*/disk.bin")), what="the disk file")
    finally:
        p.kill()
        p.wait()
    wait_until(lambda: not any(map(running, [*pids, writer])), what="the children end")
    wait_until(lambda: list(tmp_path.iterdir()) == [], what="the disk file is removed")


@slow
def test_ammt_load_duration(tmp_path):
    p = _ammt_load("--busy", "1", "--memory-mib", "16", "--duration", "1", cwd=tmp_path)
    line, pids = _first_line(p)
    rc = p.wait(120)
    err = p.stderr.read()
    assert rc == 0, err
    assert "16 MiB each" in line and "for 1 s" in line, line
    assert "ending (1 s)" in err, err
    assert not any(map(running, pids))


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--busy", "x"], "--busy"),
        (["--busy", "-1"], "--busy"),
        (["--busy", "65"], "--busy"),
        (["--busy", "2", "--duration", "0"], "--duration"),
        (["--busy", "2", "--duration", "nan"], "--duration"),
        (["--busy", "2", "--memory-mib", "-1"], "--memory-mib"),
        ([], "--busy"),
        (["--busy", "0"], "nothing to run"),
        (["--busy", "2", "--memory-mib", str(loadgen.MAX_MEMORY_MIB)], "available"),
        (["--busy", "1", "--disk", "--disk-dir", "nope"], "--disk-dir"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, named, tmp_path, capsys, monkeypatch):
    before = [signal.getsignal(s) for s in SIGNALS]
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(loadgen, "_spawn", lambda *a: pytest.fail("started"))
    try:
        rc = cli.main(["load", *argv])
    except SystemExit as e:
        rc = e.code
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert named in lines[-1] and "Traceback" not in err, err
    if "usage:" in err:  # a missing option: argparse's usage shows what to give
        assert not argv and lines[-1].startswith("ammt load: error: the following"), err
    else:  # a bad value: one line, argparse's or ours
        assert len(lines) == 1, err
        assert lines[0].startswith(("ammt load: error: argument", "ammt: ")), err
    assert list(tmp_path.iterdir()) == []
    assert [signal.getsignal(s) for s in SIGNALS] == before  # given back
