"""Fault tests on a running pair (two processes on 127.0.0.1, simulated drivers, 4 N press):
forged, replayed and second-peer messages never change what the slave commands.

Each test reads the services' own status, summaries and series. The forged messages are
put on the bus by this test's own Zenoh session, as an attacker on the network would."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from pairs import Pair, matched_publisher, wait_for

from bridge.logs.reader import read_log
from bridge.wire.auth import Authenticator, generate_key
from bridge.wire.messages import MasterToSlave, SlaveToMaster

pytestmark = pytest.mark.slow

F_TARGET = 4.0
F_BOUND = F_TARGET + 1.0
"""The slave's measured force in these runs stays under this (a normal run peaks at about
4.02 N; the attacks below asked for 30 N and more)."""


def slave_f_e(pair: Pair) -> np.ndarray:
    path = pair.tmp / f"slave{pair.n_slave}" / "series.csv"
    names = path.read_text().splitlines()[0].split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return data[:, names.index("f_e")]


def slave_rejects(pair: Pair) -> dict:
    return pair.status("slave")["m2s"]["rejected"]


def run_to_end(pair: Pair) -> dict:
    assert pair.wait_master(60) == 0
    assert pair.stop("slave") == 0
    return pair.summary("master")["metrics"]


def forged_m2s(boot: int, seq: int, f_md: float, x: float = 0.0) -> bytes:
    return MasterToSlave(
        seq, time.monotonic_ns(), (x, 0.08, -0.0127), (0.0, 0.0, 0.0), f_md, True, boot
    ).to_wire()


def test_one_forged_packet_with_a_huge_sequence_number_does_not_hijack(pair_factory):
    """Measured before: seq 2^63 - 1 with the real master's incarnation and f_md = 30 N
    locked the master out and pressed at 30 N for 21 s. Without a key, the sequence rule
    alone stops it."""
    pair = pair_factory(delay_ms=20.0, duration_s=16.0)
    pair.start_slave()
    pair.start_master()
    st = pair.wait_master_state(lambda s: s["f_m"] > 2.0, 30, "contact")
    session = pair.open_session()
    pub = matched_publisher(session, f"ammt/{pair.pair}/m2s/state")
    pub.put(forged_m2s(st["boot"], 2**63 - 1, 30.0))
    wait_for(lambda: slave_rejects(pair).get("seq-jump"), 30, lambda: slave_rejects(pair))
    slave = pair.status("slave")
    assert slave["m2s"]["rejected"].get("seq-jump") == 1
    received = slave["m2s"]["received"]
    # the real master goes on
    wait_for(lambda: pair.status("slave")["m2s"]["received"] > received + 100, 30, lambda: "")
    pub.undeclare()
    m = run_to_end(pair)
    assert m["stable"] and m["task_completed"]
    assert slave_f_e(pair).max() < F_BOUND


def test_forged_incarnations_and_replays_are_never_accepted(pair_factory):
    """A forged sender at 2 kHz (measured before: the slave alternated between master and
    attacker) and replays of the real master's own messages: all rejected."""
    pair = pair_factory(delay_ms=20.0, duration_s=16.0)
    pair.start_slave()
    pair.start_master()
    st = pair.wait_master_state(lambda s: s["f_m"] > 2.0, 30, "contact")
    session = pair.open_session()
    seen: list[bytes] = []
    sub = session.declare_subscriber(
        f"ammt/{pair.pair}/m2s/state", lambda s: seen.append(s.payload.to_bytes())
    )
    pub = matched_publisher(session, f"ammt/{pair.pair}/m2s/state")
    wait_for(lambda: len(seen) >= 500, 30, lambda: f"{len(seen)} m2s messages seen")
    sub.undeclare()
    n = 0
    for i in range(2000):  # 1 s at 2 kHz: another incarnation
        pub.put(forged_m2s(st["boot"] ^ 1, i + 1, 30.0, x=0.08))
        n += 1
        time.sleep(0.0005)
    for data in seen[:500]:  # replays of what the master really sent
        pub.put(data)
    pub.undeclare()
    wait_for(lambda: slave_rejects(pair).get("foreign", 0) >= n, 30, lambda: slave_rejects(pair))
    rej = slave_rejects(pair)
    assert rej.get("foreign", 0) == n
    assert rej.get("stale", 0) + rej.get("old", 0) == min(500, len(seen))
    m = run_to_end(pair)
    assert m["stable"] and m["task_completed"]
    assert slave_f_e(pair).max() < F_BOUND


def test_a_second_master_is_refused_and_the_pair_carries_on(pair_factory, tmp_path):
    """The first master runs until the test stops it: on a loaded machine the second one
    took 12 s to start, by when a first master that ended with its task had left the slave
    free to pair (rightly)."""
    held = tmp_path / "master.toml"
    held.write_text("[master]\nstop_when_done = false\n")
    pair = pair_factory(delay_ms=20.0, duration_s=120.0, extra_master=["-c", str(held)])
    pair.start_slave()
    pair.start_master()
    first = pair.wait_master_state(lambda s: s["f_m"] > 1.0, 30, "contact")
    second = Pair(tmp_path / "second", duration_s=5.0)
    (tmp_path / "second").mkdir()
    second.port, second.pair, second.endpoint = pair.port, pair.pair, pair.endpoint
    second.start_master()
    try:
        rc = second.wait_master(60)
    finally:
        second.close()
    log = (tmp_path / "second" / "master.log").read_text()
    assert rc == 1, log
    assert "refused to pair" in log or "already running" in log, log
    assert "Traceback" not in log
    assert pair.master is not None and pair.master.poll() is None  # the pair carries on
    assert pair.status("slave")["pairing"]["peer"] == f"{first['boot']:x}"
    assert pair.stop("master") == 0
    assert pair.stop("slave") == 0
    assert pair.summary("master")["metrics"]["stable"]
    assert pair.summary("slave")["new_peers"] == 0
    assert slave_f_e(pair).max() < F_BOUND


def test_replays_after_the_slave_is_killed_do_not_keep_the_master_rendering(pair_factory):
    """Measured before: stale replays of a killed slave's messages kept the master rendering
    about 4 N for 3 s (the watchdog counted any arrival)."""
    pair = pair_factory(delay_ms=20.0, duration_s=30.0)
    pair.start_slave()
    pair.start_master()
    session = pair.open_session()
    seen: list[bytes] = []
    sub = session.declare_subscriber(
        f"ammt/{pair.pair}/s2m/state", lambda s: seen.append(s.payload.to_bytes())
    )
    pair.wait_master_state(lambda s: s["f_m"] > 2.0, 30, "contact")
    sub.undeclare()
    os.kill(pair.slave.pid, signal.SIGKILL)
    pair.slave.wait()
    pub = matched_publisher(session, f"ammt/{pair.pair}/s2m/state")
    t_end = time.monotonic() + 2.0
    i = 0
    while time.monotonic() < t_end:  # replay at the slave's rate
        pub.put(seen[i % len(seen)])
        i += 1
        time.sleep(1 / 450)
    st = pair.status("master")
    pub.undeclare()
    assert st["watchdog"]["tripped"] and st["f_m"] == 0.0, st
    assert st["s2m"]["rejected_total"] >= i - 5
    assert SlaveToMaster.from_wire(seen[-1]).f_e > 1.0  # they did carry a contact force
    pair.stop("master")


def test_with_a_pair_key_unauthenticated_messages_never_arrive(pair_factory, tmp_path):
    key = generate_key(tmp_path / "pair.key")
    other = generate_key(tmp_path / "other.key")
    pair = pair_factory(delay_ms=20.0, duration_s=14.0, key=key)
    pair.start_slave()
    pair.start_master()
    st = pair.wait_master_state(lambda s: s["f_m"] > 2.0, 30, "contact")
    assert st["pairing"]["authenticated"]
    session = pair.open_session()
    pub = matched_publisher(session, f"ammt/{pair.pair}/m2s/state")
    seq = 10**6
    wrong = Authenticator(bytes.fromhex(other.read_text().strip()), pair.pair, "m2s")
    right_dir_wrong_key = [wrong.sign(forged_m2s(st["boot"], seq + i, 30.0)) for i in range(50)]
    unsigned = [forged_m2s(st["boot"], seq + 100 + i, 30.0) for i in range(50)]
    for data in right_dir_wrong_key + unsigned:
        pub.put(data)
    pub.undeclare()
    wait_for(lambda: slave_rejects(pair).get("mac", 0) >= 100, 30, lambda: slave_rejects(pair))
    rej = slave_rejects(pair)
    assert rej.get("mac", 0) == 100, rej
    m = run_to_end(pair)
    assert m["stable"] and m["task_completed"]
    assert slave_f_e(pair).max() < F_BOUND


def test_a_killed_master_is_replaced_without_restarting_the_slave(pair_factory):
    """kill -9 of the master mid-contact: the slave holds, then pairs with the new master
    (its old one is silent) and the pair carries on; the slave process is the same."""
    pair = pair_factory(delay_ms=20.0, duration_s=16.0)
    pair.start_slave()
    pair.start_master()
    first = pair.wait_master_state(lambda s: s["f_m"] > 2.0, 30, "contact")
    os.kill(pair.master.pid, signal.SIGKILL)
    pair.master.wait()
    time.sleep(0.3)
    st = pair.status("slave")
    assert st["holding"] and st["watchdog"]["tripped"]
    held_f = st["f_e"]
    slave_pid = pair.slave.pid
    pair.start_master()
    second = pair.wait_master_state(lambda s: s["state"] == "running", 30, "running again")
    assert second["boot"] != first["boot"]
    pair.wait_master_state(lambda s: s["model_updates"] > 0, 30, "a new contact model")
    st = pair.status("slave")
    assert st["pairing"]["peer"] == f"{second['boot']:x}" and pair.slave.pid == slave_pid
    assert held_f < F_BOUND
    assert pair.wait_master(60) == 0
    assert pair.stop("slave") == 0
    assert slave_f_e(pair).max() < F_BOUND
    s = pair.summary("slave")
    assert s["new_peers"] == 1 and s["pairings"] >= 2, (s["new_peers"], s["pairings"])
    assert "re-paired with another master" in (pair.tmp / "slave1.log").read_text()


def test_forged_commands_to_a_slave_with_no_master_are_ignored(pair_factory):
    """Measured before: forged m2s with no master running moved the robot 80 mm sideways
    and 12.7 mm into the object, then pressed at 61 N. Unpaired, the slave accepts
    nothing."""
    pair = pair_factory(delay_ms=0.0)
    pair.start_slave()
    session = pair.open_session()
    pub = matched_publisher(session, f"ammt/{pair.pair}/m2s/state")
    before = pair.status("slave")
    for i in range(1000):
        pub.put(forged_m2s(12345, i + 1, 61.0, x=0.08))
        time.sleep(0.001)
    pub.undeclare()

    def taken_apart() -> int:
        m2s = pair.status("slave")["m2s"]
        return m2s["dropped_around_pairing"] + m2s["rejected_total"]

    wait_for(lambda: taken_apart() >= 1000, 30, lambda: pair.status("slave")["m2s"])
    st = pair.status("slave")
    assert st["m2s"]["received"] == 0
    assert st["m2s"]["dropped_around_pairing"] + st["m2s"]["rejected_total"] >= 1000
    assert st["mode"] == before["mode"] and st["f_e"] < 0.1
    assert pair.stop("slave") == 0
    s = np.loadtxt(pair.tmp / "slave1" / "series.csv", delimiter=",", skiprows=1, ndmin=2)
    x_s = s[:, 1]
    assert np.ptp(x_s) < 1e-4  # the robot did not move (normal axis, m)


def test_a_second_slave_is_refused_and_a_replayed_slave_log_is_ignored(pair_factory, tmp_path):
    """Measured before: a second slave joining a running pair was accepted (a 3.94 N step
    per tick at the handle), and `ammt replay` of an old slave log into a live master was
    accepted as a new slave. Now the second slave never pairs (it is refused at start when
    it sees the first one's liveliness token, else it runs unpaired) and the replayed
    incarnation is rejected."""
    old = pair_factory(delay_ms=0.0, duration_s=6.0)
    old.start_slave()
    old.start_master()
    assert old.wait_master(60) == 0
    assert old.stop("slave") == 0
    # kept aside: the next pair's slave writes its log under the same name
    old_log = tmp_path / "old-slave.mcap"
    shutil.copy(old.tmp / "slave1.mcap", old_log)

    pair = pair_factory(delay_ms=20.0, duration_s=16.0)
    pair.start_slave()
    pair.start_master()
    pair.wait_master_state(lambda s: s["f_m"] > 2.0, 30, "contact")
    # the old run's slave log, republished into this pair: `ammt replay` refuses (the
    # master is alive and would reject them), so the test puts the recorded bytes on the
    # bus itself, as an attacker with the log would
    rp = subprocess.run(
        [
            sys.executable,
            "-m",
            "bridge.cli",
            "replay",
            str(old_log),
            "--pair",
            pair.pair,
            "--connect",
            pair.endpoint,
            "--topics",
            "/s2m/state",
            "--end",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert rp.returncode == 2 and "foreign" in rp.stderr and "--as-slave" in rp.stderr
    msgs, _, _ = read_log(old_log)
    recorded = [
        m.data for m in msgs if m.topic == "/s2m/state" and m.metadata.get("direction") == "tx"
    ][:1000]
    assert len(recorded) > 500
    pub = matched_publisher(pair.open_session(), f"ammt/{pair.pair}/s2m/state")
    for data in recorded:
        pub.put(data)
        time.sleep(0.001)
    pub.undeclare()
    # a second slave for the same pair, connected to the first one
    second = subprocess.run(
        [
            sys.executable,
            "-m",
            "bridge.cli",
            "slave",
            "--pair",
            pair.pair,
            "--connect",
            pair.endpoint,
            "--no-log",
            "--duration",
            "5",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    # refused at start where it sees the first slave's token; in this peer topology it may
    # not, and then it runs unpaired: it acts on nothing and the master keeps its slave
    assert "Traceback" not in second.stderr and "paired with master" not in second.stderr
    assert (second.returncode == 1 and "another slave is already running" in second.stderr) or (
        second.returncode == 0 and "unpaired" in second.stderr
    ), second.stderr
    m = run_to_end(pair)
    # from the summaries, not a status query: on a loaded machine the press can end before
    # the query (it did: the master was gone and the query had no answer)
    ms = pair.summary("master")
    assert ms["s2m"]["rejected"].get("foreign", 0) > 100, ms["s2m"]
    assert ms["pairing"]["peer"] == f"{pair.summary('slave')['boot']:x}"  # kept its slave
    assert m["stable"] and m["task_completed"] and m["max_force_jump_N"] < 1e-9
    assert slave_f_e(pair).max() < F_BOUND


def test_a_killed_master_servo_ends_the_run_and_the_slave_holds(pair_factory):
    """kill -9 of the master's servo process (its haptic loop) mid-contact: the master's
    network process ends the run with one line naming the servo, exit 1; the slave, sent
    nothing more, holds."""
    pair = pair_factory(delay_ms=20.0, duration_s=16.0)
    pair.start_slave()
    pair.start_master()
    st = pair.wait_master_state(lambda s: s["f_m"] > 2.0, 30, "contact")
    assert st["isolation"] == "process"
    os.kill(st["servo"]["pid"], signal.SIGKILL)
    assert pair.wait_master(30) == 1
    log = (pair.tmp / "master.log").read_text()
    assert "ammt master: the servo process" in log and "killed by signal 9" in log, log[-2000:]
    time.sleep(0.3)
    st = pair.status("slave")
    assert st["holding"] and st["watchdog"]["tripped"]
    assert st["f_e"] < F_BOUND
    assert pair.stop("slave") == 0
