"""Driver interfaces: SI units, 3-D translation in the world frame, context managers.

Every driver leaves its hardware safe on `close()` and when its `with` block exits through an
exception: a haptic device with forces off, a robot holding still. Vectors are 3-tuples of
floats (m, m/s, N).
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Protocol, TypeVar, runtime_checkable

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]
"""A 3x3 matrix as its three rows."""

_D = TypeVar("_D", bound="_Device")


class DeviceError(RuntimeError):
    """A device could not be opened or stopped answering; the message says which and why."""


class _Device(ABC):
    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def close(self) -> None:
        """Leave the hardware safe and release it. Safe to call twice."""

    def poll(self, t_ns: int) -> None:  # noqa: B027 - optional hook, no-op by default
        """Called once per control period before reading: drivers that need servicing
        (simulated physics, protocol I/O) do it here. Default: nothing."""

    def io_threads(self) -> tuple[threading.Thread, ...]:
        """The threads this driver started for its I/O (receiving and answering datagrams),
        running while it is open: the servo raises these, and only these, to real-time
        priority just below its own (`bridge.services.realtime.raise_io_threads`). A thread
        that may run for long without blocking does not belong here. Default: none."""
        return ()

    def __enter__(self: _D) -> _D:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class HapticDevice(_Device):
    """A force-controlled haptic master (Force Dimension style)."""

    @property
    def forces_enabled(self) -> bool:
        """Whether the device renders what it is sent. A device that can turn its forces off
        by itself (a force button, its own watchdog) says False from then on; default True."""
        return True

    @abstractmethod
    def position(self) -> Vec3:
        """End-effector position (m)."""

    @abstractmethod
    def velocity(self) -> Vec3:
        """End-effector linear velocity (m/s)."""

    @abstractmethod
    def set_force(self, f: Vec3) -> None:
        """Command the force the device applies to the operator's hand (N)."""

    @abstractmethod
    def enable_force(self, on: bool) -> None:
        """Forces are applied only while enabled; disabling zeroes them."""


class Robot(_Device):
    """A position-controlled robot end effector (KUKA iiwa style, Cartesian)."""

    def read_position(self) -> tuple[Vec3, int | None]:
        """`position()` and which of the robot's measurements it is (the controller's
        message counter), from the same measurement, as `ForceSensor.read_sample`; None
        (the default) for a robot that cannot tell, whose every read is taken as new."""
        return self.position(), None

    @abstractmethod
    def position(self) -> Vec3:
        """Measured end-effector position (m)."""

    @abstractmethod
    def velocity(self) -> Vec3:
        """Measured end-effector velocity (m/s)."""

    @abstractmethod
    def command(self, x_sd: Vec3) -> None:
        """Set the Cartesian position command (m)."""

    @abstractmethod
    def hold(self) -> None:
        """Stop and hold the current position."""


class ForceSensor(_Device):
    """A 3-axis force measurement at the slave's tool (ATI Net F/T style)."""

    @abstractmethod
    def read(self) -> Vec3:
        """The latest force the environment applies to the tool (N), bias removed."""

    def read_sample(self) -> tuple[Vec3, int | None]:
        """`read()` and which of the sensor's samples it is (the sensor's own sequence
        number), from the same sample, so that a caller can tell a new sample from the last
        one read again; the number is None (the default) for a sensor that cannot tell,
        whose every read is then taken as new."""
        return self.read(), None

    @abstractmethod
    def bias(self) -> None:
        """Tare: the current reading becomes zero (no contact may be present)."""


class NewSample:
    """Tells a device's new measurement from its last one read again: called with each
    period's number (`ForceSensor.read_sample`, `Robot.read_position`), True when it moved
    on since the previous call or is None (a device without numbers: every read is new)."""

    __slots__ = ("_last",)

    def __init__(self) -> None:
        self._last: int | None = None

    def __call__(self, sample: int | None) -> bool:
        if sample is None:
            return True
        new = sample != self._last
        self._last = sample
        return new


class SlaveReadings:
    """A slave period's measurements: the robot's position, the sensor's force, and
    whether both are new (`SlaveController.step`'s `fresh`: the estimators skip a period
    in which either device repeated its last reading)."""

    __slots__ = ("robot", "sensor", "_new_position", "_new_force")

    def __init__(self, robot: Robot, sensor: ForceSensor) -> None:
        self.robot, self.sensor = robot, sensor
        self._new_position, self._new_force = NewSample(), NewSample()

    def __call__(self) -> tuple[Vec3, Vec3, bool]:
        p_s, p_number = self.robot.read_position()
        f, f_number = self.sensor.read_sample()
        # `&`, not `and`: both trackers see every period's number
        return p_s, f, self._new_position(p_number) & self._new_force(f_number)


@runtime_checkable
class FlangePoseSource(Protocol):
    """A robot that knows where its flange is (optional; the `fri` driver does): what a sensor
    mounted on the flange needs to turn its own frame into the robot's base frame."""

    def flange_pose(self) -> tuple[Vec3, Mat3]:
        """The flange's position (m) and orientation R (rows; R's columns are the flange's
        axes), both in the robot's base frame (not shifted by a world `origin`), from the
        measured joints and the kinematics. DeviceError while not known (robot not open)."""
        ...


@dataclass
class DriverConfig:
    """A `[device]`, `[robot]` or `[sensor]` table: the driver's name and its options (every
    other key of the table). `bridge.app.registry` knows the drivers and checks the options."""

    driver: str = "sim"
    options: dict[str, Any] = field(default_factory=dict)
