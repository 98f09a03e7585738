"""The msgpack wire schema (`bridge.wire.messages`) and the receive inbox
(`bridge.net.inbox.Inbox`).

Every message type is driven from its own SPEC, so a field added to a SPEC is covered by the
round trip and by every per-field reject below without editing this file.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import Counter
from dataclasses import astuple, fields
from types import SimpleNamespace

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.net.inbox import Inbox
from bridge.wire.clock import VirtualClock
from bridge.wire.messages import (
    INT_MAX,
    MAX_MESSAGE_BYTES,
    SCHEMA_VERSION,
    STIFFNESS_MAX,
    MasterToSlave,
    SlaveTelemetry,
    SlaveToMaster,
    WireError,
)

CLASSES = (MasterToSlave, SlaveToMaster, SlaveTelemetry)
KINDS = {"size", "undecodable", "shape", "version", "type", "range", "nonfinite"}
HYP = settings(deadline=None, max_examples=200)


# --------------------------------------------------------------------------- helpers


def _field_strategy(kind: str, lo: float, hi: float) -> st.SearchStrategy:
    if kind == "int":
        return st.integers(int(lo), int(hi))
    if kind == "bool":
        return st.booleans()
    f = st.floats(lo, hi, allow_nan=False, allow_infinity=False)
    if kind == "float":
        return f
    assert kind == "vec3", kind
    return st.tuples(f, f, f)


def message_strategy(cls: type) -> st.SearchStrategy:
    return st.builds(cls, *(_field_strategy(k, lo, hi) for _, k, lo, hi in cls.SPEC))


def valid(cls: type):
    """A valid message of `cls` with every field well inside its range."""
    vals = []
    for _, kind, lo, hi in cls.SPEC:
        if kind == "int":
            vals.append(min(int(hi), 3))
        elif kind == "bool":
            vals.append(True)
        elif kind == "float":
            vals.append((lo + hi) / 2 + 0.25)
        else:
            vals.append((0.5, -0.25, 0.125))
    return cls(*vals)


def wire_list(msg) -> list:
    """The array that `to_wire` packs, as a mutable list: [version, tag, field, ...]."""
    return [
        SCHEMA_VERSION,
        msg.TAG,
        *(list(v) if isinstance(v, tuple) else v for v in astuple(msg)),
    ]


def pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def kind_of(cls: type, data: bytes) -> str:
    with pytest.raises(WireError) as ei:
        cls.from_wire(data)
    assert ei.value.kind in KINDS
    assert isinstance(ei.value, ValueError)  # WireError is a ValueError by contract
    return ei.value.kind


def fields_of(kinds: tuple[str, ...]) -> list[tuple[type, int, str]]:
    """(cls, index in the wire array, field name) of every field of the given kinds."""
    return [
        (cls, 2 + i, name)
        for cls in CLASSES
        for i, (name, k, _, _) in enumerate(cls.SPEC)
        if k in kinds
    ]


def _ids(params) -> list[str]:
    return [f"{c.__name__}.{n}" for c, _, n in params]


FLOAT_FIELDS = fields_of(("float",))
VEC_FIELDS = fields_of(("vec3",))
INT_FIELDS = fields_of(("int",))
BOOL_FIELDS = fields_of(("bool",))
NUMERIC_FIELDS = fields_of(("int", "float", "vec3"))


def test_spec_matches_dataclass_fields():
    # The drivers above rely on SPEC being the dataclass fields in order.
    for cls in CLASSES:
        assert [n for n, *_ in cls.SPEC] == [f.name for f in fields(cls)]
    assert len({cls.TAG for cls in CLASSES}) == len(CLASSES)


# --------------------------------------------------------------------------- round trip


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@HYP
@given(data=st.data())
def test_round_trip(cls, data):
    m = data.draw(message_strategy(cls))
    w = m.to_wire()
    assert isinstance(w, bytes)
    assert len(w) <= MAX_MESSAGE_BYTES
    # the class's generated encoder packs exactly the documented array
    assert w == msgpack.packb(wire_list(m), use_bin_type=True)
    back = cls.from_wire(w)
    assert type(back) is cls
    assert back == m
    # Types survive too (== alone would let 1 == 1.0 == True through).
    for (_, kind, _, _), v in zip(cls.SPEC, astuple(back), strict=True):
        want = {"int": int, "bool": bool, "float": float, "vec3": tuple}[kind]
        assert type(v) is want
        if kind == "vec3":
            assert all(type(c) is float for c in v)


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_round_trip_extremes(cls):
    """Every field at the low end, then at the high end, of its range."""
    for end in (2, 3):
        vals = []
        for spec in cls.SPEC:
            kind, bound = spec[1], spec[end]
            if kind == "int":
                vals.append(int(bound))
            elif kind == "bool":
                vals.append(end == 3)
            elif kind == "float":
                vals.append(float(bound))
            else:
                vals.append((float(bound),) * 3)
        m = cls(*vals)
        assert cls.from_wire(m.to_wire()) == m


def test_a_message_is_not_read_as_another_type():
    for cls in CLASSES:
        for other in CLASSES:
            if other is not cls:
                assert kind_of(other, valid(cls).to_wire()) == "shape"


# --------------------------------------------------------------------------- fuzzing


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@HYP
@given(data=st.binary(max_size=2 * MAX_MESSAGE_BYTES))
def test_random_bytes_only_raise_wire_error(cls, data):
    try:
        m = cls.from_wire(data)
    except WireError as e:
        assert e.kind in KINDS
        if len(data) > MAX_MESSAGE_BYTES:
            assert e.kind == "size"
    else:  # vanishingly unlikely, but then it must be a proper message
        assert type(m) is cls and cls.from_wire(m.to_wire()) == m


_leaf = (
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=70)
    | st.binary(max_size=4)
)
_msgpack_values = (
    _leaf | st.lists(_leaf, max_size=4) | st.dictionaries(st.text(max_size=2), _leaf, max_size=2)
)


@HYP
@given(data=st.data())
def test_structured_garbage_only_raises_wire_error(data):
    """Right header and length, arbitrary msgpack values in some fields: this reaches the
    per-field checks, which random bytes almost never do."""
    cls = data.draw(st.sampled_from(CLASSES))
    good = wire_list(valid(cls))
    body = list(good[2:])
    for i in data.draw(st.sets(st.integers(0, len(body) - 1), min_size=1)):
        body[i] = data.draw(_msgpack_values)
    raw = pack([SCHEMA_VERSION, cls.TAG, *body])
    try:
        m = cls.from_wire(raw)
    except WireError as e:
        assert e.kind in KINDS
    else:
        assert cls.from_wire(m.to_wire()) == m


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@HYP
@given(data=st.data())
def test_corrupted_valid_message_only_raises_wire_error(cls, data):
    w = bytearray(data.draw(message_strategy(cls)).to_wire())
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(w) - 1))
        w[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(w)))
    raw = bytes(w[:cut]) if data.draw(st.booleans()) else bytes(w)
    try:
        m = cls.from_wire(raw)
    except WireError as e:
        assert e.kind in KINDS
    else:
        assert cls.from_wire(m.to_wire()) == m


# --------------------------------------------------------------------------- per-field rejects


def _with(cls: type, idx: int, value) -> bytes:
    lst = wire_list(valid(cls))
    lst[idx] = value
    return pack(lst)


@pytest.mark.parametrize("cls,idx,name", FLOAT_FIELDS, ids=_ids(FLOAT_FIELDS))
@pytest.mark.parametrize("bad", ["1.0", True, None, [1.0]], ids=repr)
def test_float_field_wrong_type(cls, idx, name, bad):
    assert kind_of(cls, _with(cls, idx, bad)) == "type"


@pytest.mark.parametrize("cls,idx,name", INT_FIELDS, ids=_ids(INT_FIELDS))
@pytest.mark.parametrize("bad", [1.0, 0.0, True, False, "1", None], ids=repr)
def test_int_field_wrong_type(cls, idx, name, bad):
    assert kind_of(cls, _with(cls, idx, bad)) == "type"


@pytest.mark.parametrize("cls,idx,name", BOOL_FIELDS, ids=_ids(BOOL_FIELDS))
@pytest.mark.parametrize("bad", [1, 0, 1.0, "true", None], ids=repr)
def test_bool_field_wrong_type(cls, idx, name, bad):
    assert kind_of(cls, _with(cls, idx, bad)) == "type"


@pytest.mark.parametrize("cls,idx,name", VEC_FIELDS, ids=_ids(VEC_FIELDS))
@pytest.mark.parametrize(
    "bad",
    [
        1.0,
        [0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0],
        ["0", 0.0, 0.0],
        [0.0, True, 0.0],
        [0.0, 0.0, None],
        "abc",
    ],
    ids=repr,
)
def test_vector_field_wrong_type(cls, idx, name, bad):
    assert kind_of(cls, _with(cls, idx, bad)) == "type"


NONFINITE = [math.nan, math.inf, -math.inf]


@pytest.mark.parametrize("cls,idx,name", FLOAT_FIELDS, ids=_ids(FLOAT_FIELDS))
@pytest.mark.parametrize("bad", NONFINITE, ids=repr)
def test_float_field_nonfinite(cls, idx, name, bad):
    assert kind_of(cls, _with(cls, idx, bad)) == "nonfinite"


@pytest.mark.parametrize("cls,idx,name", VEC_FIELDS, ids=_ids(VEC_FIELDS))
@pytest.mark.parametrize("bad", NONFINITE, ids=repr)
@pytest.mark.parametrize("component", [0, 1, 2])
def test_vector_field_nonfinite(cls, idx, name, bad, component):
    vec = [0.0, 0.0, 0.0]
    vec[component] = bad
    assert kind_of(cls, _with(cls, idx, vec)) == "nonfinite"


@pytest.mark.parametrize("cls,idx,name", NUMERIC_FIELDS, ids=_ids(NUMERIC_FIELDS))
def test_numeric_field_just_outside_range(cls, idx, name):
    _, kind, lo, hi = cls.SPEC[idx - 2]
    if kind == "int":
        below, above = int(lo) - 1, int(hi) + 1  # INT_MAX + 1 still packs (uint64)
    else:
        below, above = math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)
    for v in (below, above):
        bad = [0.0, v, 0.0] if kind == "vec3" else v
        assert kind_of(cls, _with(cls, idx, bad)) == "range", v
    for v in (lo, hi):  # the bounds themselves are valid
        good = int(v) if kind == "int" else float(v)
        cls.from_wire(_with(cls, idx, [0.0, good, 0.0] if kind == "vec3" else good))


K_IDX = 2 + [n for n, *_ in SlaveToMaster.SPEC].index("k")


@pytest.mark.parametrize(
    "k", [-1.0, -1e-300, -STIFFNESS_MAX, STIFFNESS_MAX * 1.000001, 1e300, INT_MAX], ids=repr
)
def test_stiffness_out_of_range(k):
    assert kind_of(SlaveToMaster, _with(SlaveToMaster, K_IDX, k)) == "range"


@pytest.mark.parametrize("k", [0.0, -0.0, 1.0, STIFFNESS_MAX, int(STIFFNESS_MAX)], ids=repr)
def test_stiffness_in_range(k):
    m = SlaveToMaster.from_wire(_with(SlaveToMaster, K_IDX, k))
    assert m.k == k and type(m.k) is float


@HYP
@given(
    k=st.floats(max_value=-5e-324, allow_infinity=False)
    | st.floats(min_value=STIFFNESS_MAX, exclude_min=True, allow_infinity=False)
)
def test_stiffness_out_of_range_random(k):
    assert kind_of(SlaveToMaster, _with(SlaveToMaster, K_IDX, k)) == "range"


# --------------------------------------------------------------------------- envelope rejects


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_oversized_payload(cls):
    assert kind_of(cls, b"\x00" * (MAX_MESSAGE_BYTES + 1)) == "size"
    assert kind_of(cls, b"\xff" * 10_000) == "size"
    # a structurally perfect message made big by a long string is rejected on size alone
    lst = wire_list(valid(cls))
    lst[2] = "x" * MAX_MESSAGE_BYTES
    assert kind_of(cls, pack(lst)) == "size"
    # exactly the limit is not a size reject
    assert kind_of(cls, b"\x00" * MAX_MESSAGE_BYTES) != "size"


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@pytest.mark.parametrize(
    "version",
    [0, SCHEMA_VERSION + 1, -1, 2**64 - 1, float(SCHEMA_VERSION), True, "1", None],
    ids=repr,
)
def test_wrong_schema_version(cls, version):
    lst = wire_list(valid(cls))
    lst[0] = version
    assert kind_of(cls, pack(lst)) == "version"


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@pytest.mark.parametrize("tag", [0, 4, 99, -1, "1", None], ids=repr)
def test_wrong_tag(cls, tag):
    lst = wire_list(valid(cls))
    lst[1] = tag
    assert kind_of(cls, pack(lst)) == "shape"


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_wrong_tag_of_right_type(cls):
    # the tag compared by value and type: 1.0 == 1 and True == 1 must not pass
    lst = wire_list(valid(cls))
    lst[1] = float(cls.TAG)
    assert kind_of(cls, pack(lst)) == "shape"
    if cls.TAG == 1:
        lst[1] = True
        assert kind_of(cls, pack(lst)) == "shape"
    for other in CLASSES:
        if other is not cls:
            lst[1] = other.TAG
            assert kind_of(cls, pack(lst)) == "shape"


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_wrong_array_length(cls):
    lst = wire_list(valid(cls))
    assert kind_of(cls, pack(lst[:-1])) == "shape"  # e.g. a sender without `boot`
    assert kind_of(cls, pack(lst + [0])) == "shape"
    assert kind_of(cls, pack(lst[:2])) == "shape"
    assert kind_of(cls, pack([])) == "shape"


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@pytest.mark.parametrize("obj", [1, 1.5, "abc", None, True, {}], ids=repr)
def test_not_an_array(cls, obj):
    assert kind_of(cls, pack(obj)) == "shape"


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_trailing_bytes_and_truncation_are_undecodable(cls):
    w = valid(cls).to_wire()
    assert kind_of(cls, w + b"\x00") == "undecodable"
    assert kind_of(cls, w[:-1]) == "undecodable"
    assert kind_of(cls, b"") == "undecodable"


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_map_instead_of_array(cls):
    m = valid(cls)
    as_map = {
        "v": SCHEMA_VERSION,
        "tag": cls.TAG,
        **{f.name: getattr(m, f.name) for f in fields(cls)},
    }
    assert kind_of(cls, pack(as_map)) == "shape"


# --------------------------------------------------------------------------- Inbox


def _sample(data: bytes):
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: data))


def _bad_payloads(cls: type) -> dict[str, bytes]:
    good = wire_list(valid(cls))

    def mod(i, v):
        lst = list(good)
        lst[i] = v
        return pack(lst)

    return {
        "size": b"\x00" * (MAX_MESSAGE_BYTES + 1),
        "undecodable": b"\xc1",  # the one byte msgpack never uses
        "shape": pack(good[:-1]),
        "version": mod(0, SCHEMA_VERSION + 1),
        "type": mod(2, 1.0),  # seq as a float
        "range": mod(2, -1),
        "nonfinite": mod(4, [math.nan, 0.0, 0.0]),  # a vector field
    }


def test_bad_payload_table_is_right():
    bad = _bad_payloads(MasterToSlave)
    assert set(bad) == KINDS
    for kind, data in bad.items():
        assert kind_of(MasterToSlave, data) == kind


def test_inbox_counts_rejects_and_keeps_newest_valid(caplog):
    clock = VirtualClock(1_000_000_000)
    inbox: Inbox[MasterToSlave] = Inbox(MasterToSlave, "m2s-test", clock=clock)
    heard: list = []
    inbox.listeners.append(lambda m, now: heard.append((m, now)))
    bad = _bad_payloads(MasterToSlave)
    repeats = {kind: i + 1 for i, kind in enumerate(sorted(bad))}  # 1..7 of each kind

    with caplog.at_level(logging.WARNING, logger="ammt.transport"):
        for kind, n in repeats.items():
            for _ in range(n):
                inbox.on_sample(_sample(bad[kind]))
        assert inbox.take() is None  # nothing rejected is ever stored
        assert inbox.received == 0 and heard == []
        assert inbox.rejected == Counter(repeats)

        m1 = MasterToSlave(
            seq=1,
            t_send_ns=900_000_000,
            x_m=(0.0, 0.0, 0.1),
            v_m=(0.0, 0.0, 0.0),
            f_md=1.0,
            rendering=False,
        )
        m2 = MasterToSlave(
            seq=2,
            t_send_ns=950_000_000,
            x_m=(0.0, 0.0, 0.2),
            v_m=(0.0, 0.0, 0.0),
            f_md=2.0,
            rendering=True,
            boot=7,
        )
        inbox.on_sample(_sample(m1.to_wire()))
        clock.advance_to(1_010_000_000)
        inbox.on_sample(_sample(m2.to_wire()))
        # rejects after the valid ones neither replace nor clear the newest valid message
        for data in bad.values():
            inbox.on_sample(_sample(data))
        assert inbox.take() == m2
        assert inbox.take() is None
        inbox.on_sample(_sample(m1.to_wire()))
        assert inbox.take() == m1

    assert inbox.received == 3
    assert inbox.rejected == Counter({k: n + 1 for k, n in repeats.items()})
    assert [m for m, _ in heard] == [m1, m2, m1]
    assert inbox.arrivals() == [(1_000_000_000, 1), (1_010_000_000, 2), (1_010_000_000, 1)]
    assert inbox.delays_ms().tolist() == pytest.approx([100.0, 60.0, 110.0])
    st_ = inbox.stats()
    assert st_["received"] == 3
    assert st_["rejected"] == {k: n + 1 for k, n in repeats.items()}
    assert st_["rejected_total"] == sum(repeats.values()) + len(bad)

    warned = [
        r for r in caplog.records if r.name == "ammt.transport" and r.levelno == logging.WARNING
    ]
    assert len(warned) == len(KINDS)  # one per kind, however many of each came in
    for r in warned:
        assert "m2s-test" in r.getMessage()
    kinds_warned = Counter(next(k for k in KINDS if f"({k}:" in r.getMessage()) for r in warned)
    assert kinds_warned == Counter(dict.fromkeys(KINDS, 1))


def test_inbox_counts_the_sequence_numbers_it_never_accepted():
    """`missing`: the numbers between the current incarnation's first and newest accepted
    message that never were (lost, or arrived after a newer one); a new incarnation (boot)
    starts the count over; nothing accepted yet: None."""
    inbox: Inbox[MasterToSlave] = Inbox(MasterToSlave, "m2s-test", clock=VirtualClock())
    st0 = inbox.stats()
    assert (st0["seq_first"], st0["seq_newest"], st0["missing"]) == (None, None, None)

    def send(seq: int, boot: int) -> None:
        m = dataclasses.replace(valid(MasterToSlave), seq=seq, boot=boot)
        inbox.on_sample(_sample(m.to_wire()))

    for seq in (4, 5, 7, 6, 8, 12):  # 9-11 lost; 6 arrives after 7 (no peer filter here)
        send(seq, boot=7)
    st1 = inbox.stats()
    assert inbox.received == 6  # 6 was accepted, but did not advance the newest
    assert (st1["seq_first"], st1["seq_newest"], st1["missing"]) == (4, 12, 4)
    for seq in (1, 2, 3):  # a restarted sender numbers from 1 again
        send(seq, boot=8)
    st2 = inbox.stats()
    assert (st2["seq_first"], st2["seq_newest"], st2["missing"]) == (1, 3, 0)


def test_inbox_rejects_other_message_types():
    inbox: Inbox[SlaveToMaster] = Inbox(SlaveToMaster, "s2m-test", clock=VirtualClock())
    inbox.on_sample(_sample(valid(MasterToSlave).to_wire()))
    inbox.on_sample(_sample(valid(SlaveTelemetry).to_wire()))
    assert inbox.take() is None
    assert inbox.rejected == Counter({"shape": 2})
    good = valid(SlaveToMaster)
    inbox.on_sample(_sample(good.to_wire()))
    assert inbox.take() == good
