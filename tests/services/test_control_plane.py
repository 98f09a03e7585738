"""An outsider beside a keyed pair: a plain Zenoh session on the pair's endpoint, without
the key, asks for status and sets the link (the measured attack: `loss=1` on s2m for 2 s
made the slave retract 33 mm off the object). Every query is refused with one line that
tells nothing of the service, changes nothing and is counted; the same queries sealed with
the key (the positive controls) work."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time

import pytest
from pairs import Pair

from bridge.net.pairing import PairReply, PairRequest, pair_key
from bridge.net.transport import TransportConfig, open_session, query_control, query_json
from bridge.wire.auth import generate_key, load_key
from bridge.wire.control import REFUSAL, ControlAuth

pytestmark = pytest.mark.slow


def ammt(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True, timeout=60
    )


def test_an_outsider_can_neither_read_nor_cut_a_keyed_pair(pair_factory, tmp_path):
    key = generate_key(tmp_path / "pair.key")
    pair: Pair = pair_factory(delay_ms=20.0, duration_s=16.0, key=key)
    pair.start_slave()
    pair.start_master()
    st = pair.wait_master_state(lambda s: s["f_m"] > 2.0, 30, "contact")
    boots = [st["boot"], pair.status("slave")["boot"]]
    secrets = [f"{b:x}" for b in boots] + [str(b) for b in boots]
    session = pair.open_session()  # the outsider's: no key
    root = f"ammt/{pair.pair}"
    answers = []
    for _ in range(20):  # 2 s of it, as the measured cut
        for role in ("master", "slave"):
            answers += query_json(session, f"{root}/{role}/link?loss=1", timeout=2.0)
            answers += query_json(session, f"{root}/{role}/link?delay_ms=5000", timeout=2.0)
            answers += query_json(session, f"{root}/{role}/status", timeout=2.0)
            answers += query_json(session, f"{root}/{role}/link", timeout=2.0)
        time.sleep(0.1)
    answers += query_json(session, f"{root}/*/status", timeout=2.0)
    assert len(answers) >= 160
    for key_expr, ok, value in answers:
        assert not ok and key_expr is None, (key_expr, value)  # an error reply, nothing else
        assert value["error"] in (REFUSAL.format(purpose=p) for p in ("status", "link")), value
        text = json.dumps(value)
        assert not any(s in text for s in secrets), text

    # a captured sealed request, sent again, and one sealed with another key: refused too
    control = ControlAuth(load_key(key), pair.pair)
    sealed, _ = control.request("link", json.dumps({"delay_ms": 20.0}).encode(), time.time_ns())
    taken = query_json(session, f"{root}/slave/link", payload=sealed, timeout=2.0)
    assert [ok for _, ok, _ in taken] == [True]  # the key holder's request: taken once
    again = query_json(session, f"{root}/slave/link", payload=sealed, timeout=2.0)
    assert [ok for _, ok, _ in again] == [False], again
    other = ControlAuth(load_key(generate_key(tmp_path / "other.key")), pair.pair)
    forged, _ = other.request("link", json.dumps({"loss": 1.0}).encode(), time.time_ns())
    assert [ok for _, ok, _ in query_json(session, f"{root}/slave/link", payload=forged)] == [False]

    # the positive controls: the key holder reads both, the link is as it was, the pair
    # carried on through the outsider's attack (no silence, so no watchdog event), and the
    # refusals are counted
    for role in ("master", "slave"):
        link = pair.query(f"{root}/{role}/link")
        assert link is not None and link["loss"] == 0.0, link
        assert link["delay_ms"] == 20.0, link
        s = pair.status(role)
        assert s["control_plane"]["authenticated"]
        refused = s["control_plane"]["refused"]
        assert refused.get("link:mac", 0) >= 60 and refused.get("status:mac", 0) >= 20, refused
    replies = query_control(session, f"{root}/*/status", "status", control)
    assert sorted(k for k, ok, _ in replies if ok) == [
        f"{root}/master/status",
        f"{root}/slave/status",
    ]
    assert pair.wait_master(60) == 0
    m = pair.summary("master")["metrics"]
    assert m["stable"] and m["task_completed"]
    # the link never changed (the sealed request set what it was): no service logged a change
    for log in (pair.tmp / "master.log", pair.tmp / "slave1.log"):
        assert "link settings changed" not in log.read_text(), log
    assert pair.stop("slave") == 0


def test_ammt_status_and_link_take_the_key(pair_factory, tmp_path):
    key = generate_key(tmp_path / "pair.key")
    pair: Pair = pair_factory(delay_ms=20.0, duration_s=12.0, key=key)
    pair.start_slave()
    common = ["--pair", pair.pair, "--connect", pair.endpoint, "--timeout", "5"]
    refused = ammt("status", "slave", *common)
    assert refused.returncode == 2, refused.stderr
    assert refused.stderr.strip() == "ammt status: " + REFUSAL.format(purpose="status")
    ok = ammt("status", "slave", *common, "--key", str(key))
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["control_plane"]["authenticated"] is True
    changed = ammt("link", "slave", "delay_ms=30", *common, "--key", str(key))
    assert changed.returncode == 0 and json.loads(changed.stdout)["delay_ms"] == 30.0, changed
    wrong = ammt("link", "slave", "loss=1", *common, "--key", str(generate_key(tmp_path / "x")))
    assert wrong.returncode == 2 and "pair key" in wrong.stderr, wrong.stderr
    assert pair.query(f"ammt/{pair.pair}/slave/link")["loss"] == 0.0
    assert pair.stop("slave") == 0


def test_a_refused_pair_request_tells_nothing_of_the_slave(pair_factory):
    """Measured before: the refusal of a wrong request named the slave's parameter digest,
    with which an outsider's next request matched. Now a refusal says in words what was
    wrong and carries no incarnation, sequence number or digest."""
    pair: Pair = pair_factory(delay_ms=20.0, duration_s=10.0)
    pair.start_slave()
    st = pair.status("slave")
    secrets = [f"{st['boot']:x}", str(st["boot"])]
    session = pair.open_session()
    reasons = []
    for scheme, params in (("adaptive", "0123456789abcdef"), ("mmt", "0123456789abcdef")):
        req = PairRequest(0x1234, scheme, params, 1)
        replies = list(session.get(pair_key(f"ammt/{pair.pair}"), payload=req.to_wire(), timeout=5))
        assert len(replies) == 1 and replies[0].ok is not None
        reply = PairReply.from_wire(replies[0].ok.payload.to_bytes())
        assert not reply.accepted and reply.slave_boot == 0 and reply.next_seq == 0, reply
        assert not any(s in reply.reason for s in secrets), reply.reason
        assert not re.search(r"[0-9a-f]{16}", reply.reason), reply.reason  # no digest
        reasons.append(reply.reason)
    assert "control parameters differ" in reasons[0] and "runs mmt" in reasons[1], reasons
    assert pair.status("slave")["pairing"]["peer"] is None
    assert pair.stop("slave") == 0
    # an unkeyed pair says so at start, in one line
    log = (pair.tmp / "slave1.log").read_text()
    assert log.count("the pair is unauthenticated") == 1, log


def test_a_foreign_token_keeps_no_keyed_service_from_starting(pair_factory, tmp_path):
    """Measured before: an outsider's liveliness token `ammt/<pair>/master/alive` kept the
    real master from starting. With the key a token proves nothing: the master starts (one
    warning) and pairs; a second master holding the key is still refused, by a sealed
    answer."""
    key = generate_key(tmp_path / "pair.key")
    held = tmp_path / "master.toml"  # running until its duration, past the task's end
    held.write_text("[master]\nstop_when_done = false\n")
    pair: Pair = pair_factory(
        delay_ms=20.0, duration_s=30.0, key=key, extra_master=["-c", str(held)]
    )
    pair.start_slave()
    # a client of the slave, as a tool is: the slave routes its token to the master
    outsider = open_session(
        TransportConfig(pair=pair.pair, mode="client", connect=(pair.endpoint,))
    )
    squat = outsider.liveliness().declare_token(f"ammt/{pair.pair}/master/alive")
    try:
        pair.start_master()
        pair.wait_master_state(lambda s: s["f_m"] > 1.0, 30, "contact despite the token")
        log = (pair.tmp / "master.log").read_text()
        assert "nothing answers with the pair key" in log, log[-2000:]
        second = subprocess.run(
            # connected to the first master itself (two peers do not route for each other)
            [sys.executable, "-m", "bridge.cli", "master", "--pair", pair.pair, "--connect",
             str(pair.master_endpoint), "--key", str(key), "--no-log", "--duration", "3"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert second.returncode != 0 and "another master is already running" in second.stderr, (
            second.stderr
        )
    finally:
        squat.undeclare()
        outsider.close()
    assert pair.stop("master") == 0
    assert pair.stop("slave") == 0
