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
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path
from typing import Any, ParamSpec, TypeVar

import numpy as np

from bridge.control.metrics import Metrics, compute_metrics
from bridge.control.params import ControlParams, Scheme, along_fn
from bridge.control.station import MasterStation, SlaveStation
from bridge.control.tasks import TASKS, Phase
from bridge.wire.link import LinkSettings, LinkShim
from bridge.wire.messages import MasterToSlave, SlaveToMaster, newest
from bridge.wire.units import MASTER_RATE_HZ, NS_PER_S, SLAVE_RATE_HZ
from devices.interfaces import NewSample
from sim_backends.drivers import (
    SLAVES,
    SimHapticStation,
    SimRobotDriver,
    SimSensorDriver,
    SimWorld,
    ideal_force_servo,
)
from sim_backends.environments import Environment, make_environment
from sim_backends.operator import OPERATORS

COLUMNS = (
    "t_s",
    "x_m",
    "x_s",
    "x_m_tan",
    "x_s_tan",
    "f_m",
    "f_md",
    "f_e",
    "f_e_true",
    "k_md",
    "x_ref",
    "E_m",
    "master_mode",
    "slave_mode",
    "phase",
    "window",
)
"""Recorded time series: normal coordinates (m), forces along the normal (N), the model
stiffness (N/m) and reference point (m), master energy (J), modes, operator phase, and
whether the sample is in the task window of the metrics."""


@dataclass
class SimConfig:
    scheme: Scheme = Scheme.ADAPTIVE
    task: str = "press"
    env: str = ""
    """The object by name (`sim_backends.environments.ENVIRONMENTS`); "" (the default):
    quadratic, or the `environment` object's when one is given."""
    delay_ms: float = 50.0
    """One-way delay, the same in each direction."""
    link: LinkSettings | None = None
    """Jitter, loss, duplication, reordering, rate of both directions (its delay_ms is
    replaced by `delay_ms`); None: a constant delay only."""
    duration_s: float | None = None
    """None: the task's default (press 14 s, slide 18 s)."""
    seed: int = 0
    master_rate_hz: float = MASTER_RATE_HZ
    slave_rate_hz: float = SLAVE_RATE_HZ
    m2s_rate_hz: float = 1000.0
    record_rate_hz: float = 1000.0
    params: ControlParams | None = None
    subject: Any = None
    """None: a subject drawn from the population of `operator` with the seed; else an
    instance of that model's subject type (`OPERATORS[operator].subject_type`)."""
    subject_overrides: dict | None = None
    """Subject fields to set on top of the drawn (or given) subject, e.g. {"hand_damping": 2}
    (fields of the operator model's subject type)."""
    environment: Environment | None = None
    """None: `make_environment(env)`; pass your own object instead of `env` (not both). The
    summary and the log name it by its `name` attribute, else "custom" (`env_name`)."""
    slave: str = "iiwa"
    """The simulated slave (`sim_backends.drivers.SLAVES`): "iiwa", the 30 ms-lag robot with
    a tared noisy sensor and the force controller of Sec. V; "ideal", the paper's Sec. VI
    virtual slave (x_s = x_sd, noise-free f_e, and in the adaptive scheme's force mode
    f_e = f_sd through an exact force servo on the object's static law)."""
    operator: str = "v1"
    """The virtual operator model (`sim_backends.operator.OPERATORS`): "v1", the visual
    force regulator of issue 2; "v2", felt-force regulation, motor noise, tremor, a coupled
    hand impedance (`SubjectV2`)."""
    operator_params: dict | None = None
    """Options of the operator model's `build` (its `params_allowed`; picklable values)."""

    def __post_init__(self) -> None:
        from bridge.wire.config import check_number
        from sim_backends.environments import ENVIRONMENTS

        try:
            self.scheme = Scheme(self.scheme)
        except ValueError:
            raise ValueError(
                f"unknown scheme {self.scheme!r}; choose one of "
                + ", ".join(m.value for m in Scheme)
            ) from None
        if self.environment is not None and self.env and self.env != self.env_name:
            raise ValueError(
                f"env={self.env!r} and environment={self.environment!r} both given: pass "
                "env= (a name) or environment= (an object), not both"
            )
        if self.environment is None and not self.env:
            self.env = "quadratic"
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; choose one of {', '.join(TASKS)}")
        if self.environment is None and self.env not in ENVIRONMENTS:
            raise ValueError(f"unknown env {self.env!r}; choose one of {', '.join(ENVIRONMENTS)}")
        check_number("delay_ms", self.delay_ms, 0.0, 10_000.0, unit="ms")
        if self.duration_s is None:
            self.duration_s = 18.0 if self.task == "slide" else 14.0
        check_number("duration_s", self.duration_s, 0.0, 1e5, lo_open=True, unit="s")
        check_number("seed", self.seed, 0, 2**63, hi_open=True, integer=True)
        # the rates' ticks are whole nanoseconds; the master sends at most once per tick
        check_number("master_rate_hz", self.master_rate_hz, 1.0, 1e5, unit="Hz")
        check_number("slave_rate_hz", self.slave_rate_hz, 1.0, 1e5, unit="Hz")
        check_number(
            "m2s_rate_hz",
            self.m2s_rate_hz,
            1.0,
            self.master_rate_hz,
            unit="Hz",
            hi_name="master_rate_hz",
        )
        # a record rate above the master's records every master tick
        check_number("record_rate_hz", self.record_rate_hz, 1.0, 1e5, unit="Hz")
        if self.link is not None and not isinstance(self.link, LinkSettings):
            raise ValueError(f"link must be LinkSettings or None, got {self.link!r}")
        if self.slave not in SLAVES:
            raise ValueError(f"unknown slave {self.slave!r}; choose one of {', '.join(SLAVES)}")
        if self.slave == "ideal" and self.environment is not None:
            if not callable(getattr(self.environment, "depth_for_force", None)):
                raise ValueError(
                    f'slave = "ideal" needs an environment with depth_for_force(f) (the '
                    f"static inverse of its force law, for the exact force servo); "
                    f"{self.env_name!r} has none"
                )
        model = OPERATORS.get(self.operator) if isinstance(self.operator, str) else None
        if model is None:
            raise ValueError(
                f"unknown operator {self.operator!r}; choose one of {', '.join(OPERATORS)}"
            )
        model.check_params(self.operator_params)
        kind = model.subject_type
        if self.subject is not None and not isinstance(self.subject, kind):
            raise ValueError(
                f"subject {self.subject!r} is not a {kind.__name__} (operator {self.operator!r})"
            )
        if self.subject_overrides:
            names = {f.name for f in dataclasses.fields(kind)}
            bad = sorted(set(self.subject_overrides) - names)
            if bad:
                raise ValueError(
                    f"subject_overrides: unknown field(s) {', '.join(bad)} of "
                    f"{kind.__name__} (operator {self.operator!r}); allowed: "
                    + ", ".join(sorted(names))
                )

    @property
    def env_name(self) -> str:
        """The object's name: `env`, or the `environment` object's `name` attribute (the
        built-in ones have one), else "custom"."""
        if self.environment is None:
            return self.env
        name = getattr(self.environment, "name", None)
        return name if isinstance(name, str) and name else "custom"


@dataclass
class SimResult:
    config: SimConfig
    series: dict[str, np.ndarray]
    jumps: np.ndarray
    """(t_s, jump_N) for every stiffness update."""
    metrics: Metrics
    wall_s: float
    subject: Any
    """The drawn (or given) subject of the operator model (`Subject` for v1, ...)."""
    extra: dict = field(default_factory=dict)

    @property
    def realtime_factor(self) -> float:
        duration_s = self.config.duration_s
        assert duration_s is not None  # set by SimConfig.__post_init__
        return duration_s / self.wall_s if self.wall_s > 0 else float("inf")

    def summary(self) -> dict:
        c = self.config
        out = {
            "scheme": c.scheme.value,
            "task": c.task,
            "env": c.env_name,
            "delay_ms": c.delay_ms,
            "duration_s": c.duration_s,
            "seed": c.seed,
        }
        out.update(self.metrics.as_dict())
        out["realtime_factor"] = round(self.realtime_factor, 2)
        out["wall_time_s"] = round(self.wall_s, 4)
        return out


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
