"""The coordinate along the contact normal: `along` and its bound form `along_fn`, the fast
path the control loops and the simulator take for the tasks' normal +z."""

from __future__ import annotations

import math
import struct
from functools import partial
from operator import itemgetter

from hypothesis import assume, given, settings
from hypothesis import strategies as st

from bridge.control.params import ControlParams, along, along_fn

FINITE = st.floats(allow_nan=False, allow_infinity=False)  # -0.0, subnormals, 1e308 included
VEC = st.tuples(FINITE, FINITE, FINITE)
AXES = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)]
COMPONENT = st.floats(min_value=-1.0, max_value=1.0)
NORMAL = st.tuples(COMPONENT, COMPONENT, COMPONENT).filter(lambda v: math.hypot(*v) > 1e-3)

PROPERTY = settings(max_examples=500, deadline=None)


def bits(x: float) -> bytes:
    return struct.pack("<d", x)


@PROPERTY
@given(p=VEC, n=st.sampled_from(AXES))
def test_along_an_axis_is_the_dot_product_without_the_products(p, n):
    fast, general = along_fn(n)(p), along(n, p)
    assert fast == general
    axis = n.index(1.0)
    if p[axis] != 0.0:
        assert bits(fast) == bits(general)  # the same float, bit for bit
    else:
        assert bits(fast) == bits(p[axis])  # a zero keeps its sign


@PROPERTY
@given(p=VEC, n=NORMAL)
def test_along_any_other_normal_is_along_itself(p, n):
    n = ControlParams(normal=n).normal  # normalised, as the controllers get it
    assume(n not in AXES)
    fast, general = along_fn(n)(p), along(n, p)
    assert bits(fast) == bits(general) or (math.isnan(fast) and math.isnan(general))


def test_the_default_normal_takes_the_fast_path():
    assert ControlParams().normal == (0.0, 0.0, 1.0)
    assert isinstance(along_fn(ControlParams().normal), itemgetter)
    assert isinstance(along_fn(ControlParams(normal=(0.0, 0.6, 0.8)).normal), partial)
    # written with a -0.0, the +z normal is still +z
    assert along_fn((-0.0, 0.0, 1.0))((5.0, 6.0, 7.0)) == 7.0


def test_along_an_axis_ignores_what_is_off_the_axis():
    # the dot product would be NaN (0 * inf); the coordinate itself is still there
    assert math.isnan(along((0.0, 0.0, 1.0), (math.inf, 0.0, 0.5)))
    assert along_fn((0.0, 0.0, 1.0))((math.inf, math.nan, 0.5)) == 0.5
    assert math.isnan(along_fn((0.0, 0.0, 1.0))((0.0, 0.0, math.nan)))
