"""Columnar tick batches and the lean MCAP writer (in-process, except one killed writer)."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
import textwrap

import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from bridge.control.station import MasterTick, SlaveTick
from bridge.logs import tools
from bridge.logs.columns import (
    LAYOUT,
    ColumnsError,
    decode_batch,
    encode_packed,
    encode_rows,
    pack_source,
    row_struct,
    row_tuples,
)
from bridge.logs.fastmcap import McapWriter
from bridge.logs.reader import iter_ticks, read_log, scan_log, tick_columns
from bridge.logs.session import (
    TICK_BATCH_ROWS,
    TICK_BATCH_S,
    TICKS,
    SessionLog,
    WireBytes,
    tick_schema,
)
from bridge.logs.writer import Recorder
from bridge.sim import SimConfig, simulate
from bridge.wire.messages import MasterToSlave

BOOT = (1 << 62) - 12345  # incarnations are 62-bit


def master_tick(i: int, dt_ns: int = 250_000) -> MasterTick:
    return MasterTick(
        t_ns=10_000_000_000 + i * dt_ns,
        p_m=(0.1 + i * 1e-7, -0.2, 1e-300),
        v_m=(0.0, -0.0, 3.5),
        taken_seq=i if i % 3 else -1,
        taken_boot=BOOT if i % 3 else -1,
        scale=1.0 - i * 1e-5,
        f_m=i * 0.1,
        f_md=-i * 0.1,
        jump=math.nan if i % 7 else 0.25,
        mode=i % 3,
        phase=i % 5,
        window=bool(i % 2),
        k_md=math.inf if i == 5 else 123.456,
        x_ref=-1e-9,
        E_m=i * 1e-3,
    )


def slave_tick(i: int) -> SlaveTick:
    return SlaveTick(
        t_ns=i * 2_222_222,
        p_s=(0.0, 0.0, -i * 1e-6),
        f_e=i * 0.01,
        taken_seq=i,
        taken_boot=BOOT,
        holding=i % 4 == 0,
        x_sd=(1.0, 2.0, 3.0),
        mode=1,
        k=2.5e4,
        segment=i // 10,
        f_e_true=math.nan,
        fresh=i % 3 != 1,
    )


def same(a, b) -> bool:
    """Equal, NaN equal to NaN, type for type (the digest of the goldens depends on it)."""
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if type(a) is not type(b):
        return False
    return a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))


@pytest.mark.parametrize("threaded", [True, False])
def test_tick_batches_round_trip_exactly(tmp_path, threaded):
    path = tmp_path / "ticks.mcap"
    rec = Recorder(path, clock_offset_ns=0, threaded=threaded)
    slog = SessionLog(rec, "master")
    masters = [master_tick(i) for i in range(1001)]  # 250 us apart: 401 rows per 100 ms
    slaves = [slave_tick(i) for i in range(77)]
    for i, tk in enumerate(masters):
        slog.tick("/master/tick", tk)
        if i % 13 == 0 and i // 13 < len(slaves):
            slog.tick("/slave/tick", slaves[i // 13])
    rec.close()  # writes the open batches: nothing is lost
    msgs, _, complete = read_log(path)
    assert complete
    for topic, want in (("/master/tick", masters), ("/slave/tick", slaves)):
        got = list(iter_ticks(msgs, topic))
        assert len(got) == len(want)
        for g, w in zip(got, want, strict=True):
            assert same(list(g.values()), [list(v) if isinstance(v, tuple) else v for v in w.row()])
        # re-packed as the old layout stored each record: the bytes are the same
        fields = TICKS[topic]
        cols = tick_columns(msgs, topic)
        packed = [msgpack.packb(r) for r in row_tuples(fields, cols)]
        assert packed == [msgpack.packb(w.row()) for w in want]
    batches = [m for m in msgs if m.topic == "/master/tick"]
    assert [len(decode_batch(TICKS["/master/tick"], m.data)["t_ns"]) for m in batches] == [
        401,
        401,
        199,
    ]
    first = 0
    for m in batches:  # log_time: first row; publish_time: last row; sequence: first index
        t = decode_batch(TICKS["/master/tick"], m.data)["t_ns"]
        assert (m.log_time, m.publish_time, m.sequence) == (t[0], t[-1], first)
        assert t[-1] - t[0] <= TICK_BATCH_S * 1e9
        first += len(t)
        md = m.metadata
        assert md["layout"] == LAYOUT and md["layout_version"] == "1"
        assert md["fields"].startswith("t_ns:int64,p_m:3xfloat64,v_m:3xfloat64,taken_seq:int64")


def test_a_loop_faster_than_the_batch_span_closes_batches_by_row_count(tmp_path):
    """`TICK_BATCH_ROWS` rows close a batch even within `TICK_BATCH_S` of log time (here
    every row at the same time); the next row opens the next batch, and close writes the
    open one: nothing lost, in order."""
    path = tmp_path / "fast.mcap"
    rec = Recorder(path, clock_offset_ns=0, threaded=False)
    slog = SessionLog(rec, "master")
    n = 2 * TICK_BATCH_ROWS + 808
    add = slog.row_sink("/master/tick")
    for i in range(n):
        tk = dataclasses.replace(master_tick(i), t_ns=5_000, taken_seq=i)
        if i % 2:
            slog.tick("/master/tick", tk)  # both adders share the batch and its bounds
        else:
            add(*tk.row())
    rec.close()
    msgs, _, complete = read_log(path)
    assert complete
    batches = [m for m in msgs if m.topic == "/master/tick"]
    cols = [decode_batch(TICKS["/master/tick"], m.data) for m in batches]
    assert [len(c["t_ns"]) for c in cols] == [TICK_BATCH_ROWS, TICK_BATCH_ROWS, 808]
    assert [m.sequence for m in batches] == [0, TICK_BATCH_ROWS, 2 * TICK_BATCH_ROWS]
    assert np.concatenate([c["taken_seq"] for c in cols]).tolist() == list(range(n))


def _batch_rows(slog: SessionLog, topic: str) -> list[bytes]:
    return slog._batches[topic].rows


def test_a_record_and_its_values_pack_to_the_same_row_as_row_struct(tmp_path):
    fields = TICKS["/slave/tick"]
    tk = slave_tick(3)
    expected = row_struct(fields).pack(
        tk.t_ns, *tk.p_s, tk.f_e, tk.taken_seq, tk.taken_boot, tk.holding, *tk.x_sd, tk.mode,
        tk.k, tk.segment, tk.f_e_true, tk.fresh,
    )  # fmt: skip
    rec = Recorder(tmp_path / "rows.mcap", clock_offset_ns=0, threaded=False)
    slog = SessionLog(rec, "slave")
    slog.tick("/slave/tick", tk)  # the record object (the services)
    slog.row_sink("/slave/tick")(*tk.row())  # its values (the simulator)
    assert _batch_rows(slog, "/slave/tick") == [expected, expected]
    with pytest.raises(TypeError):
        slog.row_sink("/slave/tick")(*tk.row()[:-1])  # a value short: refused at the call
    rec.close()
    for bad in ("_b", "class", "p m"):  # "_": the adder's own names; no keyword, no space
        with pytest.raises(ValueError, match="public identifier"):
            pack_source([(bad, "float")], lambda n: n)
    from bridge.logs.session import tick_batch_schema

    props = json.loads(tick_batch_schema("/slave/tick")[1])["properties"]["columns"]["properties"]
    assert list(props) == [n for n, _ in fields]
    with pytest.raises(ColumnsError):
        decode_batch(fields, msgpack.packb({"version": 2, "rows": 0, "columns": {}}))
    bad = msgpack.packb({"version": 1, "rows": 2, "columns": {n: b"\0" * 8 for n, _ in fields}})
    with pytest.raises(ColumnsError):
        decode_batch(fields, bad)


def test_fields_named_like_python_builtins_still_pack(tmp_path, monkeypatch):
    """The adders' own names all start with "_": a field called `len`, `r` or `rows` (a
    record type of the future) cannot shadow them."""
    from bridge.logs import session

    fields = (("t_ns", "int"), ("len", "float"), ("r", "vec3"), ("rows", "bool"))
    monkeypatch.setitem(session.TICKS, "/test/tick", fields)
    rec = Recorder(tmp_path / "names.mcap", clock_offset_ns=0, threaded=False)
    slog = SessionLog(rec, "test")

    class Rec:
        t_ns, len, r, rows = 7, 1.5, (1.0, 2.0, 3.0), True

    slog.tick("/test/tick", Rec())  # type: ignore[arg-type]
    slog.row_sink("/test/tick")(8, 2.5, (4.0, 5.0, 6.0), False)
    assert _batch_rows(slog, "/test/tick") == [
        row_struct(fields).pack(7, 1.5, 1.0, 2.0, 3.0, True),
        row_struct(fields).pack(8, 2.5, 4.0, 5.0, 6.0, False),
    ]
    rec.close()


def write_old_layout(path, masters) -> None:
    """A log as ammt wrote it before batching: one msgpack array per tick record."""
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ammt", library="ammt 0.old")
        name, schema = tick_schema("/master/tick")
        sid = w.register_schema(name, "jsonschema", schema)
        cid = w.register_channel(
            "/master/tick", "msgpack", sid, {"role": "master", "direction": "local"}
        )
        w.add_metadata("clock", {"monotonic_to_unix_offset_ns": "1000"})
        for tk in masters:
            w.add_message(cid, tk.t_ns + 1000, msgpack.packb(tk.row()), tk.t_ns + 1000, 0)
        w.finish()


def test_old_per_record_logs_still_read(tmp_path):
    masters = [master_tick(i) for i in range(50)]
    old = tmp_path / "old.mcap"
    write_old_layout(old, masters)
    msgs = read_log(old)[0]
    got = list(iter_ticks(msgs, "/master/tick"))
    assert len(got) == 50
    for g, w in zip(got, masters, strict=True):
        assert same(list(g.values()), [list(v) if isinstance(v, tuple) else v for v in w.row()])
    cols = tick_columns(msgs, "/master/tick")
    assert cols["p_m"].shape == (50, 3) and cols["window"].dtype == bool
    assert np.array_equal(cols["taken_boot"][1:3], [BOOT, BOOT])
    # export: the same per-tick JSON messages from either layout
    new = tmp_path / "new.mcap"
    rec = Recorder(new, clock_offset_ns=1000, threaded=False)
    slog = SessionLog(rec, "master")
    for tk in masters:
        slog.tick("/master/tick", tk)
    rec.close()
    exported = []
    for src in (old, new):
        out = tmp_path / f"fox-{src.stem}.mcap"
        r = tools.export_foxglove(src, out)
        assert r["channels"]["/master/tick"] == 50
        with open(out, "rb") as fh:
            exported.append(
                [
                    (m.log_time, m.data)
                    for _, _, m in make_reader(fh).iter_messages(topics=["/master/tick"])
                ]
            )
    assert exported[0] == exported[1]
    assert [t for t, _ in exported[1]] == [tk.t_ns + 1000 for tk in masters]
    obj = json.loads(exported[1][1][1])
    assert obj["jump"] is None and obj["p_m"] == {"x": 0.1 + 1e-7, "y": -0.2, "z": 1e-300}


def test_sim_log_holds_every_tick_and_exchange_and_reads_with_crc_checks(tmp_path):
    path = tmp_path / "run.mcap"
    r = simulate(SimConfig(delay_ms=20, duration_s=1.5, seed=3), log_path=path)
    with open(path, "rb") as fh:  # mcap's own reader, CRCs checked, through the indexes
        reader = make_reader(fh, validate_crcs=True)
        stats = reader.get_summary().statistics
        via_index = list(reader.iter_messages(log_time_order=True))
    assert stats.message_count == len(via_index)
    msgs, _, complete = read_log(path)
    assert complete and len(msgs) == len(via_index)
    master, slave = tick_columns(msgs, "/master/tick"), tick_columns(msgs, "/slave/tick")
    assert len(master["t_ns"]) == 6000 and len(slave["t_ns"]) == 675  # 4 kHz, 450 Hz
    assert np.all(np.diff(master["t_ns"]) == 250_000)
    m2s = r.extra["m2s"]
    tx = [m for m in msgs if m.topic == "/m2s/state" and m.metadata["direction"] == "tx"]
    rx = [m for m in msgs if m.topic == "/m2s/state" and m.metadata["direction"] == "rx"]
    assert len(tx) == 1500 and len(rx) == m2s["delivered"]
    # a received message is logged with the bytes that were sent
    sent = {MasterToSlave.from_wire(m.data).seq: m.data for m in tx}
    assert all(sent[MasterToSlave.from_wire(m.data).seq] == m.data for m in rx)
    info = tools.info(path)
    ticks = {c["topic"]: c for c in info["channels"] if "records" in c}
    assert ticks["/master/tick"]["records"] == 6000
    assert ticks["/master/tick"]["record_rate_hz"] == pytest.approx(4000.0)
    assert ticks["/slave/tick"]["messages"] < 20


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("background", [True, False])
def test_fast_writer_files_read_back_with_mcap_crc_checks(tmp_path, compression, background):
    path = tmp_path / "w.mcap"
    rng = np.random.default_rng(0)
    want = []
    with open(path, "wb") as fh:
        w = McapWriter(fh, compression=compression, chunk_size=4096, background=background)
        w.start(profile="p", library="l")
        sid = w.register_schema("s", "jsonschema", b"{}")
        chans = [w.register_channel(f"/t{i}", "msgpack", sid, {"k": str(i)}) for i in range(3)]
        w.add_metadata("m", {"a": "b"})
        for i in range(3000):
            ch = chans[i % 3]
            data = rng.bytes(int(rng.integers(0, 100)))
            t = 1_000 + i * 10 - (i % 5)  # not quite in order
            w.add_message(ch, t, data, t + 1, i)
            want.append((ch, t, t + 1, i, data))
            if i == 1500:
                w.flush()
        w.finish()
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        got = [
            (c.id, m.log_time, m.publish_time, m.sequence, m.data)
            for _, c, m in reader.iter_messages(log_time_order=False)
        ]
        assert dict(reader.iter_metadata().__next__().metadata) == {"a": "b"}
    assert got == want
    assert summary.statistics.message_count == 3000
    assert sum(summary.statistics.channel_message_counts.values()) == 3000
    assert len(summary.chunk_indexes) > 10
    s = scan_log(path)
    assert s.complete and not s.skipped_chunks and len(s.messages) == 3000
    # cut off mid-file: everything in the complete chunks before the cut reads
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: summary.chunk_indexes[5].chunk_start_offset + 7])
    s = scan_log(cut)
    assert s.truncated and not s.complete
    assert [m.sequence for m in s.messages] == list(range(len(s.messages)))
    assert len(s.messages) > 0


def test_a_killed_writer_loses_at_most_the_open_batch_and_flush_s(tmp_path):
    path = tmp_path / "killed.mcap"
    code = textwrap.dedent(
        f"""
        import os, sys, time
        sys.path.insert(0, {str(_here())!r})
        from test_columnar import master_tick
        from bridge.logs.session import SessionLog
        from bridge.logs.writer import Recorder
        rec = Recorder({str(path)!r}, flush_s=0.1, clock_offset_ns=0)
        slog = SessionLog(rec, "master")
        for i in range(1000):  # 250 ms of ticks: two closed batches, one open
            slog.tick("/master/tick", master_tick(i))
        time.sleep(1.0)  # ten flush periods
        os._exit(9)
        """
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 9, p.stderr
    s = scan_log(path)
    assert not s.complete
    msgs = read_log(path)[0]
    t = tick_columns(msgs, "/master/tick")["t_ns"]
    assert len(t) == 802  # the two closed batches; the open one (198 rows) is lost
    assert list(t) == [master_tick(i).t_ns for i in range(802)]


def _here():
    from pathlib import Path

    return Path(__file__).resolve().parent


def test_wire_bytes_are_the_sent_bytes_or_encoded_afresh():
    wb = WireBytes(limit=2)
    msgs = [MasterToSlave(i, i, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0), 1.0, True, 7) for i in range(5)]
    sent = [wb.keep(m) for m in msgs]
    assert sent == [m.to_wire() for m in msgs]
    assert wb.of(msgs[4]) is sent[4] and wb.of(msgs[2]) is sent[2]  # remembered
    assert wb.of(msgs[0]) == sent[0] and wb.of(msgs[0]) is not sent[0]  # forgotten: encoded
    assert len(wb.sent) + len(wb.older) <= 2 * wb.limit  # again, the same bytes
    other = MasterToSlave(4, 4, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0), 2.0, True, 7)
    assert wb.of(other) == other.to_wire() != sent[4]  # not the object sent: its own bytes


def test_encode_rows_matches_the_packed_path():
    fields = TICKS["/master/tick"]
    recs = [master_tick(i) for i in range(10)]
    pack = row_struct(fields).pack
    packed = [pack(r.t_ns, *r.p_m, *r.v_m, *r.row()[3:]) for r in recs]
    assert encode_rows(fields, [r.row() for r in recs]) == encode_packed(fields, packed)


def test_the_simulators_synchronous_recorder_flushes_too(tmp_path):
    path = tmp_path / "sync.mcap"
    rec = Recorder(path, flush_s=0.0, clock_offset_ns=0, threaded=False)
    slog = SessionLog(rec, "master")
    for i in range(1000):
        slog.tick("/master/tick", master_tick(i))
    # before close: the two closed batches are on disk (what a crash would leave)
    assert len(tick_columns(read_log(path)[0], "/master/tick")["t_ns"]) == 802
    rec.close()
    msgs, _, complete = read_log(path)
    assert complete and len(tick_columns(msgs, "/master/tick")["t_ns"]) == 1000


def test_message_records_wait_for_the_next_tick_batch_and_keep_their_order(tmp_path):
    """The simulator's message records (`tx_msg`, `rx_msg`) are written together, before
    the tick batch of their time and at the close: the same records, bytes and order as
    written one by one."""
    path = tmp_path / "msgs.mcap"
    rec = Recorder(path, clock_offset_ns=0, threaded=False)
    wb = WireBytes()
    m_log, s_log = SessionLog(rec, "master", wb), SessionLog(rec, "slave", wb)
    sent = []
    for i in range(300):
        t = 10_000_000_000 + i * 1_000_000  # master_tick's times
        msg = MasterToSlave(i + 1, t, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0), 1.0, True, 7)
        m_log.tx_msg("/m2s/state", t, msg)
        s_log.rx_msg("/m2s/state", t + 100_000_000, msg)  # the slave's view, 100 ms later
        sent.append(msg)
        if i == 150:
            assert wb.pending  # not written yet: nothing encoded in the period
        m_log.tick("/master/tick", master_tick(i, dt_ns=1_000_000))
    rec.close()
    assert not wb.pending
    msgs, _, complete = read_log(path)
    assert complete
    tx = [m for m in msgs if m.topic == "/m2s/state" and m.metadata["role"] == "master"]
    rx = [m for m in msgs if m.topic == "/m2s/state" and m.metadata["role"] == "slave"]
    assert [m.data for m in tx] == [m.data for m in rx] == [m.to_wire() for m in sent]
    assert [m.log_time for m in rx] == [m.t_send_ns + 100_000_000 for m in sent]
    assert [m.publish_time for m in rx] == [m.t_send_ns for m in sent]
    # in the file, each batch comes after every message sent in its time
    batches = [i for i, m in enumerate(msgs) if m.topic == "/master/tick"]
    assert len(batches) >= 3
    for i in batches:
        last_row = msgs[i].publish_time
        before = {m.log_time for m in msgs[:i] if m.topic == "/m2s/state"}
        assert {m.log_time for m in tx if m.log_time <= last_row} <= before


def test_sessions_sharing_wire_bytes_share_one_recorder_and_a_bad_message_is_written_never(
    tmp_path,
):
    wb = WireBytes()
    rec = Recorder(tmp_path / "a.mcap", clock_offset_ns=0, threaded=False)
    slog = SessionLog(rec, "master", wb)
    other = Recorder(tmp_path / "b.mcap", clock_offset_ns=0, threaded=False)
    with pytest.raises(ValueError, match="share their recorder"):
        SessionLog(other, "slave", wb)
    other.close()

    class Broken(MasterToSlave):
        def to_wire(self) -> bytes:
            raise RuntimeError("no encoding")

    good = [MasterToSlave(i, i, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0, True, 7) for i in (1, 3)]
    slog.tx_msg("/m2s/state", 1, good[0])
    slog.tx_msg("/m2s/state", 2, Broken(2, 2, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1.0, True, 7))
    slog.tx_msg("/m2s/state", 3, good[1])
    with pytest.raises(RuntimeError, match="no encoding"):
        slog.flush()
    assert not wb.pending  # dropped, not retried at every later flush
    rec.close()
    msgs, _, complete = read_log(tmp_path / "a.mcap")
    assert complete and [m.data for m in msgs] == [m.to_wire() for m in good]  # the others
