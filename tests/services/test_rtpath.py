"""The network process's message path at SCHED_FIFO (`bridge.services.rtpath`): exactly the
named threads are raised, the rest stays at normal priority, a refusal is said once."""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from bridge.services import rtpath
from bridge.services.config import MasterLoopConfig, SlaveLoopConfig

FAKE = 10_000_000  # kernel thread ids no real thread here has: Zenoh's threads, stubbed
ZENOH_PATH = {FAKE + 1: "rx-0", FAKE + 2: "rx-1", FAKE + 3: "tx-0", FAKE + 4: "acc-0"}
ZENOH_PATH[FAKE + 5] = "net-0"
ZENOH_OTHER = {FAKE + 6: "app-0"}


class Sched:
    """os.sched_setscheduler / sched_getscheduler stubbed: a policy table per thread id."""

    def __init__(self, refuse: bool = False) -> None:
        self.policy: dict[int, tuple[int, int]] = {}
        self.calls: list[tuple[int, int, int]] = []
        self.refuse = refuse

    def set(self, tid: int, policy: int, param: os.sched_param) -> None:
        self.calls.append((tid, policy, param.sched_priority))
        if self.refuse and policy == os.SCHED_FIFO:
            raise PermissionError(1, "Operation not permitted")
        self.policy[tid] = (policy, param.sched_priority)

    def get(self, tid: int) -> int:
        return self.policy.get(tid, (os.SCHED_OTHER, 0))[0]


@pytest.fixture
def sched(monkeypatch) -> Sched:
    s = Sched()
    monkeypatch.setattr(rtpath.os, "sched_setscheduler", s.set)
    monkeypatch.setattr(rtpath.os, "sched_getscheduler", s.get)
    monkeypatch.setattr(rtpath, "lock_memory", lambda: "stubbed")
    return s


class Rig:
    """Real threads named as a service's are, each blocked on an event (the "subscriber"
    one delivers a message to `mark` first, as the Inbox's callback thread does), and a
    `MessagePath` over them, the main thread and fake Zenoh threads (`tasks`)."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self.threads: dict[str, threading.Thread] = {}
        self.extra: dict[int, str] = {}
        self.mp = rtpath.MessagePath(60, tasks=self.tasks)
        for name in ("servo-drain", "ammt-master-link", "ammt-recorder", "master-pairing"):
            self.start(name)
        self.start("Thread-7 (pyo3-closure)", self.mp.mark)  # the subscriber's
        self.start("Thread-8 (pyo3-closure)")  # a queryable's: never delivers a message

    def start(self, name: str, deliver=None) -> None:
        ready = threading.Event()

        def run() -> None:
            if deliver is not None:
                deliver(None, 0)
            ready.set()
            self.stop.wait()

        t = threading.Thread(target=run, name=name, daemon=True)
        t.start()
        assert ready.wait(5.0)
        self.threads[name] = t

    def tid(self, name: str) -> int:
        tid = self.threads[name].native_id
        assert tid is not None
        return tid

    def tasks(self) -> dict[int, str]:
        """The stubbed /proc/self/task."""
        out = {threading.main_thread().native_id or 0: "python"}
        out.update({self.tid(n): "python" for n in self.threads})
        out.update(ZENOH_PATH)
        out.update(ZENOH_OTHER)
        out.update(self.extra)
        return out

    def close(self) -> None:
        self.stop.set()
        for t in self.threads.values():
            t.join(2.0)


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def fifo(sched: Sched) -> dict[int, int]:
    return {tid: prio for tid, (pol, prio) in sched.policy.items() if pol == os.SCHED_FIFO}


def test_exactly_the_message_path_threads_are_raised(sched, rig):
    mp = rig.mp
    rep = mp.apply()
    raised = fifo(sched)
    path_py = ("servo-drain", "ammt-master-link", "Thread-7 (pyo3-closure)")
    want = {rig.tid(n) for n in path_py} | set(ZENOH_PATH)
    assert set(raised) == want
    assert set(raised.values()) == {60}
    for n in ("ammt-recorder", "master-pairing", "Thread-8 (pyo3-closure)"):
        assert rig.tid(n) not in raised, n
    assert threading.main_thread().native_id not in raised
    assert FAKE + 6 not in raised  # app-0
    assert rep["sched"] == "SCHED_FIFO 60"
    assert set(rep["raised"]) == {
        "rx-0",
        "rx-1",
        "tx-0",
        "acc-0",
        "net-0",
        "servo-drain",
        "ammt-master-link",
        "Thread-7 (pyo3-closure) [subscriber]",
    }
    assert {"MainThread", "ammt-recorder", "app-0", "Thread-8 (pyo3-closure)"} <= set(rep["normal"])
    # a second pass changes nothing that is already right
    n = len(sched.calls)
    mp.apply()
    assert len(sched.calls) == n


def test_late_threads_are_raised_and_inherited_fifo_is_put_back(sched, rig):
    mp = rig.mp
    mp.apply()
    # tokio's blocking threads come later; one not on the path inherited FIFO from its creator
    rig.extra.update({FAKE + 7: "rx-2", FAKE + 8: "app-1"})
    sched.policy[FAKE + 8] = (os.SCHED_FIFO, 60)
    rep = mp.apply()
    assert sched.policy[FAKE + 7] == (os.SCHED_FIFO, 60)
    assert sched.policy[FAKE + 8][0] == os.SCHED_OTHER
    assert rep["put_back"] == ["app-1"]
    assert "rx-2" in rep["raised"]


def test_close_puts_the_raised_threads_back_and_keeps_the_report(sched, rig):
    mp = rig.mp
    mp.apply()
    assert fifo(sched)
    mp.close()
    assert fifo(sched) == {}
    assert "servo-drain" in mp.report()["raised"]  # what the run had, for the summary
    mp.apply()  # closed: nothing is raised again
    assert fifo(sched) == {}


def test_refused_says_so_once_and_runs(monkeypatch, rig, caplog):
    s = Sched(refuse=True)
    monkeypatch.setattr(rtpath.os, "sched_setscheduler", s.set)
    monkeypatch.setattr(rtpath.os, "sched_getscheduler", s.get)
    monkeypatch.setattr(rtpath, "lock_memory", lambda: "refused: stubbed")
    mp = rig.mp
    with caplog.at_level(logging.INFO, logger="ammt.rtpath"):
        mp.start()
        mp.apply()
        mp.apply()
    lines = [r for r in caplog.records if r.name == "ammt.rtpath"]
    assert len(lines) == 1 and lines[0].levelno == logging.WARNING
    assert "may not take SCHED_FIFO" in lines[0].getMessage()
    assert len([c for c in s.calls if c[1] == os.SCHED_FIFO]) == 1  # not asked again
    assert mp._thread is None  # no re-checking either
    rep = mp.report()
    assert rep["sched"].startswith("SCHED_OTHER: SCHED_FIFO refused")
    assert rep["raised"] == {}
    mp.close()


def test_not_asked_does_nothing(sched, rig):
    mp = rtpath.MessagePath(0, tasks=rig.tasks)
    mp.start()
    mp.apply()
    assert sched.calls == []
    assert mp.report() == {"sched": "SCHED_OTHER (net_rt_priority = 0)"}
    listeners: list = []
    rtpath.start_message_path(0, listeners)
    assert listeners == []  # no per-message listener either


def test_mark_notes_the_delivering_thread_only():
    mp = rtpath.MessagePath(60, tasks=dict)
    mp.mark(None, 0)
    mp.mark(None, 0)
    t = threading.Thread(target=mp.mark, args=(None, 0))
    t.start()
    t.join()
    assert mp._callbacks == {threading.get_native_id(), t.native_id}


def test_own_tasks_lists_this_thread_by_its_kernel_id():
    tasks = rtpath.own_tasks()
    assert threading.get_native_id() in tasks
    assert os.getpid() in tasks


@pytest.mark.parametrize("cls", [MasterLoopConfig, SlaveLoopConfig])
def test_net_rt_priority_is_validated_below_the_servo(cls):
    assert cls(net_rt_priority=0).net_rt_priority == 0
    assert 0 < cls().net_rt_priority < cls().servo_rt_priority
    with pytest.raises(ValueError, match="net_rt_priority = 100"):
        cls(net_rt_priority=100)
    with pytest.raises(ValueError, match="must be below servo_rt_priority"):
        cls(net_rt_priority=cls().servo_rt_priority)
    # the servo not asking for FIFO leaves nothing to be below
    assert cls(servo_rt_priority=0, net_rt_priority=60).net_rt_priority == 60


def test_the_defaults_keep_every_network_thread_below_both_servos():
    m, s = MasterLoopConfig(), SlaveLoopConfig()
    # on one machine (the demo) the master's network must not preempt the slave's servo,
    # nor its driver threads (one below it)
    assert m.net_rt_priority < s.servo_rt_priority - 1
    assert s.net_rt_priority < m.net_rt_priority


def test_brief_is_one_line():
    assert rtpath.brief(None) is None
    line = rtpath.brief({"sched": "SCHED_FIFO 60", "raised": {"rx-0": 1, "servo-drain": 2}})
    assert line == "SCHED_FIFO 60: rx-0, servo-drain"


def _fifo_granted() -> bool:
    """Whether this process may set SCHED_FIFO (a child tries, so nothing here changes)."""
    code = (
        "import os\n"
        "try:\n"
        "    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))\n"
        "except OSError:\n"
        "    raise SystemExit(1)\n"
    )
    return subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0


def _policy_of(pid: int, tid: int) -> tuple[str, int]:
    """The kernel's policy and real-time priority of a thread of another process
    (/proc/PID/task/TID/stat: fields 40 rt_priority and 41 policy)."""
    with open(f"/proc/{pid}/task/{tid}/stat") as fh:
        st = fh.read()
    f = st[st.rindex(")") + 2 :].split()
    return {0: "OTHER", 1: "FIFO", 2: "RR"}.get(int(f[38]), f[38]), int(f[37])


def _comms(pid: int) -> dict[int, str]:
    out = {}
    for t in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(OSError):
            out[int(t)] = Path(f"/proc/{pid}/task/{t}/comm").read_text().strip()
    return out


@pytest.mark.slow
def test_a_running_pair_has_its_message_path_at_fifo_and_its_recorder_not(pair_factory):
    """In a running `ammt slave` / `ammt master`: Zenoh's rx and tx threads, the servo's
    drain and the subscriber's callback at SCHED_FIFO at the configured priority (read from
    the kernel, not from the service's report), the recorder's writer and the main thread
    at SCHED_OTHER."""
    if not _fifo_granted():
        pytest.skip("SCHED_FIFO is not granted here (needs root, cap_sys_nice or an rtprio limit)")
    pair = pair_factory(duration_s=30.0)
    pair.start_slave()
    pair.start_master()
    st = pair.wait_master_state(
        lambda s: (
            s.get("state") == "running" and "servo-drain" in s.get("net_rt", {}).get("raised", {})
        ),
        30.0,
        "running with its drain raised",
    )
    time.sleep(RECHECK_WAIT_S)  # the subscriber's thread is found at its first message
    for role, proc, prio in (("master", pair.master, 60), ("slave", pair.slave, 50)):
        assert proc is not None
        st = pair.status(role)
        assert st is not None, role
        rep = st["net_rt"]
        assert rep["sched"] == f"SCHED_FIFO {prio}", rep
        comms = _comms(proc.pid)
        zenoh_rx_tx = [t for t, c in comms.items() if c.startswith(("rx-", "tx-"))]
        assert zenoh_rx_tx, comms
        for tid in zenoh_rx_tx:
            assert _policy_of(proc.pid, tid) == ("FIFO", prio), (role, comms[tid])
        raised = rep["raised"]
        subscriber = [n for n in raised if n.endswith("[subscriber]")]
        assert len(subscriber) == 1, raised
        for name in ("servo-drain", f"ammt-{role}-link", subscriber[0]):
            assert _policy_of(proc.pid, raised[name]) == ("FIFO", prio), (role, name)
        normal = rep["normal"]
        for name in ("ammt-recorder", "MainThread"):
            assert _policy_of(proc.pid, normal[name])[0] == "OTHER", (role, name)
        assert _policy_of(proc.pid, proc.pid)[0] == "OTHER"
    assert pair.stop("master") == 0
    assert pair.stop("slave") == 0


RECHECK_WAIT_S = 3 * rtpath.RECHECK_S
