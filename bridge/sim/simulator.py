"""Lockstep simulation: master at 4 kHz, slave at the robot's rate, a delay line per
direction, all on one virtual clock in integer nanoseconds.

The tick objects are the ones the services run (`MasterStation`, `SlaveStation` in
`bridge.control.station`); this module only wires them to the simulated devices, the
operator and the links. The same
config and seed give bit-identical results: every random draw comes from generators spawned
from the seed, and nothing reads the wall clock except the real-time-factor measurement.
"""

from __future__ import annotations

import dataclasses
import functools
import gc
import json
import time
from collections.abc import Callable
from itertools import chain
from pathlib import Path
from typing import ParamSpec, TypeVar

import numpy as np

from bridge.control.metrics import compute_metrics
from bridge.control.params import ControlParams, along_fn
from bridge.control.station import MasterStation, SlaveStation
from bridge.control.tasks import TASKS, Phase
from bridge.sim.config import COLUMNS, SimConfig, SimResult
from bridge.wire.link import LinkSettings, LinkShim
from bridge.wire.messages import MasterToSlave, SlaveToMaster, newest
from bridge.wire.units import NS_PER_S
from devices.interfaces import NewSample
from sim_backends.drivers import (
    SimHapticStation,
    SimRobotDriver,
    SimSensorDriver,
    SimWorld,
    ideal_force_servo,
)
from sim_backends.environments import make_environment
from sim_backends.operators import OPERATORS


def _open_log(
    path, cfg: SimConfig, params: ControlParams, dt_m: float, dt_s: float, m2s_every: int
):
    from bridge import __version__
    from bridge.logs.session import SessionLog, WireBytes, control_metadata, jsonable
    from bridge.logs.writer import Recorder

    rec = Recorder(path, clock_offset_ns=0, threaded=False)  # one thread: no GIL fight
    rec.metadata("clock", {"log_time": "virtual time of the simulator, ns from 0"})
    rec.metadata(
        "run",
        {
            "role": "sim",
            "scheme": cfg.scheme.value,
            "seed": cfg.seed,
            "task": cfg.task,
            "env": cfg.env_name,
            "delay_ms": cfg.delay_ms,
            "ammt": __version__,
        },
    )
    rec.metadata(
        "config",
        {"json": json.dumps(jsonable(dataclasses.replace(cfg, environment=None, params=params)))},
    )
    control_metadata(rec, "master", params, dt_m, 0, send_every=m2s_every)
    control_metadata(rec, "slave", params, dt_s, 0, send_every=1)
    wire = WireBytes()  # the links carry objects: each is encoded once, when sent
    return rec, SessionLog(rec, "master", wire), SessionLog(rec, "slave", wire)


_NEVER = 2**63
_NONE_DUE: list[SlaveToMaster] = []  # the master's messages when it skips the pop; only read


def _due_ns(link: LinkShim) -> int:
    """When `link` next has a message due (`_NEVER`: none). Until then a pop returns nothing
    and changes nothing that a later send or pop would see (`LinkShim.next_due_ns` is
    exact), so the master's 4 kHz body pops only from then on."""
    t = link.next_due_ns()
    return _NEVER if t is None else t


_P = ParamSpec("_P")
_R = TypeVar("_R")


def _collector_paused(fn: Callable[_P, _R]) -> Callable[_P, _R]:
    """`fn` with Python's cyclic garbage collector paused, and restored after (also on an
    error). A run allocates millions of short-lived tuples, floats and messages and makes no
    reference cycles: reference counting frees them all, and the collector, triggered by
    the allocations, would only walk the young ones again and again (about 4 % of a run)."""

    @functools.wraps(fn)
    def paused(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        was_enabled = gc.isenabled()
        gc.disable()
        try:
            return fn(*args, **kwargs)
        finally:
            if was_enabled:
                gc.enable()

    return paused


@_collector_paused
def simulate(
    cfg: SimConfig,
    log_path: str | Path | None = None,
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Run one session. With `log_path`, also write an MCAP log of every exchange and each
    controller's inputs and outputs (the services' log format, in virtual time).
    `progress`, when given, is called with the simulated time (s) once per simulated second
    and at the end (a progress bar's hook; it does not change the run)."""
    params = cfg.params or ControlParams(scheme=cfg.scheme)
    if params.scheme is not cfg.scheme:
        params = dataclasses.replace(params, scheme=cfg.scheme)
    seeds = np.random.SeedSequence(cfg.seed).spawn(4)
    op_model = OPERATORS[cfg.operator]
    subject = cfg.subject
    if subject is None:
        subject = op_model.sample(np.random.default_rng(seeds[0]))
    if cfg.subject_overrides:
        subject = dataclasses.replace(subject, **cfg.subject_overrides)
    task = TASKS[cfg.task]()
    env = cfg.environment or make_environment(cfg.env, extent=task.extent)

    dt_m_ns = int(round(NS_PER_S / cfg.master_rate_hz))
    dt_s_ns = int(round(NS_PER_S / cfg.slave_rate_hz))
    dt_m, dt_s = dt_m_ns * 1e-9, dt_s_ns * 1e-9
    m2s_every = max(1, int(round(cfg.master_rate_hz / cfg.m2s_rate_hz)))
    rec_every = max(1, int(round(cfg.master_rate_hz / cfg.record_rate_hz)))
    assert cfg.duration_s is not None  # set by SimConfig.__post_init__
    end_ns = int(round(cfg.duration_s * NS_PER_S))

    master_st = MasterStation(params, dt_m, send_every=m2s_every)
    servo = ideal_force_servo(env, params.normal) if cfg.slave == "ideal" else None
    slave_st = SlaveStation(params, dt_s, force_servo=servo)
    master, slave = master_st.ctrl, slave_st.ctrl
    station = SimHapticStation(cfg.task, subject, cfg.operator, cfg.operator_params)
    world = SimWorld(env, task.start, np.random.default_rng(seeds[1]), slave=cfg.slave)
    robot, sensor = SimRobotDriver(world), SimSensorDriver(world)
    link = (cfg.link or LinkSettings()).replace(delay_ms=cfg.delay_ms)
    m2s: LinkShim[MasterToSlave] = LinkShim(link, seed=int(seeds[2].generate_state(1)[0]))
    s2m: LinkShim[SlaveToMaster] = LinkShim(link, seed=int(seeds[3].generate_state(1)[0]))
    x_of, x_tan_of = along_fn(params.normal), along_fn((1.0, 0.0, 0.0))

    rec = log_m = log_s = None
    if log_path is not None:
        rec, log_m, log_s = _open_log(log_path, cfg, params, dt_m, dt_s, m2s_every)
        # the tick records go straight into the logs' batches, no object a period
        row_m, row_s = log_m.row_sink("/master/tick"), log_s.row_sink("/slave/tick")

    world.advance(0)
    for d in (station, robot, sensor):
        d.open()  # the sensor tares here, before contact, as a real slave does
    station.enable_force(True)
    operator = station.operator
    bot = world.robot
    dev = station.device
    # bound once: the master's body runs these every tick
    poll, master_step, set_force = station.poll, master_st.step, dev.set_force
    s2m_due = _due_ns(s2m)
    new_force = NewSample()

    rows: list[tuple] = []
    # past the end when nobody listens: one integer comparison a tick either way
    next_report_ns = NS_PER_S if progress is not None else end_ns + 1
    f_e_true = 0.0
    t_master = 0
    t_slave = 0
    i_m = 0
    i_rec = 0  # the next master tick that takes a row of the series
    wall0 = time.perf_counter()
    while t_master < end_ns:
        if t_slave <= t_master:
            world.advance(t_slave)
            due_s = m2s.pop_due(t_slave)
            msg_s = newest(due_s) if due_s else None
            f_e_true = x_of(world.sensor.true)
            f, f_number = sensor.read_sample()
            # the simulated robot's position is new at every step
            p_s, f_n, fresh = bot.p, x_of(f), new_force(f_number)
            x_sd = slave_st.step(t_slave, p_s, f_n, msg_s, fresh=fresh)
            robot.command(x_sd)
            out_s = slave_st.sent
            if out_s is not None:
                s2m.send(t_slave, out_s)
                s2m_due = _due_ns(s2m)
            if log_s is not None:
                for m_s in due_s:
                    log_s.rx_msg("/m2s/state", t_slave, m_s)
                if out_s is not None:
                    log_s.tx_msg("/s2m/state", t_slave, out_s)
                slave_st.record(
                    row_s, t_slave, p_s, f_n, msg_s, x_sd, f_e_true=f_e_true, fresh=fresh
                )
            t_slave += dt_s_ns
            continue
        if t_master >= next_report_ns:
            assert progress is not None
            progress(t_master * 1e-9)
            next_report_ns += NS_PER_S
        poll(t_master)
        if t_master >= s2m_due:
            due = s2m.pop_due(t_master)
            s2m_due = _due_ns(s2m)
            msg = newest(due)
            if msg is not None:
                station.show(msg.f_e)
        else:
            due, msg = _NONE_DUE, None
        p_m, v_m = dev.p, dev.v
        e_m = master_step(t_master, p_m, v_m, msg)
        set_force(master_st.force)
        if log_m is not None:
            for m in due:
                log_m.rx_msg("/s2m/state", t_master, m)
        out = master_st.sent
        if out is not None:
            m2s.send(t_master, out)
            if log_m is not None:
                log_m.tx_msg("/m2s/state", t_master, out)
        if log_m is not None:
            # scale 1.0; the phase as the Phase itself: an int, packed as one
            master_st.record(
                row_m, t_master, p_m, v_m, msg, e_m, 1.0, operator.phase, operator.in_task_window
            )
        if i_m == i_rec:
            i_rec += rec_every
            p_s = bot.p
            model = master.model
            # the modes and the phase as themselves: the series' float array converts them
            rows.append(
                (
                    t_master * 1e-9,
                    master.x_m,
                    x_of(p_s),
                    x_tan_of(p_m),
                    x_tan_of(p_s),
                    master.f_m,
                    master.f_md,
                    slave.f_e,
                    f_e_true,
                    model.k,
                    model.x_ref,
                    e_m,
                    master.mode,
                    slave.mode,
                    operator.phase,
                    operator.in_task_window,
                )
            )
        i_m += 1
        t_master += dt_m_ns
    if progress is not None:
        progress(end_ns * 1e-9)
    if rec is not None:
        rec.close()  # the last batches and chunk count in the run's wall time
    wall = time.perf_counter() - wall0
    for d in (station, robot, sensor):
        d.close()

    # a third faster than np.array(rows) for the same floats
    arr = np.fromiter(chain.from_iterable(rows), float, len(rows) * len(COLUMNS))
    arr = arr.reshape(len(rows), len(COLUMNS))
    series = {name: arr[:, i] for i, name in enumerate(COLUMNS)}
    jarr = np.array(master_st.jumps, dtype=float).reshape(-1, 2)
    rarr = np.array(master_st.resets, dtype=float).reshape(-1, 2)
    metrics = compute_metrics(
        series,
        jarr,
        rarr,
        f_target=task.f_target,
        f_sn=params.f_sn,
        completed=operator.phase >= Phase.RELEASE,
    )
    return SimResult(
        cfg,
        series,
        jarr,
        metrics,
        wall,
        subject,
        extra={"m2s": m2s.counters(), "s2m": s2m.counters()},
    )
