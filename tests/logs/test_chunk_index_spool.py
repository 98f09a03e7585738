"""The MCAP writer's chunk indexes stay on disk until the summary: its memory does not grow
with the number of chunks, and the summary still indexes every chunk."""

from __future__ import annotations

import tracemalloc

from mcap.reader import make_reader

from bridge.logs.fastmcap import McapWriter


def _chunks(w: McapWriter, chans: list[int], n: int, t0: int) -> int:
    """`n` chunks of a message on each channel; returns the next time."""
    t = t0
    for _ in range(n):
        for ch in chans:
            w.add_message(ch, t, b"x" * 20, t, t)
            t += 1
        w.flush()
    return t


def test_chunk_indexes_do_not_grow_in_memory_and_the_summary_has_them_all(tmp_path):
    path = tmp_path / "many.mcap"
    first, more = 200, 2000
    with open(path, "wb") as fh:
        w = McapWriter(fh, compression="none", background=False)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        chans = [w.register_channel(f"/t{i}", "msgpack", sid, {}) for i in range(8)]
        t = _chunks(w, chans, first, 1000)  # the spool file open, the caches warm
        tracemalloc.start()
        try:
            base = tracemalloc.take_snapshot()
            t = _chunks(w, chans, more, t)
            grown = sum(
                s.size_diff for s in tracemalloc.take_snapshot().compare_to(base, "filename")
            )
            # the reference: what the same chunks' index records take as bytes alone
            # (the least an in-memory list of them could hold)
            one = len(w._record(_an_index(chans)))
        finally:
            tracemalloc.stop()
        w.finish()
    assert grown < 0.1 * more * one, (grown, more * one)
    with open(path, "rb") as fh:
        summary = make_reader(fh, validate_crcs=True).get_summary()
        assert summary is not None
        idx = summary.chunk_indexes
        assert len(idx) == first + more
        assert [i.message_start_time for i in idx] == sorted(i.message_start_time for i in idx)
        assert sorted(idx[-1].message_index_offsets) == chans
        assert summary.statistics.chunk_count == first + more
        fh.seek(0)
        got = [m.log_time for _, _, m in make_reader(fh).iter_messages()]
    assert got == list(range(1000, t))


def _an_index(chans: list[int]):
    from mcap.records import ChunkIndex

    return ChunkIndex(
        message_start_time=1,
        message_end_time=2,
        chunk_start_offset=3,
        chunk_length=4,
        message_index_offsets={c: 5 for c in chans},
        message_index_length=6,
        compression="",
        compressed_size=7,
        uncompressed_size=8,
    )


def test_a_writer_with_no_chunk_writes_an_empty_index(tmp_path):
    path = tmp_path / "empty.mcap"
    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start()
        w.finish()
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.chunk_indexes == []
