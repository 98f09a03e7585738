"""IntRing: the last N integers at constant memory."""

from hypothesis import given
from hypothesis import strategies as st

from bridge.wire.ring import IntRing


@given(st.integers(1, 20), st.lists(st.integers(-(2**62), 2**62), max_size=100), st.integers(0, 30))
def test_ring_keeps_the_last_values_in_order(size, values, n):
    r = IntRing(size)
    for v in values:
        r.append(v)
    kept = values[-size:]
    assert list(r) == kept and len(r) == len(kept)
    assert r.last(n).tolist() == (kept[-n:] if n else [])
    if kept:
        assert r[-1] == kept[-1] and r[0] == kept[0]


@given(
    st.integers(1, 20),
    st.lists(st.lists(st.integers(-(2**62), 2**62), max_size=40), max_size=8),
)
def test_extend_is_append_of_each(size, batches):
    by_append, by_extend = IntRing(size), IntRing(size)
    for batch in batches:
        for v in batch:
            by_append.append(v)
        by_extend.extend(batch)
        assert list(by_extend) == list(by_append) and len(by_extend) == len(by_append)
