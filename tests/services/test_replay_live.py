"""`ammt replay --as-slave`: a recorded slave's log fed into a live master, which pairs
with the replay and renders its messages; without --as-slave the replay is refused and the
master stays unpaired."""

from __future__ import annotations

import subprocess
import sys

import pytest
from pairs import Pair, wait_for

from bridge.logs.reader import read_log

pytestmark = pytest.mark.slow


def replay_proc(*args: str, log) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "replay", *args],
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
    )


@pytest.fixture(scope="module")
def slave_log(tmp_path_factory):
    """A slave's log of a real pair's run (in contact: the model updates)."""
    tmp = tmp_path_factory.mktemp("rec")
    p = Pair(tmp, scheme="adaptive", delay_ms=0.0, duration_s=8.0)
    try:
        p.start_slave()
        p.start_master()
        assert p.wait_master(90) == 0, (tmp / "master.log").read_text()[-2000:]
        assert p.stop("slave") == 0
        assert p.summary("master")["model_updates"] > 0
    finally:
        p.close()
    return tmp / "slave1.mcap"


def replayed_span_s(path) -> float:
    """How long `ammt replay --as-slave` of `path` takes: its slave's sent messages."""
    t = [m.log_time for m in read_log(path)[0] if m.topic.startswith("/s2m/")]
    return (max(t) - min(t)) * 1e-9


def test_replay_as_slave_pairs_with_a_live_master(slave_log, tmp_path, pair_factory):
    # the master runs through the whole replay: on a loaded machine the recorded slave
    # waited seconds for its master, and its contact (the model updates) came late in it
    span_s = replayed_span_s(slave_log)
    p: Pair = pair_factory(scheme="adaptive", delay_ms=0.0, duration_s=span_s + 2.0)
    log = tmp_path / "replay.log"
    with open(log, "w") as fh:
        r = replay_proc(
            str(slave_log),
            "--as-slave",
            "--pair",
            p.pair,
            "--listen",
            p.endpoint,
            "--wait-peer",
            "60",
            log=fh,
        )
    try:
        wait_for(lambda: "waiting up to" in log.read_text(), 30, lambda: log.read_text())
        p.start_master()
        assert p.wait_master(90) == 0, (tmp_path / "master.log").read_text()[-2000:]
        r.wait(60)
    finally:
        if r.poll() is None:
            r.kill()
            r.wait()
    out = log.read_text()
    assert "paired with master" in out, out
    s = p.summary("master")
    assert s["s2m"]["received"] > 1000, s["s2m"]
    assert s["model_updates"] > 0
    assert not s["s2m"].get("rejected", {}).get("foreign"), s["s2m"]


def test_replay_without_as_slave_into_a_live_master_is_refused(slave_log, tmp_path, pair_factory):
    p: Pair = pair_factory(
        scheme="adaptive", delay_ms=0.0, duration_s=5.0, extra_master=["--wait-peer", "4"]
    )
    log = tmp_path / "replay.log"
    with open(log, "w") as fh:
        r = replay_proc(
            str(slave_log), "--pair", p.pair, "--listen", p.endpoint, "--warmup", "20", log=fh
        )
    try:
        p.start_master()
        assert r.wait(60) == 2, log.read_text()
        rc = p.wait_master(60)
    finally:
        if r.poll() is None:
            r.kill()
            r.wait()
    out = log.read_text()
    assert "foreign" in out and "--as-slave" in out, out
    assert len(out.strip().splitlines()) == 1, out
    assert rc != 0
    assert "paired with slave" not in (tmp_path / "master.log").read_text()


def _key(path) -> str:
    from bridge.wire.auth import generate_key

    generate_key(path)
    return str(path)


def test_replay_as_slave_with_the_pair_key_pairs_with_a_keyed_master(
    slave_log, tmp_path, pair_factory
):
    """A master with a pair key pairs with a replay signing with the same key, and every
    replayed s2m message passes its MAC check."""
    key = _key(tmp_path / "pair.key")
    p: Pair = pair_factory(
        scheme="adaptive",
        delay_ms=0.0,
        duration_s=replayed_span_s(slave_log) + 2.0,
        extra_master=["--key", key],
    )
    log = tmp_path / "replay.log"
    with open(log, "w") as fh:
        r = replay_proc(
            str(slave_log), "--as-slave", "--key", key, "--pair", p.pair,
            "--listen", p.endpoint, "--wait-peer", "60", log=fh,
        )  # fmt: skip
    try:
        wait_for(lambda: "waiting up to" in log.read_text(), 30, lambda: log.read_text())
        p.start_master()
        assert p.wait_master(90) == 0, (tmp_path / "master.log").read_text()[-2000:]
        assert r.wait(60) == 0, log.read_text()
    finally:
        if r.poll() is None:
            r.kill()
            r.wait()
    out = log.read_text()
    assert "paired with master" in out, out
    s = p.summary("master")
    assert s["s2m"]["received"] > 1000, s["s2m"]
    assert s["model_updates"] > 0
    assert not s["s2m"].get("rejected"), s["s2m"]


@pytest.mark.parametrize("given", ["wrong", "none"])
def test_replay_as_slave_with_a_wrong_key_is_refused(slave_log, tmp_path, pair_factory, given):
    """A replay signing with another key (or none) never pairs with a keyed master: it exits
    2 with one line saying why the master's requests were refused (their MAC does not match,
    or unsigned it cannot read them) and what to give, and the master renders nothing of it."""
    key, wrong = _key(tmp_path / "pair.key"), _key(tmp_path / "other.key")
    key_args = ["--key", wrong] if given == "wrong" else []
    p: Pair = pair_factory(
        scheme="adaptive",
        delay_ms=0.0,
        duration_s=5.0,
        extra_master=["--key", key, "--wait-peer", "6"],
    )
    log = tmp_path / "replay.log"
    with open(log, "w") as fh:
        r = replay_proc(
            str(slave_log), "--as-slave", *key_args, "--pair", p.pair,
            "--listen", p.endpoint, "--wait-peer", "20", log=fh,
        )  # fmt: skip
    # the replay waits past the master's start and its 6 s of requests: a loaded machine
    # took more than 8 s to start a master, and the replay, having seen no request, could
    # not say why
    try:
        wait_for(lambda: "waiting up to" in log.read_text(), 30, lambda: log.read_text())
        p.start_master()
        assert r.wait(60) == 2, log.read_text()
        rc = p.wait_master(60)
    finally:
        if r.poll() is None:
            r.kill()
            r.wait()
    lines = [ln for ln in log.read_text().splitlines() if ln.strip()]
    assert "paired with master" not in "\n".join(lines), lines
    assert lines[-1].startswith("ammt") and "no master paired" in lines[-1], lines
    if key_args:
        assert "MAC does not match" in lines[-1], lines
        assert "--key the pair's key file" in lines[-1], lines
    else:  # unsigned, the replay cannot read the master's signed requests
        assert "pair key signs them" in lines[-1] and "--key FILE" in lines[-1], lines
    assert "Traceback" not in "\n".join(lines)
    assert rc != 0  # the master found no slave it could authenticate
    assert "paired with slave" not in (tmp_path / "master.log").read_text()
