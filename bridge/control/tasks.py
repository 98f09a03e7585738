"""The tasks of the paper's experiments, and what a master device may report about them.

Neutral ground for the simulator, the services and the simulated operator: a task says where
it starts, which force it asks for and, for the slide, where it goes; `Phase` names its
stages. Normal +z, slide along +x (the `bridge.control` sign convention).

`TaskProgress` and `ForceDisplay` are optional protocols of a haptic device: the simulated
station (a virtual operator holding a simulated device) implements both; a real device
implements neither, and the master then records phase -1 and no task window.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Protocol, runtime_checkable

from bridge.wire.units import BOX_WIDTH, F_TARGET, MM

Vec3 = tuple[float, float, float]


class Phase(IntEnum):
    APPROACH = 0
    PRESS = 1
    HOLD = 2
    SLIDE = 3
    RELEASE = 4
    DONE = 5


NO_PHASE = -1
"""The phase recorded when the device does not report one (real hardware)."""


class Task:
    """Where the task starts and what it asks."""

    name = "task"
    start: Vec3 = (0.0, 0.0, 10 * MM)
    f_target = F_TARGET
    slide_to: float | None = None
    extent: tuple[float, float] | None = None


class PressTask(Task):
    """Sec. V: press the object to 4 N and hold at least 4 s (held 5 s), then let go."""

    name = "press"


class SlideTask(Task):
    """Sec. VI-A: press at the left edge of a 200 mm box, slide to the right edge at 4 N."""

    name = "slide"
    extent = (-BOX_WIDTH / 2, BOX_WIDTH / 2)
    start = (-BOX_WIDTH / 2 + 5 * MM, 0.0, 10 * MM)
    slide_to = BOX_WIDTH / 2 - 5 * MM


TASKS: dict[str, type[Task]] = {"press": PressTask, "slide": SlideTask}


def make_task(name: str) -> Task:
    try:
        return TASKS[name]()
    except KeyError:
        raise ValueError(f"unknown task {name!r}; choose one of {', '.join(TASKS)}") from None


@runtime_checkable
class TaskProgress(Protocol):
    """A master device that knows how far its operator is in the task (the simulated one)."""

    @property
    def phase(self) -> int: ...

    @property
    def in_task_window(self) -> bool:
        """Inside the span the task's metrics are computed over."""
        ...

    @property
    def done(self) -> bool:
        """The operator has finished the task."""
        ...


@runtime_checkable
class ForceDisplay(Protocol):
    """A master device with a display of the slave's measured force (Sec. V: "the reactive
    force over time is displayed to the operator")."""

    def show(self, f_e: float) -> None: ...
