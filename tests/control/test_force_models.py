"""Master-side force models: the adaptive spring of eq. (6)-(12), the previous MMT's fixed
reference spring (the model jump of Fig. 2(a)), direct reflection and the FMU rate limit."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.control.force_models import (
    AdaptiveSpring,
    DirectReflection,
    FixedReferenceSpring,
    rate_limit,
)

STIFFNESS = st.floats(min_value=10.0, max_value=1e5, allow_nan=False, allow_infinity=False)
POSITION = st.floats(min_value=-0.05, max_value=0.05, allow_nan=False, allow_infinity=False)
UPDATES = st.lists(st.tuples(STIFFNESS, POSITION), min_size=1, max_size=30)
FORCE = st.floats(min_value=-100.0, max_value=100.0, allow_nan=False, allow_infinity=False)

PROPERTY = settings(max_examples=200, deadline=None)


def eq8_reference(history: list[tuple[float, float]]) -> tuple[float, float]:
    """x*_md,k of eq. (8) written out, from the sequence (k_md,j, x_th_j), j = 1..k.

    Returns (x*_md,k, the magnitude of the terms, for a round-off tolerance)."""
    k_k, x_th_k = history[-1]
    total = 0.0
    scale = 0.0
    for j in range(len(history) - 1):  # j = 1 .. k-1 in the paper's 1-based numbering
        k_j, x_th_j = history[j]
        x_th_next = history[j + 1][1]
        term = k_j * (x_th_next - x_th_j)
        total += term
        scale += abs(term)
    return x_th_k - total / k_k, abs(x_th_k) + scale / k_k


# --------------------------------------------------------------------------- AdaptiveSpring


@PROPERTY
@given(UPDATES)
def test_adaptive_update_never_changes_force_at_same_position(updates):
    """Eq. (12): f_md(t+) = f_md(t-) when x_m(t+) = x_m(t-), for every update."""
    model = AdaptiveSpring()
    for k, x_m in updates:
        before = model.force(x_m)
        model.on_update(k, x_m, 0.0, 0.0)
        after = model.force(x_m)
        assert abs(after - before) < 1e-9
        assert after == before  # the implementation makes it the same float
        assert model.k == k


@PROPERTY
@given(UPDATES, POSITION)
def test_adaptive_reference_matches_eq8(updates, x_probe):
    """The stored (k, x_th, f_th) form is eq. (6)-(8): reference point and force law."""
    model = AdaptiveSpring()
    history: list[tuple[float, float]] = []
    for k, x_m in updates:
        model.on_update(k, x_m, 0.0, 0.0)
        history.append((k, x_m))
        x_ref, scale = eq8_reference(history)
        assert math.isclose(model.x_ref, x_ref, rel_tol=1e-9, abs_tol=1e-12 * (1.0 + scale))
        # eq. (6) with eq. (7) and (8): f_md = -k_md,k (x_m - x*_md,k)
        f6 = -k * (x_probe - x_ref)
        assert math.isclose(
            model.force(x_probe), f6, rel_tol=1e-9, abs_tol=1e-11 * k * (1.0 + scale)
        )
    assert model.updates == len(updates)


@PROPERTY
@given(UPDATES, POSITION, st.floats(min_value=1e-5, max_value=1e-2))
def test_adaptive_slope_is_current_stiffness(updates, x, h):
    model = AdaptiveSpring()
    for k, x_m in updates:
        model.on_update(k, x_m, 0.0, 0.0)
    k = updates[-1][0]
    slope = -(model.force(x + h) - model.force(x)) / h
    assert math.isclose(slope, k, rel_tol=1e-6)


@PROPERTY
@given(STIFFNESS, POSITION, POSITION, FORCE)
def test_adaptive_first_update_is_zero_at_threshold(k, x_th, x_contact, f_e):
    """The first stiffness starts the spring at zero force where the master is (x_th_1),
    whatever the slave's contact position or force: the master's x_m,1^th of eq. (8)."""
    model = AdaptiveSpring()
    assert not model.active
    assert model.force(x_th) == 0.0
    model.on_update(k, x_th, x_contact, f_e)
    assert model.active
    assert model.force(x_th) == 0.0
    assert model.x_ref == x_th
    # pressing 1 mm further into the object pushes back with k * 1 mm
    assert math.isclose(model.force(x_th - 1e-3), k * 1e-3, rel_tol=1e-9)
    assert model.force(x_th + 1e-3) < 0.0  # unclamped model; the master clamps


def test_adaptive_two_updates_worked_example():
    """Fig. 2(b) with numbers: k0 = 100 N/m from x = 0, k1 = 400 N/m arrives at x = -10 mm."""
    model = AdaptiveSpring()
    model.on_update(100.0, 0.0, 0.0, 0.0)
    assert model.force(-0.010) == pytest.approx(1.0)
    model.on_update(400.0, -0.010, 0.0, 0.0)
    assert model.force(-0.010) == pytest.approx(1.0)
    assert model.force(-0.011) == pytest.approx(1.4)
    # eq. (2) with the sign convention: x1* = x1 (k1 - k0) / k1
    assert model.x_ref == pytest.approx(-0.010 * (400.0 - 100.0) / 400.0)


def test_adaptive_reset_forgets_contact():
    model = AdaptiveSpring()
    model.on_update(300.0, 0.0, 0.0, 0.0)
    model.on_update(600.0, -0.005, 0.0, 0.0)
    model.reset()
    assert not model.active
    assert model.updates == 0
    assert model.force(-0.01) == 0.0
    model.on_update(500.0, -0.002, 0.0, 0.0)
    assert model.force(-0.002) == 0.0  # a new contact starts from zero again
    assert model.force(-0.003) == pytest.approx(0.5)


# ----------------------------------------------------------------------- FixedReferenceSpring


@PROPERTY
@given(UPDATES, POSITION)
def test_fixed_reference_jump_is_stiffness_change_times_penetration(updates, x_contact):
    """Fig. 2(a): at the update the force jumps by -(k_new - k_old)(x_m - x*_c); the first
    update from an inactive model jumps from 0 to -k_1 (x_m - x*_c)."""
    model = FixedReferenceSpring()
    k_old = 0.0
    for i, (k, x_m) in enumerate(updates):
        before = model.force(x_m)
        if i == 0:
            assert before == 0.0
        model.on_update(k, x_m, x_contact, 0.0)
        after = model.force(x_m)
        expected = -(k - k_old) * (x_m - x_contact)
        tol = 1e-9 + 1e-12 * (k + k_old) * abs(x_m - x_contact)
        assert math.isclose(after - before, expected, rel_tol=1e-9, abs_tol=tol)
        assert model.x_ref == x_contact
        k_old = k


def test_fixed_reference_renders_surface_at_contact_point():
    model = FixedReferenceSpring()
    model.on_update(300.0, -0.004, -0.001, 0.9)
    assert model.force(-0.001) == 0.0
    assert model.force(-0.011) == pytest.approx(3.0)
    model.reset()
    assert not model.active
    assert model.force(-0.011) == 0.0


# ------------------------------------------------------------------------- DirectReflection


def test_direct_reflection_renders_last_measured_force():
    model = DirectReflection()
    assert model.force(-0.01) == 0.0
    model.on_update(300.0, -0.01, 0.0, 1.25)
    assert model.active
    for x in (-0.05, 0.0, 0.05):
        assert model.force(x) == 1.25
    model.on_update(900.0, 0.02, -0.003, 3.5)
    assert model.force(-0.01) == 3.5
    assert model.updates == 2
    model.reset()
    assert model.force(-0.01) == 0.0


# ------------------------------------------------------------------------------- rate_limit


@PROPERTY
@given(FORCE, FORCE, st.floats(min_value=1e-6, max_value=10.0))
def test_rate_limit_bounded_step_towards_target(f_prev, f_target, max_step):
    out = rate_limit(f_prev, f_target, max_step)
    assert abs(out - f_prev) <= max_step * (1 + 1e-12) + 1e-12 * abs(f_prev)
    if abs(f_target - f_prev) <= max_step:
        assert out == f_target
    else:
        # moved the full step, in the right direction, without overshooting
        assert math.isclose(
            abs(out - f_prev), max_step, rel_tol=1e-9, abs_tol=1e-12 * (1 + abs(f_prev))
        )
        assert (out - f_prev) * (f_target - f_prev) > 0
        assert abs(f_target - out) < abs(f_target - f_prev)


@PROPERTY
@given(FORCE, FORCE, st.floats(min_value=0.01, max_value=10.0))
def test_rate_limit_reaches_target(f_prev, f_target, max_step):
    n_needed = math.ceil(abs(f_target - f_prev) / max_step)
    f = f_prev
    for _ in range(n_needed + 1):
        f = rate_limit(f, f_target, max_step)
    assert f == f_target
    assert rate_limit(f, f_target, max_step) == f_target  # stays there


def test_rate_limit_examples():
    assert rate_limit(0.0, 1.0, 0.25) == 0.25
    assert rate_limit(0.0, -1.0, 0.25) == -0.25
    assert rate_limit(1.0, 1.1, 0.25) == 1.1
