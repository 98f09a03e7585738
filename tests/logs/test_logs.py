"""MCAP logging, recovery, export, replay, re-simulation and reports."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from pairs import Pair

from bridge.logs.reader import read_log
from bridge.net.transport import TransportConfig, open_session
from bridge.sim import SimConfig, simulate
from bridge.wire.messages import SlaveToMaster

pytestmark = pytest.mark.slow  # every test here starts other processes


def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def count(path, topic, direction):
    with open(path, "rb") as fh:
        return sum(
            1
            for _, ch, _ in make_reader(fh).iter_messages()
            if ch.topic == topic and ch.metadata.get("direction") == direction
        )


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    path = d / "run.mcap"
    simulate(SimConfig(scheme="adaptive", delay_ms=50, seed=2, duration_s=6), log_path=path)
    return path


def test_demo_logs_hold_every_message_sent_and_received(tmp_path):
    p = cli("demo", "--json", "--out", str(tmp_path), "--duration", "8")
    assert p.returncode == 0, p.stderr
    ms = json.loads((tmp_path / "master" / "summary.json").read_text())
    ss = json.loads((tmp_path / "slave" / "summary.json").read_text())
    m_log, s_log = tmp_path / "master.mcap", tmp_path / "slave.mcap"
    assert count(m_log, "/m2s/state", "tx") == ms["sent"]
    assert count(m_log, "/s2m/state", "rx") == ms["s2m"]["received"]
    assert count(s_log, "/s2m/state", "tx") == ss["sent"]
    assert count(s_log, "/m2s/state", "rx") == ss["m2s"]["received"]
    assert count(s_log, "/s2m/telemetry", "tx") == ss["telemetry_sent"]
    # counts of a real run, not of a few messages: 8 s at 1 kHz is 8000, of which a loaded
    # machine lost over a third once (5582 sent, 4903 received, with the hypervisor taking
    # 40% of the CPU time); what must hold is the equality above
    assert ms["sent"] > 2000 and ss["m2s"]["received"] > 2000
    # log_time / publish_time / sequence as documented
    with open(s_log, "rb") as fh:
        for _, _ch, m in make_reader(fh).iter_messages(topics=["/m2s/state"]):
            assert m.log_time > m.publish_time  # received after it was sent
            assert m.log_time - m.publish_time < 1e9
            break
    # both logs re-simulate bit for bit (every input of every tick is in the log)
    for f in (m_log, s_log):
        r = cli("replay", "--resim", str(f))
        assert r.returncode == 0, r.stdout + r.stderr
        assert "bit-identical" in r.stdout
    # each side's report: the master's metrics are its summary's (one function, and the
    # slave's messages aligned as the summary aligned them); the slave's, what it saw
    for f in (m_log, s_log):
        r = cli("report", str(f), "-o", str(tmp_path / f"report-{f.stem}"))
        assert r.returncode == 0, r.stderr
    rm = json.loads((tmp_path / "report-master" / "metrics.json").read_text())
    for k, v in ms["metrics"].items():
        assert rm[k] == (float(f"{v:.6g}") if isinstance(v, float) else v), (k, rm[k], v)
    rs = json.loads((tmp_path / "report-slave" / "metrics.json").read_text())
    assert rs["stiffness_estimates"] > 0 and rs["max_abs_force_N"] > 1.0, rs
    assert rs["delay_m2s_ms_p50"] > 0 and "slave_period_us_p50" in rs, rs
    assert "(slave log)" in (tmp_path / "report-slave" / "index.html").read_text()


def test_kill_mid_recording_then_recover(tmp_path):
    pair = Pair(tmp_path, delay_ms=0.0)
    try:
        pair.start_slave()
        time.sleep(3.2)
        st = pair.status("slave")
        t_status = time.monotonic_ns()
        os.kill(pair.slave.pid, signal.SIGKILL)
        pair.slave.wait()
    finally:
        pair.close()
    src = tmp_path / "slave1.mcap"
    with open(src, "rb") as fh:  # no footer: the indexed reader refuses the file
        with pytest.raises(Exception):  # noqa: B017 - mcap raises several types here
            list(make_reader(fh).iter_messages())
    out = tmp_path / "recovered.mcap"
    r = cli("log", "recover", str(src), "-o", str(out))
    assert r.returncode == 0, r.stderr
    with open(out, "rb") as fh:
        msgs = [
            (ch.topic, ch.metadata.get("direction"), m.log_time)
            for _, ch, m in make_reader(fh).iter_messages()
        ]
    tx = [t for topic, d, t in msgs if topic == "/s2m/state" and d == "tx"]
    # everything up to the last flush survives: at most 1 s of the 450 Hz stream is lost
    assert len(tx) >= st["sent"] - 450 * 1.0 - 10, (len(tx), st["sent"])
    _, meta, complete = read_log(out)
    assert complete
    offset = int(meta["clock"]["monotonic_to_unix_offset_ns"])
    assert max(tx) - offset >= t_status - 1.1e9
    info = cli("log", "info", str(src))
    assert info.returncode == 3 and "cut off" in info.stdout


def test_sim_log_resim_is_bit_identical_and_detects_tampering(sim_log, tmp_path):
    r = cli("replay", "--resim", str(sim_log), "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    d = json.loads(r.stdout)
    assert d["identical"] and d["roles"]["master"]["ticks"] == 24000
    assert all(v == 0 for v in d["roles"]["slave"]["max_diff"].values())
    # a log whose recorded outputs were altered is caught
    bad = tmp_path / "tampered.mcap"

    def nudge_f_m(cols) -> bool:
        big = np.flatnonzero(cols["f_m"] > 1.0)
        if len(big):
            cols["f_m"][big[0]] += 1e-6  # one tick's recorded output, in one batch
        return bool(len(big))

    rewrite_tick_batches(sim_log, bad, "/master/tick", edit_columns("/master/tick", nudge_f_m))
    r = cli("replay", "--resim", str(bad), "--json")
    assert r.returncode == 1
    d = json.loads(r.stdout)
    assert not d["identical"] and d["roles"]["master"]["max_diff"]["f_m"] == pytest.approx(
        1e-6, rel=1e-3
    )


def rewrite_tick_batches(src: Path, dst: Path, topic: str, edit, every: bool = False) -> None:
    """`src` copied to `dst` with `topic`'s tick batches edited: `edit(data)` returns a
    batch's new bytes, or None to leave it; only the first batch it changes, or every one
    with `every`."""
    from mcap.writer import Writer

    _, meta, _ = read_log(src)
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        reader = make_reader(fin)
        summary = reader.get_summary()
        w = Writer(fout)
        w.start()
        sids = {
            sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()
        }
        cids = {
            cid: w.register_channel(
                c.topic, c.message_encoding, sids.get(c.schema_id, 0), dict(c.metadata)
            )
            for cid, c in summary.channels.items()
        }
        for name, data in meta.items():
            w.add_metadata(name, data)
        done = False
        for _, ch, m in reader.iter_messages():
            data = m.data
            if ch.topic == topic and (every or not done):
                new = edit(data)
                if new is not None:
                    data, done = new, True
            w.add_message(cids[ch.id], m.log_time, data, m.publish_time, m.sequence)
        w.finish()


def edit_columns(topic: str, change):
    """An `edit` for `rewrite_tick_batches`: `change(columns)` alters the decoded columns
    in place and says whether it changed something."""
    from bridge.logs.columns import decode_batch, encode_rows, row_tuples
    from bridge.logs.session import TICKS

    fields = TICKS[topic]

    def edit(data: bytes) -> bytes | None:
        cols = {k: v.copy() for k, v in decode_batch(fields, data).items()}
        return encode_rows(fields, list(row_tuples(fields, cols))) if change(cols) else None

    return edit


def test_resim_takes_each_slave_tick_s_force_freshness_from_the_log(sim_log, tmp_path):
    """`fresh` is an input: the simulator's samples are all new; a log that says the
    contact's samples were repeats re-runs to other stiffness estimates (the estimator skips
    them), so re-simulation reads the flag from the log and does not assume it."""
    flagged = tmp_path / "repeats.mcap"

    def contact_samples_repeated(cols) -> bool:
        touching = np.flatnonzero(cols["f_e"] > 0.5)
        cols["fresh"][touching[::2]] = False
        return bool(len(touching))

    rewrite_tick_batches(
        sim_log, flagged, "/slave/tick", edit_columns("/slave/tick", contact_samples_repeated)
    )
    r = cli("replay", "--resim", str(flagged), "--json")
    assert r.returncode == 1, r.stdout + r.stderr
    d = json.loads(r.stdout)
    assert d["roles"]["master"]["identical"]  # only the slave's inputs changed
    slave = d["roles"]["slave"]
    assert not slave["identical"] and slave["max_diff"]["k"] > 0


def test_a_log_from_before_fresh_reads_with_every_sample_new(sim_log, tmp_path):
    """A log written before SlaveTick had `fresh` (its batches have no such column):
    the readers fill in the field's default, so it re-simulates bit for bit, `log info`
    counts its records and `log export` writes them."""
    import msgpack

    old = tmp_path / "before-fresh.mcap"

    def drop_fresh(data: bytes) -> bytes:
        obj = msgpack.unpackb(data, raw=False)
        del obj["columns"]["fresh"]
        return msgpack.packb(obj)

    rewrite_tick_batches(sim_log, old, "/slave/tick", drop_fresh, every=True)
    from bridge.logs.columns import ColumnsError, decode_batch
    from bridge.logs.session import TICKS

    with open(old, "rb") as fh:  # the column is really gone
        batch = next(m.data for _, ch, m in make_reader(fh).iter_messages(topics=["/slave/tick"]))
    with pytest.raises(ColumnsError, match="no column 'fresh'"):
        decode_batch(TICKS["/slave/tick"], batch)
    r = cli("replay", "--resim", str(old), "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    d = json.loads(r.stdout)
    assert d["identical"] and d["roles"]["slave"]["ticks"] > 1000
    info = cli("log", "info", str(sim_log))
    info_old = cli("log", "info", str(old))
    assert info_old.returncode == 0 and info_old.stdout.replace(str(old), "") == (
        info.stdout.replace(str(sim_log), "")
    )
    out = tmp_path / "export.mcap"
    r = cli("log", "export", str(old), "-o", str(out))
    assert r.returncode == 0, r.stderr
    exported, _, _ = read_log(out)
    rows = [m for m in exported if m.topic == "/slave/tick"]
    assert rows and all(json.loads(m.data)["fresh"] is True for m in rows[:50])


PACED = """
import sys, time
from bridge.net.transport import TransportConfig, open_session
pair, ep, key = sys.argv[1:4]
gap_ns, seconds = int(sys.argv[4]), float(sys.argv[5])
s = open_session(TransportConfig(pair=pair, mode="client", connect=(ep,)))
pub = s.declare_publisher(key)
while not pub.matching_status.matching:
    time.sleep(0.01)
t = t0 = time.monotonic_ns()
while t - t0 < seconds * 1e9:
    t += gap_ns
    d = t - time.monotonic_ns()
    if d > 0:
        time.sleep(d * 1e-9)
    pub.put(b"x")
s.close()
"""


class PacedReference:
    """A stream published by a process of its own, at normal priority as `ammt replay`,
    on an absolute schedule (one message every `gap_ns`), to a subscriber of the test's
    session: its gaps' error is what this machine does to a well-paced stream's timing
    as the test sees it."""

    def __init__(self, session, pair: str, ep: str, gap_ns: int, seconds: float) -> None:
        self.gap_ns = gap_ns
        self.rx: list[int] = []
        key = f"ammt/{pair}/reference"
        self._sub = session.declare_subscriber(key, lambda _s: self.rx.append(time.monotonic_ns()))
        self._args = [sys.executable, "-c", PACED, pair, ep, key, str(gap_ns), str(seconds)]
        self._proc: subprocess.Popen | None = None

    def start(self) -> None:
        self._proc = subprocess.Popen(self._args)

    def stop(self) -> None:
        if self._proc is not None:
            try:
                self._proc.wait(30)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._sub.undeclare()

    def median_error_ns(self) -> float:
        gaps = np.diff(np.array(self.rx))
        assert len(gaps) > 100, len(gaps)
        return float(np.median(np.abs(gaps - self.gap_ns)))


def test_replay_reproduces_recorded_timing_and_rate(sim_log, tmp_path):
    msgs, _, _ = read_log(sim_log)
    rec_t = np.array(
        sorted(
            m.log_time for m in msgs if m.topic == "/s2m/state" and m.metadata["direction"] == "tx"
        )
    )
    port = __import__("bridge.app.demo", fromlist=["free_port"]).free_port()
    ep = f"tcp/127.0.0.1:{port}"
    for rate in (1.0, 2.0):
        pair = f"replay{os.getpid()}r{int(rate)}"
        got: list[tuple[int, int]] = []

        def on(smp, got=got):
            got.append((time.monotonic_ns(), SlaveToMaster.from_wire(smp.payload.to_bytes()).seq))

        s = open_session(TransportConfig(pair=pair, listen=(ep,)))
        gap_ns = int(np.median(np.diff(rec_t)) / rate)
        ref = PacedReference(s, pair, ep, gap_ns, 3.0)
        try:
            sub = s.declare_subscriber(f"ammt/{pair}/s2m/state", on)
            ref.start()
            p = cli(
                "replay",
                str(sim_log),
                "--topics",
                "/s2m/state",
                "--pair",
                pair,
                "--connect",
                ep,
                "--rate",
                str(rate),
                "--end",
                "4",
                "--warmup",
                "1.0",
            )
            assert p.returncode == 0, p.stderr
            # the last messages may still be on their way (a loaded machine runs this
            # process's callbacks late): until none has come for 0.5 s, 10 s at most
            t_end, n = time.monotonic() + 10.0, -1
            while n != len(got) and time.monotonic() < t_end:
                n = len(got)
                time.sleep(0.5)
            sub.undeclare()
        finally:
            ref.stop()
            s.close()
        arr = np.array(got)
        assert len(arr) > 0.95 * np.count_nonzero(rec_t <= rec_t[0] + 4e9)
        seq = arr[:, 1]
        assert np.all(np.diff(seq) > 0)  # in order
        t_rx = arr[:, 0]
        # recorded send times of the same messages (seq n is the n-th sent)
        t_rec = rec_t[seq - 1]
        err = np.diff(t_rx) - np.diff(t_rec) / rate
        # the p99 figure (target 1 ms) is measured by benchmarks/replay_timing.py on a quiet
        # machine; here the typical gap is right (a replayer that sends in bursts is off by
        # about a whole gap), beside what this machine did at the same time to a stream
        # paced by a process of its own and timed by the same receiving thread (beside
        # three busy processes: a median error of 1.35 ms on 2.2 ms gaps)
        gap = np.median(np.diff(t_rec)) / rate
        ref_err = ref.median_error_ns()
        assert np.median(np.abs(err)) < 0.4 * gap + ref_err, (np.median(np.abs(err)), gap, ref_err)
        span_rx = (t_rx[-1] - t_rx[0]) * 1e-9
        span_rec = (t_rec[-1] - t_rec[0]) * 1e-9
        assert span_rx == pytest.approx(span_rec / rate, rel=0.02)


def test_record_a_running_pair(tmp_path):
    # the master outlives the recording however long its start takes on a loaded machine
    pair = Pair(tmp_path, delay_ms=10.0, duration_s=60.0)
    try:
        pair.start_slave()
        pair.start_master()
        pair.wait_master_state(lambda s: s["state"] == "running", 30, "running")
        out = tmp_path / "bus.mcap"
        r = cli(
            "record",
            "--pair",
            pair.pair,
            "--connect",
            pair.endpoint,
            "-o",
            str(out),
            "--duration",
            "2.5",
        )
        assert r.returncode == 0, r.stderr
    finally:
        pair.close()
    with open(out, "rb") as fh:
        topics = {}
        for _, ch, _m in make_reader(fh).iter_messages():
            topics[(ch.topic, ch.metadata["direction"])] = (
                topics.get((ch.topic, ch.metadata["direction"]), 0) + 1
            )
    assert topics[("/m2s/state", "bus")] > 1000
    assert topics[("/s2m/state", "bus")] > 500
    assert topics[("/s2m/telemetry", "bus")] > 5


def test_export_foxglove_and_report(sim_log, tmp_path):
    out = tmp_path / "fox.mcap"
    r = cli("log", "export", "--foxglove", str(sim_log), "-o", str(out))
    assert r.returncode == 0, r.stderr
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        seen = set()
        for schema, ch, m in reader.iter_messages():
            assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
            obj = json.loads(m.data)
            props = json.loads(schema.data)["properties"]
            assert set(obj) == set(props)
            seen.add(ch.topic)
    assert {"/master/tick", "/slave/tick", "/master/tx/m2s/state", "/slave/rx/m2s/state"} <= seen
    rep = tmp_path / "report"
    r = cli("report", str(sim_log), "-o", str(rep))
    assert r.returncode == 0, r.stderr
    page = (rep / "index.html").read_text()
    assert page.count("data:image/png;base64,") >= 4
    metrics = json.loads((rep / "metrics.json").read_text())
    assert metrics["stable"] is True and metrics["max_force_jump_N"] == 0.0
    assert metrics["delay_s2m_ms_p50"] == pytest.approx(50.0, abs=1.0)


def test_log_command_errors(tmp_path):
    r = cli("log", "info", str(tmp_path / "nope.mcap"))
    assert r.returncode == 2 and "no such file" in r.stderr
    f = tmp_path / "x.mcap"
    simulate(SimConfig(duration_s=1.0), log_path=f)
    r = cli("report", str(f), "-o", str(tmp_path / "r"))
    assert r.returncode == 0
    r = cli("replay", str(f), "--rate", "0")
    assert r.returncode == 2 and "--rate" in r.stderr
