"""Logs written by an older wire schema stay readable: report, re-simulation, export.

Schema 3 added m2s `scale`. A schema-2 log is made here from a fresh simulator log by
re-encoding its wire messages as schema 2 wrote them (the same fields without `scale`),
everything else copied record for record."""

from __future__ import annotations

import json
import subprocess
import sys

import msgpack
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from bridge.sim import SimConfig, simulate
from bridge.wire.messages import (
    OLDEST_LOG_VERSION,
    SCHEMA_VERSION,
    MasterToSlave,
    SlaveToMaster,
    WireError,
)

M2S = MasterToSlave(7, 123, (0.01, 0.02, -0.003), (0.0, 0.0, -0.01), 1.25, True, 9, 5, 6, 0.4)


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_a_schema_2_message_reads_with_the_new_fields_defaulted():
    old = M2S.to_wire_as(2)
    assert msgpack.unpackb(old)[0] == 2 and len(msgpack.unpackb(old)) == 2 + 9
    got = MasterToSlave.from_log(old)
    assert got.scale == 1.0  # schema 2 had no scale: the master sent it unscaled
    assert (got.seq, got.x_m, got.f_md, got.boot, got.t_echo_rx_ns) == (7, M2S.x_m, 1.25, 9, 6)
    with pytest.raises(WireError) as e:
        MasterToSlave.from_wire(old)  # a live receiver takes this version only
    assert e.value.kind == "version"
    s2m = SlaveToMaster(3, 4, 300.0, 2, 1, True, -0.001, 2.5, (0.0, 0.0, -0.002), 2, 8, 1, 2)
    assert SlaveToMaster.from_log(s2m.to_wire_as(2)) == s2m  # unchanged in schema 3


def test_from_log_reads_this_version_and_refuses_others():
    assert MasterToSlave.from_log(M2S.to_wire()) == M2S
    assert M2S.to_wire_as(SCHEMA_VERSION) == M2S.to_wire()
    for v in (OLDEST_LOG_VERSION - 1, SCHEMA_VERSION + 1):
        data = msgpack.packb([v, MasterToSlave.TAG, *msgpack.unpackb(M2S.to_wire())[2:]])
        with pytest.raises(WireError) as e:
            MasterToSlave.from_log(data)
        assert e.value.kind == "version"
        with pytest.raises(ValueError):
            M2S.to_wire_as(v)
    # schema 2 with schema 3's length is malformed, as is another message
    long = msgpack.packb([2, *msgpack.unpackb(M2S.to_wire())[1:]])
    with pytest.raises(WireError, match="v2"):
        MasterToSlave.from_log(long)
    with pytest.raises(WireError) as e:
        SlaveToMaster.from_log(M2S.to_wire_as(2))
    assert e.value.kind == "shape"


def as_schema_2(src, dst) -> int:
    """`src` copied to `dst` with every m2s and s2m message re-encoded as schema 2."""
    n = 0
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        reader = make_reader(fi)
        w = Writer(fo)
        w.start(profile="ammt", library="ammt (schema 2, rewritten by the test)")
        for md in reader.iter_metadata():
            w.add_metadata(md.name, md.metadata)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, ch, m in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if ch.id not in channels:
                sid = schemas[schema.id] if schema is not None else 0
                channels[ch.id] = w.register_channel(
                    ch.topic, ch.message_encoding, sid, dict(ch.metadata)
                )
            data = m.data
            if ch.topic in ("/m2s/state", "/s2m/state"):
                cls = MasterToSlave if ch.topic == "/m2s/state" else SlaveToMaster
                data = cls.from_wire(data).to_wire_as(2)
                n += 1
            w.add_message(channels[ch.id], m.log_time, data, m.publish_time, m.sequence)
        w.finish()
    return n


def test_a_schema_2_log_reports_resimulates_and_exports(tmp_path):
    new = tmp_path / "run.mcap"
    simulate(SimConfig(scheme="adaptive", delay_ms=50, seed=2, duration_s=3), log_path=new)
    old = tmp_path / "old.mcap"
    assert as_schema_2(new, old) > 3000
    # re-simulation compares its messages with the log's in the log's version
    for path in (new, old):
        r = cli("replay", "--resim", str(path), "--json")
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        assert all(v["identical"] for v in out["roles"].values()), out
    rep = tmp_path / "report"
    r = cli("report", str(old), "-o", str(rep))
    assert r.returncode == 0, r.stderr
    assert json.loads((rep / "metrics.json").read_text())["stable"] is True
    fox = tmp_path / "fox.mcap"
    r = cli("log", "export", "--foxglove", str(old), "-o", str(fox))
    assert r.returncode == 0, r.stderr
    with open(fox, "rb") as fh:
        for schema, _ch, m in make_reader(fh).iter_messages(topics=["/master/tx/m2s/state"]):
            obj = json.loads(m.data)
            assert obj["schema_version"] == 2 and "scale" not in obj
            assert set(obj) == set(json.loads(schema.data)["properties"])
            break
        else:
            pytest.fail("no m2s in the export")
