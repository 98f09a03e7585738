"""An outsider beside a keyed pair: a plain Zenoh session on the pair's endpoint, without
the key, asks for status and sets the link (the measured attack: `loss=1` on s2m for 2 s
made the slave retract 33 mm off the object). Every query is refused with one line that
tells nothing of the service, changes nothing and is counted; the same queries sealed with
the key (the positive controls) work."""

from __future__ import annotations

import csv
import json
import re
import statistics
import subprocess
import sys
import time

import pytest
from pairs import Pair, pair_params_digest

from bridge.logs.reader import read_log
from bridge.net.pairing import PairReply, PairRequest, pair_key
from bridge.net.transport import TransportConfig, open_session, query_control, query_json
from bridge.wire.auth import Authenticator, generate_key, load_key
from bridge.wire.control import REFUSAL, ControlAuth
from bridge.wire.messages import WireError

pytestmark = pytest.mark.slow


def ammt(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True, timeout=60
    )


def slave_forces(pair: Pair) -> tuple[float, float]:
    """The slave's measured force over its run: (the largest, the median while pressing
    above 1 N), N."""
    with open(pair.tmp / "slave1" / "series.csv") as fh:
        f_e = [float(r["f_e"]) for r in csv.DictReader(fh)]
    pressing = [f for f in f_e if f > 1.0]
    assert len(pressing) > 1000, len(pressing)
    return max(f_e), statistics.median(pressing)


def test_an_outsider_can_neither_read_nor_cut_a_keyed_pair(pair_factory, tmp_path):
    """Beside the attacked pair, the same pair unattacked (at the same time, under the
    same load): the slave's measured force of the two differs by less than 0.5 N."""
    key = generate_key(tmp_path / "pair.key")
    # the masters run on after the operator is done: beside two busy processes the 160
    # queries below took longer than the press task's 10 s from contact to its end
    cfg = tmp_path / "master.toml"
    cfg.write_text("[master]\nstop_when_done = false\n")
    run = dict(delay_ms=20.0, duration_s=30.0, key=key, extra_master=["--config", str(cfg)])
    pair: Pair = pair_factory(**run)
    ref: Pair = pair_factory(tmp=tmp_path / "ref", **run)
    pair.start_slave()
    ref.start_slave()
    # a liveliness token of a master declared before the master starts, kept while it runs
    # (a foreign token keeps no keyed service from starting: test below)
    outsider_client = open_session(
        TransportConfig(pair=pair.pair, mode="client", connect=(pair.endpoint,))
    )
    squat = outsider_client.liveliness().declare_token(f"ammt/{pair.pair}/master/alive")
    pair.start_master()
    ref.start_master()
    st = pair.wait_master_state(lambda s: s["f_m"] > 2.0, 30, "contact")
    slave_st = pair.status("slave")
    boots = [st["boot"], slave_st["boot"]]
    seqs = [str(slave_st["sent_seq"]), str(st["sent_seq"])]
    secrets = [f"{b:x}" for b in boots] + [str(b) for b in boots]
    session = pair.open_session()  # the outsider's: no key
    root = f"ammt/{pair.pair}"
    # a second token while it runs, and pair requests of wrong and right parameters: no
    # valid reply (the refusals are sealed), nothing learnt, nothing changed
    squat2 = session.liveliness().declare_token(f"ammt/{pair.pair}/slave/alive")
    for params in ("0123456789abcdef", pair_params_digest()):
        raw = list(
            session.get(
                pair_key(root), payload=PairRequest(7, "adaptive", params, 1).to_wire(), timeout=10
            )
        )
        assert len(raw) == 1 and raw[0].ok is not None
        data = raw[0].ok.payload.to_bytes()
        with pytest.raises(WireError):
            PairReply.from_wire(data)  # sealed: only a key holder reads it
        assert not any(s.encode() in data for s in secrets), data
        with pytest.raises(WireError):
            Authenticator(load_key(key), pair.pair, "pair-reply").verify(data[:-1] + b"x")
        reply = PairReply.from_wire(
            Authenticator(load_key(key), pair.pair, "pair-reply").verify(data)
        )
        assert not reply.accepted and reply.slave_boot == 0 and reply.next_seq == 0, reply
        assert "invalid request" in reply.reason, reply.reason
    answers = []
    for _ in range(20):  # 2 s of it, as the measured cut
        for role in ("master", "slave"):
            answers += query_json(session, f"{root}/{role}/link?loss=1", timeout=10.0)
            answers += query_json(session, f"{root}/{role}/link?delay_ms=5000", timeout=10.0)
            answers += query_json(session, f"{root}/{role}/status", timeout=10.0)
            answers += query_json(session, f"{root}/{role}/link", timeout=10.0)
        time.sleep(0.1)
    answers += query_json(session, f"{root}/*/status", timeout=10.0)
    assert len(answers) >= 160
    for key_expr, ok, value in answers:
        assert not ok and key_expr is None, (key_expr, value)  # an error reply, nothing else
        assert value["error"] in (REFUSAL.format(purpose=p) for p in ("status", "link")), value
        text = json.dumps(value)
        assert not any(s in text for s in secrets + seqs), text

    # a captured sealed request, sent again, and one sealed with another key: refused too
    control = ControlAuth(load_key(key), pair.pair)
    sealed, _ = control.request("link", json.dumps({"delay_ms": 20.0}).encode(), time.time_ns())
    taken = query_json(session, f"{root}/slave/link", payload=sealed, timeout=10.0)
    assert [ok for _, ok, _ in taken] == [True]  # the key holder's request: taken once
    again = query_json(session, f"{root}/slave/link", payload=sealed, timeout=10.0)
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
        assert s is not None and "control_plane" in s, s  # an error reply says which
        assert s["control_plane"]["authenticated"]
        refused = s["control_plane"]["refused"]
        assert refused.get("link:mac", 0) >= 60 and refused.get("status:mac", 0) >= 20, refused
    replies = query_control(session, f"{root}/*/status", "status", control)
    assert sorted(k for k, ok, _ in replies if ok) == [
        f"{root}/master/status",
        f"{root}/slave/status",
    ]
    assert pair.wait_master(90) == 0
    assert ref.wait_master(90) == 0
    squat.undeclare()
    squat2.undeclare()
    outsider_client.close()
    m = pair.summary("master")["metrics"]
    assert m["stable"] and m["task_completed"]
    assert pair.summary("master")["new_peers"] == 0
    # the link never changed (the sealed request set what it was): no service logged a change
    for log in (pair.tmp / "master.log", pair.tmp / "slave1.log"):
        assert "link settings changed" not in log.read_text(), log
    assert pair.stop("slave") == 0
    assert ref.stop("slave") == 0
    s = pair.summary("slave")
    assert s["new_peers"] == 0, s["new_peers"]
    attacked, unattacked = slave_forces(pair), slave_forces(ref)
    print(f"slave force (max, median pressing), N: attacked {attacked}, unattacked {unattacked}")
    for a, b in zip(attacked, unattacked, strict=True):
        assert abs(a - b) < 0.5, (attacked, unattacked)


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
    # recording: with the key the payloads, checked; without it, kept as rejected, and why
    rec = {}
    for name, extra in (("keyed", ["--key", str(key)]), ("plain", [])):
        out = tmp_path / f"{name}.mcap"
        r = ammt("record", "-o", str(out), "--duration", "1.5", *common[:4], *extra)
        assert r.returncode == 0, r.stderr
        rec[name] = (read_log(out)[0], r.stderr)
    msgs, err = rec["keyed"]
    s2m = [m for m in msgs if m.topic == "/s2m/state"]
    assert len(s2m) > 100 and "--key" not in err, (len(s2m), err)
    msgs, err = rec["plain"]
    assert not any(m.topic == "/s2m/state" for m in msgs)
    assert "a keyed pair's carry a MAC; give the pair key with --key FILE" in err, err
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
