"""The simulated stand-ins as drivers for the wall-clock services.

In the services nothing steps the physics but the driver itself: `poll(t_ns)` advances it to
t (in sub-steps short enough for the stiffest contact), so the same master and slave loops
run unchanged on simulated and real hardware.

- `SimHapticStation`: the mass-damper master device (eq. (13)) held by a virtual operator
  (`sim_backends.operator`) who does the configured task; `show(f_e)` is the force display.
- `SimRobotDriver` + `SimSensorDriver`: the iiwa-style robot and a force sensor measuring the
  simulated environment at the robot's tool; built together by `make_sim_slave`.

Each is a driver like any vendor's: `bridge.app.registry` names the factories below.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bridge.control.tasks import Phase, make_task
from devices.interfaces import ForceSensor, HapticDevice, Robot, Vec3
from sim_backends.environments import Environment, make_environment
from sim_backends.haptic import SimHapticDevice
from sim_backends.operator import SimOperator, Subject
from sim_backends.robot import SimRobot
from sim_backends.sensor import SimForceSensor

HAPTIC_SUBSTEP_NS = 250_000  # the simulator's 4 kHz
ROBOT_SUBSTEP_NS = 1_000_000


def draw_subject(seed: int, overrides: dict | None = None) -> Subject:
    """The virtual subject of a seed (the simulator draws the same one for the same seed)."""
    subject = Subject.sample(np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[0]))
    return dataclasses.replace(subject, **overrides) if overrides else subject


class SimHapticStation(HapticDevice):
    def __init__(self, task: str = "press", subject: Subject | None = None) -> None:
        self.task = make_task(task)
        self.subject = subject or Subject()
        self.device = SimHapticDevice(p0=self.task.start)
        self.operator = SimOperator(self.subject, self.task, plan_dt=1e-3)
        self.f_shown = 0.0
        self.t_ns: int | None = None
        self.next_plan_ns = 0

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
        dev, op = self.device, self.operator
        hand = op.s
        while t < t_ns:
            step = t_ns - t
            if step > HAPTIC_SUBSTEP_NS:
                step = HAPTIC_SUBSTEP_NS
            if t >= self.next_plan_ns:
                # the force felt is the one set before this poll (nothing sets it during one)
                op.plan(t, dev.p, self.f_shown, dev.f[2] if dev.enabled else 0.0)
                self.next_plan_ns += 1_000_000
            # advance(dt, op.hand_force(dev.p, dev.v), hand mass), in one call
            dev.advance_held(
                step * 1e-9, op.p_hd, hand.hand_stiffness, hand.hand_damping, hand.hand_mass
            )
            t += step
        self.t_ns = t


class SimWorld:
    """What the simulated robot and sensor share: the robot's state and the environment."""

    def __init__(self, env: Environment, start: Vec3, rng: np.random.Generator) -> None:
        self.env = env
        self.robot = SimRobot(p0=start)
        self.sensor = SimForceSensor(rng)
        self.t_ns: int | None = None

    def advance(self, t_ns: int) -> None:
        t = t_ns if self.t_ns is None else self.t_ns
        r = self.robot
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

    def bias(self) -> None:
        self.world.sensor.bias()


def make_sim_slave(
    env: str = "quadratic", task: str = "press", seed: int = 0, env_params: dict | None = None
) -> tuple[SimRobotDriver, SimSensorDriver]:
    """The simulated robot and sensor over one simulated object, starting where the task
    starts (the master's handle and the robot's tool begin at the same point)."""
    t = make_task(task)
    e = make_environment(env, extent=t.extent, **(env_params or {}))
    world = SimWorld(e, t.start, np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[1]))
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
