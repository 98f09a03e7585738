"""Issue 24's outages in virtual time (`bridge.sim.outage`): a 2 s cut of s2m or m2s while
the operator holds the press at 4 N.

The rules (the issue's "Done when"): the slave stays in contact within 2 mm of where it
was, its force never more than 0.5 N above its force at the start of the cut, the
operator's hand (the handle) moves less than 5 mm, the model is not reset, the rendered
force never changes faster than its rate limit. Measured before the render-through and the
slave's hold (this harness, seed 0): the s2m cut took the slave 19.1 mm back, off the
object (f_e 0 N), and the hand 12.2 mm down; the m2s cut was within the rules already.
Past the render-through the master ramps down and the slave keeps a touch (`TOUCH_F_SN`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bridge.control.params import ControlParams, Scheme
from bridge.control.slave import TOUCH_F_SN
from bridge.services.config import WatchdogConfig
from bridge.sim.outage import Cut, OutageConfig, OutageRun, run_outage

SLAVE_MM, FORCE_N, HAND_MM = 2.0, 0.5, 5.0


def check_rules(r: OutageRun) -> dict[str, float]:
    f = r.figures()
    print(r.cfg.cut, {k: round(v, 3) for k, v in f.items()})
    assert f["in_contact"], f
    assert f["slave_displacement_mm"] < SLAVE_MM, f
    assert f["slave_force_rise_N"] < FORCE_N, f
    assert f["slave_force_rise_measured_N"] < FORCE_N, f
    assert f["resets_before_release"] == 0 and f["model_active_throughout"], f
    assert f["rendered_rate_max_N_per_s"] <= f["rendered_rate_limit_N_per_s"] + 1e-6, f
    return f


def test_the_harness_runs_the_services_watchdog_defaults():
    """`OutageConfig` is the services' pair: its watchdog times are `[watchdog]`'s."""
    w, o = WatchdogConfig(), OutageConfig()
    for k in ("timeout_ms", "ramp_ms", "resume_ms", "render_ms"):
        assert getattr(o, k) == getattr(w, k), k


@pytest.mark.parametrize("direction", ["s2m", "m2s"])
def test_a_two_second_cut_during_the_hold(direction):
    r = run_outage(OutageConfig(cut=Cut(direction, 2.0)))
    # the cut was one: the silent direction's receiver tripped, once
    silent_side = "master" if direction == "s2m" else "slave"
    assert r.watchdog_events == {"master": 0, "slave": 0, silent_side: 1}
    f = check_rules(r)
    assert f["hand_motion_mm"] < HAND_MM, f
    # the master rendered its model all along (2 s < the default render-through)
    assert f["scale_min"] == 1.0, f
    if direction == "m2s":
        assert_held_still(r, "holding")  # the slave held for the master's silence


def assert_held_still(r: OutageRun, column: str) -> None:
    """The slave held (`column`: for the master's silence) for most of the cut, and while
    it held, its position and contact force stood still."""
    s = r.slave
    held = s[column] > 0.5
    t_held = s["t_s"][held]
    assert len(t_held) and t_held[-1] - t_held[0] > 0.8 * (r.t_cut[1] - r.t_cut[0])
    assert np.ptp(s["x_s"][held]) < 1e-6
    assert np.ptp(s["f_e_true"][held]) < 0.01


def test_the_same_cut_without_render_through_ramps_the_master_and_the_slave_keeps_a_touch():
    """`render_ms = 0`: the master ramps its force down 50 ms into the cut, and the f_md it
    sends with it. The slave follows it down, never pressing harder, to a touch: on the
    object, the model kept, the force back with the scale. The hand, pressing on a handle
    that gave way, falls: what rendering the model through is for."""
    r = run_outage(OutageConfig(cut=Cut("s2m", 2.0), render_ms=0.0))
    f = r.figures()
    print({k: round(v, 3) for k, v in f.items()})
    assert f["scale_min"] == 0.0
    assert f["in_contact"], f
    assert f["resets_before_release"] == 0 and f["model_active_throughout"], f
    assert f["hand_motion_mm"] > HAND_MM, f
    s = r.slave
    ramped = s["ramped"] > 0.5
    in_cut = (s["t_s"] >= r.t_cut[0]) & (s["t_s"] <= r.t_cut[1])
    i0 = int(np.searchsorted(s["t_s"], r.t_cut[0]))
    assert s["f_e_true"][in_cut].max() <= s["f_e_true"][i0] + 0.05  # never pressed harder
    # down to a touch, on the object (f_sn 0.1 N), not off it
    touch = TOUCH_F_SN * ControlParams().f_sn
    assert touch < s["f_e_true"][ramped].min() < touch + 0.1
    # (after the cut the handle, which the hand had pushed 12 mm deeper, renders 7.5 N and
    # the slave follows: tests/services/test_outages.py's rule, in the test below)


@pytest.mark.parametrize("render_ms", [0.0, 5000.0])
def test_a_cut_longer_than_the_render_through(render_ms):
    """A 3 s s2m cut with render_ms 0 or 5000 (the default; it then renders 3 s). While
    the master's scale is below 1 the slave never presses harder than when it fell, and
    lightens to a touch within 1.5 s (by feedback: fed forward, the 50 ms ramp took the
    robot off the object); otherwise its force is never more than 0.5 N above what the
    operator felt in the preceding 200 ms, or, while it lightens and for 1 s after, above
    its force when the scale fell (tests/services/test_outages.py's rule for a hold)."""
    r = run_outage(OutageConfig(cut=Cut("s2m", 3.0, after_hold_s=0.5), render_ms=render_ms))
    m, s = r.master, r.slave
    ramped = s["ramped"] > 0.5
    assert ramped.any() == (render_ms == 0.0)
    f_start = t_start = None
    t_end_ramp = -np.inf
    worst = -np.inf
    touch = TOUCH_F_SN * ControlParams().f_sn
    for i in range(len(s["t_s"])):
        t = s["t_s"][i]
        if ramped[i] and (i == 0 or not ramped[i - 1]):
            f_start, t_start = s["f_e_true"][i], t
        if ramped[i]:
            assert f_start is not None and t_start is not None
            assert s["f_e_true"][i] <= f_start + 0.05
            if t - t_start > 1.5:
                assert s["f_e_true"][i] < touch + FORCE_N
            t_end_ramp = t + 1.0
        j0 = max(0, int(np.searchsorted(m["t_s"], t - 0.2)) - 1)
        j1 = int(np.searchsorted(m["t_s"], t, side="right"))
        if j1 > j0:
            allowed = m["f_m"][j0:j1].max()
            if t <= t_end_ramp and f_start is not None:
                allowed = max(allowed, f_start)
            worst = max(worst, s["f_e_true"][i] - allowed)
    assert worst <= FORCE_N
    rate = np.abs(np.diff(m["f_m"])) / np.diff(m["t_s"])
    # the model's limit, plus the watchdog's ramps of the largest force
    assert rate.max() <= r.model_rate_N_per_s + m["f_md"].max() / (r.cfg.ramp_ms * 1e-3)
    f = r.figures()
    assert f["resets_before_release"] == 0 and f["in_contact"], f


def test_direct_reflection_does_not_render_through():
    """Direct reflection has no local model (it renders the last f_e): the master ramps
    at the timeout, as before."""
    r = run_outage(OutageConfig(cut=Cut("s2m", 2.0), scheme=Scheme.DIRECT))
    m = r.master
    t0, t1 = r.t_cut
    low = m["t_s"][(m["scale"] < 1.0) & (m["t_s"] >= t0)]
    assert len(low) and low[0] - t0 < (r.cfg.delay_ms + r.cfg.timeout_ms + 5.0) * 1e-3
    assert m["scale"][(m["t_s"] > t0 + 0.3) & (m["t_s"] < t1)].max() == 0.0


def test_without_a_cut_no_watchdog_ever_trips():
    r = run_outage(OutageConfig())
    assert r.watchdog_events == {"master": 0, "slave": 0}
    m = r.master
    assert (m["scale"][m["active"] > 0.5] == 1.0).all()
    assert not (r.slave["ramped"] > 0.5).any() and not (r.slave["holding"] > 0.5).any()


def test_runs_are_deterministic():
    cfg = OutageConfig(cut=Cut("m2s", 1.0))
    a, b = run_outage(cfg), run_outage(dataclasses.replace(cfg))
    for k in a.slave:
        assert np.array_equal(a.slave[k], b.slave[k]), k
    for k in a.master:
        assert np.array_equal(a.master[k], b.master[k]), k
