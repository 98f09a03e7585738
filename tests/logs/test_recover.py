"""`ammt log recover/info` on damaged and non-MCAP files (in-process, no services)."""

from __future__ import annotations

import pytest
from mcap.reader import make_reader

from bridge.app.cli import main
from bridge.logs import tools
from bridge.logs.reader import read_log
from bridge.sim import SimConfig, simulate


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    simulate(SimConfig(scheme="adaptive", delay_ms=50, seed=2, duration_s=6), log_path=path)
    return path


def test_recover_skips_a_corrupt_chunk_and_keeps_the_rest(sim_log, tmp_path):
    data = bytearray(sim_log.read_bytes())
    n_all = len(read_log(sim_log)[0])
    with open(sim_log, "rb") as fh:  # the chunk in the middle of the file (the message
        chunks = make_reader(fh).get_summary().chunk_indexes  # indexes between them are not)
    c = chunks[len(chunks) // 2]
    mid = c.chunk_start_offset + c.chunk_length // 2
    for i in range(64):  # 64 flipped bytes in the middle of that chunk
        data[mid + i] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    out = tmp_path / "fixed.mcap"
    r = tools.recover(bad, out, progress=False)
    n = len(read_log(out)[0])
    assert r["skipped_chunks"] == 1 and r["messages"] == n
    # before: the stream reader stopped at the corrupt chunk, 53 % were kept; now only
    # the corrupt chunk (of ~6) is lost
    assert n / n_all > 0.75, n / n_all
    assert read_log(out)[2]  # a complete file


def test_recover_refuses_non_mcap_and_its_own_input(sim_log, tmp_path, capsys):
    txt = tmp_path / "notes.md"
    txt.write_text("# not a log\n" * 100)
    out = tmp_path / "x.mcap"
    assert main(["log", "recover", str(txt), "-o", str(out)]) == 2
    assert not out.exists()
    assert main(["log", "info", str(txt)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("not an MCAP file" in e for e in err), err
    copy = tmp_path / "in.mcap"
    copy.write_bytes(sim_log.read_bytes())
    size = copy.stat().st_size
    link = tmp_path / "link.mcap"
    link.symlink_to(copy)
    for target in (copy, link, tmp_path / "." / "in.mcap"):
        assert main(["log", "recover", str(copy), "-o", str(target)]) == 2
        assert copy.stat().st_size == size
    assert "overwrite" in capsys.readouterr().err


def test_export_format_defaults_and_replay_flags(sim_log, tmp_path, capsys):
    out = tmp_path / "fox.mcap"
    assert main(["log", "export", str(sim_log), "-o", str(out)]) == 0
    assert out.exists()
    assert main(["log", "export", "--foxglove", str(sim_log), "-o", str(tmp_path / "b.mcap")]) == 0
    assert main(["replay", str(sim_log), "--start", "5", "--end", "2"]) == 2
    err = capsys.readouterr().err
    assert "--start" in err and "--end" in err and "nothing to replay" not in err
    assert main(["replay", str(sim_log), "--as-slave"]) == 2  # a sim log is no slave's
    assert "slave's log" in capsys.readouterr().err
