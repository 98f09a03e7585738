"""Issue 24, "Outages without jumps", on a real pair: a 2 s cut of s2m or m2s by the link
shim (`loss=1` at run time) while the operator holds the press at 4 N, keyed pair, 50 ms
each way (the demo's).

The rules (the issue's "Done when"): the slave stays in contact within 2 mm of where it
was, its force never more than 0.5 N above its force at the start of the cut, the hand (the
handle) moves less than 5 mm, the model is not reset, the rendered force never changes
faster than its rate limit (400 N/s). Judged over the cut, and over the resume (1 s after
it: the slave's force never more than 0.5 N above its force at the cut or what the operator
felt in the preceding 200 ms, still in contact, the model kept), from the services' own
series (one machine: both series align by their monotonic start times).
Measured before (issue 24, s2m): the slave 33 mm off the object, then 7.07 N at the handle,
the model reset and the hand 25 mm down. The deterministic version of these cases is
tests/sim/test_outages.py."""

from __future__ import annotations

import time

import numpy as np
import pytest
from pairs import Pair

from bridge.wire.auth import generate_key

pytestmark = pytest.mark.slow

SLAVE_MM, FORCE_N, HAND_MM = 2.0, 0.5, 5.0
MODEL_RATE_N_PER_S = 400.0
"""`[limits] model_rate_N_per_s`'s default."""
SETTLE_S = 1.0
HOLD_S = 10.0
FORCE_MODE, RENDERING = 2, 1


def series(path) -> dict[str, np.ndarray]:
    names = path.read_text().splitlines()[0].split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {n: data[:, i] for i, n in enumerate(names)}


def link(pair: Pair, role: str, **settings) -> None:
    q = ";".join(f"{k}={v}" for k, v in settings.items())
    r = pair.query(f"ammt/{pair.pair}/{role}/link?{q}")
    assert r is not None and "error" not in r, r


def figures(pair: Pair, t0: float, t1: float) -> dict[str, float]:
    """The cut's figures (monotonic seconds t0, t1: the cut's start and end). Over the cut
    itself: the slave's displacement from where it was, its force rise above its force just
    before the cut, the hand's motion. Over the cut and SETTLE_S after it (the resume): the
    slave's force above the larger of that and what the operator felt in the preceding
    200 ms (after the cut the slave follows the operator again, who may press on or lighten),
    whether the slave stayed in force control, the model rendered, the rendered force's
    fastest change and the lowest watchdog scale."""
    ms, ss = pair.summary("master"), pair.summary("slave")
    m = series(pair.tmp / "master" / "series.csv")
    s = series(pair.tmp / f"slave{pair.n_slave}" / "series.csv")
    t_m = m["t_s"] + ms["t0_ns"] * 1e-9
    t_s = s["t_s"] + ss["t0_ns"] * 1e-9
    cm, cs = (t_m >= t0) & (t_m <= t1), (t_s >= t0) & (t_s <= t1)
    wm = (t_m >= t0) & (t_m <= t1 + SETTLE_S)
    ws = (t_s >= t0) & (t_s <= t1 + SETTLE_S)
    before = (t_s >= t0 - 0.1) & (t_s < t0)
    f0 = float(s["f_e"][before].mean())
    i0m, i0s = int(np.searchsorted(t_m, t0)), int(np.searchsorted(t_s, t0))
    excess = -np.inf
    for i in np.flatnonzero(ws):
        j0 = max(0, int(np.searchsorted(t_m, t_s[i] - 0.2)) - 1)
        j1 = int(np.searchsorted(t_m, t_s[i], side="right"))
        felt = m["f_m"][j0:j1].max() if j1 > j0 else 0.0
        excess = max(excess, s["f_e"][i] - max(f0, felt))
    # the model's limit is per control period (1 ms): a loop catching up after a late
    # wake-up runs periods closer together, so a step is measured against one period at least
    rate = np.abs(np.diff(m["f_m"])) / np.maximum(np.diff(m["t_s"]), 1e-3)
    return {
        "slave_displacement_mm": float(np.abs(s["x_s"][cs] - s["x_s"][i0s]).max() * 1e3),
        "slave_force_rise_N": float(s["f_e"][cs].max() - f0),
        "hand_motion_mm": float(np.abs(m["x_m"][cm] - m["x_m"][i0m]).max() * 1e3),
        "slave_held_s": float(np.sum(s["holding"][cs] > 0.5) / 450.0),
        "after_slave_displacement_mm": float(np.abs(s["x_s"][ws] - s["x_s"][i0s]).max() * 1e3),
        "after_slave_force_rise_N": float(s["f_e"][ws].max() - f0),
        "after_hand_motion_mm": float(np.abs(m["x_m"][wm] - m["x_m"][i0m]).max() * 1e3),
        "after_force_over_felt_N": float(excess),
        "slave_force_min_N": float(s["f_e"][ws].min()),
        "slave_in_force_mode": bool((s["slave_mode"][ws] == FORCE_MODE).all()),
        "rendered_rate_max_N_per_s": float(rate.max()),
        "scale_min": float(m["watchdog_scale"][wm].min()),
        "model_rendering_throughout": bool((m["master_mode"][wm] == RENDERING).all()),
        "f_m_at_cut_N": float(m["f_m"][i0m]),
        "hold_phase_throughout": bool((m["phase"][wm] == 2).all()),
    }


@pytest.mark.parametrize("direction", ["s2m", "m2s"])
def test_a_two_second_cut_during_the_hold(pair_factory, tmp_path, direction):
    key = generate_key(tmp_path / "pair.key")
    # the operator holds from 0.9 x 4 N on, for 10 s (5 s by default: beside two busy
    # processes the status and link queries around the cut took the window past it)
    pair = pair_factory(
        delay_ms=50.0,
        duration_s=30.0,
        key=key,
        extra_master=["--set", f"subject.hold_s={HOLD_S}"],
    )
    pair.start_slave()
    pair.start_master()
    # cut 1 s into the hold
    pair.wait_master_state(lambda s: s["f_m"] > 3.6, 30, "the hold")
    time.sleep(1.0)
    role = "slave" if direction == "s2m" else "master"  # the shim is on the sender's egress
    t0 = time.monotonic()
    link(pair, role, loss=1)
    time.sleep(2.0)
    link(pair, role, loss=0)
    t1 = time.monotonic()
    assert pair.wait_master(90) == 0
    assert pair.stop("slave") == 0
    f = figures(pair, t0, t1)
    print(direction, {k: round(v, 3) for k, v in f.items()})
    assert f["hold_phase_throughout"], f  # the case is the hold's: the premise, not a check
    assert f["slave_in_force_mode"] and f["slave_force_min_N"] > 1.0, f
    assert f["slave_displacement_mm"] < SLAVE_MM, f
    assert f["slave_force_rise_N"] < FORCE_N, f
    assert f["hand_motion_mm"] < HAND_MM, f
    assert f["after_force_over_felt_N"] < FORCE_N, f
    assert f["model_rendering_throughout"], f
    assert f["rendered_rate_max_N_per_s"] <= MODEL_RATE_N_PER_S + 1e-6, f
    m = pair.summary("master")["metrics"]
    assert m["task_completed"] and m["stable"], m
    if direction == "s2m":
        assert f["scale_min"] == 1.0, f  # the model rendered through the cut
    else:
        assert f["slave_held_s"] > 1.5, f  # the slave held for the master's silence
