"""A pair with its watchdogs in virtual time, and one-way cuts of its links: the outages of
issue 24, deterministic.

The lockstep simulator (`bridge.sim.simulator`) runs the control laws with ideal links and
no watchdogs; the services run them with watchdogs on wall-clock time. This module runs
what the services' period loops run, on one virtual clock: the master's 1 kHz loop
(`MasterStation.tick` with the arrival watchdog's scale, rendering its local model through
a silence of the slave, `ArrivalWatchdog` with `render_ns`) and the slave's 450 Hz loop
(`SlaveStation.tick(..., master_silent=wd.tripped)`, the robot told to hold once when the
master falls silent), with the services' receive-side limits and their simulated devices
(`sim_backends.drivers.sim_haptic`, `sim_robot`, `sim_sensor`), and a `LinkShim` per
direction whose loss is set to 1 for the cut, as the services' link shim does it at run
time (`ammt link ... loss=1`). The same config gives the same run, bit for bit.

What it does not run: Zenoh, pairing, signing, the processes; the device's forces are
always on (the services' `MasterForceGate` adds the zero for forces off, and its logs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from bridge.control.limits import SafetyLimits
from bridge.control.params import ControlParams, Scheme, along_fn
from bridge.control.station import MasterStation, SlaveStation
from bridge.control.tasks import TASKS, Phase
from bridge.control.watchdog import ArrivalWatchdog
from bridge.wire.link import LinkSettings, LinkShim
from bridge.wire.messages import MasterToSlave, SlaveToMaster, newest
from bridge.wire.units import NS_PER_S
from devices.interfaces import NewSample
from sim_backends.drivers import sim_haptic, sim_robot, sim_sensor

DIRECTIONS = ("s2m", "m2s")


@dataclass(frozen=True)
class Cut:
    """One direction's messages all lost for `duration_s`, from `after_hold_s` after the
    operator entered the task's HOLD phase."""

    direction: str
    duration_s: float
    after_hold_s: float = 1.0

    def __post_init__(self) -> None:
        if self.direction not in DIRECTIONS:
            raise ValueError(f"cut direction {self.direction!r}; allowed: {DIRECTIONS}")
        if not (self.duration_s > 0.0 and self.after_hold_s >= 0.0):
            raise ValueError("a cut's duration must be > 0 s and its start >= 0 s")


@dataclass
class OutageConfig:
    """The pair of the services' defaults (`configs/master.toml`, `configs/slave.toml`,
    `ammt demo`): the press task on the quadratic object, 50 ms each way, master 1 kHz,
    slave 450 Hz, the `[watchdog]` and `[limits]` defaults."""

    cut: Cut | None = None
    scheme: Scheme = Scheme.ADAPTIVE
    seed: int = 0
    env: str = "quadratic"
    delay_ms: float = 50.0
    master_rate_hz: float = 1000.0
    slave_rate_hz: float = 450.0
    duration_s: float = 14.0
    timeout_ms: float = 50.0
    ramp_ms: float = 50.0
    resume_ms: float = 200.0
    render_ms: float = 5000.0
    params: ControlParams | None = None

    def watchdog(self) -> ArrivalWatchdog:
        ms = 1_000_000
        return ArrivalWatchdog(
            int(self.timeout_ms * ms),
            int(self.ramp_ms * ms),
            int(self.resume_ms * ms),
            int(self.render_ms * ms),
        )


@dataclass
class OutageRun:
    """The run's series: `master` (t_s, x_m, hand, f_m, f_md, scale, active, phase) at every
    master period (f_m: the rendered force, after the scale; hand: the operator's intended
    hand position along the normal), `slave` (t_s, x_s, f_e, f_e_true, holding: for the
    master's silence, ramped: in FORCE with the master's scale below 1, mode, contact, x_sd) at
    every slave period, the master's model `resets` (t_s, change of the
    rendered force), the cut's start and end (s; NaN: no cut) and the model rate limit
    (N/s)."""

    cfg: OutageConfig
    master: dict[str, npt.NDArray[np.float64]]
    slave: dict[str, npt.NDArray[np.float64]]
    resets: list[tuple[float, float]]
    t_cut: tuple[float, float]
    model_rate_N_per_s: float
    watchdog_events: dict[str, int] = field(default_factory=dict)

    def figures(self, settle_s: float = 1.0) -> dict[str, float]:
        """The outage's figures over the cut and `settle_s` after it (while the operator
        holds): the slave's largest displacement from where it was at the cut (mm), its
        largest contact force above the force at the cut (N; noise-free and measured), the
        hand's largest motion (mm, the handle; and the operator's intent), the rendered
        force's fastest change (N/s), the lowest watchdog scale, whether the slave stayed in
        contact (FORCE mode, f_e above f_sn), and the model resets over the whole run
        before the operator let go."""
        t0, t1 = self.t_cut
        m, s = self.master, self.slave
        end = t1 + settle_s
        in_hold_m = m["phase"] == float(Phase.HOLD)
        wm = (m["t_s"] >= t0) & (m["t_s"] <= end) & in_hold_m
        ws = (s["t_s"] >= t0) & (s["t_s"] <= end)
        i0m = int(np.searchsorted(m["t_s"], t0))
        i0s = int(np.searchsorted(s["t_s"], t0))
        before_s = (s["t_s"] >= t0 - 0.1) & (s["t_s"] < t0)
        f_sn = (self.cfg.params or ControlParams()).f_sn
        t_release = float(m["t_s"][np.argmax(m["phase"] >= float(Phase.RELEASE))])
        rate = np.abs(np.diff(m["f_m"])) / np.diff(m["t_s"])
        return {
            "slave_displacement_mm": float(np.abs(s["x_s"][ws] - s["x_s"][i0s]).max() * 1e3),
            "slave_force_rise_N": float((s["f_e_true"][ws] - s["f_e_true"][i0s]).max()),
            "slave_force_rise_measured_N": float(s["f_e"][ws].max() - s["f_e"][before_s].mean()),
            "slave_force_min_N": float(s["f_e_true"][ws].min()),
            "in_contact": bool(
                (s["mode"][ws] == 2).all()
                and (s["contact"][ws] > 0.5).all()
                and (s["f_e_true"][ws] > f_sn).all()
            ),
            "hand_motion_mm": float(np.abs(m["x_m"][wm] - m["x_m"][i0m]).max() * 1e3),
            "hand_intent_motion_mm": float(np.abs(m["hand"][wm] - m["hand"][i0m]).max() * 1e3),
            "rendered_rate_max_N_per_s": float(rate.max()),
            "rendered_rate_limit_N_per_s": self.model_rate_N_per_s,
            "scale_min": float(m["scale"][wm].min()),
            "resets_before_release": float(sum(1 for t, _ in self.resets if t < t_release)),
            "model_active_throughout": bool(m["active"][wm].all()),
        }


def _series(rows: list[tuple[float, ...]], names: tuple[str, ...]) -> dict[str, npt.NDArray]:
    a = np.asarray(rows, dtype=float).reshape(-1, len(names))
    return {n: a[:, i] for i, n in enumerate(names)}


MASTER_COLUMNS = ("t_s", "x_m", "hand", "f_m", "f_md", "scale", "active", "phase")
SLAVE_COLUMNS = (
    "t_s",
    "x_s",
    "f_e",
    "f_e_true",
    "holding",
    "ramped",
    "mode",
    "contact",
    "x_sd",
)


def run_outage(cfg: OutageConfig) -> OutageRun:
    """Run the pair with `cfg.cut` (None: no outage) for `cfg.duration_s` of virtual time."""
    params = cfg.params or ControlParams(scheme=cfg.scheme)
    task = TASKS["press"]()
    n = params.normal
    along = along_fn(n)
    dt_m_ns = int(round(NS_PER_S / cfg.master_rate_hz))
    dt_s_ns = int(round(NS_PER_S / cfg.slave_rate_hz))
    end_ns = int(round(cfg.duration_s * NS_PER_S))

    station = sim_haptic("press", seed=cfg.seed)
    robot = sim_robot("press", env=cfg.env, seed=cfg.seed)
    sensor = sim_sensor(robot)
    world = robot.world
    m_st = MasterStation(params, dt_m_ns * 1e-9)
    s_st = SlaveStation(params, dt_s_ns * 1e-9)
    m_limits = SafetyLimits.from_task(task.f_target, (0.0, 0.0, 0.0), n)
    m_st.ctrl.set_limits(m_limits)
    wd_m, wd_s = cfg.watchdog(), cfg.watchdog()
    link = LinkSettings(delay_ms=cfg.delay_ms)
    m2s: LinkShim[MasterToSlave] = LinkShim(link, seed=cfg.seed + 1)
    s2m: LinkShim[SlaveToMaster] = LinkShim(link, seed=cfg.seed + 2)
    shims: dict[str, LinkShim[Any]] = {"m2s": m2s, "s2m": s2m}
    local_model = m_st.ctrl.local_model

    for d in (station, robot, sensor):
        d.open()
    station.enable_force(True)
    op = station.operator
    new_force = NewSample()
    rows_m: list[tuple[float, ...]] = []
    rows_s: list[tuple[float, ...]] = []
    arrival_m: int | None = None
    arrival_s: int | None = None
    t_hold: int | None = None
    cut_at: tuple[int, int] | None = None
    cut_on = False
    t_m = t_s = 0
    first_slave = True
    try:
        while t_m < end_ns:
            # the cut, on the first period (either side's) at or past its start and end
            t = min(t_m, t_s)
            if cut_at is not None:
                on = cut_at[0] <= t < cut_at[1]
                if on != cut_on:
                    assert cfg.cut is not None
                    shim = shims[cfg.cut.direction]
                    shim.settings = shim.settings.replace(loss=1.0 if on else 0.0)
                    cut_on = on
            if t_s <= t_m:
                robot.poll(t_s)
                sensor.poll(t_s)
                p_s = robot.position()
                if first_slave:  # the box is around where the robot starts, as the servo's
                    s_st.ctrl.set_limits(SafetyLimits.from_task(task.f_target, p_s, n), p_s)
                    first_slave = False
                due = m2s.pop_due(t_s)
                msg_s = newest(due) if due else None
                if msg_s is not None:
                    arrival_s = t_s
                wd_s.step(t_s, arrival_s)
                was_holding = s_st.holding
                f, f_number = sensor.read_sample()
                tk = s_st.tick(
                    t_s,
                    p_s,
                    along(f),
                    msg_s,
                    master_silent=wd_s.tripped,
                    fresh=new_force(f_number),
                )
                if tk.holding:
                    if not was_holding:
                        robot.hold()
                else:
                    robot.command(tk.x_sd)
                if s_st.sent is not None:
                    s2m.send(t_s, s_st.sent)
                c = s_st.ctrl
                rows_s.append(
                    (
                        t_s * 1e-9,
                        along(p_s),
                        tk.f_e,
                        along(world.sensor.true),
                        float(tk.holding),
                        float(c.touch is not None),
                        float(tk.mode),
                        float(c.contact),
                        along(tk.x_sd),
                    )
                )
                t_s += dt_s_ns
                continue
            station.poll(t_m)
            due_m = s2m.pop_due(t_m)
            msg = newest(due_m) if due_m else None
            if msg is not None:
                arrival_m = t_m
                station.show(msg.f_e)
            scale = wd_m.step(t_m, arrival_m, local_model)
            phase = op.phase
            tk_m = m_st.tick(
                t_m,
                station.position(),
                station.velocity(),
                msg,
                scale,
                int(phase),
                op.in_task_window,
            )
            station.set_force(m_st.force)
            if m_st.sent is not None:
                m2s.send(t_m, m_st.sent)
            if phase is Phase.HOLD and t_hold is None:
                t_hold = t_m
                if cfg.cut is not None:
                    a = t_hold + int(round(cfg.cut.after_hold_s * NS_PER_S))
                    cut_at = (a, a + int(round(cfg.cut.duration_s * NS_PER_S)))
            rows_m.append(
                (
                    t_m * 1e-9,
                    m_st.ctrl.x_m,
                    op.p_hd[2],
                    along(m_st.force),
                    tk_m.f_md,
                    scale,
                    float(m_st.ctrl.model.active),
                    float(phase),
                )
            )
            t_m += dt_m_ns
    finally:
        for d in (station, robot, sensor):
            d.close()
    mr = m_st.ctrl.model_rate
    return OutageRun(
        cfg,
        _series(rows_m, MASTER_COLUMNS),
        _series(rows_s, SLAVE_COLUMNS),
        list(m_st.resets),
        (cut_at[0] * 1e-9, cut_at[1] * 1e-9) if cut_at is not None else (math.nan, math.nan),
        mr.rate_N_per_s if mr is not None else math.inf,
        {"master": wd_m.events, "slave": wd_s.events},
    )
