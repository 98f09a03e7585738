"""EnergyMeter, eq. (30): E_m(t) = int_0^t -f_m v_m dt by the rectangle rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.control.metrics import EnergyMeter


def test_starts_at_zero():
    assert EnergyMeter().e_m == 0.0


def test_hand_computed_sums():
    m = EnergyMeter()
    samples = [(2.0, -0.1, 1e-3), (3.0, -0.2, 1e-3), (1.0, 0.5, 2e-3), (0.0, 7.0, 1e-3)]
    expected = 0.0
    for f, v, dt in samples:
        expected -= f * v * dt
        assert m.step(f, v, dt) == pytest.approx(expected, abs=1e-15)
    # 2e-4 + 6e-4 - 1e-3 + 0
    assert m.e_m == pytest.approx(-2e-4, abs=1e-15)


def test_sign_pushing_against_a_moving_handle():
    """f_m > 0 pushes the operator out along +n; with v_m > 0 the handle moves out with the
    force: the model does work on the operator, E_m decreases (eq. (30) has -f_m v_m)."""
    m = EnergyMeter()
    e = [m.step(2.0, 0.05, 1e-3) for _ in range(10)]
    assert all(b < a for a, b in zip([0.0, *e], e, strict=False))
    assert e[-1] == pytest.approx(-10 * 2.0 * 0.05 * 1e-3)
    # pressing into the force (v_m < 0) puts energy into the model: E_m grows
    m = EnergyMeter()
    assert m.step(2.0, -0.05, 1e-3) == pytest.approx(1e-4)
    assert m.step(-2.0, 0.05, 1e-3) == pytest.approx(2e-4)


def test_passive_spring_cycle_returns_near_zero():
    """Press 5 mm into a 500 N/m spring and back: peak k A^2 / 2, about 0 after release."""
    k, depth, x_star = 500.0, 5e-3, 0.0
    dt, period = 1e-4, 2.0
    t = np.arange(0.0, period + dt / 2, dt)
    x = x_star - depth * 0.5 * (1 - np.cos(2 * np.pi * t / period))  # in and out, smooth
    v = np.gradient(x, dt)
    m = EnergyMeter()
    e = []
    for xi, vi in zip(x, v, strict=True):
        f = k * max(0.0, x_star - xi)  # pushes out along +n, never pulls
        e.append(m.step(f, vi, dt))
    e = np.array(e)
    peak = k * depth**2 / 2
    assert e.max() == pytest.approx(peak, rel=1e-3)
    assert abs(e[-1]) < 1e-3 * peak
    assert e.min() > -1e-3 * peak  # a passive element never gives out more than it got


def test_a_damper_absorbs_and_a_negative_damper_generates():
    m_pos, m_neg = EnergyMeter(), EnergyMeter()
    b, dt = 5.0, 1e-3
    for i in range(1000):
        v = 0.02 * math.sin(2 * math.pi * i * dt)
        m_pos.step(-b * v, v, dt)  # f = -b v opposes the motion
        m_neg.step(+b * v, v, dt)
    expected = b * sum((0.02 * math.sin(2 * math.pi * i * dt)) ** 2 for i in range(1000)) * dt
    assert m_pos.e_m == pytest.approx(expected)
    assert m_pos.e_m > 0 and m_neg.e_m == pytest.approx(-expected)
