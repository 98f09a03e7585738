"""The FRI command guard (`devices.fri.guard`): joint position and velocity limits, pure.

Unit tests of each rule and counter, then hypothesis properties over arbitrary finite input.
The velocity bound is checked exactly (`<=`, no tolerance): the guard promises it in floating
point.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from devices.fri.driver import FRIRobot
from devices.fri.guard import IIWA7_LIMITS, IIWA14_LIMITS, CommandGuard, JointLimits
from devices.fri.kinematics import HOME, IIWA7, IIWA14

DT = 0.001  # s, FRI's 1 ms send period
LO = np.array(IIWA14_LIMITS.q_min)
HI = np.array(IIWA14_LIMITS.q_max)
QD = np.array(IIWA14_LIMITS.qd_max)


def no_clamps(g: CommandGuard) -> bool:
    return g.counts() == {"position_clamps": 0, "velocity_clamps": 0, "non_finite_holds": 0}


# ------------------------------------------------------------------------------ limits


def test_default_limits_are_the_kinematics_data_sheet_values():
    for limits, model in ((IIWA14_LIMITS, IIWA14), (IIWA7_LIMITS, IIWA7)):
        assert limits.q_min == tuple(model.q_min)
        assert limits.q_max == tuple(model.q_max)
        assert limits.qd_max == tuple(model.qd_max)
        assert limits == JointLimits.from_model(model.name)
        assert limits.n_joints == 7
    assert IIWA14_LIMITS.q_max[6] == pytest.approx(math.radians(175.0))
    assert IIWA14_LIMITS.qd_max[3] == pytest.approx(math.radians(75.0))
    assert IIWA7_LIMITS.qd_max[6] == pytest.approx(math.radians(180.0))
    assert CommandGuard().limits == IIWA14_LIMITS


def test_the_driver_uses_the_guard_with_its_limits():
    assert FRIRobot().guard.limits == IIWA14_LIMITS
    assert FRIRobot(model="iiwa7").guard.limits == IIWA7_LIMITS
    lo, hi, qd = HOME - 0.1, HOME + 0.1, np.full(7, 0.5)
    robot = FRIRobot(q_min=lo, q_max=hi, qd_max=qd)
    assert robot.guard.limits == JointLimits(tuple(lo), tuple(hi), tuple(qd))
    np.testing.assert_array_equal(robot.guard.lower, lo)
    np.testing.assert_array_equal(robot.guard.upper, hi)


@pytest.mark.parametrize(
    "q_min,q_max,qd_max",
    [
        ((0.0, 0.0), (1.0,), (1.0, 1.0)),  # lengths differ
        ((), (), ()),  # no joints
        ((1.0,), (0.0,), (1.0,)),  # q_min > q_max
        ((0.0,), (1.0,), (0.0,)),  # qd_max not > 0
        ((0.0,), (1.0,), (-1.0,)),
        ((math.nan,), (1.0,), (1.0,)),
        ((0.0,), (math.inf,), (1.0,)),
        ((0.0,), (1.0,), (math.nan,)),
    ],
)
def test_bad_limits_raise(q_min, q_max, qd_max):
    with pytest.raises(ValueError):
        JointLimits(q_min, q_max, qd_max)


def test_limits_are_frozen_floats():
    lim = JointLimits((0, -1), (1, 1), (2, 3))
    assert lim.q_min == (0.0, -1.0) and all(type(x) is float for x in lim.q_min)
    with pytest.raises(AttributeError):
        lim.q_min = (0.0, 0.0)  # type: ignore[misc]


def test_bad_guard_arguments_raise():
    with pytest.raises(ValueError):
        CommandGuard(margin=-0.01)
    with pytest.raises(ValueError):
        CommandGuard(margin=math.nan)
    with pytest.raises(ValueError):
        CommandGuard(margin=(0.1, 0.1))  # neither one nor 7 values
    with pytest.raises(ValueError, match="no room"):
        CommandGuard(margin=2.5)  # more than half of A2's 240 deg range
    with pytest.raises(ValueError):
        FRIRobot(q_min=HOME + 0.1, q_max=HOME - 0.1)  # the driver's limits go through it
    with pytest.raises(ValueError):
        FRIRobot(qd_max=[0.0] * 7)


# ------------------------------------------------------------------------------ apply


def test_in_range_commands_pass_through_unchanged():
    g = CommandGuard()
    prev = HOME.copy()
    desired = HOME + 0.5 * QD * DT * np.array([1, -1, 0.3, -0.7, 1, 0, -1])
    out = g.apply(prev, desired, DT)
    assert out.dtype == np.float64 and out.shape == (7,)
    assert np.array_equal(out, desired)  # exactly, not approximately
    assert out is not desired and out is not prev
    assert no_clamps(g)
    # lists work as well
    desired = list(HOME + 0.99 * QD * DT)
    assert g.apply(list(HOME), desired, DT).tolist() == desired
    assert no_clamps(g)
    assert np.array_equal(g.apply(HOME, HOME, DT), HOME)  # standing still


def test_the_input_arrays_are_not_modified():
    g = CommandGuard()
    prev, desired = HOME.copy(), HOME + 1.0
    out = g.apply(prev, desired, DT)
    out += 1.0
    assert np.array_equal(prev, HOME) and np.array_equal(desired, HOME + 1.0)


@pytest.mark.parametrize("side", [+1.0, -1.0])
def test_the_position_limit_clamps_and_is_counted(side):
    g = CommandGuard()
    limit = HI if side > 0 else LO
    prev = limit - side * 1e-4  # just inside
    desired = prev.copy()
    desired[2] = limit[2] + side * 0.5  # A3 far beyond its limit
    out = g.apply(prev, desired, DT)
    expected = prev.copy()
    expected[2] = limit[2]
    assert np.array_equal(out, expected)
    assert g.counts() == {"position_clamps": 1, "velocity_clamps": 0, "non_finite_holds": 0}


def test_a_margin_keeps_commands_inside_the_limits():
    margin = math.radians(5.0)
    g = CommandGuard(margin=margin)
    np.testing.assert_allclose(g.lower, LO + margin, rtol=0, atol=1e-15)
    np.testing.assert_allclose(g.upper, HI - margin, rtol=0, atol=1e-15)
    assert g.margin == (margin,) * 7
    prev = g.upper.copy()
    out = g.apply(prev, HI, DT)  # the hardware limit is beyond the margin
    assert np.array_equal(out, g.upper)
    assert g.position_clamps == 1
    per_joint = CommandGuard(margin=[0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.2])
    assert per_joint.upper[1] == pytest.approx(HI[1] - 0.1)
    assert per_joint.lower[6] == pytest.approx(LO[6] + 0.2)
    assert per_joint.upper[0] == HI[0]


def test_the_velocity_limit_scales_the_whole_step_and_is_counted():
    g = CommandGuard()
    prev = HOME.copy()
    direction = np.array([1.0, 0.5, -0.25, 0.0, 0.1, -1.0, 0.3])
    desired = prev + 0.2 * direction  # 0.2 rad on A1: far more than one step
    out = g.apply(prev, desired, DT)
    dq = out - prev
    step = QD * DT
    assert np.all(np.abs(dq) <= step)
    ratio = np.abs(dq) / step
    assert np.isclose(ratio.max(), 1.0, rtol=1e-12)  # the fastest joint at its limit
    np.testing.assert_allclose(
        dq / np.linalg.norm(dq), direction / np.linalg.norm(direction), rtol=0, atol=1e-12
    )  # same joint-space direction
    assert g.counts() == {"position_clamps": 0, "velocity_clamps": 1, "non_finite_holds": 0}


def test_both_limits_in_one_call_count_once_each_per_call():
    g = CommandGuard()
    out = g.apply(HOME, HI + 1.0, DT)  # every joint beyond its limit and out of reach
    assert np.all(np.abs(out - HOME) <= QD * DT)
    assert g.counts() == {"position_clamps": 1, "velocity_clamps": 1, "non_finite_holds": 0}
    g.apply(out, HI + 1.0, DT)
    assert g.counts() == {"position_clamps": 2, "velocity_clamps": 2, "non_finite_holds": 0}
    g.reset_counts()
    assert no_clamps(g)


@pytest.mark.parametrize("dt", [0.001, 0.005, 0.0123])
def test_velocity_limiting_converges_to_the_target_step_by_step(dt):
    g = CommandGuard()
    target = HOME + np.array([0.3, -0.2, 0.25, 0.4, -0.5, 0.35, -0.6])
    step = g.max_step(dt)
    need = int(math.ceil(float(np.max(np.abs(target - HOME) / step))))
    q = HOME.copy()
    path = [q]
    for _ in range(need + 5):
        q_next = g.apply(q, target, dt)
        assert np.all(np.abs(q_next - q) <= step)  # never beyond the limit, exactly
        assert np.all(q_next >= LO) and np.all(q_next <= HI)
        q = q_next
        path.append(q)
    assert np.array_equal(q, target)  # arrived exactly, and stays there
    arrived = next(i for i, p in enumerate(path) if np.array_equal(p, target))
    assert need - 1 <= arrived <= need + 1
    assert g.velocity_clamps == arrived - 1  # every step but the last was cut
    assert g.position_clamps == 0
    # distance to the target never grows
    dist = [float(np.max(np.abs(p - target))) for p in path]
    assert all(b <= a for a, b in zip(dist, dist[1:], strict=False))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_non_finite_desired_holds_the_previous_command(bad):
    g = CommandGuard()
    prev = HOME + 0.01
    desired = HOME.copy()
    desired[4] = bad
    out = g.apply(prev, desired, DT)
    assert np.array_equal(out, prev) and out is not prev
    assert g.counts() == {"position_clamps": 0, "velocity_clamps": 0, "non_finite_holds": 1}
    g.apply(prev, [math.nan] * 7, DT)
    assert g.non_finite_holds == 2


@pytest.mark.parametrize(
    "prev,desired,dt",
    [
        (HOME, HOME, 0.0),
        (HOME, HOME, -0.001),
        (HOME, HOME, math.nan),
        (HOME, HOME, math.inf),
        (np.full(7, math.nan), HOME, DT),  # nothing safe to hold
        (np.r_[HOME[:6], math.inf], HOME, DT),
        (HOME[:6], HOME, DT),  # wrong number of joints
        (HOME, HOME[:6], DT),
        (HOME, np.zeros((7, 1)), DT),
        (HOME, ["a"] * 7, DT),
    ],
)
def test_caller_errors_raise_and_count_nothing(prev, desired, dt):
    g = CommandGuard()
    with pytest.raises(ValueError):
        g.apply(prev, desired, dt)
    assert no_clamps(g)


def test_a_dt_too_small_to_move_raises():
    g = CommandGuard(JointLimits((0.0,), (1.0,), (0.4,)))
    with pytest.raises(ValueError, match="too small"):
        g.apply([0.5], [0.6], 5e-324)  # 0.4 * 5e-324 rounds to 0
    assert no_clamps(g)


def test_a_previous_command_outside_the_limits_comes_back_without_a_jump():
    g = CommandGuard()
    prev = HI.copy()
    prev[0] += 0.01  # A1 10 mrad beyond its limit (a robot anchored there)
    assert not g.within_limits(prev) and g.within_limits(prev, tol=0.02)
    step = g.max_step(DT)
    q = prev
    for _ in range(20):
        q_next = g.apply(q, HI + 1.0, DT)
        assert np.all(np.abs(q_next - q) <= step)
        assert q_next[0] <= q[0]  # only ever back towards the limit
        q = q_next
    assert g.within_limits(q)
    assert q[0] == HI[0]


def test_within_limits():
    g = CommandGuard(margin=0.1)
    assert g.within_limits(HOME)
    assert not g.within_limits(HI)
    assert g.within_limits(HI, tol=0.1 + 1e-12)
    assert not g.within_limits(np.r_[HOME[:6], math.nan])
    with pytest.raises(ValueError):
        g.within_limits(HOME[:3])


def test_the_driver_step_goes_through_the_guard_and_reports_its_counts():
    robot = FRIRobot(max_cart_speed=None)
    _, R = robot.kin.fk(HOME)
    robot._q_cmd, robot._R_ref = HOME.copy(), R
    far = robot.kin.position(HOME) + (0.3, 0.2, -0.2)
    robot._step(far, DT)
    q1 = robot.commanded_joint_positions()
    assert q1 is not None
    assert np.all(np.abs(np.array(q1) - HOME) <= QD * DT)
    st_ = robot.status()
    assert st_["velocity_limited"] == robot.guard.velocity_clamps == 1
    assert st_["position_limited"] == robot.guard.position_clamps == 0


# ------------------------------------------------------------------------------ properties

finite = st.floats(allow_nan=False, allow_infinity=False)
dts = st.floats(min_value=1e-4, max_value=0.05)


@st.composite
def iiwa_case(draw):
    """(guard, previous within its limits, any finite desired, dt) for the iiwa 14 with a
    random margin."""
    margin = draw(st.floats(min_value=0.0, max_value=0.5))
    g = CommandGuard(margin=margin)
    lo, hi = g.lower, g.upper
    prev = np.array([draw(st.floats(min_value=lo[i], max_value=hi[i])) for i in range(7)])
    desired = np.array(draw(st.lists(finite, min_size=7, max_size=7)))
    return g, prev, desired, draw(dts)


@st.composite
def any_limits_case(draw):
    """The same for random limits on 1 to 9 joints."""
    n = draw(st.integers(min_value=1, max_value=9))
    lo = np.array(draw(st.lists(st.floats(-10.0, 10.0), min_size=n, max_size=n)))
    width = np.array(draw(st.lists(st.floats(0.0, 10.0), min_size=n, max_size=n)))
    qd = np.array(draw(st.lists(st.floats(1e-3, 10.0), min_size=n, max_size=n)))
    g = CommandGuard(JointLimits(tuple(lo), tuple(lo + width), tuple(qd)))
    lo, hi = g.lower, g.upper
    prev = np.array([draw(st.floats(min_value=lo[i], max_value=hi[i])) for i in range(n)])
    desired = np.array(draw(st.lists(finite, min_size=n, max_size=n)))
    return g, prev, desired, draw(dts)


def check_bounds(g: CommandGuard, prev: np.ndarray, desired: np.ndarray, dt: float) -> None:
    out = g.apply(prev, desired, dt)
    assert np.all(np.isfinite(out))
    assert np.all(out >= g.lower) and np.all(out <= g.upper)
    assert np.all(np.abs(out - prev) <= g.max_step(dt))
    assert g.non_finite_holds == 0
    in_reach = (
        np.all(desired >= g.lower)
        and np.all(desired <= g.upper)
        and np.all(np.abs(desired - prev) <= g.max_step(dt))
    )
    if in_reach:
        assert np.array_equal(out, desired) and no_clamps(g)
    else:
        assert g.position_clamps + g.velocity_clamps >= 1


@settings(deadline=None, max_examples=300)
@given(iiwa_case())
def test_property_output_within_position_and_velocity_limits(case):
    check_bounds(*case)


@settings(deadline=None, max_examples=300)
@given(any_limits_case())
def test_property_holds_for_any_limits(case):
    check_bounds(*case)


@settings(deadline=None)
@given(
    iiwa_case(),
    st.integers(min_value=0, max_value=6),
    st.sampled_from([math.nan, math.inf, -math.inf]),
)
def test_property_non_finite_desired_always_holds(case, joint, bad):
    g, prev, desired, dt = case
    desired[joint] = bad
    out = g.apply(prev, desired, dt)
    assert np.array_equal(out, prev)
    assert g.non_finite_holds == 1 and g.position_clamps == g.velocity_clamps == 0


@settings(deadline=None)
@given(st.lists(finite, min_size=7, max_size=7), st.lists(finite, min_size=7, max_size=7), dts)
def test_property_from_anywhere_never_a_jump(prev, desired, dt):
    """Even a previous command outside the limits (finite, however far) is left at no more
    than the velocity limit, and never further from the limits than it was."""
    g = CommandGuard()
    prev_a = np.array(prev)
    out = g.apply(prev_a, desired, dt)
    assert np.all(np.isfinite(out))
    assert np.all(np.abs(out - prev_a) <= g.max_step(dt))
    outside = np.maximum(g.lower - prev_a, 0.0) + np.maximum(prev_a - g.upper, 0.0)
    outside_now = np.maximum(g.lower - out, 0.0) + np.maximum(out - g.upper, 0.0)
    assert np.all(outside_now <= outside)
