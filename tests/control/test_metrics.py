"""Metrics: eq. (30), (37), (38) and the stability verdict."""

from __future__ import annotations

import math

import numpy as np

from bridge.control.metrics import (
    OSC_RMS_MAX_N,
    compute_metrics,
    contact_losses,
    e_em,
    e_te,
    oscillation_rms,
)


def test_e_em_and_e_te_follow_the_equations():
    f_e = np.array([1.0, 2.0, 3.0, 4.0])
    f_m = np.array([1.5, 2.0, 2.0, 4.0])
    assert math.isclose(e_em(f_e, f_m), math.sqrt((0.25 + 1.0) / 30.0))
    assert math.isclose(e_te(f_e, 4.0), math.sqrt((9 + 4 + 1 + 0) / (4 * 16.0)))
    assert e_em(f_e, f_e) == 0.0


def test_oscillation_rms_ignores_slow_drift_and_sees_shaking():
    t = np.arange(0, 5, 1e-3)
    drift = 4.0 + 0.5 * t / 5.0
    assert oscillation_rms(drift, 1e-3) < 1e-6
    shaking = drift + 1.0 * np.sin(2 * np.pi * 4 * t)  # whole periods in the 0.5 s window
    assert math.isclose(oscillation_rms(shaking, 1e-3), 1 / math.sqrt(2), rel_tol=0.05)


def test_contact_losses_counts_drops_below_threshold():
    f = np.array([0, 1, 1, 0, 1, 0.05, 1, 1, 0])
    assert contact_losses(f, 0.1) == 3


def _series(f_e, f_m, window=None):
    n = len(f_e)
    return {
        "t_s": np.arange(n) * 1e-3,
        "f_e": np.asarray(f_e, float),
        "f_m": np.asarray(f_m, float),
        "E_m": np.zeros(n),
        "window": np.ones(n) if window is None else np.asarray(window, float),
    }


def test_verdict_stable_for_a_steady_hold_unstable_for_oscillation_and_runaway():
    t = np.arange(0, 5, 1e-3)
    steady = 4.0 + 0.01 * np.sin(2 * np.pi * 0.2 * t)
    none = np.zeros((0, 2))
    m = compute_metrics(_series(steady, steady), none, none, 4.0, 0.1, True)
    assert m.stable and m.contact_losses == 0
    osc = 4.0 + 2 * OSC_RMS_MAX_N * np.sin(2 * np.pi * 4 * t)
    m = compute_metrics(_series(osc, osc), none, none, 4.0, 0.1, True)
    assert not m.stable and m.osc_rms_N > OSC_RMS_MAX_N
    runaway = steady.copy()
    runaway[-10:] = 16.0
    assert not compute_metrics(_series(runaway, steady), none, none, 4.0, 0.1, True).stable
    bounce = steady.copy()
    bounce[2000:2010] = 0.0
    m = compute_metrics(_series(bounce, steady), none, none, 4.0, 0.1, True)
    assert not m.stable and m.contact_losses == 1


def test_jumps_are_reported_as_largest_magnitude():
    s = _series(np.full(100, 4.0), np.full(100, 4.0))
    jumps = np.array([[0.1, 0.2], [0.2, -0.7]])
    resets = np.array([[0.5, -0.3]])
    m = compute_metrics(s, jumps, resets, 4.0, 0.1, True)
    assert m.max_force_jump_N == 0.7 and m.model_updates == 2 and m.max_reset_jump_N == 0.3
