"""AdaptiveForceController: v_sd = -(k_f (f_sd - f_e) + (d f_sd/dt) / k_hat_fc), integrated
into x_sd and clamped to v_max (Sec. V, Fig. 7)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.control.estimators import ForgettingRLS
from bridge.control.force_control import AdaptiveForceController
from bridge.wire.units import K_F_FORCE_GAIN, K_RLS_INITIAL, RLS_FORGETTING

DT = 1e-3


def make(v_max: float = 0.1, tau_ff: float = 0.02) -> AdaptiveForceController:
    return AdaptiveForceController(
        K_F_FORCE_GAIN, ForgettingRLS(K_RLS_INITIAL, RLS_FORGETTING), tau_ff=tau_ff, v_max=v_max
    )


def test_start_sets_zero_position_error():
    fc = make()
    fc.x_sd, fc.df_sd = 0.3, 5.0  # left over from an earlier contact
    fc.start(-0.0123, 2.5)
    assert fc.x_sd == -0.0123
    assert fc.f_sd_prev == 2.5
    assert fc.df_sd == 0.0


def test_steady_state_command_does_not_move():
    fc = make()
    x_c, x_s = 0.0, -0.004
    fc.start(x_s, 4.0)
    for _ in range(2000):
        x = fc.step(DT, 4.0, 4.0, x_s, x_c)
        assert x == x_s
    assert fc.df_sd == 0.0


def test_pressing_harder_moves_the_command_against_the_normal():
    fc = make()
    fc.start(0.0, 3.0)
    # f_sd above f_e, f_sd constant: feedback only, v = -k_f (f_sd - f_e) < 0
    x1 = fc.step(DT, 3.0, 2.0, 0.0, 0.001)
    assert x1 < 0.0
    assert x1 == pytest.approx(-K_F_FORCE_GAIN * 1.0 * DT)
    # too much force: the command moves back out along +n
    fc.start(0.0, 3.0)
    x2 = fc.step(DT, 3.0, 4.0, 0.0, 0.001)
    assert x2 == pytest.approx(+K_F_FORCE_GAIN * 1.0 * DT)


def test_a_rising_force_command_feeds_forward_into_the_normal():
    """A rising f_sd moves x_sd down even with f_sd == f_e (the feed-forward term)."""
    fc = make()
    k_env = 1000.0
    fc.rls.k = k_env
    fc.start(0.0, 1.0)
    x = fc.step(DT, 1.01, 1.01, 0.0, 0.001)  # f_sd rose by 0.01 N in one period
    a = DT / (fc.tau_ff + DT)
    df = a * (0.01 / DT)
    k_fc = fc.rls.k
    assert x == pytest.approx(-df / k_fc * DT)
    assert x < 0.0


@pytest.mark.parametrize("v_max", [0.001, 0.01, 0.1])
def test_velocity_clamp(v_max):
    fc = make(v_max=v_max)
    fc.start(0.0, 0.0)
    x = fc.step(DT, 1000.0, 0.0, 0.0, 0.001)  # a huge force error, and a huge f_sd step
    assert x == pytest.approx(-v_max * DT)
    fc.start(0.0, 0.0)
    x = fc.step(DT, 0.0, 1000.0, 0.0, 0.001)
    assert x == pytest.approx(+v_max * DT)


finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, allow_infinity=False)
position = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(
    v_max=st.floats(min_value=1e-4, max_value=1.0),
    start=st.tuples(position, finite),
    steps=st.lists(
        st.tuples(st.floats(min_value=1e-5, max_value=0.1), finite, finite, position, position),
        min_size=1,
        max_size=50,
    ),
)
def test_command_moves_at_most_v_max_dt_per_step(v_max, start, steps):
    """For any finite input (NaN is not clamped, see the report: it is not tested here)."""
    fc = make(v_max=v_max)
    fc.start(*start)
    x_prev = fc.x_sd
    for dt, f_sd, f_e, x_s, x_c in steps:
        x = fc.step(dt, f_sd, f_e, x_s, x_c)
        assert math.isfinite(x)
        assert abs(x - x_prev) <= v_max * dt * (1 + 1e-9) + 1e-15
        x_prev = x


def press(k_env: float, f_sd_of_t, seconds: float, x_c: float = 0.0):
    """Closed loop against f_e = k (x_c - x) (one-sided), ideal position servo x = x_sd."""
    fc = make()
    x = x_c - 0.5 / k_env  # in contact with 0.5 N
    f_e = k_env * (x_c - x)
    fc.start(x, f_sd_of_t(0.0))
    trace = []
    for i in range(1, int(round(seconds / DT)) + 1):
        t = i * DT
        f_sd = f_sd_of_t(t)
        x = fc.step(DT, f_sd, f_e, x, x_c)
        f_e = k_env * max(0.0, x_c - x)
        trace.append((t, f_sd, f_e))
    return fc, trace


@pytest.mark.parametrize("k_env", [300.0, 1000.0, 5000.0])
def test_closed_loop_against_a_spring_converges_to_the_commanded_force(k_env):
    fc, trace = press(k_env, lambda t: 4.0, 4.0)
    _, f_sd, f_e = trace[-1]
    assert f_e == pytest.approx(4.0, abs=2e-3)
    # monotone approach: the feedback loop is first order, it does not overshoot
    fs = [f for _, _, f in trace]
    assert all(b >= a - 1e-9 for a, b in zip(fs, fs[1:], strict=False))
    assert max(fs) <= 4.0 + 1e-9
    # the controller's own stiffness estimate found the spring
    assert fc.rls.k == pytest.approx(k_env, rel=1e-6)


@pytest.mark.parametrize("k_env", [300.0, 1000.0, 5000.0])
def test_closed_loop_tracks_a_force_ramp_thanks_to_the_feed_forward(k_env):
    rate = 3.5  # N/s, from 0.5 N to 4 N in 1 s

    def f_sd(t):
        return min(4.0, 0.5 + rate * t)

    _, trace = press(k_env, f_sd, 4.0)
    during = [abs(fs - fe) for t, fs, fe in trace if 0.2 < t < 0.95]
    # feedback alone would lag a ramp by rate / (k_f k): the feed-forward removes most of it
    lag_feedback_only = rate / (K_F_FORCE_GAIN * k_env)
    assert max(during) < 0.1 * lag_feedback_only
    assert trace[-1][2] == pytest.approx(4.0, abs=2e-3)


def test_without_feedforward_a_falling_command_moves_by_feedback_alone():
    """`feedforward=False` (the slave while the master's force is scaled): the velocity is
    -k_f (f_sd - f_e), the filter starts again from zero, and a later step with the feed-
    forward on sees only the command's change from then."""
    fc, ref = make(), make()
    x_c, x_s = 0.0, -0.012
    fc.start(x_s, 4.0)
    ref.start(x_s, 4.0)
    for i in range(1, 51):  # the command falls 4 N in 50 ms
        f_sd = 4.0 - 0.08 * i
        x0 = fc.x_sd
        x = fc.step(DT, f_sd, 4.0, x_s, x_c, feedforward=False)
        assert x - x0 == pytest.approx(-K_F_FORCE_GAIN * (f_sd - 4.0) * DT, rel=1e-12)
        assert fc.df_sd == 0.0 and fc.f_sd_prev == f_sd
        ref.step(DT, f_sd, 4.0, x_s, x_c)
    # fed forward, the same fall moves the command much further up (off the object)
    assert ref.x_sd - x_s > 3 * (fc.x_sd - x_s) > 0
    # the feed-forward on again, the command now steady at 0 N: no kick from the fall before
    # (its filter would have seen 4 N in one period had f_sd_prev not followed)
    fc.step(DT, 0.0, 4.0, x_s, x_c)
    assert fc.df_sd == 0.0
