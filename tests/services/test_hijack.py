"""The measured hijack, replayed: an outsider's plain Zenoh session cuts the master's link
(`link master loss=1`), waits 150 ms, asks the slave to pair as a new master with the
pair's parameters, then commands the robot 50 mm into the object at 7 N. Measured before
on an unkeyed pair: the slave pressed at its 7 N limit for 49.5 s under the outsider's
commands.

Keyed: the cut and the pairing are refused and the real master keeps the robot. Unkeyed
there is no proof to ask for, and the outsider does pair once the real master is silent;
what holds is that the slave starts it as at a fresh start (held where it is, no force
control from the old master's contact), says so loudly and counts it, and that the pair
said at start it is unauthenticated."""

from __future__ import annotations

import random
import threading
import time

import pytest
from pairs import Pair, matched_publisher, pair_params_digest, wait_for

from bridge.net.pairing import PairingError, PairRequest, request_pairing
from bridge.net.transport import query_json
from bridge.wire.auth import Authenticator, generate_key, load_key
from bridge.wire.clock import monotonic_ns
from bridge.wire.messages import MasterToSlave

pytestmark = pytest.mark.slow


def pair_attempts(session, root: str, digest: str, boot: int, within_s: float, auth=None):
    """Ask to pair as master `boot` every 100 ms for `within_s`: (the accepting reply or
    None, the refusals' reasons)."""
    reasons: list[str] = []
    t_end = time.monotonic() + within_s
    while time.monotonic() < t_end:
        try:
            reply = request_pairing(
                session, root, PairRequest(boot, "adaptive", digest, 1), *(auth or (None, None))
            )
        except PairingError as e:
            reasons.append(str(e))
        else:
            if reply is not None:
                return reply, reasons
        time.sleep(0.1)
    return None, reasons


def press(session, root: str, boot: int, stop: threading.Event, sign=None) -> int:
    """The outsider's commands at 500 Hz until `stop`: 50 mm below the robot's start, a
    7 N force command, rendering. Returns the count sent."""
    pub = matched_publisher(session, f"{root}/m2s/state")
    seq = 0
    try:
        while not stop.is_set():
            seq += 1
            msg = MasterToSlave(
                seq, monotonic_ns(), (0.0, 0.0, -0.05), (0.0, 0.0, 0.0), 7.0, True, boot
            )
            data = msg.to_wire()
            pub.put(data if sign is None else sign(data))
            time.sleep(0.002)
    finally:
        pub.undeclare()
    return seq


@pytest.mark.parametrize(
    "keyed, topology",
    [(True, "peer"), (False, "peer"), (True, "router")],
    ids=["keyed", "unkeyed", "keyed-router"],
)
def test_link_cut_then_pair_request(pair_factory, tmp_path, keyed, topology):
    """The router case: the outsider is a peer of the pair's router, as master and slave
    are its clients."""
    key = generate_key(tmp_path / "pair.key") if keyed else None
    held = tmp_path / "master.toml"  # the master runs its whole duration
    held.write_text("[master]\nstop_when_done = false\n")
    pair: Pair = pair_factory(
        delay_ms=20.0, duration_s=14.0, key=key, extra_master=["-c", str(held)], topology=topology
    )
    pair.start_slave()
    pair.start_master()
    master = pair.wait_master_state(lambda s: s["f_m"] > 2.0, 30, "contact")
    real = f"{master['boot']:x}"
    slave = pair.status("slave")
    assert slave["pairing"]["peer"] == real
    digest = pair_params_digest()

    outsider = _outsider(pair)
    root = f"ammt/{pair.pair}"
    cut = query_json(outsider, f"{root}/master/link?loss=1", timeout=2.0)
    assert [ok for _, ok, _ in cut] == [not keyed], cut
    time.sleep(0.15)
    boot = random.getrandbits(60)
    reply, reasons = pair_attempts(outsider, root, digest, boot, 6.0)

    if keyed:
        # refused: no valid reply at all (the slave's refusal is sealed), and the key
        # holder's same request (the positive control) gets one: busy, its master alive
        assert reply is None and reasons == [], (reply, reasons)
        k = load_key(key)
        auth = (
            Authenticator(k, pair.pair, "pair-request"),
            Authenticator(k, pair.pair, "pair-reply"),
        )
        _, held_reasons = pair_attempts(pair.open_session(), root, digest, boot, 0.3, auth)
        assert held_reasons and "another master that is alive" in held_reasons[0], held_reasons
        # the outsider's commands, unsigned: dropped, as before pairing
        stop = threading.Event()
        t = threading.Thread(target=press, args=(outsider, root, boot, stop), daemon=True)
        t.start()
        time.sleep(2.0)
        stop.set()
        t.join(5)
        slave = pair.status("slave")
        assert slave["pairing"]["peer"] == real and slave["new_peers"] == 0, slave["pairing"]
        assert slave["f_e"] < 7.0 - 1.0
        assert pair.wait_master(60) == 0
        m = pair.summary("master")
        assert m["metrics"]["stable"] and m["new_peers"] == 0
        assert pair.stop("slave") == 0
        s = pair.summary("slave")
        assert s["new_peers"] == 0, (s["pairings"], s["new_peers"])
        outsider.close()
        return

    # unkeyed: it pairs once the real master is silent, and gets a held robot
    assert reply is not None, reasons
    held_st = pair.status("slave")
    assert held_st["holding"], held_st  # the real master silent: held where it pressed
    f_before = held_st["f_e"]
    stop = threading.Event()
    t = threading.Thread(target=press, args=(outsider, root, boot, stop), daemon=True)
    t.start()
    seen = []
    try:

        def commanded() -> bool:  # paired, and its messages taken: the hold is over
            st = pair.status("slave") or {}
            return st.get("pairing", {}).get("peer") == f"{boot:x}" and not st.get("holding")

        wait_for(commanded, 10, "the slave never took the outsider's messages")
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            seen.append(pair.status("slave"))
            time.sleep(0.1)
    finally:
        stop.set()
        t.join(5)
    assert len(seen) >= 5
    modes = {s["mode"] for s in seen}
    assert modes == {"HOLD_RELEASE"}, modes  # held where it was, not force control
    f_max = max(s["f_e"] for s in seen)
    print(f"held at {f_before:.3f} N; under the outsider's commands at most {f_max:.3f} N")
    assert f_max < f_before + 0.5, (f_before, f_max)  # measured before: 7 N
    assert seen[-1]["new_peers"] == 1 and seen[-1]["pairings"] >= 2
    pair.stop("master")
    assert pair.stop("slave") == 0
    log = (pair.tmp / "slave1.log").read_text()
    assert log.count("the pair is unauthenticated") == 2, log[-3000:]  # start, re-pair
    assert f"re-paired with another master ({boot:x}, was {real})" in log, log[-3000:]
    s = pair.summary("slave")
    assert s["new_peers"] == 1
    assert "(with a new peer 1)" in log, log[-2000:]  # the final line


def _outsider(pair: Pair):
    from bridge.net.transport import TransportConfig, open_session

    connect = tuple(e for e in (pair.endpoint, pair.master_endpoint) if e)
    return open_session(TransportConfig(pair=pair.pair, connect=connect))
