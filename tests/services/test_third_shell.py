"""Every documented command from a third shell, in both topologies: "peer" (the slave
listens, the master connects) and "router" (`ammt router`, master and slave its clients).

Measured before: in the peer set-up a third process on the slave's endpoint (a Zenoh peer)
got the master's status in 1 of 6 tries, could not restore a cut link, and recorded only
s2m. The tools are now Zenoh clients (a peer routes for its clients) and nothing listens
but the endpoints configured."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
from pairs import TOPOLOGIES, listening

from bridge.logs.reader import read_log
from bridge.wire.messages import MasterToSlave, SlaveToMaster

pytestmark = pytest.mark.slow

MASTER_CFG = "[master]\nstop_when_done = false\nrate_hz = 500.0\nm2s_rate_hz = 500.0\n"
"""The master keeps running (at 500 Hz, lighter on two cores) until the test stops it."""


def ammt(cwd, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=cwd,
    )


def answer(p: subprocess.CompletedProcess) -> dict:
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def start(pair_factory, tmp_path, topology: str):
    cfg = tmp_path / "master.toml"
    cfg.write_text(MASTER_CFG)
    pair = pair_factory(
        topology=topology,
        master_listens=False,  # the README's set-up: the third shell reaches it via the slave
        delay_ms=20.0,
        duration_s=60.0,
        extra_master=["-c", str(cfg)],
    )
    pair.start_slave()
    pair.start_master()
    pair.wait_master_state(lambda s: s["state"] == "running", 30, "running")
    return pair


def arrivals(session, key: str, window_s: float = 0.3) -> int:
    got: list[int] = []
    sub = session.declare_subscriber(key, lambda s: got.append(1))
    time.sleep(window_s)
    sub.undeclare()
    return len(got)


def eventually(pred, timeout_s: float = 10.0) -> bool:
    """Whether `pred()` comes true within the bound (polled: a loaded machine may take a
    while to deliver what is already in flight)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
    return False


@pytest.mark.parametrize("topology", TOPOLOGIES)
def test_status_and_link_of_both_roles_from_a_third_shell(pair_factory, tmp_path, topology):
    pair = start(pair_factory, tmp_path, topology)
    at = ["--pair", pair.pair, "--connect", pair.endpoint, "--timeout", "5"]
    here = pair.endpoint.removeprefix("tcp/")

    # what listens: the one endpoint, loopback only; the master nowhere
    assert listening(pair.master.pid) == set()
    if topology == "peer":
        assert listening(pair.slave.pid) == {here}
    else:
        assert listening(pair.slave.pid) == set()
        assert listening(pair.router.pid) == {here}

    for role in ("master", "slave"):
        st = answer(ammt(tmp_path, "status", role, *at))
        assert st["role"] == role and st["state"] == "running" and st["pair"] == pair.pair
    for every in ("all", "*"):
        both = answer(ammt(tmp_path, "status", every, *at))
        assert {r: st["role"] for r, st in both.items()} == {"master": "master", "slave": "slave"}
    if topology == "router":
        routers = answer(ammt(tmp_path, "status", "router", "--connect", pair.endpoint))
        assert routers[f"r{pair.port}"]["sessions"]["client"] >= 3  # master, slave, this one

    # link: query, then a cut of each direction that takes effect and is undone
    links = answer(ammt(tmp_path, "link", "all", *at))
    assert links["master"]["delay_ms"] == links["slave"]["delay_ms"] == 20.0
    session = pair.open_session()
    for role, key in (("master", "m2s/state"), ("slave", "s2m/state")):
        key = f"ammt/{pair.pair}/{key}"
        assert answer(ammt(tmp_path, "link", role, *at))["loss"] == 0.0
        assert eventually(lambda key=key: arrivals(session, key) > 30)
        assert answer(ammt(tmp_path, "link", role, "loss=1", *at))["loss"] == 1.0
        # the cut: once what was in flight is out, nothing more arrives
        assert eventually(lambda key=key: arrivals(session, key) == 0)
        assert arrivals(session, key, 0.5) == 0
        assert answer(ammt(tmp_path, "link", role, "loss=0", *at))["loss"] == 0.0
        assert eventually(lambda key=key: arrivals(session, key) > 30)
    bad = ammt(tmp_path, "link", "master", "delay_ms=-1", *at)
    assert bad.returncode == 2 and "delay_ms" in bad.stderr
    assert pair.stop("master") == 0
    assert pair.stop("slave") == 0
    assert pair.stop("router") == 0  # no router in the peer set-up: 0 as well


@pytest.mark.parametrize("topology", TOPOLOGIES)
def test_record_both_directions_and_replay_from_a_third_shell(pair_factory, tmp_path, topology):
    pair = start(pair_factory, tmp_path, topology)
    bus = tmp_path / "bus.mcap"
    p = ammt(tmp_path, "record", "--pair", pair.pair, "-o", str(bus), "--connect", pair.endpoint,
             "--duration", "2")  # fmt: skip
    assert p.returncode == 0, p.stderr
    msgs, _, complete = read_log(bus)
    assert complete
    recorded = {t: [m for m in msgs if m.topic == t] for t in ("/m2s/state", "/s2m/state")}
    assert len(recorded["/m2s/state"]) > 200 and len(recorded["/s2m/state"]) > 200
    assert all(m.metadata["direction"] == "bus" for ms in recorded.values() for m in ms)
    assert pair.stop("master") == 0

    # replay the recording under another pair name (the live one would reject it), received
    # by this test's subscriber through the slave or the router
    other = f"{pair.pair}r"
    session = pair.open_session()
    got: dict[str, list[int]] = {"m2s": [], "s2m": []}
    wire = {"m2s": MasterToSlave, "s2m": SlaveToMaster}

    def on(sample) -> None:
        d = str(sample.key_expr).split("/")[2]
        got[d].append(wire[d].from_wire(sample.payload.to_bytes()).seq)

    sub = session.declare_subscriber(f"ammt/{other}/*/state", on)
    p = ammt(tmp_path, "replay", str(bus), "--pair", other, "--connect", pair.endpoint,
             "--warmup", "1.0")  # fmt: skip
    # the last messages may still be on their way: until none has come for 0.5 s
    t_end, n = time.monotonic() + 10.0, -1
    while n != len(got["m2s"]) + len(got["s2m"]) and time.monotonic() < t_end:
        n = len(got["m2s"]) + len(got["s2m"])
        time.sleep(0.5)
    sub.undeclare()
    assert p.returncode == 0, p.stderr
    for d in ("m2s", "s2m"):
        sent = [wire[d].from_wire(m.data).seq for m in recorded[f"/{d}/state"]]
        # a replay blocks rather than drops (with DROP, 44-74% came through on a loaded
        # machine); the first ones may go before the route to this subscriber is known
        assert len(got[d]) >= 0.9 * len(sent), (d, len(got[d]), len(sent))
        assert got[d] == sorted(got[d]) and set(got[d]) <= set(sent), d
    assert pair.stop("slave") == 0
