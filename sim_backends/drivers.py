"""The simulated stand-ins as drivers for the wall-clock services.

In the services nothing steps the physics but the driver itself: `poll(t_ns)` advances it to
t (in sub-steps short enough for the stiffest contact), so the same master and slave loops
run unchanged on simulated and real hardware.

- `SimHapticStation`: the mass-damper master device (eq. (13)) held by a virtual operator
  (`sim_backends.operator`) who does the configured task; `show(f_e)` is the force display.
- `SimRobotDriver` + `SimSensorDriver`: the iiwa-style robot and a force sensor measuring the
  simulated environment at the robot's tool; built together by `make_sim_slave`. With
  `slave="ideal"` (`SLAVES`) they are the paper's Sec. VI virtual slave instead: the tool
  is where it is commanded and the sensor reads the true force.

Each is a driver like any vendor's: `bridge.app.registry` names the factories below.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from bridge.control.tasks import Phase, make_task
from devices.interfaces import ForceSensor, HapticDevice, Robot, Vec3
from sim_backends.environments import Environment, make_environment
from sim_backends.haptic import SimHapticDevice
from sim_backends.operators import OPERATORS
from sim_backends.robot import IdealRobot, SimRobot
from sim_backends.sensor import IdealForceSensor, SimForceSensor

HAPTIC_SUBSTEP_NS = 250_000  # the simulator's 4 kHz
ROBOT_SUBSTEP_NS = 1_000_000
_SUBSTEP_S = HAPTIC_SUBSTEP_NS * 1e-9
"""A full haptic sub-step in s: the same float as `step * 1e-9` for it."""

SLAVES = ("iiwa", "ideal")
"""The simulated slaves: "iiwa", the 30 ms-lag position-controlled robot (`SimRobot`) with
a biased, tared, noisy sensor (`SimForceSensor`); "ideal", the paper's Sec. VI virtual
slave (`IdealRobot`, `IdealForceSensor`: x_s = x_sd, f_e measured = f_e true)."""


def draw_subject(seed: int, overrides: dict | None = None, operator: str = "v1") -> Any:
    """The virtual subject of a seed for an operator model (`OPERATORS`; the simulator
    draws the same one for the same seed)."""
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[0])
    subject = OPERATORS[operator].sample(rng)
    return dataclasses.replace(subject, **overrides) if overrides else subject


class SimHapticStation(HapticDevice):
    """The simulated master device held by a virtual operator of model `operator`
    (`OPERATORS`; `subject` None: the model's default subject), built with
    `operator_params`."""

    def __init__(
        self,
        task: str = "press",
        subject: Any = None,
        operator: str = "v1",
        operator_params: dict | None = None,
    ) -> None:
        self.task = make_task(task)
        model = OPERATORS[operator]
        self.subject = subject if subject is not None else model.subject_type()
        self.device = SimHapticDevice(p0=self.task.start)
        self.operator = model.build(self.subject, self.task, 1e-3, operator_params)
        self.f_shown = 0.0
        self.t_ns: int | None = None
        self.next_plan_ns = 0
        op = self.operator
        self._hand: tuple[float, float, float] | None = (
            (op.hand_stiffness, op.hand_damping, op.hand_mass)  # type: ignore[attr-defined]
            if op.diagonal_hand
            else None
        )
        """A diagonal hand's (k_h, b_h, m_h), read once (a subject is fixed for its run):
        `poll` steps the device with them every sample; None: the general hand."""

    def open(self) -> None:
        self.device.open()

    def close(self) -> None:
        self.device.close()

    def position(self) -> Vec3:
        return self.device.p

    def velocity(self) -> Vec3:
        return self.device.v

    def set_force(self, f: Vec3) -> None:
        self.device.set_force(f)

    def enable_force(self, on: bool) -> None:
        self.device.enable_force(on)

    def show(self, f_e: float) -> None:
        """The operator's force display (Sec. V)."""
        self.f_shown = f_e

    @property
    def phase(self) -> Phase:
        return self.operator.phase

    @property
    def in_task_window(self) -> bool:
        return self.operator.in_task_window

    @property
    def done(self) -> bool:
        return self.operator.phase is Phase.DONE

    def poll(self, t_ns: int) -> None:
        t = self.t_ns
        if t is None:
            self.t_ns = self.next_plan_ns = t_ns
            return
        hand = self._hand
        if hand is None:
            self._poll_general(t, t_ns)
            return
        k_h, b_h, m_h = hand
        dev, op = self.device, self.operator
        if t_ns - t == HAPTIC_SUBSTEP_NS and t < self.next_plan_ns:
            # the simulator's every tick: one sub-step, no plan due (the loop below, unrolled)
            dev.advance_held(_SUBSTEP_S, op.p_hd, k_h, b_h, m_h)
            self.t_ns = t_ns
            return
        while t < t_ns:
            step = t_ns - t
            if step > HAPTIC_SUBSTEP_NS:
                step = HAPTIC_SUBSTEP_NS
            if t >= self.next_plan_ns:
                # the force felt is the one set before this poll (nothing sets it during one)
                op.plan(t, dev.p, self.f_shown, dev.f[2] if dev.enabled else 0.0)
                self.next_plan_ns += 1_000_000
            # advance(dt, op.hand_force(dev.p, dev.v), hand mass), in one call
            dev.advance_held(step * 1e-9, op.p_hd, k_h, b_h, m_h)
            t += step
        self.t_ns = t

    def _poll_general(self, t: int, t_ns: int) -> None:
        """`poll` for an operator whose hand is not diagonal: `hand_force` + `advance`."""
        dev, op = self.device, self.operator
        plan, hand_force, advance, m_h = op.plan, op.hand_force, dev.advance, op.hand_mass
        while t < t_ns:
            step = t_ns - t
            if step > HAPTIC_SUBSTEP_NS:
                step = HAPTIC_SUBSTEP_NS
            if t >= self.next_plan_ns:
                plan(t, dev.p, self.f_shown, dev.f[2] if dev.enabled else 0.0)
                self.next_plan_ns += 1_000_000
            advance(step * 1e-9, hand_force(dev.p, dev.v), m_h)
            t += step
        self.t_ns = t


class SimWorld:
    """What the simulated robot and sensor share: the robot's state and the environment.
    `slave`: one of `SLAVES`."""

    def __init__(
        self, env: Environment, start: Vec3, rng: np.random.Generator, slave: str = "iiwa"
    ) -> None:
        if slave not in SLAVES:
            raise ValueError(f"unknown slave {slave!r}; choose one of {', '.join(SLAVES)}")
        self.env = env
        self.ideal = slave == "ideal"
        self.robot: SimRobot | IdealRobot = (
            IdealRobot(p0=start) if self.ideal else SimRobot(p0=start)
        )
        self.sensor = IdealForceSensor(rng) if self.ideal else SimForceSensor(rng)
        self.t_ns: int | None = None

    def advance(self, t_ns: int) -> None:
        t = t_ns if self.t_ns is None else self.t_ns
        r = self.robot
        if self.ideal:
            # no dynamics to sub-step: one step reports the period's mean velocity
            r.advance((t_ns - t) * 1e-9)
            self.t_ns = t_ns
            self.sensor.measure(t_ns, self.env.force(r.p, r.v))
            return
        while t < t_ns:
            step = t_ns - t
            if step > ROBOT_SUBSTEP_NS:
                step = ROBOT_SUBSTEP_NS
            r.advance(step * 1e-9)
            t += step
        self.t_ns = t
        self.sensor.measure(t_ns, self.env.force(r.p, r.v))


class SimRobotDriver(Robot):
    def __init__(self, world: SimWorld) -> None:
        self.world = world

    def open(self) -> None:
        self.world.robot.open()

    def close(self) -> None:
        self.world.robot.close()

    def position(self) -> Vec3:
        return self.world.robot.p

    def velocity(self) -> Vec3:
        return self.world.robot.v

    def command(self, x_sd: Vec3) -> None:
        self.world.robot.command(x_sd)

    def hold(self) -> None:
        self.world.robot.hold()

    def poll(self, t_ns: int) -> None:
        self.world.advance(t_ns)


class SimSensorDriver(ForceSensor):
    def __init__(self, world: SimWorld) -> None:
        self.world = world

    def open(self) -> None:
        self.world.sensor.open()
        self.world.sensor.bias()

    def close(self) -> None:
        self.world.sensor.close()

    def read(self) -> Vec3:
        return self.world.sensor.read()

    def read_sample(self) -> tuple[Vec3, int]:
        return self.world.sensor.read_sample()

    def bias(self) -> None:
        self.world.sensor.bias()


def make_sim_slave(
    env: str = "quadratic",
    task: str = "press",
    seed: int = 0,
    env_params: dict | None = None,
    slave: str = "iiwa",
) -> tuple[SimRobotDriver, SimSensorDriver]:
    """The simulated robot and sensor over one simulated object, starting where the task
    starts (the master's handle and the robot's tool begin at the same point)."""
    t = make_task(task)
    e = make_environment(env, extent=t.extent, **(env_params or {}))
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[1])
    world = SimWorld(e, t.start, rng, slave=slave)
    world.sensor.measure(0, (0.0, 0.0, 0.0))
    return SimRobotDriver(world), SimSensorDriver(world)


# Factories for the driver registry (`bridge.app.registry`). The registry passes the
# simulation context (task, env, seed, subject) and, to a sensor, the robot it is mounted
# on, to any factory whose signature names them, simulated or not.


def sim_haptic(task: str = "press", seed: int = 0, subject: dict | None = None) -> SimHapticStation:
    """`[device] driver = "sim"`: the simulated device held by the seed's virtual subject
    (`subject`: fields set on top of the drawn subject)."""
    return SimHapticStation(task, draw_subject(seed, subject))


def sim_robot(task: str = "press", env: str = "quadratic", seed: int = 0) -> SimRobotDriver:
    """`[robot] driver = "sim"`: the iiwa-style robot over the simulated object."""
    return make_sim_slave(env=env, task=task, seed=seed)[0]


def sim_sensor(robot: Robot) -> SimSensorDriver:
    """`[sensor] driver = "sim"`: the F/T sensor on the simulated robot's tool."""
    if not isinstance(robot, SimRobotDriver):
        raise ValueError(
            "the simulated sensor measures the simulated robot's contact: use "
            'driver = "sim" for both [robot] and [sensor], or real drivers for '
            "both (the FRI and Net F/T stand-ins: configs/slave-sim-fri.toml)"
        )
    return SimSensorDriver(robot.world)


class IdealForceServo:
    """The ideal slave's force mode (Sec. VI: f_e = f_sd): the normal coordinate at which
    `env` pushes with f_sd at rest (`NormalContact.surface_coordinate`), for any commanded
    position. Exact for a rate-independent law; on a Hunt-Crossley object the damping term
    adds alpha d_dot while the depth changes."""

    __slots__ = ("depth", "surface")

    def __init__(self, env: Any) -> None:
        self.depth = env.depth_for_force
        self.surface = float(getattr(env, "surface", 0.0))

    def __call__(self, f_sd: float, p: Vec3) -> float:
        return self.surface - self.depth(f_sd)


def ideal_force_servo(env: Environment, normal: Vec3) -> IdealForceServo:
    """The exact force servo for `SlaveController(force_servo=...)` over `env`, whose
    normal must be the controller's (ValueError otherwise, or when `env` cannot invert its
    law: no `depth_for_force`)."""
    if not callable(getattr(env, "depth_for_force", None)):
        raise ValueError(
            'slave = "ideal" needs an environment with depth_for_force(f) (the static '
            f"inverse of its force law, for the exact force servo); {env!r} has none"
        )
    env_normal = tuple(float(c) for c in getattr(env, "normal", (0.0, 0.0, 1.0)))
    if env_normal != tuple(float(c) for c in normal):
        raise ValueError(
            f"the ideal slave's force servo works along the object's normal {env_normal}, "
            f"which must be the controller's normal {tuple(normal)}"
        )
    return IdealForceServo(env)
