"""Outages on a running pair: a one-way cut, a stalled process, bursty loss, a slow link.

Checked from the services' own series: the slave's measured force is never more than 0.5 N
above the largest force the operator felt at the handle in the preceding 200 ms (or, while
the slave holds or after it stalled, than the force when that began), nor more than 0.5 N
above the slave's force command limit (the task's 4 N target + 3 N; measured before these
limits: 12 N, 8 N, 8.5 N and 16 N for the faults below), and the run stays stable. Both
processes run on one machine, so their monotonic clocks agree and the two series align by
their start times (`t0_ns` in the summaries)."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import time

import numpy as np
import pytest
from pairs import Pair

from bridge.services.config import WatchdogConfig

pytestmark = pytest.mark.slow

MARGIN_N = 0.5
WINDOW_S = 0.2
F_LIMIT = 4.0 + 3.0
"""The slave's force limit for the 4 N press (`[limits] force_margin_N`, default 3 N)."""


def series(path) -> dict[str, np.ndarray]:
    names = path.read_text().splitlines()[0].split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {n: data[:, i] for i, n in enumerate(names)}


RECOVERY_S = 1.0


def excess_over_felt(pair: Pair, report: bool = False) -> float:
    """The largest f_e(t) - allowed(t) over the slave's samples, where allowed(t) is the
    largest force the operator felt over [t - 200 ms, t] (the master's last rendered force
    counts while the master is stalled: the device keeps it), and, while the slave holds
    for the master's silence or stalls itself and for 1 s after, also the force it
    measured when that began (holding never presses harder than at the moment the hold
    began; a stalled robot cannot release faster than it resumes)."""
    ms, ss = pair.summary("master"), pair.summary("slave")
    m = series(pair.tmp / "master" / "series.csv")
    s = series(pair.tmp / f"slave{pair.n_slave}" / "series.csv")
    t_m = m["t_s"] + ms["t0_ns"] * 1e-9
    t_s = s["t_s"] + ss["t0_ns"] * 1e-9
    felt = m["f_m"]  # what the device rendered (after the watchdog's scale)
    f_e, holding = s["f_e"], s["holding"] > 0.5
    # episodes: a gap in the slave's own series (a stall) or a hold for the master's silence
    start_of = np.full(len(t_s), -1)
    for i in range(1, len(t_s)):
        if t_s[i] - t_s[i - 1] > 0.05 or (holding[i] and not holding[i - 1]):
            start_of[i] = i - 1 if t_s[i] - t_s[i - 1] > 0.05 else i
    worst, where = -np.inf, None
    f_hold, t_end_hold = 0.0, -np.inf
    for i, t in enumerate(t_s):
        if start_of[i] >= 0:
            f_hold = f_e[start_of[i]]
        if holding[i] or start_of[i] >= 0:
            t_end_hold = t + RECOVERY_S
        if t < t_m[0] + WINDOW_S or t > t_m[-1]:
            continue
        j0 = max(0, np.searchsorted(t_m, t - WINDOW_S) - 1)
        j1 = np.searchsorted(t_m, t, side="right")
        allowed = felt[j0:j1].max()
        if t <= t_end_hold:
            allowed = max(allowed, f_hold)
        if f_e[i] - allowed > worst:
            worst, where = f_e[i] - allowed, (t - t_s[0], f_e[i], allowed)
    if report:
        print("worst excess", worst, "at (t_s, f_e, allowed)", where)
    return float(worst)


def check(pair: Pair, what: str) -> None:
    s = series(pair.tmp / f"slave{pair.n_slave}" / "series.csv")
    excess = excess_over_felt(pair)
    print(
        f"{what}: slave f_e max {s['f_e'].max():.2f} N, over the felt force by at most "
        f"{excess:.2f} N (rule: {MARGIN_N} N)"
    )
    assert excess <= MARGIN_N
    # the limit bounds the command; the measured force adds sensor noise and tracking error
    assert s["f_e"].max() <= F_LIMIT + MARGIN_N
    # the handle: the rendered force changes at most at the model rate limit plus the
    # watchdog's ramp of the largest force (400 N/s + 20 N / 50 ms), never in a jump. The
    # model's limit is per control period (1 ms): a loop catching up after a late wake-up
    # runs periods closer together, so a step is measured against at least one period
    m = series(pair.tmp / "master" / "series.csv")
    rate = np.abs(np.diff(m["f_m"])) / np.maximum(np.diff(m["t_s"]), 1e-3)
    assert rate.max() <= 400.0 + 20.0 / 0.05


def link(pair: Pair, role: str, **settings) -> dict:
    q = ";".join(f"{k}={v}" for k, v in settings.items())
    r = pair.query(f"ammt/{pair.pair}/{role}/link?{q}")
    assert r is not None and "error" not in r, r
    return r


def finish(pair: Pair) -> dict:
    assert pair.wait_master(90) == 0
    assert pair.stop("slave") == 0
    return pair.summary("master")["metrics"]


def start(pair_factory, **kw) -> Pair:
    pair = pair_factory(delay_ms=20.0, duration_s=kw.pop("duration_s", 18.0), **kw)
    pair.start_slave()
    pair.start_master()
    pair.wait_master_state(lambda s: s["f_m"] > 2.5, 30, "contact")
    return pair


@pytest.mark.parametrize("direction", ["s2m", "m2s"])
def test_a_two_second_one_way_cut(pair_factory, direction):
    """Measured before, s2m cut: 12 N peak, 8.1 N sustained (3x the target)."""
    pair = start(pair_factory)
    role = "slave" if direction == "s2m" else "master"
    link(pair, role, loss=1)
    time.sleep(2.0)
    link(pair, role, loss=0)
    m = finish(pair)
    check(pair, f"{direction} cut 2 s")
    assert m["stable"]
    # and the press went on: before the m2s scale, the s2m cut released the contact while
    # the operator pressed on, nothing was rendered and the handle fell through to -190 mm
    assert m["task_completed"], m


def long_hold(pair_factory, tmp_path, **kw) -> Pair:
    """A pair whose simulated operator holds the press for a minute and that runs until it
    is stopped (`[subject] hold_s`, `[master] duration_s = 0`)."""
    cfg = tmp_path / "long-hold.toml"
    cfg.write_text("[subject]\nhold_s = 60.0\n[master]\nstop_when_done = false\n")
    pair = pair_factory(delay_ms=20.0, duration_s=0.0, extra_master=["-c", str(cfg)], **kw)
    pair.start_slave()
    pair.start_master()
    pair.wait_master_state(lambda s: s["f_m"] > 2.5, 30, "contact")
    time.sleep(1.0)  # into the hold
    return pair


def final_line(log) -> str:
    lines = [x for x in log.read_text().splitlines() if "stopped cleanly" in x or " ended " in x]
    assert lines, log.read_text()[-2000:]
    return lines[-1]


@pytest.mark.parametrize(
    "role,stall_s", [("slave", 3.0), ("master", 3.0), ("slave", 10.0), ("master", 10.0)]
)
def test_a_stalled_network_process_is_silence_then_the_pair_presses_again(
    pair_factory, tmp_path, role, stall_s
):
    """SIGSTOP of a service's network process (its servo runs on): the other side and its
    own servo see silence and fail safe (the master renders its model through
    `[watchdog] render_ms`, then ramps its force to zero; the slave holds); after SIGCONT
    the pair re-forms and presses again within 2 s, nothing is restarted, the services end
    when asked with exit 0, and their final lines name the stall. Measured before: the
    servos ended themselves 0.6 s into the stall and the run ended "cleanly"."""
    pair = long_hold(pair_factory, tmp_path)
    proc = pair.slave if role == "slave" else pair.master
    assert proc is not None
    os.kill(proc.pid, signal.SIGSTOP)
    time.sleep(stall_s)
    os.kill(proc.pid, signal.SIGCONT)
    t_cont = time.monotonic()
    time.sleep(4.0)  # pressing again, then a while of it
    assert pair.master is not None and pair.master.poll() is None  # neither side ended
    assert pair.slave is not None and pair.slave.poll() is None
    assert pair.stop("master") == 0
    assert pair.stop("slave") == 0
    ms = pair.summary("master")
    m = series(pair.tmp / "master" / "series.csv")
    t_m = m["t_s"] + ms["t0_ns"] * 1e-9
    # during the stall the master rendered its model through `render_ms` (5 s): the
    # operator felt the contact (scale 1), then, in a longer stall, nothing (scale 0) ...
    render_s = WatchdogConfig().render_ms * 1e-3
    t_stop = t_cont - stall_s
    through = (t_m > t_stop + 0.2) & (t_m < min(t_cont, t_stop + render_s) - 0.2)
    assert through.any() and m["watchdog_scale"][through].min() == 1.0
    if stall_s > render_s + 1.0:
        ramped = (t_m > t_stop + render_s + 0.5) & (t_m < t_cont - 0.2)
        assert ramped.any() and m["watchdog_scale"][ramped].max() == 0.0
    # ... and once it was over, the press again: the rendered force back above 2.5 N
    again = np.flatnonzero((t_m > t_cont) & (m["f_m"] > 2.5) & (m["watchdog_scale"] == 1.0))
    assert len(again), "the master never pressed again"
    resumed_s = t_m[again[0]] - t_cont
    print(f"SIGSTOP {role} network {stall_s} s: pressing again {resumed_s:.2f} s after SIGCONT")
    assert resumed_s < 2.0
    check(pair, f"SIGSTOP {role} network {stall_s} s")
    # the stalled side's servo saw its network process stall, the other side lost the pair;
    # both final lines say so
    own = final_line(pair.tmp / f"{role}{'1' if role == 'slave' else ''}.log")
    got = re.search(r"network stalls (\d+) \(longest ([\d.]+) s\)", own)
    assert got and int(got[1]) >= 1 and float(got[2]) > 0.8 * stall_s, own
    other = final_line(pair.tmp / ("master.log" if role == "slave" else "slave1.log"))
    got = re.search(r"pair losses (\d+) \(longest ([\d.]+) s\)", other)
    assert got and int(got[1]) >= 1 and float(got[2]) > 0.8 * stall_s, other


def test_a_network_stall_past_the_bound_ends_the_service_with_exit_1(pair_factory, tmp_path):
    cfg = tmp_path / "bound.toml"
    cfg.write_text("[watchdog]\nstall_limit_s = 2.0\n")
    pair = long_hold(pair_factory, tmp_path, extra_slave=["-c", str(cfg)])
    assert pair.slave is not None
    os.kill(pair.slave.pid, signal.SIGSTOP)
    time.sleep(4.0)
    os.kill(pair.slave.pid, signal.SIGCONT)
    assert pair.slave.wait(30) == 1
    line = final_line(pair.tmp / "slave1.log")
    assert "ended (the network process was stalled for" in line, line
    assert "stall_limit_s = 2" in line, line
    assert pair.stop("master") == 0  # the master holds on, its slave silent


def test_a_servo_stall_past_the_bound_ends_the_service_with_exit_1(pair_factory, tmp_path):
    cfg = tmp_path / "bound.toml"
    cfg.write_text("[watchdog]\nstall_limit_s = 2.0\n")
    pair = long_hold(pair_factory, tmp_path, extra_slave=["-c", str(cfg)])
    st = pair.status("slave")
    assert st is not None
    servo = st["servo"]["pid"]
    os.kill(servo, signal.SIGSTOP)
    try:
        assert pair.slave is not None and pair.slave.wait(30) == 1
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(servo, signal.SIGCONT)
    log = (pair.tmp / "slave1.log").read_text()
    assert "the servo process was stalled for" in log and "stall_limit_s = 2" in log, log[-2000:]
    assert pair.stop("master") == 0


def test_bursty_loss(pair_factory):
    """Measured before: 20 % loss with correlation 0.9 on both directions gave 8.5 N."""
    pair = start(pair_factory)
    for role in ("master", "slave"):
        link(pair, role, loss=0.2, loss_corr=0.9)
    time.sleep(4.0)
    for role in ("master", "slave"):
        link(pair, role, loss=0, loss_corr=0)
    finish(pair)
    check(pair, "bursty loss 20 %, correlation 0.9, 4 s")


def test_a_rate_limit_below_the_traffic(pair_factory):
    """Measured before: 300 kbps on m2s queued without bound (p50 5.9 s, p99 11.6 s) and
    pressed at 16 N with no watchdog event."""
    pair = start(pair_factory)
    link(pair, "master", rate_kbps=300)
    time.sleep(4.0)
    st = pair.status("slave")
    link(pair, "master", rate_kbps=0)
    finish(pair)
    assert st["m2s"]["delay_ms_p99"] is None or st["m2s"]["delay_ms_p99"] < 1000.0
    check(pair, "300 kbps on m2s, 4 s")
