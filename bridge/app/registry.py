"""Config-selected drivers. A `[device]`, `[robot]` or `[sensor]` table names its driver
(`driver = "sim"`) and passes every other key to the driver's constructor; the services
never import a vendor library, they ask here.

  haptic: sim (simulated device + virtual operator), forcedimension
  robot:  sim (iiwa-style Cartesian robot), fri (KUKA LBR iiwa over FRI 1.15)
  sensor: sim (F/T on the simulated robot's contact), netft (ATI Net F/T over RDT)
"""

from __future__ import annotations

import importlib
import inspect
from dataclasses import dataclass, field

from devices.interfaces import DeviceError, ForceSensor, HapticDevice, Robot

DRIVERS: dict[str, dict[str, tuple[str, str] | None]] = {
    "device": {"sim": None, "forcedimension": ("devices.forcedimension", "ForceDimensionDevice")},
    "robot": {"sim": None, "fri": ("devices.fri.driver", "FRIRobot")},
    "sensor": {"sim": None, "netft": ("devices.netft", "NetFTSensor")},
}


@dataclass
class DriverConfig:
    driver: str = "sim"
    options: dict = field(default_factory=dict)
    """The driver's constructor arguments (every key of the table but `driver`)."""


def driver_class(kind: str, name: str) -> type | None:
    table = DRIVERS[kind]
    if name not in table:
        raise ValueError(f"[{kind}] driver = {name!r} is unknown; available: "
                         f"{', '.join(table)}")
    spec = table[name]
    if spec is None:
        return None
    module, cls = spec
    return getattr(importlib.import_module(module), cls)


def driver_config(kind: str, table: dict) -> DriverConfig:
    """Validate a `[device]`/`[robot]`/`[sensor]` table: a known driver and only options its
    constructor takes."""
    table = dict(table)
    name = table.pop("driver", "sim")
    if not isinstance(name, str):
        raise ValueError(f"[{kind}] driver must be a string, got {name!r}")
    cls = driver_class(kind, name)
    if cls is None:
        if table:
            raise ValueError(f"[{kind}] driver = \"sim\" takes no options (got "
                             f"{', '.join(sorted(table))}); the simulation is set in [sim]")
        return DriverConfig(name, {})
    params = inspect.signature(cls.__init__).parameters
    allowed = [p for p in params if p != "self"]
    for key, value in table.items():
        if key not in allowed:
            raise ValueError(f"[{kind}] {key!r} is not an option of driver {name!r}; allowed: "
                             f"{', '.join(allowed)}")
        if isinstance(value, list):
            table[key] = tuple(value)
    return DriverConfig(name, table)


def _construct(kind: str, dc: DriverConfig):
    cls = driver_class(kind, dc.driver)
    try:
        return cls(**dc.options)
    except (TypeError, ValueError) as e:
        raise DeviceError(f"[{kind}] {dc.driver}: {e}") from None


def make_haptic(dc: DriverConfig, task: str = "press", seed: int = 0,
                subject_overrides: dict | None = None) -> HapticDevice:
    if dc.driver == "sim":
        from sim_backends.drivers import SimHapticStation, draw_subject

        try:
            return SimHapticStation(task, draw_subject(seed, subject_overrides))
        except ValueError as e:
            raise DeviceError(str(e)) from None
    return _construct("device", dc)


def make_robot_and_sensor(robot: DriverConfig, sensor: DriverConfig, env: str = "quadratic",
                          task: str = "press", seed: int = 0) -> tuple[Robot, ForceSensor]:
    if (robot.driver == "sim") != (sensor.driver == "sim"):
        raise DeviceError("the simulated sensor measures the simulated robot's contact: use "
                          "driver = \"sim\" for both [robot] and [sensor], or real drivers for "
                          "both (the FRI and Net F/T stand-ins: configs/slave-sim-fri.toml)")
    if robot.driver == "sim":
        from sim_backends.drivers import make_sim_slave

        try:
            return make_sim_slave(env=env, task=task, seed=seed)
        except ValueError as e:
            raise DeviceError(str(e)) from None
    return _construct("robot", robot), _construct("sensor", sensor)
