"""`to_wire` encodes with a packer per thread: the same bytes as `msgpack.packb`, from any
number of threads at once (the services encode on the servo relay, the pump and the
inboxes' threads)."""

from __future__ import annotations

import threading

import msgpack
import pytest

from bridge.wire import messages as wm
from bridge.wire.messages import SCHEMA_VERSION, MasterToSlave, SlaveToMaster


def reference(m) -> bytes:
    fields = [getattr(m, f[0]) for f in type(m).SPEC]
    return msgpack.packb((SCHEMA_VERSION, m.TAG, *fields), use_bin_type=True)


def test_threads_encoding_at_once_each_get_their_own_messages_bytes():
    bad: list[tuple[int, int]] = []
    packers: list[object] = []

    def work(k: int) -> None:
        for i in range(3000):
            m = MasterToSlave(
                i + 1,
                k * 10**9 + i,
                (k * 1e-3, i * 1e-6, 0.0),
                (0.0, 0.0, 0.0),
                (i % 7) * 0.5,
                bool(i % 2),
                k,
            )
            if m.to_wire() != reference(m) or MasterToSlave.from_wire(m.to_wire()) != m:
                bad.append((k, i))
        packers.append(wm.thread_packer())  # the one this thread's to_wire used

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert bad == []
    # one packer each: a packer holds a buffer, and msgpack does not promise a shared one
    # stays whole under threads (today's build holds the GIL through a pack)
    assert len({id(getattr(p, "__self__", p)) for p in packers}) == 4


def test_a_failed_encode_leaves_nothing_behind_for_the_next():
    pack = wm.thread_packer()  # this thread's packer, the one to_wire uses next
    with pytest.raises(TypeError):
        pack([1, object()])
    s = _example()
    assert s.to_wire() == reference(s)


def _example() -> SlaveToMaster:
    import dataclasses

    kw = {}
    for f in dataclasses.fields(SlaveToMaster):
        kind = next(k for n, k, _, _ in SlaveToMaster.SPEC if n == f.name)
        kw[f.name] = {"int": 1, "float": 0.5, "bool": True, "vec3": (0.0, 0.0, 0.01)}[kind]
    return SlaveToMaster(**kw)
