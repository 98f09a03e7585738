"""`from_wire`'s generated fast path (`_fast_validator`) against the field-by-field checks
(`_check`): for any values, either the fast path declines (None) or it returns exactly what
the checks return, and it never accepts what the checks reject."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.wire.messages import (
    SCHEMA_VERSION,
    MasterToSlave,
    SlaveTelemetry,
    SlaveToMaster,
    WireError,
    _check,
    _fast_validator,
)

CLASSES = (MasterToSlave, SlaveToMaster, SlaveTelemetry)

scalars = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-3.0, max_value=3.0),
    st.integers(min_value=-(2**64), max_value=2**64),
    st.integers(min_value=-5, max_value=5),
    st.booleans(),
    st.none(),
    st.text(max_size=3),
)
values = st.one_of(scalars, st.lists(scalars, min_size=0, max_size=4))


def slow(spec, vals):
    """The checks' verdict: the normalised values, or the WireError's kind."""
    try:
        return tuple(_check(n, k, lo, hi, v) for (n, k, lo, hi), v in zip(spec, vals, strict=True))
    except WireError as e:
        return e.kind


def same(a, b) -> bool:
    # element-wise, types included (1.0 is not 1; True is not 1)
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return type(a) is type(b) and (
        a == b or (isinstance(a, float) and math.isnan(a) and math.isnan(b))
    )


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_fast_path_agrees_with_the_checks(cls, data) -> None:
    spec = cls.SPEC
    fast = _fast_validator(spec)
    vals = [data.draw(values) for _ in spec]
    got = fast(*vals)
    want = slow(spec, vals)
    if got is not None:
        assert not isinstance(want, str), f"fast path accepted what the checks reject ({want})"
        assert same(got, want)


def example(cls) -> list:
    """Field values a sender would encode: each of its own type, within its range."""
    pick = {"float": 0.5, "int": 1, "bool": False, "vec3": [0.0, 0.1, -0.1]}
    return [pick[kind] for _, kind, _, _ in cls.SPEC]


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_well_formed_messages_take_the_fast_path(cls) -> None:
    vals = example(cls)
    assert cls._VALIDATE(*vals) is not None
    data = msgpack.packb([SCHEMA_VERSION, cls.TAG, *vals])
    m = cls.from_wire(data)
    assert m.to_wire() == data


def test_an_int_where_a_float_is_due_still_decodes_as_a_float() -> None:
    # the fast path declines it; the checks convert it, as before
    m = MasterToSlave(3, 10, (0.01, 0.02, 0.03), (0.0, 0.0, -0.01), 1.5, True, 7)
    raw = msgpack.unpackb(m.to_wire())
    raw[6] = 2  # f_md as an int
    got = MasterToSlave.from_wire(msgpack.packb(raw))
    assert type(got.f_md) is float and got.f_md == 2.0
