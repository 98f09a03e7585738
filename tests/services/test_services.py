"""Two-process tests: master and slave services over Zenoh on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
from pairs import matched_publisher, wait_for

from bridge.net.pairing import QUIET_KINDS
from bridge.services.config import WatchdogConfig
from bridge.wire.messages import SCHEMA_VERSION, MasterToSlave, SlaveToMaster

pytestmark = pytest.mark.slow  # every test here starts other processes


def read_csv(path):
    with open(path) as fh:
        names = fh.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {n: data[:, i] for i, n in enumerate(names)}


def test_demo_end_to_end_two_processes(tmp_path):
    """`ammt demo`: 50 ms each way, press task; contact, continuous force, stable, exit 0."""
    p = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "demo", "--json", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    log = tmp_path / "master.log"
    assert p.returncode == 0, p.stderr + (log.read_text()[-3000:] if log.exists() else "")
    s = json.loads(p.stdout)
    for key in (
        "stable",
        "e_em",
        "e_te",
        "max_force_jump_N",
        "delay_m2s_ms_p50",
        "delay_m2s_ms_p99",
        "delay_s2m_ms_p50",
        "delay_s2m_ms_p99",
        "master_rate_hz",
        "master_lateness_us_p99",
        "rejected",
        "watchdog_events",
    ):
        assert key in s, key
    assert s["master_exit"] == 0 and s["slave_exit"] == 0
    assert s["stable"] is True
    assert s["model_updates"] > 10
    assert s["max_force_jump_N"] < 1e-9  # eq. (12) through two processes and a network
    assert s["mean_force_window_N"] > 3.0  # contact reached and held near 4 N
    assert 49.0 < s["delay_m2s_ms_p50"] < 60.0 and 49.0 < s["delay_s2m_ms_p50"] < 60.0
    # nothing malformed, foreign or forged; a loaded machine's late messages ("old") are
    # silence, not a reject of the link's doing
    for role, way in (("master", "s2m"), ("slave", "m2s")):
        summary = json.loads((tmp_path / role / "summary.json").read_text())
        assert set(summary[way]["rejected"]) <= QUIET_KINDS | {"old"}
    # every message numbered is accounted for, each direction: before the first received,
    # received, missing between, after the newest (a row the servo's ring dropped is a
    # number never sent; the links here lose nothing, the end of the run only)
    ms_, ss_ = (
        json.loads((tmp_path / r / "summary.json").read_text()) for r in ("master", "slave")
    )
    for d, sender in (("m2s", ms_), ("s2m", ss_)):
        parts = [s[f"{d}_{k}"] for k in ("before_first_received", "received", "missing")]
        total = sum(parts) + s[f"{d}_after_last_received"]
        # numbered: the sent, and those a stalled sender found too old to send
        sent = s[f"{d}_sent"] + s[f"{d}_unsent_stale"]
        assert sent <= total <= sent + sender.get("ring_dropped", 0), (d, parts, s)
    assert s["s2m_before_first_received"] > 0  # the slave sends while it waits to pair
    series = read_csv(tmp_path / "master" / "series.csv")
    assert series["f_e"].max() > 3.5
    # eq. (9)-(12) across the network, tick by tick from the master's log: at every
    # stiffness update the rendered force changes only as the OLD spring predicts for the
    # master's motion since the previous tick, f - f_prev = -k_old (x - x_prev)
    from bridge.logs.reader import iter_ticks, read_log

    ticks = list(iter_ticks(read_log(tmp_path / "master.mcap")[0], "/master/tick"))
    checked = 0
    for prev, tk in zip(ticks, ticks[1:], strict=False):
        if np.isnan(tk["jump"]) or prev["f_m"] <= 0 or tk["f_m"] <= 0 or prev["k_md"] == 0:
            continue
        expect = -prev["k_md"] * (tk["p_m"][2] - prev["p_m"][2])
        assert abs((tk["f_m"] - prev["f_m"]) - expect) < 1e-9
        checked += 1
    assert checked > 10
    slave = read_csv(tmp_path / "slave" / "series.csv")
    assert set(np.unique(slave["slave_mode"]).astype(int)) >= {0, 1, 2, 3}


BAD_PAYLOADS = [
    b"",
    b"\x00\x01\x02",
    os.urandom(64),
    os.urandom(4096),  # oversized
    msgpack.packb("hello"),
    msgpack.packb({"seq": 1}),
]


def _variants(ok, tag: int, changes) -> list[bytes]:
    """ok's wire form with one field changed, for each (field, value); plus one with a wrong
    schema version."""
    fields = [getattr(ok, f) for f in ok.__slots__]
    out = [msgpack.packb((99, tag, *fields))]
    for field, value in changes:
        vals = list(fields)
        vals[ok.__slots__.index(field)] = value
        out.append(msgpack.packb((SCHEMA_VERSION, tag, *vals)))
    return out


def _bad_s2m() -> list[bytes]:
    ok = SlaveToMaster(10**9, 1, 300.0, 1, 1, True, 0.0, 1.0, (0.0, 0.0, 0.0), 2, 5)
    return _variants(
        ok,
        2,
        [
            ("k", -5.0),
            ("k", 1e12),
            ("k", float("nan")),
            ("k", "stiff"),
            ("segment", 1.5),
            ("f_e", float("inf")),
            ("x_s", (float("nan"), 0.0, 0.0)),
            ("slave_mode", 77),
            ("contact", 1),
        ],
    )


def _bad_m2s() -> list[bytes]:
    ok = MasterToSlave(10**9, 1, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0, True, 5)
    return _variants(
        ok,
        1,
        [
            ("f_md", float("nan")),
            ("f_md", 1e9),
            ("x_m", (0.0, 1e3, 0.0)),
            ("x_m", "here"),
            ("v_m", (float("inf"), 0.0, 0.0)),
            ("rendering", 3),
            ("seq", -1),
        ],
    )


def test_malformed_input_is_rejected_counted_and_harmless(pair_factory):
    pair = pair_factory(delay_ms=20.0, duration_s=20.0)
    pair.start_slave()
    pair.start_master()
    pair.wait_master_state(lambda s: s["state"] == "running", 20, "running")
    session = pair.open_session()
    s2m_bad = BAD_PAYLOADS + _bad_s2m()
    m2s_bad = BAD_PAYLOADS + _bad_m2s()
    keys = {"m2s": f"ammt/{pair.pair}/m2s/state", "s2m": f"ammt/{pair.pair}/s2m/state"}
    pubs = {k: matched_publisher(session, v) for k, v in keys.items()}
    for _ in range(5):  # repeat during the press
        for b in s2m_bad:
            pubs["s2m"].put(b)
        for b in m2s_bad:
            pubs["m2s"].put(b)
        time.sleep(0.3)
    for p in pubs.values():
        p.undeclare()
    kinds = {"undecodable", "size", "shape", "type", "version", "range", "nonfinite"}

    def malformed(inbox: dict) -> int:
        """Rejects of the malformed kinds (a loaded machine adds "old" ones of its own)."""
        return sum(v for k, v in inbox["rejected"].items() if k in kinds)

    wait_for(
        lambda: (
            malformed(pair.status("master")["s2m"]) >= 5 * len(s2m_bad)
            and malformed(pair.status("slave")["m2s"]) >= 5 * len(m2s_bad)
        ),
        30,
        lambda: (pair.status("master"), pair.status("slave")),
    )
    master = pair.status("master")
    slave = pair.status("slave")
    # the haptic loop runs in its servo process; both loops report the run and the worst
    # second (issue 14)
    assert master["isolation"] == "process" and master["servo"]["pid"] > 0, master
    for st in (master, slave):
        assert st["loop"]["run"]["ticks"] > 0 and st["loop"]["worst_second"]["ticks"] > 0
    assert malformed(master["s2m"]) == 5 * len(s2m_bad), master["s2m"]
    assert malformed(slave["m2s"]) == 5 * len(m2s_bad), slave["m2s"]
    # messages in flight around the handshake are dropped too, under kinds of their own,
    # and so are messages a loaded machine held back ("old")
    assert kinds == set(master["s2m"]["rejected"]) - QUIET_KINDS - {"old"}
    assert kinds == set(slave["m2s"]["rejected"]) - QUIET_KINDS - {"old"}
    assert pair.wait_master(60) == 0
    assert pair.stop("slave") == 0
    m = pair.summary("master")["metrics"]
    assert m["stable"] and m["max_force_jump_N"] < 1e-9 and m["mean_force_window_N"] > 3.0
    log = (pair.tmp / "master.log").read_text()
    assert log.count("rejected a message (range") == 1  # logged once per kind


def test_watchdog_kill_slave_mid_contact_then_restart(pair_factory):
    pair = pair_factory(delay_ms=20.0, duration_s=40.0)
    pair.start_slave()
    pair.start_master()
    pair.wait_master_state(lambda s: s["f_m"] > 1.5, 30, "contact (f_m > 1.5 N)")
    t_kill = time.monotonic_ns()
    os.kill(pair.slave.pid, signal.SIGKILL)
    pair.slave.wait()
    # a dead slave's liveliness token goes with its session: the master does not render its
    # model through this silence (`[watchdog] render_ms` is for a slave that is there but
    # silent), it ramps at once
    render_s = WatchdogConfig().render_ms * 1e-3
    st = pair.wait_master_state(
        lambda s: s["watchdog"]["tripped"] and s["f_m"] == 0.0,
        5 + render_s,
        "zero force after the kill",
    )
    assert st["watchdog"]["events"] >= 1
    time.sleep(0.5)
    pair.start_slave()  # same endpoint and pair: the master carries on without a restart
    pair.wait_master_state(
        lambda s: not s["watchdog"]["tripped"] and s["model_updates"] > 0 and s["f_m"] > 1.0,
        30,
        "force again with the new slave",
    )
    pair.stop("master")
    assert pair.master.returncode == 0
    assert pair.stop("slave") == 0
    summary = pair.summary("master")
    series = read_csv(pair.tmp / "master" / "series.csv")
    t = series["t_s"] * 1e9 + summary["t0_ns"]
    ramp_ns = 50e6
    after = t > t_kill
    # the first sample after the kill where the watchdog acts, and where the force is zero
    i_trip = np.argmax(after & (series["watchdog_scale"] < 1.0))
    i_zero = np.argmax(after & (series["f_m"] == 0.0))
    assert after[i_trip] and after[i_zero]
    # within the configured ramp: the scale falls by (elapsed time) / ramp each tick, so zero
    # comes at the first tick after the ramp time, however late the loop runs
    gap = np.max(np.diff(t[i_trip : i_zero + 1]), initial=0.0)
    assert t[i_zero] - t[i_trip] <= ramp_ns + gap + 1e6
    # the ramp follows the kill by the token's going (or the 50 ms timeout), long before a
    # render-through would have ended (an order: a loaded machine only makes it later)
    assert 0 < t[i_trip] - t_kill < render_s * 1e9
    # force decays monotonically during the ramp (no jump up)
    ramp = series["f_m"][i_trip : i_zero + 1]
    assert np.all(np.diff(ramp) <= 1e-9)


def test_link_delay_changes_at_run_time(pair_factory):
    pair = pair_factory(delay_ms=20.0, duration_s=20.0)
    pair.start_slave()
    pair.start_master()
    pair.wait_master_state(lambda s: s["state"] == "running", 20, "running")
    session = pair.open_session()
    delays: list[tuple[int, float]] = []

    def on_m2s(sample):
        now = time.monotonic_ns()
        m = MasterToSlave.from_wire(sample.payload.to_bytes())
        delays.append((now, (now - m.t_send_ns) * 1e-6))

    sub = session.declare_subscriber(f"ammt/{pair.pair}/m2s/state", on_m2s)
    time.sleep(1.5)
    reply = pair.query(f"ammt/{pair.pair}/master/link?delay_ms=80")
    t_change = time.monotonic_ns()
    assert reply["delay_ms"] == 80.0
    bad = pair.query(f"ammt/{pair.pair}/master/link?delay_ms=-1")
    assert "error" in bad and "delay_ms" in bad["error"]["error"]
    assert pair.query(f"ammt/{pair.pair}/master/link")["delay_ms"] == 80.0  # unchanged
    time.sleep(1.5)
    sub.undeclare()
    d = np.array(delays)
    before = d[d[:, 0] < t_change, 1]
    after = d[d[:, 0] > t_change + 200e6, 1]  # once the old in-flight messages are out
    assert len(before) > 500 and len(after) > 500
    # never early: the shim holds every message its delay
    assert before.min() > 19.5 and after.min() > 79.5
    # the new delay, not the old (+0 ms) nor both at once (+80 ms): the change of the
    # medians, since the lateness added by the scheduling of the pump, the services and this
    # subscriber is in both (a full suite on two workers measured 5.45 ms; a suite and a
    # stand-ins demo next to it, 11.9 ms), within 10 ms
    assert 50.0 < np.median(after) - np.median(before) < 70.0
    st = pair.status("master")
    assert st["link"]["delay_ms"] == 80.0
    pair.stop("master")
    pair.stop("slave")


def test_service_errors_are_one_line(tmp_path):
    def run(*args):  # in tmp_path: a run's default log goes under ./runs
        return subprocess.run(
            [sys.executable, "-m", "bridge.cli", *args],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=tmp_path,
        )

    cfg = tmp_path / "m.toml"
    cfg.write_text("[master]\nrate_hz = 9000.0\n")
    p = run("master", "-c", str(cfg))
    assert p.returncode == 2 and "rate_hz" in p.stderr and "Traceback" not in p.stderr
    cfg.write_text('[transport]\npair = "a/b"\n')
    p = run("slave", "-c", str(cfg))
    assert p.returncode == 2 and "pair" in p.stderr
    # no slave: the master gives up with one clear line and exit 1
    p = run("master", "--pair", "nobody", "--connect", "tcp/127.0.0.1:9", "--wait-peer", "0.5")
    assert p.returncode == 1 and "no slave answered" in p.stderr
    assert "Traceback" not in p.stderr
    # nothing was logged: no empty MCAP file and no runs/ folder left behind
    assert not (tmp_path / "runs").exists(), list((tmp_path / "runs").iterdir())


def test_link_shim_jitter_and_loss_through_zenoh(pair_factory, tmp_path):
    """50 ms delay, 5 ms normal jitter, 10 % loss on the master's egress, measured by a
    third Zenoh session on m2s/state. Robust statistics (median, IQR) keep the test
    independent of the scheduling hiccups of a loaded machine."""
    cfg = tmp_path / "m.toml"
    cfg.write_text("[link]\njitter_ms = 5.0\nloss = 0.1\n")
    pair = pair_factory(delay_ms=50.0, duration_s=20.0, extra_master=["-c", str(cfg)])
    pair.start_slave()
    pair.start_master()
    pair.wait_master_state(lambda s: s["state"] == "running", 20, "running")
    session = pair.open_session()
    got: list[tuple[int, int, int]] = []

    def on_m2s(sample):
        now = time.monotonic_ns()
        m = MasterToSlave.from_wire(sample.payload.to_bytes())
        got.append((m.seq, m.t_send_ns, now))

    sub = session.declare_subscriber(f"ammt/{pair.pair}/m2s/state", on_m2s)
    time.sleep(5.0)
    sub.undeclare()
    pair.stop("master")
    pair.stop("slave")
    a = np.array(got[200:-200], dtype=np.int64)  # steady state only
    seqs = np.unique(a[:, 0])
    n_sent = int(seqs.max() - seqs.min() + 1)
    loss = 1.0 - len(seqs) / n_sent
    # binomial standard error sqrt(p (1 - p) / n) ~ 0.005 for n ~ 4000; allow 5 of them
    se = np.sqrt(0.1 * 0.9 / n_sent)
    # the shim's 10 % within 5 SE from below; from above also what a loaded machine's
    # congestion drops (DROP congestion control) may add
    assert 0.1 - 5 * se < loss < 0.1 + 5 * se + 0.02, (loss, n_sent)
    # the slave's own count says the same: of the numbers from its first message to its
    # newest, those it never accepted (`missing`) less those that came after a newer one
    # (the jitter reorders: `overtaken`) are the ones lost
    m2s = pair.summary("slave")["m2s"]
    span = m2s["seq_newest"] - m2s["seq_first"] + 1
    assert m2s["received"] + m2s["missing"] == span  # every accepted one advanced the newest
    rej = m2s["rejected"]
    assert m2s["overtaken"] == rej["overtaken"] > 0, m2s  # apart from the pairing's drops
    assert m2s["dropped_around_pairing"] == rej.get("unpaired", 0) + rej.get("before-pairing", 0)
    lost = (m2s["missing"] - m2s["overtaken"]) / span
    se_all = np.sqrt(0.1 * 0.9 / span)
    assert 0.1 - 5 * se_all < lost < 0.1 + 5 * se_all + 0.02, (m2s, span)
    d = (a[:, 2] - a[:, 1]) * 1e-6
    q25, q50, q75 = np.percentile(d, [25, 50, 75])
    sigma = (q75 - q25) / 1.349  # the normal's std from its IQR
    # 50 ms plus transport and scheduling: at most 5 ms late, as the other two-process
    # tests allow (a full suite on 2 cores measured 53.1 ms and 53.7 ms)
    assert 49.5 < q50 < 55.0, q50
    # the shim's 5 ms, not none nor twice that; the scheduling's own spread adds to it in
    # quadrature (a CI run under 440 ms/s of hypervisor steal measured 6.93 ms)
    assert 4.2 < sigma < 7.5, sigma
    assert d.min() > 20.0  # 6 sigma below the mean: no message skipped the delay
