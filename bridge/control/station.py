"""One tick object per side: everything a master or slave does in one control period
besides talking to hardware and the network.

The services and re-simulation call `MasterStation.tick` and `SlaveStation.tick`, the
simulator `step` and, when it logs, `record` (the two halves of `tick`); none of them
re-implements a part of it. A station owns its controller
(`MasterController`, `SlaveController`), the record of model updates and resets (master),
the energy meter of eq. (30) (master), the hold-on-silence policy (slave) and the send
schedule, and returns a typed tick record (`MasterTick`, `SlaveTick`): the controller's
inputs and outputs of the period, enough to re-run it. The MCAP schema of a tick channel is
generated from these dataclasses (`bridge.logs.session.tick_schema`), so a field is added
here and nowhere else. `record(make, ...)` assembles a record's values once, for `tick`
(make = the record type) and for a caller that logs them without an object (make = a log's
row sink: the simulator).

The shell (simulator, service) decides the period's inputs: the device state, the newest
message, the watchdog's scale or verdict, and what the operator reports; it applies the
outputs: `force` to the haptic device, `MasterTick`/`SlaveTick.x_sd` to the robot, `sent`
to the link.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import TypeVar

from bridge.control.master import MasterController
from bridge.control.metrics import EnergyMeter
from bridge.control.params import ControlParams
from bridge.control.slave import SlaveController
from bridge.control.tasks import NO_PHASE
from bridge.wire.messages import MasterToSlave, SlaveToMaster, Vec3

R = TypeVar("R")
_NAN = math.nan  # `record` runs every period: a module constant, not an attribute lookup


class _Record:
    """A tick record as a positional row (the MCAP tick message is its msgpack array)."""

    __slots__ = ()

    def row(self) -> tuple[object, ...]:
        return tuple(getattr(self, f.name) for f in fields(self))  # type: ignore[arg-type]


@dataclass(slots=True)
class MasterTick(_Record):
    """One master period. Inputs: `t_ns`, `p_m`, `v_m`, the message taken (`taken_seq`,
    `taken_boot`; -1 when none), the watchdog's `scale`, the operator's `phase` and
    `window`. Outputs: the rendered normal force before the scale `f_m` (the device gets
    `f_m * scale`), the model force `f_md`, the force `jump` a stiffness update caused (NaN
    when none), the master `mode`, the model's `k_md` and `x_ref`, the energy `E_m`, and
    the force change a model reset caused, `reset_jump` (NaN when none)."""

    t_ns: int
    p_m: Vec3
    v_m: Vec3
    taken_seq: int
    taken_boot: int
    scale: float
    f_m: float
    f_md: float
    jump: float
    mode: int
    phase: int
    window: bool
    k_md: float
    x_ref: float
    E_m: float
    reset_jump: float = _NAN


@dataclass(slots=True)
class SlaveTick(_Record):
    """One slave period. Inputs: `t_ns`, the robot's `p_s`, the measured normal force
    `f_e`, the message taken (`taken_seq`, `taken_boot`; -1 when none), and whether the
    robot was `holding` because the master was silent. Outputs: the position command
    `x_sd`, the slave `mode`, the stiffness `k` and its `segment`. `f_e_true` is the
    noise-free contact force where a simulator knows it (NaN on hardware). `fresh`
    (input): whether `p_s` and `f_e` were both new measurements (False: one of them was
    its device's previous reading again, which the estimators skip;
    `Robot.read_position` and `ForceSensor.read_sample` number them, the simulator's
    sensor too)."""

    t_ns: int
    p_s: Vec3
    f_e: float
    taken_seq: int
    taken_boot: int
    holding: bool
    x_sd: Vec3
    mode: int
    k: float
    segment: int
    f_e_true: float
    fresh: bool = True


class MasterStation:
    """The master's period: `tick` steps the controller, records model updates and resets,
    integrates the energy, sends every `send_every`-th period and returns the record
    (`step` does the same but for the record).

    After `tick`: `force` is the force vector for the device (N, scaled by the watchdog),
    `sent` the m2s message of this period (or None), `jumps` and `resets` the
    (t_s from the first tick, change of the rendered force) of every update and reset."""

    def __init__(
        self, params: ControlParams, dt: float, boot: int = 0, send_every: int = 1
    ) -> None:
        if send_every < 1:
            raise ValueError(f"send_every must be >= 1, got {send_every}")
        self.ctrl = MasterController(params, dt, boot=boot)
        self.dt = dt
        self.send_every = send_every
        self.energy = EnergyMeter()
        self.jumps: list[tuple[float, float]] = []
        self.resets: list[tuple[float, float]] = []
        self.force: Vec3 = (0.0, 0.0, 0.0)
        self.sent: MasterToSlave | None = None
        self.echo: tuple[int, int] = (0, 0)
        """(send time, arrival) of the newest message taken: the clock echo every message
        sent carries (`bridge.wire.timesync`)."""
        self.ticks = 0
        self.t0_ns: int | None = None
        self._t_prev_ns: int | None = None

    def step(
        self,
        t_ns: int,
        p_m: Vec3,
        v_m: Vec3,
        msg: SlaveToMaster | None,
        scale: float = 1.0,
        arrival_ns: int | None = None,
    ) -> float:
        """The period's work without its record object (the simulator, which logs the
        record's values through `record` when it logs); returns E_m. `tick` is this plus
        `record`. `arrival_ns`: when
        `msg` arrived (None: now, as in the simulator, which delivers at the tick)."""
        c = self.ctrl
        if msg is not None:
            self.echo = (msg.t_send_ns, t_ns if arrival_ns is None else arrival_ns)
        f = c.step(p_m, v_m, msg)
        # f * 1.0 is f: skip the product when the watchdog does not scale (the simulator)
        self.force = f if scale == 1.0 else (f[0] * scale, f[1] * scale, f[2] * scale)
        t0 = self.t0_ns
        if t0 is None:
            t0 = self.t0_ns = t_ns
        if c.jump is not None:
            self.jumps.append(((t_ns - t0) * 1e-9, c.jump))
        elif c.reset_jump is not None:
            self.resets.append(((t_ns - t0) * 1e-9, c.reset_jump))
        if self.ticks % self.send_every == 0:
            out = self.sent = c.message(t_ns, scale)
            out.t_echo_ns, out.t_echo_rx_ns = self.echo
        else:
            self.sent = None
        # eq. (30) over the force the device rendered; the first period counts as nominal
        t_prev = self._t_prev_ns
        dt = self.dt if t_prev is None else (t_ns - t_prev) * 1e-9
        self._t_prev_ns = t_ns
        self.ticks += 1
        return self.energy.step(c.f_m * scale, c.v_n, dt)

    def tick(
        self,
        t_ns: int,
        p_m: Vec3,
        v_m: Vec3,
        msg: SlaveToMaster | None,
        scale: float = 1.0,
        phase: int = NO_PHASE,
        window: bool = False,
        arrival_ns: int | None = None,
    ) -> MasterTick:
        """One period (`step`) and its record."""
        e_m = self.step(t_ns, p_m, v_m, msg, scale, arrival_ns)
        return self.record(MasterTick, t_ns, p_m, v_m, msg, e_m, scale, phase, window)

    def record(
        self,
        make: Callable[..., R],
        t_ns: int,
        p_m: Vec3,
        v_m: Vec3,
        msg: SlaveToMaster | None,
        e_m: float,
        scale: float = 1.0,
        phase: int = NO_PHASE,
        window: bool = False,
    ) -> R:
        """The record of the period `step` just ran (its inputs, and `e_m` it returned),
        as `make` of the `MasterTick` fields in order: `MasterTick` itself (`tick`), or a
        log's row sink that packs them without an object
        (`bridge.logs.session.SessionLog.row_sink`, the simulator). Call it before the
        next `step`: it reads the controller's outputs."""
        c = self.ctrl
        model = c.model
        jump, reset_jump = c.jump, c.reset_jump
        if msg is None:
            seq = boot = -1
        else:
            seq, boot = msg.seq, msg.boot
        return make(
            t_ns,
            p_m,
            v_m,
            seq,
            boot,
            scale,
            c.f_m,
            c.f_md,
            _NAN if jump is None else jump,
            int(c.mode),
            phase,
            window,
            model.k,
            model.x_ref,
            e_m,
            _NAN if reset_jump is None else reset_jump,
        )


class SlaveStation:
    """The slave's period: `tick` steps the controller, or, while the master is silent,
    holds (the controller only observes, and the position command is where the robot is),
    sends the slave's state every `send_every`-th period and returns the record (`step`
    does the same but for the record).

    After `tick`: `sent` is the s2m message of this period (or None), `holding` whether the
    robot holds for the master's silence."""

    def __init__(
        self,
        params: ControlParams,
        dt: float,
        boot: int = 0,
        send_every: int = 1,
        force_servo: Callable[[float, Vec3], float] | None = None,
    ) -> None:
        """`force_servo`: passed to `SlaveController` (the ideal slave's exact force servo;
        None: the force controller)."""
        if send_every < 1:
            raise ValueError(f"send_every must be >= 1, got {send_every}")
        self.ctrl = SlaveController(params, dt, boot=boot, force_servo=force_servo)
        self.send_every = send_every
        self.holding = False
        self.sent: SlaveToMaster | None = None
        self.echo: tuple[int, int] = (0, 0)
        """As `MasterStation.echo`."""
        self.ticks = 0

    def step(
        self,
        t_ns: int,
        p_s: Vec3,
        f_e: float,
        msg: MasterToSlave | None,
        master_silent: bool = False,
        arrival_ns: int | None = None,
        fresh: bool = True,
    ) -> Vec3:
        """The period's work without its record object (the simulator; as
        `MasterStation.step`); returns the position command x_sd. `tick` is this plus
        `record`; `arrival_ns` as in `MasterStation.step`; `fresh` as in
        `SlaveController.step`."""
        c = self.ctrl
        if msg is not None:
            self.echo = (msg.t_send_ns, t_ns if arrival_ns is None else arrival_ns)
        if master_silent:
            # hold where the robot is; the next step starts from the measured state
            c.observe(t_ns, p_s, f_e)
            x_sd = p_s
        else:
            x_sd = c.step(t_ns, p_s, f_e, msg, fresh)
        self.holding = master_silent
        if self.ticks % self.send_every == 0:
            out = self.sent = c.message(t_ns)
            out.t_echo_ns, out.t_echo_rx_ns = self.echo
        else:
            self.sent = None
        self.ticks += 1
        return x_sd

    def tick(
        self,
        t_ns: int,
        p_s: Vec3,
        f_e: float,
        msg: MasterToSlave | None,
        master_silent: bool = False,
        f_e_true: float = math.nan,
        arrival_ns: int | None = None,
        fresh: bool = True,
    ) -> SlaveTick:
        """One period (`step`) and its record."""
        x_sd = self.step(t_ns, p_s, f_e, msg, master_silent, arrival_ns, fresh)
        return self.record(SlaveTick, t_ns, p_s, f_e, msg, x_sd, master_silent, f_e_true, fresh)

    def record(
        self,
        make: Callable[..., R],
        t_ns: int,
        p_s: Vec3,
        f_e: float,
        msg: MasterToSlave | None,
        x_sd: Vec3,
        master_silent: bool = False,
        f_e_true: float = math.nan,
        fresh: bool = True,
    ) -> R:
        """The record of the period `step` just ran (its inputs, and the `x_sd` it
        returned), as `make` of the `SlaveTick` fields in order; as
        `MasterStation.record`."""
        c = self.ctrl
        return make(
            t_ns,
            p_s,
            f_e,
            msg.seq if msg is not None else -1,
            msg.boot if msg is not None else -1,
            master_silent,
            x_sd,
            int(c.mode),
            c.k,
            c.segment,
            f_e_true,
            fresh,
        )


TICK_RECORDS: dict[str, type[_Record]] = {"/master/tick": MasterTick, "/slave/tick": SlaveTick}
"""The tick channel of each role's log and its record type."""
