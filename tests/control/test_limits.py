"""The receive-side limits (`bridge.control.limits`): ForceCommandLimit, WorkspaceLimit,
ContactForceCeiling, StiffnessLimit, ModelRateLimit and SafetyLimits.

Unit tests of each rule and counter (in range passes unchanged, each clamp triggers and is
counted, reset semantics, non-finite input), then hypothesis properties over arbitrary
sequences of finite and non-finite inputs.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from bridge.control.limits import (
    FORCE_MARGIN_N,
    ContactForceCeiling,
    ForceCommandLimit,
    ModelRateLimit,
    SafetyLimits,
    StiffnessLimit,
    WorkspaceLimit,
)
from bridge.control.params import ControlParams
from bridge.wire.messages import FORCE_MAX, POS_MAX, VEL_MAX
from bridge.wire.units import F_TARGET, MASTER_RATE_HZ, SLAVE_RATE_HZ

DT = 1.0 / SLAVE_RATE_HZ
DT_M = 1.0 / MASTER_RATE_HZ
NAN, INF = math.nan, math.inf
NONFINITE = [NAN, INF, -INF]
BAD_POSITIVE = [0.0, -1.0, NAN, INF, -INF]
LO, HI = (-0.3, -0.3, -0.1), (0.3, 0.3, 0.3)
HYP = settings(deadline=None, max_examples=300)


# --------------------------------------------------------------------------- ForceCommandLimit


def force_limit(f_limit: float = 7.0, rate: float = 30.0) -> ForceCommandLimit:
    return ForceCommandLimit(f_limit, rate)


def test_force_in_range_passes_unchanged():
    lim = force_limit()
    lim.reset(3.0)
    for f in (3.0, 3.01, 3.05, 3.0, 2.99):  # every step within 30 N/s * DT = 0.067 N
        out = lim.step(f, DT)
        assert out == f and type(out) is float
    assert lim.counts() == {"level_clamps": 0, "rate_clamps": 0, "non_finite": 0}


def test_force_bounds_themselves_pass():
    lim = force_limit(f_limit=7.0, rate=1e9)
    assert lim.step(7.0, DT) == 7.0
    assert lim.step(0.0, DT) == 0.0
    assert lim.level_clamps == 0


@pytest.mark.parametrize("f_md,want", [(30.0, 7.0), (7.000001, 7.0), (-1.0, 0.0), (-1e300, 0.0)])
def test_force_level_clamp_is_counted(f_md, want):
    lim = force_limit(rate=1e9)  # no rate limit in the way
    assert lim.step(f_md, DT) == want
    assert lim.level_clamps == 1 and lim.rate_clamps == 0


def test_forged_30_N_is_held_to_the_limit_and_ramped():
    """The attack: one m2s with f_md = 30 N while the robot presses 4 N."""
    lim = force_limit(7.0, 30.0)
    lim.reset(4.0)
    out = lim.step(30.0, DT)
    assert out == pytest.approx(4.0 + 30.0 * DT)
    assert lim.level_clamps == 1 and lim.rate_clamps == 1
    outs = [lim.step(30.0, DT) for _ in range(200)]
    assert max(outs) == 7.0 and outs[-1] == 7.0
    # 3 N at 30 N/s: 0.1 s, i.e. 45 periods at 450 Hz
    assert outs.index(7.0) + 2 == pytest.approx(0.1 / DT, abs=1)


def test_force_rate_clamp_up_and_down():
    lim = force_limit(7.0, 30.0)
    step = 30.0 * DT
    assert lim.step(5.0, DT) == pytest.approx(step)
    assert lim.rate_clamps == 1
    lim.reset(5.0)
    assert lim.step(0.0, DT) == pytest.approx(5.0 - step)
    assert lim.rate_clamps == 2 and lim.level_clamps == 0


def test_force_rate_limit_reaches_a_fixed_target_exactly():
    lim = force_limit(7.0, 30.0)
    outs = [lim.step(4.0, DT) for _ in range(100)]
    assert outs[-1] == 4.0
    assert all(b >= a for a, b in zip(outs, outs[1:], strict=False))


def test_force_zero_dt_allows_no_change():
    lim = force_limit()
    lim.reset(2.0)
    assert lim.step(5.0, 0.0) == 2.0
    assert lim.step(2.0, 0.0) == 2.0  # no change needed: not a clamp
    assert lim.rate_clamps == 1


@pytest.mark.parametrize("bad", NONFINITE, ids=repr)
def test_force_non_finite_fails_towards_zero(bad):
    lim = force_limit(7.0, 30.0)
    lim.reset(4.0)
    out = lim.step(bad, DT)
    assert out == pytest.approx(4.0 - 30.0 * DT)  # towards 0 N, rate limited
    assert lim.non_finite == 1 and lim.rate_clamps == 1 and lim.level_clamps == 0
    for _ in range(200):
        out = lim.step(bad, DT)
    assert out == 0.0 and lim.non_finite == 201


def test_force_reset_starts_from_the_measured_force():
    lim = force_limit(7.0, 30.0)
    lim.step(0.0, DT)
    lim.reset(3.5)
    assert lim.f_cmd == 3.5
    # a stale or forged f_md after a stall is approached from 3.5 N, not jumped to
    assert lim.step(6.5, DT) == pytest.approx(3.5 + 30.0 * DT)


def test_force_starts_as_after_reset_zero():
    lim = force_limit(7.0, 30.0)
    assert lim.f_cmd == 0.0
    assert lim.step(4.0, DT) == pytest.approx(30.0 * DT)


def test_force_reset_clips_into_the_level_range():
    lim = force_limit(7.0, 30.0)
    lim.reset(25.0)  # pressing harder than the limit: the command starts at the limit
    assert lim.f_cmd == 7.0 and lim.level_clamps == 1
    lim.reset(-0.02)  # sensor noise around no contact: 0 N, not counted
    assert lim.f_cmd == 0.0 and lim.level_clamps == 1


@pytest.mark.parametrize("bad", NONFINITE, ids=repr)
def test_force_reset_non_finite_starts_from_zero(bad):
    lim = force_limit()
    lim.reset(bad)
    assert lim.f_cmd == 0.0 and lim.non_finite == 1


@pytest.mark.parametrize("bad", BAD_POSITIVE, ids=repr)
def test_force_constructor_validates(bad):
    with pytest.raises(ValueError, match="f_limit"):
        ForceCommandLimit(bad, 30.0)
    with pytest.raises(ValueError, match="rate_N_per_s"):
        ForceCommandLimit(7.0, bad)


@pytest.mark.parametrize("dt", [-DT, NAN, INF, -INF], ids=repr)
def test_force_bad_dt_raises_and_changes_nothing(dt):
    lim = force_limit()
    lim.reset(2.0)
    with pytest.raises(ValueError, match="dt"):
        lim.step(3.0, dt)
    assert lim.f_cmd == 2.0 and lim.counts() == dict.fromkeys(lim.counts(), 0)


# --------------------------------------------------------------------------- WorkspaceLimit


def workspace(v_max: float = 0.25, start: tuple[float, float, float] | None = (0.0, 0.0, 0.02)):
    lim = WorkspaceLimit(LO, HI, v_max)
    if start is not None:
        lim.reset(start)
    return lim


def test_workspace_in_range_passes_unchanged():
    lim = workspace()
    p = (0.0, 0.0, 0.02)
    for _ in range(5):
        p = (p[0] + 1e-4, p[1] - 1e-4, p[2] - 2e-5)  # 0.14 mm per period, reach 0.56 mm
        out = lim.step(p, DT)
        assert out == p and out is p
    assert lim.counts() == {"box_clamps": 0, "speed_clamps": 0, "non_finite": 0}


def test_workspace_box_bounds_themselves_pass():
    lim = workspace(v_max=1e9)
    for p in (LO, HI, (LO[0], HI[1], LO[2])):
        assert lim.step(p, DT) == p
    assert lim.box_clamps == 0


def test_workspace_box_clamp_is_counted():
    lim = workspace(v_max=1e9)
    assert lim.step((1.0, -0.5, -0.2), DT) == (0.3, -0.3, -0.1)
    assert lim.box_clamps == 1 and lim.speed_clamps == 0
    assert lim.step((0.0, 0.0, 5.0), DT) == (0.0, 0.0, 0.3)
    assert lim.box_clamps == 2


def test_workspace_speed_clamp_keeps_direction():
    lim = workspace(v_max=0.25, start=(0.0, 0.0, 0.0))
    target = (0.03, 0.0, -0.04)  # 50 mm away, 3-4-5
    out = lim.step(target, DT)
    reach = 0.25 * DT
    assert math.dist(out, (0.0, 0.0, 0.0)) <= reach
    assert math.dist(out, (0.0, 0.0, 0.0)) == pytest.approx(reach, rel=1e-9)
    assert out[0] / out[2] == pytest.approx(0.03 / -0.04) and out[1] == 0.0
    assert lim.speed_clamps == 1 and lim.box_clamps == 0


def test_forged_80_mm_sideways_moves_at_v_max():
    """The attack: positions 80 mm sideways and 12.7 mm into the object, at once."""
    lim = workspace(start=(0.0, 0.0, 0.0))
    forged = (0.08, 0.0, -0.0127)
    outs = []
    prev = (0.0, 0.0, 0.0)
    for _ in range(int(0.5 / DT)):
        out = lim.step(forged, DT)
        assert math.dist(out, prev) <= 0.25 * DT
        outs.append(out)
        prev = out
    n = math.dist(forged, (0.0, 0.0, 0.0)) / (0.25 * DT)
    assert outs[math.ceil(n)] == forged  # arrives after the distance at v_max, not before
    assert outs[math.floor(n) - 1] != forged


def test_workspace_reaches_a_fixed_target_exactly():
    lim = workspace(start=(0.0, 0.0, 0.0))
    target = (0.1, -0.05, 0.2)
    for _ in range(int(1.0 / DT)):
        out = lim.step(target, DT)
    assert out == target


def test_workspace_zero_dt_allows_no_move():
    lim = workspace(start=(0.0, 0.0, 0.0))
    assert lim.step((0.01, 0.0, 0.0), 0.0) == (0.0, 0.0, 0.0)
    assert lim.step((0.0, 0.0, 0.0), 0.0) == (0.0, 0.0, 0.0)
    assert lim.speed_clamps == 1


@pytest.mark.parametrize("bad", NONFINITE, ids=repr)
@pytest.mark.parametrize("component", [0, 1, 2])
def test_workspace_non_finite_holds_the_previous_command(bad, component):
    lim = workspace(start=(0.0, 0.0, 0.0))
    first = lim.step((0.0001, 0.0, 0.0), DT)
    x = [0.05, 0.05, 0.05]
    x[component] = bad
    assert lim.step((x[0], x[1], x[2]), DT) == first
    assert lim.non_finite == 1 and lim.box_clamps == 0 and lim.speed_clamps == 0
    assert lim.x_cmd == first


def test_workspace_step_before_reset_raises():
    lim = workspace(start=None)
    with pytest.raises(RuntimeError, match="reset"):
        lim.step((0.0, 0.0, 0.0), DT)


def test_workspace_reset_starts_from_the_robot():
    lim = workspace(start=(0.0, 0.0, 0.0))
    lim.step((0.0001, 0.0, 0.0), DT)
    lim.reset((0.1, 0.1, 0.1))
    assert lim.x_cmd == (0.1, 0.1, 0.1)
    out = lim.step((0.0, 0.0, 0.0), DT)
    assert math.dist(out, (0.1, 0.1, 0.1)) <= 0.25 * DT


@pytest.mark.parametrize("bad", NONFINITE, ids=repr)
def test_workspace_reset_must_be_finite(bad):
    lim = workspace(start=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="p_measured"):
        lim.reset((0.0, bad, 0.0))
    assert lim.x_cmd == (0.0, 0.0, 0.0)


def test_workspace_reset_outside_the_box_moves_back_at_v_max():
    """Defined behaviour: the command is not jumped into the box; it moves back towards it
    at most at v_max, never further out on any axis, and stays inside once in."""
    start = (0.5, 0.0, -0.2)  # 0.2 m beyond +x, 0.1 m below
    lim = workspace(start=start)
    assert not lim.inside(start)
    prev = start
    target = (0.0, 0.0, 0.0)
    entered_at = None
    for i in range(int(3.0 / DT)):  # 0.54 m at 0.25 m/s: 2.2 s
        out = lim.step(target, DT)
        assert math.dist(out, prev) <= 0.25 * DT
        assert out[0] <= prev[0] and out[2] >= prev[2]  # never further out
        if entered_at is None and lim.inside(out):
            entered_at = i
        if entered_at is not None:
            assert lim.inside(out)
        prev = out
    assert out == target
    # the box is entered after about the distance to it at v_max along the straight line
    assert entered_at is not None and entered_at * 0.25 * DT >= 0.2


def test_workspace_reset_outside_and_target_outside_too():
    lim = workspace(start=(0.5, 0.0, 0.0))
    for _ in range(int(2.0 / DT)):
        out = lim.step((0.9, 0.0, 0.0), DT)  # clamped to the wall at 0.3
    assert out == (0.3, 0.0, 0.0) and lim.box_clamps > 0


@pytest.mark.parametrize(
    "lo,hi", [((0, 0, 0), (0, 1, 1)), ((0, 0, 1), (1, 1, 0)), ((0, NAN, 0), (1, 1, 1))]
)
def test_workspace_box_validates(lo, hi):
    with pytest.raises(ValueError):
        WorkspaceLimit(lo, hi, 0.25)


@pytest.mark.parametrize("bad", BAD_POSITIVE, ids=repr)
def test_workspace_v_max_validates(bad):
    with pytest.raises(ValueError, match="v_max"):
        WorkspaceLimit(LO, HI, bad)


def test_workspace_box_must_be_three_numbers():
    with pytest.raises(ValueError, match="lo"):
        WorkspaceLimit((0.0, 0.0), HI, 0.25)  # type: ignore[arg-type]


@pytest.mark.parametrize("dt", [-DT, NAN, INF], ids=repr)
def test_workspace_bad_dt_raises(dt):
    lim = workspace()
    with pytest.raises(ValueError, match="dt"):
        lim.step((0.0, 0.0, 0.0), dt)


# ------------------------------------------------------------------------ ContactForceCeiling

UP = (0.0, 0.0, 1.0)


def test_ceiling_below_the_limit_passes_unchanged():
    c = ContactForceCeiling(7.0, UP)
    cmd = (0.01, 0.02, -0.05)
    assert c.step(cmd, (0.0, 0.0, 0.0), 7.0) is cmd  # at the limit: still unchanged
    assert c.clamps == 0


def test_ceiling_above_the_limit_holds_the_depth_keeps_the_tangent():
    c = ContactForceCeiling(7.0, UP)
    p_s = (0.001, 0.0, -0.004)
    assert c.step((0.01, 0.02, -0.05), p_s, 7.5) == (0.01, 0.02, -0.004)
    assert c.clamps == 1
    out = (0.0, 0.0, 0.003)  # out of the object: a release goes through
    assert c.step(out, p_s, 30.0) is out
    assert c.clamps == 1


def test_ceiling_along_a_tilted_normal():
    n = (0.0, math.sqrt(0.5), math.sqrt(0.5))
    c = ContactForceCeiling(7.0, n)
    p_s = (0.0, 0.0, 0.0)
    got = c.step((0.01, -0.02, 0.0), p_s, 9.0)  # 0.014 m deep along n
    assert abs(sum(g * k for g, k in zip(got, n, strict=True))) < 1e-15
    assert got[0] == 0.01  # the part across the normal is kept
    assert got[1] - got[2] == pytest.approx(-0.02)


@pytest.mark.parametrize("bad", NONFINITE)
def test_ceiling_non_finite_force_holds_the_depth(bad):
    c = ContactForceCeiling(7.0, UP)
    assert c.step((0.0, 0.0, -0.05), (0.0, 0.0, -0.004), bad)[2] == -0.004


def test_ceiling_non_finite_command_holds_the_robot():
    c = ContactForceCeiling(7.0, UP)
    p_s = (0.0, 0.0, -0.004)
    assert c.step((NAN, 0.0, -0.05), p_s, 8.0) is p_s


@pytest.mark.parametrize(
    "f_max, normal", [(0.0, UP), (NAN, UP), (7.0, (0.0, 0.0, 2.0)), (7.0, (0.0, 0.0, NAN))]
)
def test_ceiling_validates(f_max, normal):
    with pytest.raises(ValueError):
        ContactForceCeiling(f_max, normal)


unit = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
    lambda v: math.hypot(*v) > 0.1
)
finite_pt = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))


@HYP
@given(v=unit, cmd=finite_pt, p_s=finite_pt, f_e=st.floats(allow_nan=True))
@example(v=(0.0, 0.0, 1.0), cmd=(0.0, 0.0, 0.0), p_s=(0.0, 0.0, 1.0), f_e=-math.inf)
def test_ceiling_property_never_deeper_above_the_limit(v, cmd, p_s, f_e):
    r = math.hypot(*v)
    n = (v[0] / r, v[1] / r, v[2] / r)
    c = ContactForceCeiling(7.0, n)
    out = c.step(cmd, p_s, f_e)
    if -math.inf < f_e <= 7.0:  # -inf and NaN are no reading: treated as over the limit
        assert out is cmd
        return
    depth = sum((o - p) * k for o, p, k in zip(out, p_s, n, strict=True))
    if n.count(0.0) == 2:  # along a world axis: exactly
        assert depth >= 0.0
    assert depth >= -1e-12
    # it moved along the normal only: the part across it is the command's
    delta = [o - x for o, x in zip(out, cmd, strict=True)]
    along = sum(d * k for d, k in zip(delta, n, strict=True))
    assert max(abs(d - along * k) for d, k in zip(delta, n, strict=True)) < 1e-12


# --------------------------------------------------------------------------- StiffnessLimit


def test_stiffness_in_range_passes_unchanged():
    lim = StiffnessLimit(10.0, 1e5)
    for k in (10.0, 300.0, 2449.704526392689, 1e5):
        assert lim.apply(k) == k
    assert lim.counts() == {"clamps": 0, "ignored": 0}


@pytest.mark.parametrize(
    "k,want", [(1e7, 1e5), (1e5 * (1 + 1e-15), 1e5), (5.0, 10.0), (1e-300, 10.0)]
)
def test_stiffness_clamp_is_counted(k, want):
    lim = StiffnessLimit(10.0, 1e5)
    assert lim.apply(k) == want
    assert lim.clamps == 1 and lim.ignored == 0


@pytest.mark.parametrize("k", [0.0, -0.0, -300.0, NAN, INF, -INF], ids=repr)
def test_stiffness_nonsense_is_ignored(k):
    lim = StiffnessLimit(10.0, 1e5)
    assert lim.apply(k) is None
    assert lim.ignored == 1 and lim.clamps == 0


def test_stiffness_from_control_params():
    p = ControlParams()
    lim = StiffnessLimit(p.k_min, p.k_max)
    assert lim.apply(1e7) == p.k_max


@pytest.mark.parametrize("lo,hi", [(0.0, 1e5), (-1.0, 1e5), (10.0, NAN), (1e5, 10.0), (10, INF)])
def test_stiffness_validates(lo, hi):
    with pytest.raises(ValueError):
        StiffnessLimit(lo, hi)


def test_stiffness_equal_bounds_allowed():
    assert StiffnessLimit(300.0, 300.0).apply(1.0) == 300.0


# --------------------------------------------------------------------------- ModelRateLimit


def test_model_rate_in_range_passes_unchanged():
    lim = ModelRateLimit(400.0)
    f = 0.0
    for _ in range(100):
        f += 0.05  # 200 N/s
        assert lim.step(f, DT_M) == f
    assert lim.counts() == {"clamps": 0, "non_finite": 0}


def test_model_rate_forged_stiffness_step_is_spread():
    """The attack: k = 1e7 steps the model force to the master's 20 N cap in one sample."""
    lim = ModelRateLimit(400.0)
    out = lim.step(20.0, DT_M)
    assert out == pytest.approx(400.0 * DT_M) and lim.clamps == 1
    outs = [lim.step(20.0, DT_M) for _ in range(400)]
    assert outs[-1] == 20.0
    assert outs.index(20.0) + 2 == pytest.approx(20.0 / 400.0 / DT_M, abs=1)


def test_model_rate_limits_down_too_and_reset():
    lim = ModelRateLimit(400.0)
    lim.reset(4.0)
    assert lim.step(0.0, DT_M) == pytest.approx(4.0 - 0.1)
    assert lim.clamps == 1
    lim.reset(1.5)
    assert lim.f == 1.5 and lim.step(1.5, DT_M) == 1.5


@pytest.mark.parametrize("bad", NONFINITE, ids=repr)
def test_model_rate_non_finite_fails_towards_zero(bad):
    lim = ModelRateLimit(400.0)
    lim.reset(4.0)
    assert lim.step(bad, DT_M) == pytest.approx(3.9)
    assert lim.non_finite == 1
    lim.reset(bad)
    assert lim.f == 0.0 and lim.non_finite == 2


def test_model_rate_does_not_act_on_the_fmu_scheme():
    """With FMU (10 N/s) before it, the model rate limit (default 400 N/s) never clamps."""
    from bridge.control.force_models import rate_limit

    p = ControlParams()
    lim = SafetyLimits().model_rate_limit()
    f = 0.0
    for target in [20.0] * 4000 + [0.0] * 4000:
        f = rate_limit(f, target, p.fmu_rate_N_per_s * DT_M)
        assert lim.step(f, DT_M) == f
    assert lim.clamps == 0


@pytest.mark.parametrize("bad", BAD_POSITIVE, ids=repr)
def test_model_rate_validates(bad):
    with pytest.raises(ValueError, match="rate_N_per_s"):
        ModelRateLimit(bad)


# --------------------------------------------------------------------------- SafetyLimits


def test_safety_defaults():
    s = SafetyLimits()
    assert s.f_limit == F_TARGET + FORCE_MARGIN_N == 7.0
    assert 20.0 <= s.force_rate_N_per_s <= 50.0
    assert s.box_lo == (-0.3, -0.3, -0.1) and s.box_hi == (0.3, 0.3, 0.3)
    assert s.v_max == 0.25
    assert s.model_rate_N_per_s > 10 * ControlParams().fmu_rate_N_per_s
    assert s == SafetyLimits.from_task(F_TARGET)


def test_safety_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        SafetyLimits().f_limit = 30.0  # type: ignore[misc]


def test_safety_from_task():
    s = SafetyLimits.from_task(10.0, centre=(0.5, 0.0, 0.2))
    assert s.f_limit == 13.0
    assert s.box_lo == pytest.approx((0.2, -0.3, 0.1)) and s.box_hi == pytest.approx(
        (0.8, 0.3, 0.5)
    )


@pytest.mark.parametrize(
    "normal,lo,hi",
    [
        ((0, 0, -1), (-0.3, -0.3, -0.3), (0.3, 0.3, 0.1)),
        ((1, 0, 0), (-0.1, -0.3, -0.3), (0.3, 0.3, 0.3)),
        ((0, -2.0, 0), (-0.3, -0.3, -0.3), (0.3, 0.1, 0.3)),
    ],
)
def test_safety_from_task_along_other_axes(normal, lo, hi):
    s = SafetyLimits.from_task(F_TARGET, normal=normal)
    assert s.box_lo == pytest.approx(lo) and s.box_hi == pytest.approx(hi)


def test_safety_from_task_needs_an_axis_normal():
    with pytest.raises(ValueError, match="world axis"):
        SafetyLimits.from_task(F_TARGET, normal=(0.0, 0.6, 0.8))
    with pytest.raises(ValueError, match="world axis"):
        SafetyLimits.from_task(F_TARGET, normal=(0.0, 0.0, 0.0))


def test_safety_builds_the_limits():
    s = SafetyLimits()
    f = s.force_command_limit()
    assert (f.f_limit, f.rate_N_per_s) == (s.f_limit, s.force_rate_N_per_s)
    w = s.workspace_limit()
    assert (w.lo, w.hi, w.v_max, w.x_cmd) == (s.box_lo, s.box_hi, s.v_max, None)
    assert s.model_rate_limit().rate_N_per_s == s.model_rate_N_per_s
    c = s.contact_force_ceiling(UP)
    assert (c.f_max, c.normal) == (s.f_limit, UP)


@pytest.mark.parametrize(
    "kw",
    [
        {"f_limit": 0.0},
        {"f_limit": NAN},
        {"f_limit": FORCE_MAX + 1},
        {"force_rate_N_per_s": -1.0},
        {"v_max": INF},
        {"v_max": VEL_MAX * 2},
        {"model_rate_N_per_s": 0.0},
        {"box_lo": (0.0, 0.0, 0.3)},  # lo == hi on z
        {"box_hi": (0.3, 0.3, NAN)},
        {"box_lo": (-POS_MAX * 2, -0.3, -0.1)},
        {"box_hi": (0.3, 0.3)},
    ],
    ids=repr,
)
def test_safety_validates(kw):
    with pytest.raises(ValueError):
        SafetyLimits(**kw)


@pytest.mark.parametrize(
    "kw", [{"f_target": 0.0}, {"margin_N": -1.0}, {"lateral": 0.0}, {"below": NAN}]
)
def test_safety_from_task_validates(kw):
    args = {"f_target": F_TARGET, **kw}
    with pytest.raises(ValueError):
        SafetyLimits.from_task(**args)


# --------------------------------------------------------------------------- properties

anything = st.floats(allow_nan=True, allow_infinity=True)
finite = st.floats(allow_nan=False, allow_infinity=False)
dts = st.floats(0.0, 0.1)


@HYP
@given(
    f_limit=st.floats(0.01, 1000.0),
    rate=st.floats(0.01, 1e4),
    start=anything,
    steps=st.lists(st.tuples(anything | st.floats(-10, 20), dts), max_size=60),
)
def test_force_property_level_and_rate(f_limit, rate, start, steps):
    lim = ForceCommandLimit(f_limit, rate)
    lim.reset(start)
    prev = lim.f_cmd
    assert 0.0 <= prev <= f_limit
    for f_md, dt in steps:
        out = lim.step(f_md, dt)
        assert 0.0 <= out <= f_limit
        assert abs(out - prev) <= rate * dt
        if math.isfinite(f_md) and 0.0 <= f_md <= f_limit and abs(f_md - prev) <= rate * dt:
            assert out == f_md
        prev = out
    assert lim.non_finite == (not math.isfinite(start)) + sum(
        not math.isfinite(f) for f, _ in steps
    )


coord = st.floats(-0.5, 0.5)
inside_pt = st.tuples(st.floats(LO[0], HI[0]), st.floats(LO[1], HI[1]), st.floats(LO[2], HI[2]))
any_pt = st.tuples(anything | coord, anything | coord, anything | coord)


def _violation(lim: WorkspaceLimit, p: tuple[float, float, float]) -> list[float]:
    return [max(0.0, lim.lo[i] - p[i], p[i] - lim.hi[i]) for i in range(3)]


@HYP
@given(
    v_max=st.floats(0.001, 10.0),
    start=inside_pt,
    steps=st.lists(st.tuples(any_pt, dts), max_size=60),
)
def test_workspace_property_inside_and_speed(v_max, start, steps):
    lim = WorkspaceLimit(LO, HI, v_max)
    lim.reset(start)
    prev = start
    for x_sd, dt in steps:
        out = lim.step(x_sd, dt)
        assert lim.inside(out)
        assert math.dist(out, prev) <= v_max * dt
        if all(math.isfinite(c) for c in x_sd) and lim.inside(x_sd):
            if math.dist(x_sd, prev) <= v_max * dt:
                assert out == x_sd
        prev = out


@HYP
@given(
    v_max=st.floats(0.001, 10.0),
    start=st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-3, 3)),
    steps=st.lists(st.tuples(any_pt, dts), max_size=60),
)
def test_workspace_property_from_outside(v_max, start, steps):
    """From any reset point: never faster than v_max, no axis moves further outside the
    box, and once inside the output stays inside."""
    lim = WorkspaceLimit(LO, HI, v_max)
    lim.reset(start)
    prev = start
    was_inside = lim.inside(start)
    for x_sd, dt in steps:
        out = lim.step(x_sd, dt)
        assert math.dist(out, prev) <= v_max * dt
        assert all(a <= b for a, b in zip(_violation(lim, out), _violation(lim, prev), strict=True))
        if was_inside:
            assert lim.inside(out)
        was_inside = lim.inside(out)
        prev = out


@HYP
@given(
    v_max=st.floats(0.01, 1.0),
    start=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)),
    target=any_pt.filter(lambda p: all(math.isfinite(c) for c in p)),
)
def test_workspace_property_arrives_back_in_the_box(v_max, start, target):
    """A fixed target is reached (clipped into the box) after the distance at v_max."""
    lim = WorkspaceLimit(LO, HI, v_max)
    lim.reset(start)
    goal = lim.clip(target)
    n = math.ceil(math.dist(goal, start) / (v_max * DT)) + 1
    for _ in range(n):
        out = lim.step(target, DT)
    assert out == goal


@HYP
@given(
    rate=st.floats(0.01, 1e5),
    start=anything,
    steps=st.lists(st.tuples(anything, st.floats(0.0, 0.01)), max_size=60),
)
def test_model_rate_property(rate, start, steps):
    lim = ModelRateLimit(rate)
    lim.reset(start)
    prev = lim.f
    for f, dt in steps:
        out = lim.step(f, dt)
        assert math.isfinite(out)
        assert abs(out - prev) <= rate * dt
        prev = out


@HYP
@given(k=anything)
def test_stiffness_property(k):
    lim = StiffnessLimit(10.0, 1e5)
    out = lim.apply(k)
    if math.isfinite(k) and k > 0:
        assert out is not None and 10.0 <= out <= 1e5
        assert (out == k) == (lim.clamps == 0)
    else:
        assert out is None and lim.ignored == 1


@HYP
@given(x=st.lists(finite, min_size=3, max_size=3), dt=dts)
def test_workspace_property_never_non_finite(x, dt):
    lim = WorkspaceLimit(LO, HI, 0.25)
    lim.reset((0.0, 0.0, 0.0))
    out = lim.step((x[0], x[1], x[2]), dt)
    assert all(math.isfinite(c) for c in out) and lim.inside(out)
