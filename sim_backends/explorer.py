"""A virtual subject exploring an object's stiffness by a few presses (Sec. VI-B's task).

The subject of the JND experiment does not hold a force: it presses the object a few times
and lets go, as people do when judging softness (Lederman & Klatzky 1987, Cognitive
Psychology 19(3): "pressure" is the exploratory procedure for hardness). Each press of the
plan has its own target force and speed (drawn per press by the experiment,
`bridge.study.jnd`); the press is regulated on the FELT force (the force the master renders
to the hand), perceived after the subject's proprioceptive delay:

- APPROACH: the intent p_hd moves down at the first press's speed until the felt force
  passes the onset threshold (the contact height is remembered there);
- PRESS: down at the press's speed until the felt (delayed) force reaches the target; the
  delay makes the real peak overshoot, as it does for a person;
- RELEASE: up at `v_release` until the intent is back at the start height and the felt
  (delayed) force has fallen below the onset threshold (the hand lifts off the object
  completely); then the next press, or DONE after the last. Lifting only just clear of
  the felt contact is not enough in teleoperation: the felt contact of the adaptive scheme
  lies below the slave's (the master-slave position offset of Sec. V), and a tool left touching
  the object keeps the slave from detecting the next contact (see the issue-12 notes in
  docs/user_study_jnd.part.md).

The hand is the v2 subject's (`sim_backends.operator.SubjectV2`, issue 12): a mass with a
stiffness and damping ellipse in the x-z plane around the intent, f_h = K (p_hd - p_m) -
B v_m, and its proprioceptive delay (50-100 ms); the model draws the subject from the v2
population (`SubjectV2.sample`). The v2 motor noise and tremor are not added: the press
targets drawn per press are this subject's motor variability, and the perception noise of
`bridge.study.psychophysics` is what the calibration sets. The visual force display is not
used: Sec. VI-B shows two objects, no gauge (Fig. 17).

Parameters (`operator_params`), defaults in brackets, all SI:
  presses   [(3.0, 0.03), (3.0, 0.03)]  (target force N, intent speed m/s) per press
  v_release [0.06]   release speed: 1.5-3x the press speeds (lifting off is quicker), assumed
  f_onset   [0.1]    felt force taken as contact, N (of the order of the force detection
                     threshold at the hand, a few tenths of a newton at most; assumed)
  floor     [0.06]   the intent never goes more than this below the start (a safety net
                     for a rendering that never pushes back)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import ClassVar

import numpy as np

from bridge.control.tasks import Phase, Task
from sim_backends.operator import OperatorModel, SubjectV2

Vec3 = tuple[float, float, float]

_APPROACH, _PRESS, _RELEASE, _DONE = Phase.APPROACH, Phase.PRESS, Phase.RELEASE, Phase.DONE

DEFAULT_PRESSES: tuple[tuple[float, float], ...] = ((3.0, 0.03), (3.0, 0.03))


class Explorer:
    """The press-exploring operator: `plan` at the planning rate, `hand_force` every
    sample (the `Operator` protocol of `sim_backends.operator`; a coupled hand, so the
    station steps it with `hand_force` + `advance`)."""

    diagonal_hand: ClassVar[bool] = False

    def __init__(
        self,
        subject: SubjectV2,
        task: Task,
        plan_dt: float = 1e-3,
        params: dict | None = None,
    ) -> None:
        p = dict(params or {})
        presses = [(float(f), float(v)) for f, v in p.pop("presses", DEFAULT_PRESSES)]
        self.v_release = float(p.pop("v_release", 0.06))
        self.f_onset = float(p.pop("f_onset", 0.1))
        floor = float(p.pop("floor", 0.06))
        if p:
            raise ValueError(f"unknown explorer parameters: {', '.join(sorted(p))}")
        if not presses:
            raise ValueError("the explorer needs at least one press")
        for f, v in presses:
            if not (0.0 < f < 50.0 and 0.0 < v < 1.0):
                raise ValueError(f"press (force {f} N, speed {v} m/s) out of range")
        for name in ("v_release", "f_onset", "floor"):
            v = getattr(self, name) if name != "floor" else floor
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} = {v!r}: must be positive")
        self.s = subject
        self.task = task
        self.plan_dt = plan_dt
        self.presses: list[tuple[float, float]] = presses
        self.p_hd: Vec3 = task.start
        self.phase = _APPROACH
        self.press_index = 0
        self.z_contact: float | None = None
        self._z_floor = task.start[2] - floor
        n = int(math.ceil(subject.proprio_delay / plan_dt)) + 2
        self._buf = [0.0] * n
        self._i = 0
        self._lag = int(round(subject.proprio_delay / plan_dt))
        self.kxx, self.kxz, self.kzz, self.kyy = subject.stiffness()
        self.bxx, self.bxz, self.bzz, self.byy = subject.damping()
        self.hand_mass = subject.hand_mass

    @property
    def in_task_window(self) -> bool:
        """The loading phases (what the observer uses)."""
        return self.phase is _PRESS

    @property
    def done(self) -> bool:
        return self.phase is _DONE

    def hand_force(self, p_m: Vec3, v_m: Vec3) -> Vec3:
        hx, hy, hz = self.p_hd
        dx, dy, dz = hx - p_m[0], hy - p_m[1], hz - p_m[2]
        vx, vy, vz = v_m
        return (
            self.kxx * dx + self.kxz * dz - (self.bxx * vx + self.bxz * vz),
            self.kyy * dy - self.byy * vy,
            self.kxz * dx + self.kzz * dz - (self.bxz * vx + self.bzz * vz),
        )

    def plan(self, t_ns: int, p_m: Vec3, f_seen: float, f_felt: float) -> None:
        """Perceive the felt force (f_seen, the display, is ignored) and move the intent."""
        n = len(self._buf)
        i = self._i
        self._buf[i % n] = f_felt
        felt = self._buf[(i - self._lag) % n] if i >= self._lag else 0.0
        self._i = i + 1
        x, y, z = self.p_hd
        dt = self.plan_dt
        ph = self.phase
        if ph is _APPROACH:
            z -= self.presses[0][1] * dt
            if felt > self.f_onset:
                # the handle's height when the (delayed) contact is felt
                self.z_contact = p_m[2]
                self.phase = _PRESS
        elif ph is _PRESS:
            f_target, v = self.presses[self.press_index]
            z -= v * dt
            if felt >= f_target:
                self.phase = _RELEASE
        elif ph is _RELEASE:
            z += self.v_release * dt
            top = self.task.start[2]
            if z >= top:
                z = top
            if z >= top and felt < self.f_onset:
                self.press_index += 1
                self.phase = _DONE if self.press_index >= len(self.presses) else _PRESS
        if z < self._z_floor:
            z = self._z_floor
            if ph is _PRESS:  # nothing pushes back: give up this press
                self.phase = _RELEASE
        self.p_hd = (x, y, z)


class ExplorerModel(OperatorModel):
    """`sim_backends.operators.OPERATORS["explorer"]`: draws the subject from the v2 population
    (`SubjectV2.sample`) and builds the explorer from `operator_params`."""

    name = "explorer"
    subject_type = SubjectV2
    params_allowed = ("presses", "v_release", "f_onset", "floor")

    def sample(self, rng: np.random.Generator) -> SubjectV2:
        return SubjectV2.sample(rng)

    def build(
        self, subject: SubjectV2, task: Task, plan_dt: float, params: dict | None
    ) -> Explorer:
        self.check_params(params)
        return Explorer(subject, task, plan_dt, params)


def exploration_time(
    presses: Sequence[tuple[float, float]],
    k_e: float,
    hand_stiffness: float,
    start_height: float,
    v_release: float = 0.06,
    margin: float = 1.4,
) -> float:
    """A bound on the simulated time a plan takes on a quadratic object of k_e (N/m^2)
    rendered ideally: per press the intent travels the object's depth at the target,
    sqrt(f/k_e), plus the hand spring's stretch f/k_h, down, and back up with the
    start height;
    `margin` covers the delay's overshoot and a rendering softer than the object."""
    t = 0.0
    for f, v in presses:
        travel = math.sqrt(f / k_e) + f / hand_stiffness + start_height
        t += travel / v + travel / v_release
    return margin * t + 0.2
