"""The mode logic of Sec. III on both sides, driven directly (no simulator): a scripted
master position, a 1-D linear environment f_e = k max(0, -x_s), a robot that follows its
command through a first-order lag (or exactly), and zero delay: each side's `message(t)` is
passed to the other side's next `step`."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import pytest

from bridge.control.limits import SafetyLimits
from bridge.control.master import MasterController, MasterMode
from bridge.control.params import ControlParams, Scheme
from bridge.control.slave import REGAIN_NS, REPRESS_M, TOUCH_F_SN, SlaveController, SlaveMode
from bridge.control.watchdog import ArrivalWatchdog
from bridge.wire.messages import MasterToSlave, SlaveToMaster

DT = 1e-3
DT_NS = 1_000_000
TOP = 0.005  # the master starts 5 mm above the surface (x* = 0)


def scripted_path(
    depth: float = -0.010,
    hover: float = -0.0008,
    v_down: float = 0.01,
    v_up: float = 0.01,
    hover_s: float = 2.0,
) -> list[float]:
    """Down at v_down to `depth`, back up at 10 mm/s to `hover` (barely pressing) and stay
    there `hover_s` (the slave's force decays to the master's near-zero command), then up
    at v_up to TOP and stay 0.5 s."""
    xs: list[float] = []
    x = TOP
    while x > depth:
        xs.append(x)
        x -= v_down * DT
    while x < hover:
        xs.append(x)
        x += 0.01 * DT
    xs += [hover] * int(hover_s / DT)
    x = hover
    while x < TOP:
        xs.append(x)
        x += v_up * DT
    xs += [TOP] * int(0.5 / DT)
    return xs


@dataclass
class Row:
    i: int
    x_m: float
    x_s: float
    f_e: float
    m2s: MasterToSlave
    s2m: SlaveToMaster
    s2m_in: SlaveToMaster | None
    cmd: float
    master_mode: MasterMode
    slave_mode: SlaveMode
    f_m: float
    jump: float | None


def run(
    params: ControlParams,
    path: list[float],
    k_env: float = 300.0,
    lag_s: float = 0.0,
    scale_at: Callable[[int], float] = lambda i: 1.0,
    k_env_at: Callable[[int], float] | None = None,
    limits: SafetyLimits | None = None,
    sample_every: int = 1,
    flag_repeats: bool = True,
    position_every: int = 1,
) -> tuple[list[Row], MasterController, SlaveController]:
    """The pair in lockstep over `path` (master positions, one per period). `scale_at(i)`:
    the master watchdog's scale in period i; `k_env_at(i)`: the object's stiffness then
    (default `k_env` throughout); `limits`: the slave's receive-side limits (none: the paper's
    law unguarded); `sample_every`: the force sensor takes a new sample every this many
    periods and repeats it in between, and the robot's measured position every
    `position_every` periods, which the slave is told (`fresh`) when `flag_repeats`."""
    master = MasterController(params, DT)
    slave = SlaveController(params, DT)
    if limits is not None:
        slave.set_limits(limits, (0.0, 0.0, path[0]))
    x_s = path[0]
    s2m: SlaveToMaster | None = None
    rows: list[Row] = []
    f_e = 0.0
    x_meas = x_s
    for i, x_m in enumerate(path):
        t = i * DT_NS
        s2m_in = s2m
        master.step((0.0, 0.0, x_m), (0.0, 0.0, 0.0), s2m_in)
        m2s = master.message(t, scale_at(i))
        new_f, new_x = i % sample_every == 0, i % position_every == 0
        if new_f:
            f_e = max(0.0, -(k_env if k_env_at is None else k_env_at(i)) * x_s)
        if new_x:
            x_meas = x_s
        fresh = (new_f and new_x) or not flag_repeats
        cmd = slave.step(t, (0.0, 0.0, x_meas), f_e, m2s, fresh)[2]
        s2m = slave.message(t)
        rows.append(
            Row(
                i,
                x_m,
                x_s,
                f_e,
                m2s,
                s2m,
                s2m_in,
                cmd,
                master.mode,
                slave.mode,
                master.f_m,
                master.jump,
            )
        )
        x_s = cmd if lag_s == 0.0 else x_s + (cmd - x_s) * DT / lag_s
    return rows, master, slave


def distinct(seq):
    out = []
    for v in seq:
        if not out or out[-1] != v:
            out.append(v)
    return out


SLAVE_SEQUENCE = [
    SlaveMode.FREE,
    SlaveMode.HOLD_CONTACT,
    SlaveMode.FORCE,
    SlaveMode.HOLD_RELEASE,
    SlaveMode.FREE,
]
MASTER_SEQUENCE = [MasterMode.IDLE, MasterMode.RENDERING, MasterMode.IDLE]


# ------------------------------------------------------------------------- adaptive scheme


@pytest.mark.parametrize("k_env, hover_s", [(300.0, 2.0), (300.0, 0.0)])
def test_adaptive_press_and_release_mode_sequence(k_env, hover_s):
    """One press and release. The robot lags its command by 30 ms (Sec. V): with a robot
    that jumps to its command the release exercises the re-contact hysteresis below."""
    p = ControlParams()
    rows, master, slave = run(p, scripted_path(hover_s=hover_s), k_env=k_env, lag_s=0.03)
    assert distinct(r.slave_mode for r in rows) == SLAVE_SEQUENCE
    assert distinct(r.master_mode for r in rows) == MASTER_SEQUENCE

    i_hc = next(r.i for r in rows if r.slave_mode is SlaveMode.HOLD_CONTACT)
    i_fc = next(r.i for r in rows if r.slave_mode is SlaveMode.FORCE)
    i_hr = next(r.i for r in rows if r.slave_mode is SlaveMode.HOLD_RELEASE)
    i_free = next(r.i for r in rows[i_hr:] if r.slave_mode is SlaveMode.FREE)
    i_render = next(r.i for r in rows if r.master_mode is MasterMode.RENDERING)
    i_idle = next(r.i for r in rows[i_render:] if r.master_mode is MasterMode.IDLE)

    # FREE: position control, the command is the master position
    for r in rows[:i_hc]:
        assert r.cmd == r.m2s.x_m[2]
        assert not r.s2m.contact
    # HOLD_CONTACT on the first stiffness: contact reported with segment 1, position held
    hc = rows[i_hc]
    assert hc.s2m.contact and hc.s2m.segment == 1 and hc.s2m.episode == 1
    assert hc.s2m.k == pytest.approx(k_env, rel=0.01)
    assert hc.f_e > p.f_sn
    assert hc.cmd == hc.x_s
    assert {r.cmd for r in rows[i_hc:i_fc]} == {hc.cmd}
    for r in rows[i_hc:i_fc]:
        assert not (r.m2s.rendering and r.m2s.f_md >= r.f_e)
    # the master starts rendering on the first message that carries a stiffness, from zero
    assert i_render == i_hc + 1
    assert rows[i_render].s2m_in.segment == 1
    assert rows[i_render].f_m == 0.0
    # FORCE once the master's force command reaches the measured force
    fc = rows[i_fc]
    assert fc.m2s.rendering and fc.m2s.f_md >= fc.f_e
    assert fc.m2s.f_md > 0.0
    for r in rows[i_fc:i_hr]:
        assert r.f_e > p.f_sn
        assert r.s2m.contact
    # the slave pressed: the force followed the master's model well past the first contact
    assert max(r.f_e for r in rows[i_fc:i_hr]) > 2.0
    # HOLD_RELEASE when f_e <= f_sn; contact is off from then on, the position is held
    hr = rows[i_hr]
    assert hr.f_e <= p.f_sn
    assert not hr.s2m.contact
    assert {r.cmd for r in rows[i_hr:i_free]} == {hr.x_s}
    for r in rows[i_hr + 1 : i_free]:  # the switch back is checked from the next period on
        assert r.m2s.x_m[2] < r.x_s - p.reach_tol
    # master drops the model on the first message with contact False
    assert i_idle == i_hr + 1
    assert not rows[i_idle].s2m_in.contact
    assert all(r.f_m == 0.0 for r in rows[i_idle:])
    # FREE when the master's position has come back to the slave
    fr = rows[i_free]
    assert fr.m2s.x_m[2] >= fr.x_s - p.reach_tol
    assert fr.cmd == fr.m2s.x_m[2]
    # eq. (12) end to end: no stiffness update changed the rendered force
    jumps = [r.jump for r in rows if r.jump is not None]
    assert len(jumps) > 10
    assert all(j == 0.0 for j in jumps)
    assert slave.rejected_stale == 0 and master.rejected_stale == 0


# Regression: a slave that leaves contact while the tool still touches the object (release
# with the master a little below the slave, or a withdrawal from HOLD_CONTACT) must not start
# a second, phantom contact from the unloading: contact detection re-arms only once f_e has
# fallen below f_sn / 2.
@pytest.mark.parametrize(
    "k_env, lag_s, v_up",
    [
        (300.0, 0.0, 0.01),  # robot = command: a full second HOLD_CONTACT / RENDERING
        (3000.0, 0.03, 0.01),  # 30 ms lag on a stiff object
        (300.0, 0.03, 0.01),  # the passing walk above: a second episode is started silently
    ],
)
def test_adaptive_release_has_no_spurious_second_contact(k_env, lag_s, v_up):
    rows, master, slave = run(ControlParams(), scripted_path(v_up=v_up), k_env=k_env, lag_s=lag_s)
    assert distinct(r.slave_mode for r in rows) == SLAVE_SEQUENCE
    assert distinct(r.master_mode for r in rows) == MASTER_SEQUENCE
    assert slave.episode == 1


@pytest.mark.parametrize("k_env", [1000.0, 3000.0])
def test_adaptive_slow_withdrawal_reload_is_a_felt_contact(k_env):
    """A slow withdrawal (1 mm/s) on a stiff object: HOLD_RELEASE ends with the master up to
    reach_tol below the slave, which then follows it down into the object and loads it again
    by more than f_sn. That is a real press (the hand is inside the object), so it is a second
    contact and the master renders it; before the resting-contact fix it was pushed unfelt."""
    p = ControlParams()
    rows, master, slave = run(p, scripted_path(v_up=0.001), k_env=k_env, lag_s=0.03)
    assert slave.episode == 2
    assert distinct(r.master_mode for r in rows) == MASTER_SEQUENCE + MASTER_SEQUENCE[1:]
    i_free = next(
        i
        for i in range(1, len(rows))
        if rows[i - 1].slave_mode is SlaveMode.HOLD_RELEASE and rows[i].slave_mode is SlaveMode.FREE
    )
    i_second = next(r.i for r in rows[i_free:] if r.slave_mode is not SlaveMode.FREE)
    between = rows[i_free:i_second]
    assert any(r.x_m < r.x_s for r in between)  # the slave followed the master down
    lowest = min(range(len(between)), key=lambda i: between[i].f_e)
    assert max(r.f_e for r in between[lowest:]) > between[lowest].f_e + p.f_sn  # a reload


def rest_and_press_again(rest: float, depth: float = -0.010) -> list[float]:
    """One press and release to `rest`, where the tool still rests on the object with
    f_sn / 2 < f_e < f_sn, a second held, then down again to `depth` and held 1 s."""
    path = scripted_path(hover=rest, hover_s=1.0)
    end = path.index(rest) + int(1.0 / DT)
    path = path[:end]
    x = rest
    while x > depth:
        path.append(x)
        x -= 0.01 * DT
    return path + [depth] * int(1.0 / DT)


# Regression (found by the JND explorer): after a release that leaves the tool resting on the
# object (f_e between f_sn / 2 and f_sn), contact detection never re-armed, and the next press
# was tracked in position mode with nothing rendered: 3 N at the slave (10 N at 1000 N/m), 0 N
# at the handle, the operator pushing on.
@pytest.mark.parametrize("k_env", [300.0, 1000.0])
def test_adaptive_press_from_resting_contact_is_felt(k_env):
    p = ControlParams()
    rest = -0.75 * p.f_sn / k_env  # f_e = 0.075 N
    rows, master, slave = run(p, rest_and_press_again(rest), k_env=k_env, lag_s=0.03)
    assert distinct(r.slave_mode for r in rows) == SLAVE_SEQUENCE + SLAVE_SEQUENCE[1:3]
    assert slave.episode == 2
    i_rest = len(rows) - int(1.0 / DT) - int((rest + 0.010) / (0.01 * DT)) - 1
    resting = [r.f_e for r in rows[i_rest - 500 : i_rest]]
    assert 0.5 * p.f_sn < min(resting) and max(resting) < p.f_sn
    last = rows[-1]
    assert last.master_mode is MasterMode.RENDERING
    # the handle feels what the robot does, within the estimator's and controller's error
    assert last.f_e > 10 * p.f_sn
    assert abs(last.f_m - last.f_e) < 0.2 * last.f_e


def withdraw_path() -> list[float]:
    """Down to -0.9 mm (the first stiffness arrives, f_md stays below f_e), then back up."""
    path = []
    x = TOP
    while x > -0.0009:
        path.append(x)
        x -= 0.01 * DT
    while x < TOP:
        path.append(x)
        x += 0.01 * DT
    return path


def test_adaptive_hold_contact_withdraw_returns_to_free():
    """The addition to the paper: withdrawing above the held position before pressing hard
    enough ends the contact (slave FREE, master IDLE)."""
    p = ControlParams()
    rows, master, slave = run(p, withdraw_path(), lag_s=0.03)
    slave_modes = distinct(r.slave_mode for r in rows)
    master_modes = distinct(r.master_mode for r in rows)
    assert slave_modes[:3] == [SlaveMode.FREE, SlaveMode.HOLD_CONTACT, SlaveMode.FREE]
    assert master_modes[:3] == MASTER_SEQUENCE
    assert SlaveMode.FORCE not in slave_modes
    i_hc = next(r.i for r in rows if r.slave_mode is SlaveMode.HOLD_CONTACT)
    i_back = next(r.i for r in rows[i_hc:] if r.slave_mode is SlaveMode.FREE)
    for r in rows[i_hc + 1 : i_back]:
        assert r.m2s.x_m[2] < r.x_s + p.reach_tol
        assert r.m2s.f_md < r.f_e
    back = rows[i_back]
    assert back.m2s.x_m[2] >= back.x_s + p.reach_tol
    assert back.cmd == back.m2s.x_m[2]
    assert not back.s2m.contact
    assert rows[i_back + 1].master_mode is MasterMode.IDLE


def test_adaptive_withdraw_has_no_spurious_second_contact():
    rows, master, slave = run(ControlParams(), withdraw_path(), lag_s=0.03)
    assert distinct(r.slave_mode for r in rows) == [
        SlaveMode.FREE,
        SlaveMode.HOLD_CONTACT,
        SlaveMode.FREE,
    ]
    assert distinct(r.master_mode for r in rows) == MASTER_SEQUENCE
    assert slave.episode == 1


def press_and_hold(hold_s: float, depth: float = -0.010) -> list[float]:
    """Down at 10 mm/s from TOP to `depth`, then held there `hold_s`."""
    path = []
    x = TOP
    while x > depth:
        path.append(x)
        x -= 0.01 * DT
    return path + [depth] * int(hold_s / DT)


def watchdog_scales(n: int, i_silent: int, silent_s: float) -> list[float]:
    """The master watchdog's scale (the services' defaults: 50 ms timeout, 50 ms down, 200 ms
    back up) when the slave's messages stop arriving for `silent_s` from period i_silent."""
    wd = ArrivalWatchdog(50_000_000, 50_000_000, 200_000_000)
    i_back = i_silent + int(silent_s / DT)
    last = None
    out = []
    for i in range(n):
        if not i_silent <= i < i_back:
            last = i * DT_NS
        out.append(wd.step(i * DT_NS, last))
    return out


def first(rows: list[Row], pred: Callable[[Row], bool], start: int = 0) -> int:
    return next(r.i for r in rows[start:] if pred(r))


# Regression (a demo run on a loaded machine, and the one-way cut in test_outages.py): while
# the master's watchdog scaled its force towards zero, the slave's force control followed
# the command down, f_e fell below f_sn and the slave took it for a release. The master then
# dropped its model with the operator still pressing, the slave held, and the operator fell
# through to -190 mm with nothing rendered. Then (issue 24): the slave no longer released,
# but it followed the command to zero, off the object (33 mm measured in the services), and
# pressed back in from the air when the scale came back. Now it keeps a touch.
@pytest.mark.parametrize("guarded", [False, True])
@pytest.mark.parametrize("silent_s", [1.0, 2.0])
def test_adaptive_watchdog_ramp_keeps_a_touch(silent_s, guarded):
    p = ControlParams()
    path = press_and_hold(5.0)
    i_silent = len(path) - int(4.0 / DT)
    scales = watchdog_scales(len(path), i_silent, silent_s)
    limits = SafetyLimits.from_task(4.0, centre=(0.0, 0.0, 0.0)) if guarded else None
    rows, master, slave = run(p, path, lag_s=0.03, scale_at=scales.__getitem__, limits=limits)
    i_off = first(rows, lambda r: r.m2s.scale < 1.0)
    i_on = first(rows, lambda r: r.m2s.scale == 1.0, i_off)
    touch = TOUCH_F_SN * p.f_sn
    # the case: the command fell with the scale, below f_sn
    assert min(r.m2s.f_md for r in rows[i_off:i_on]) < p.f_sn
    # the slave followed it down, never pressing harder than before, to a touch: on the
    # object (above f_sn) all along, and at the touch once the scale had been 0 a while
    f0 = rows[i_off - 1].f_e
    assert max(r.f_e for r in rows[i_off:i_on]) <= f0 + 1e-9
    assert min(r.f_e for r in rows[i_off : i_on + 1]) > p.f_sn
    i_zero = first(rows, lambda r: r.m2s.scale == 0.0, i_off)
    i_up = first(rows, lambda r: r.m2s.scale > 0.0, i_zero)
    assert rows[i_up - 1].f_e < 0.2 * f0
    if i_up - i_zero > 1500:  # 1.5 s at scale 0: force control has settled at the touch
        assert rows[i_up - 1].f_e == pytest.approx(touch, abs=0.02)
    # and the contact held: no release, the model kept rendering, the force came back
    assert distinct(r.slave_mode for r in rows) == SLAVE_SEQUENCE[:3]
    i_render = first(rows, lambda r: r.master_mode is MasterMode.RENDERING)
    assert all(r.master_mode is MasterMode.RENDERING for r in rows[i_render:])
    assert all(r.s2m.contact for r in rows[first(rows, lambda r: r.s2m.contact) :])
    # without a step: over the master's ramp back up the slave's force changes no faster
    # than the command does (plus the controller's lag: 10 %)
    i_back = i_on + 300
    df_e = max(
        abs(b.f_e - a.f_e)
        for a, b in zip(rows[i_on - 200 : i_back], rows[i_on - 199 : i_back + 1], strict=True)
    )
    df_md = max(
        abs(b.m2s.f_md - a.m2s.f_md)
        for a, b in zip(rows[i_on - 200 : i_back], rows[i_on - 199 : i_back + 1], strict=True)
    )
    assert df_e <= 1.1 * df_md
    assert rows[-1].f_e == pytest.approx(rows[-1].m2s.f_md, rel=0.05)
    assert slave.episode == 1


def test_adaptive_release_during_the_watchdog_ramp_ends_the_contact_when_it_is_back():
    """The operator lets go while the slave is silent to the master: the slave kept a touch
    during the ramp (never more than it pressed before); with the scale back at 1 the
    command is low, which is a release as soon as f_e is below f_sn (not REGAIN_NS later:
    the command says the operator let go); then FREE once the master is above."""
    p = ControlParams()
    path = press_and_hold(1.0)
    i_silent = len(path) - int(0.5 / DT)
    path += [TOP] * int(3.0 / DT)
    scales = watchdog_scales(len(path), i_silent, 1.0)
    rows, master, slave = run(p, path, lag_s=0.03, scale_at=scales.__getitem__)
    assert distinct(r.slave_mode for r in rows) == SLAVE_SEQUENCE
    i_off = first(rows, lambda r: r.m2s.scale < 1.0)
    i_on = first(rows, lambda r: r.m2s.scale == 1.0, i_off)
    f0 = rows[i_off - 1].f_e
    assert max(r.f_e for r in rows[i_off:i_on]) <= f0 + 1e-9  # never pressed harder
    assert min(r.f_e for r in rows[i_off:i_on]) > p.f_sn  # kept a touch
    i_release = first(rows, lambda r: r.slave_mode is SlaveMode.HOLD_RELEASE)
    assert i_release >= i_on
    assert all(r.m2s.f_md <= p.f_sn for r in rows[i_on:i_release])
    assert i_release - i_on < REGAIN_NS // DT_NS
    assert rows[-1].master_mode is MasterMode.IDLE


@pytest.mark.parametrize("guarded", [False, True])
def test_adaptive_object_gone_after_the_watchdog_ramp_releases_after_regain(guarded):
    """The object is gone when the slave is heard again and the operator still presses: the
    force cannot come back, and the contact ends REGAIN_NS after the scale is back at 1,
    having pressed into nothing at most at the contact speed limit until then."""
    p = ControlParams()
    path = press_and_hold(3.0)
    i_silent = len(path) - int(2.0 / DT)
    scales = watchdog_scales(len(path), i_silent, 0.3)
    i_gone = i_silent + 100
    rows, master, slave = run(
        p,
        path,
        lag_s=0.03,
        scale_at=scales.__getitem__,
        k_env_at=lambda i: 300.0 if i < i_gone else 0.0,
        limits=SafetyLimits.from_task(4.0, centre=(0.0, 0.0, 0.0)) if guarded else None,
    )
    i_off = first(rows, lambda r: r.m2s.scale < 1.0, i_silent)
    i_on = first(rows, lambda r: r.m2s.scale == 1.0, i_off)
    i_release = first(rows, lambda r: r.slave_mode is SlaveMode.HOLD_RELEASE)
    assert all(r.f_e == 0.0 for r in rows[i_on:i_release])
    assert all(r.m2s.f_md > p.f_sn for r in rows[i_on:i_release])  # the operator presses
    # REGAIN_NS from the last period with the scale below 1
    assert i_release - (i_on - 1) == REGAIN_NS // DT_NS
    v_press = slave.fc.v_press
    travel = rows[i_gone].x_s - min(r.cmd for r in rows[i_gone:])
    assert travel <= v_press * (i_release - i_gone) * DT + 1e-9
    # then it goes no deeper: it holds where it is, or, if it went below the master's
    # position, follows the master back up in FREE
    deepest = rows[i_release - 1].cmd
    assert all(r.cmd >= deepest for r in rows[i_release:])
    r = rows[i_release]
    below = r.m2s.x_m[2] >= r.x_s - p.reach_tol
    assert rows[-1].slave_mode is (SlaveMode.FREE if below else SlaveMode.HOLD_RELEASE)


# Regression (the demo with the FRI stand-ins, CI under load): a light first touch went to
# FORCE at f_e just above f_sn, a dip released it, the master dropped its model, and the
# slave held in HOLD_RELEASE while the handle sank 170 mm with nothing rendered.
def test_adaptive_pressing_on_after_a_release_finds_the_contact_again():
    p = ControlParams()
    path = press_and_hold(0.5, -0.030)  # on down to -30 mm: the operator feels nothing
    i_dip = next(i for i, x in enumerate(path) if x < -0.006)
    # the object gives way for 40 ms mid-press: f_e 0, a release by the paper's rule
    rows, master, slave = run(
        p,
        path,
        lag_s=0.03,
        k_env_at=lambda i: 0.0 if i_dip <= i < i_dip + 40 else 300.0,
    )
    modes = distinct(r.slave_mode for r in rows)
    assert modes[:5] == SLAVE_SEQUENCE  # released, then FREE again ...
    i_rel = first(rows, lambda r: r.slave_mode is SlaveMode.HOLD_RELEASE)
    i_free = first(rows, lambda r: r.slave_mode is SlaveMode.FREE, i_rel)
    # ... because the master went REPRESS_M deeper, not back up
    assert rows[i_free].m2s.x_m[2] < rows[i_rel].m2s.x_m[2] - REPRESS_M + 1e-4
    assert rows[i_free].m2s.x_m[2] < rows[i_free].x_s - p.reach_tol
    assert modes[5:] == [SlaveMode.HOLD_CONTACT, SlaveMode.FORCE]
    assert slave.episode == 2
    last = rows[-1]
    assert last.master_mode is MasterMode.RENDERING
    assert last.f_e > 10 * p.f_sn
    assert abs(last.f_m - last.f_e) < 0.2 * last.f_e


def test_adaptive_hold_release_waits_while_the_master_stays():
    """The paper's rule stands when the master neither comes back nor presses on: the slave
    holds (here the object gives way at the end of the press and the operator stays)."""
    p = ControlParams()
    path = press_and_hold(1.0)
    i_dip = len(path) - 500
    rows, master, slave = run(p, path, lag_s=0.03, k_env_at=lambda i: 0.0 if i >= i_dip else 300.0)
    assert distinct(r.slave_mode for r in rows) == SLAVE_SEQUENCE[:4]
    i_rel = first(rows, lambda r: r.slave_mode is SlaveMode.HOLD_RELEASE)
    assert {r.cmd for r in rows[i_rel:]} == {rows[i_rel].x_s}


@pytest.mark.parametrize("scheme", [Scheme.MMT, Scheme.DIRECT])
@pytest.mark.parametrize("guarded", [False, True])
def test_position_control_into_a_stiff_object_stops_at_the_force_limit(scheme, guarded):
    """The slave tracks the master's position (the previous MMT, direct reflection): 10 mm
    into a 3000 N/m object is 30 N. Guarded, the contact force ceiling stops the robot at
    the force limit (7 N for the 4 N task), within what it moves in one period past it."""
    p = ControlParams(scheme=scheme)
    limits = SafetyLimits.from_task(4.0, centre=(0.0, 0.0, 0.0))
    rows, master, slave = run(
        p, press_and_hold(1.0), k_env=3000.0, lag_s=0.03, limits=limits if guarded else None
    )
    peak = max(r.f_e for r in rows)
    if not guarded:
        assert peak > 25.0  # the case the ceiling is for
        return
    step = max(abs(b.x_s - a.x_s) for a, b in zip(rows, rows[1:], strict=False))
    assert limits.f_limit < peak <= limits.f_limit + 3000.0 * step
    assert slave.limit_counts()["contact_force"]["clamps"] > 0
    assert rows[-1].f_e == pytest.approx(limits.f_limit, abs=3000.0 * step)


# ----------------------------------------------------------------------------- previous MMT


@pytest.mark.parametrize("lag_s", [0.0, 0.03])
def test_mmt_tracks_master_and_renders_fixed_reference_spring(lag_s):
    p = ControlParams(scheme=Scheme.MMT)
    rows, master, slave = run(p, scripted_path(hover=-0.008, hover_s=0.2), lag_s=lag_s)
    applied: tuple[int, int] | None = None
    k_applied = x_c = None
    rendered = 0
    n_updates = 0
    for r in rows:
        assert r.slave_mode is SlaveMode.TRACK
        assert r.cmd == r.m2s.x_m[2]
        msg = r.s2m_in
        if (
            msg is not None
            and msg.contact
            and msg.segment >= 1
            and (msg.episode, msg.segment) != applied
        ):
            applied = (msg.episode, msg.segment)
            k_applied, x_c = msg.k, msg.x_contact
            n_updates += 1
        if k_applied is None:
            assert r.f_m == 0.0
            assert r.master_mode is MasterMode.IDLE
        else:
            expected = min(max(-k_applied * (r.x_m - x_c), 0.0), p.f_max)
            assert r.f_m == pytest.approx(expected, rel=1e-12, abs=1e-12)
            assert r.master_mode is MasterMode.RENDERING
            rendered += r.f_m > 0.5
    assert rendered > 100
    assert n_updates > 10
    # k is the secant from the contact point x_c (where f_e already is f_sn): >= k_env
    assert 300.0 <= k_applied < 3000.0
    # the surface model survives the end of the contact (classic MMT)
    assert not rows[-1].s2m.contact
    assert master.mode is MasterMode.RENDERING
    assert rows[-1].f_m == 0.0  # above the surface


# ---------------------------------------------------------------------------- stale messages


def s2m_msg(seq, k=300.0, segment=1, episode=1, contact=True, x_contact=0.0, f_e=0.5):
    return SlaveToMaster(
        seq,
        seq * DT_NS,
        k,
        segment,
        episode,
        contact,
        x_contact,
        f_e,
        (0.0, 0.0, 0.0),
        int(SlaveMode.FORCE),
    )


@pytest.mark.parametrize("scheme", [Scheme.ADAPTIVE, Scheme.MMT])
def test_master_ignores_stale_messages(scheme):
    master = MasterController(ControlParams(scheme=scheme), DT)
    p = (0.0, 0.0, -0.002)
    v = (0.0, 0.0, 0.0)
    master.step(p, v, s2m_msg(5, k=300.0, segment=1))
    assert master.mode is MasterMode.RENDERING
    assert master.jump is not None
    p2 = (0.0, 0.0, -0.004)
    master.step(p2, v, None)
    f_before = master.f_m
    assert f_before > 0.0
    # same seq and older seq: a newer stiffness, and a contact end, both ignored
    master.step(p2, v, s2m_msg(5, k=900.0, segment=2))
    master.step(p2, v, s2m_msg(3, contact=False, segment=0, f_e=0.0))
    assert master.rejected_stale == 2
    assert master.jump is None
    assert master.model.k == 300.0
    assert master.f_m == f_before
    assert master.mode is MasterMode.RENDERING
    # a newer one is applied
    master.step(p2, v, s2m_msg(6, k=900.0, segment=2))
    assert master.rejected_stale == 2
    assert master.model.k == 900.0


def m2s_msg(seq, z, f_md=0.0, rendering=False):
    return MasterToSlave(seq, seq * DT_NS, (0.0, 0.0, z), (0.0, 0.0, 0.0), f_md, rendering)


def segment_ks(rows: list[Row]) -> list[float]:
    """The stiffness of each segment the slave sent, in order."""
    ks, seen = [], 0
    for r in rows:
        if r.s2m.segment != seen and r.s2m.segment > 0:
            seen = r.s2m.segment
            ks.append(r.s2m.k)
    return ks


@pytest.mark.parametrize("every", [2, 3, 5])
@pytest.mark.parametrize("repeats", ["sample_every", "position_every"])
def test_adaptive_estimator_skips_a_repeated_reading(repeats, every):
    """A sensor (or robot) slower than the loop repeats its last reading while the other
    moves on. Told which periods repeat one, the segment estimator sees only points on the
    linear object's line and every k_j is its stiffness; fed them as samples, an old force
    with a new position pulls the estimates down (by 2, 4 and 8 % here: the longer a
    reading repeats, the more), a new force with an old position pushes them up."""
    path = press_and_hold(1.0)
    told, _, _ = run(ControlParams(), path, lag_s=0.02, **{repeats: every})
    ks = segment_ks(told)
    assert len(ks) >= 5 and max(abs(k / 300.0 - 1.0) for k in ks) < 1e-9
    fooled, _, _ = run(ControlParams(), path, lag_s=0.02, flag_repeats=False, **{repeats: every})
    ks = segment_ks(fooled)
    assert len(ks) >= 5
    if repeats == "sample_every":
        assert all(k / 300.0 < 0.99 for k in ks)
    else:
        assert max(k / 300.0 for k in ks) > 1.01


@pytest.mark.parametrize("sample_every", [2, 3])
def test_adaptive_press_from_resting_contact_anchors_on_a_new_sample(sample_every):
    """A new press from a resting contact arms on one period and starts its segments on the
    next: when that one repeats the sensor's sample, the anchor waits for a new one (an old
    force with the new position would bias the press's first k_j)."""
    p = ControlParams()
    rest = -0.75 * p.f_sn / 300.0  # resting at f_e = 0.075 N, as in the test above
    rows, _, slave = run(p, rest_and_press_again(rest), lag_s=0.03, sample_every=sample_every)
    assert slave.episode == 2
    ks = segment_ks(rows)
    assert len(ks) >= 10 and max(abs(k / 300.0 - 1.0) for k in ks) < 1e-9


def test_mmt_rls_takes_only_the_new_samples():
    """The previous MMT's RLS estimate is updated on new samples only: the same as an RLS
    fed the contact's new samples alone."""
    from bridge.control.estimators import ForgettingRLS

    p = ControlParams(scheme=Scheme.MMT)
    rows, _, slave = run(p, press_and_hold(0.5), lag_s=0.02, sample_every=3)
    rls = ForgettingRLS(p.mmt_k0, p.mmt_rls_lambda, p0=p.mmt_rls_p0, k_min=p.k_min, k_max=p.k_max)
    x_c = None
    for r in rows:
        if x_c is None and r.f_e > p.f_sn:
            x_c = r.x_s
        if x_c is not None and r.i % 3 == 0:
            rls.step(x_c - r.x_s, r.f_e)
    assert x_c is not None and slave.contact and slave.k == rls.k
    fooled, _, fooled_slave = run(
        p, press_and_hold(0.5), lag_s=0.02, sample_every=3, flag_repeats=False
    )
    assert fooled_slave.k != rls.k


@pytest.mark.parametrize("scheme", [Scheme.ADAPTIVE, Scheme.MMT])
def test_slave_ignores_stale_messages(scheme):
    slave = SlaveController(ControlParams(scheme=scheme), DT)
    p_s = (0.0, 0.0, 0.01)
    assert slave.step(0, p_s, 0.0, m2s_msg(5, 0.012)) == (0.0, 0.0, 0.012)
    assert slave.step(DT_NS, p_s, 0.0, m2s_msg(5, 0.002)) == (0.0, 0.0, 0.012)
    assert slave.step(2 * DT_NS, p_s, 0.0, m2s_msg(4, -0.05)) == (0.0, 0.0, 0.012)
    assert slave.rejected_stale == 2
    assert slave.master.seq == 5
    assert slave.step(3 * DT_NS, p_s, 0.0, None) == (0.0, 0.0, 0.012)  # None is not stale
    assert slave.rejected_stale == 2
    assert slave.step(4 * DT_NS, p_s, 0.0, m2s_msg(6, 0.003)) == (0.0, 0.0, 0.003)
    assert slave.rejected_stale == 2


def test_slave_holds_still_before_any_master_message():
    slave = SlaveController(ControlParams(), DT)
    p_s = (0.01, 0.02, 0.03)
    assert slave.step(0, p_s, 0.0, None) == p_s
    assert slave.step(DT_NS, (0.0, 0.0, 0.0), 0.0, None) == p_s


def intruder(seq: int, z: float, f_md: float, boot: int = 0xBAD) -> MasterToSlave:
    """A master of another incarnation, commanding a deep position and a high force."""
    return MasterToSlave(seq, seq * DT_NS, (0.0, 0.0, z), (0.0, 0.0, 0.0), f_md, True, boot=boot)


@pytest.mark.parametrize("scheme", [Scheme.ADAPTIVE, Scheme.MMT])
def test_a_new_master_incarnation_starts_the_slave_afresh(scheme):
    """Measured before: a session that paired after the real master's 150 ms silence took
    over force control at once and pressed at the force limit. Another master incarnation
    now gets nothing of the old one's contact: the adaptive slave holds where it is while
    the new master stays below the robot, moves freely once it has come back, and takes a
    force command only after a contact of its own; the previous MMT's slave starts its
    estimate over."""
    p = ControlParams(scheme=scheme)
    rows, _, slave = run(p, press_and_hold(0.5), lag_s=0.02)
    was = rows[-1]
    assert slave.contact and slave.k > 0.0
    if scheme is Scheme.ADAPTIVE:
        assert was.slave_mode is SlaveMode.FORCE
    x_s = was.x_s
    t0 = len(rows) * DT_NS
    k_env = 300.0
    held = []
    for i in range(500):  # the intruder commands 20 mm deeper and 7 N
        t = t0 + i * DT_NS
        f_e = max(0.0, -k_env * x_s)
        cmd = slave.step(t, (0.0, 0.0, x_s), f_e, intruder(i + 1, x_s - 0.02, 7.0))[2]
        held.append(cmd)
        if scheme is Scheme.ADAPTIVE:
            x_s = cmd
    assert slave.new_masters == 1
    if scheme is Scheme.MMT:  # a contact of its own: a new episode, the estimate afresh
        assert slave.episode == was.s2m.episode + 1 and slave.contact
        return
    assert slave.mode is SlaveMode.HOLD_RELEASE and not slave.contact
    assert max(abs(c - was.x_s) for c in held) < 1e-12  # held, not pressed deeper
    msg = slave.message(t0)
    assert msg.k == 0.0 and not msg.contact
    # the intruder comes back to the robot: free motion, tracking it (the same position
    # as the robot: no force)
    t = t0 + 500 * DT_NS
    cmd = slave.step(t, (0.0, 0.0, x_s), max(0.0, -k_env * x_s), intruder(501, x_s + 0.001, 7.0))
    assert slave.mode is SlaveMode.FREE and cmd[2] == pytest.approx(x_s + 0.001)
    # a second switch of incarnation in FREE keeps the slave free, counted again
    slave.step(t + DT_NS, (0.0, 0.0, x_s), 0.0, intruder(1, x_s + 0.001, 0.0, boot=0xF00))
    assert slave.new_masters == 2 and slave.mode is SlaveMode.FREE
