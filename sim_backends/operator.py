"""A simulated human operator holding the master: hand impedance driven by a task intent.

The hand is a mass-spring-damper attached to the handle: f_h = k_h (p_hd - p_m) - b_h v_m,
with its mass added to the device's. The intent p_hd (the equilibrium-point view of arm
control, Feldman 1986) is moved by a slow force regulator on what the operator perceives:
the force display of f_e (Sec. V: "the reactive force over time is displayed to the
operator"), seen after a visual reaction delay, and the haptic force felt after a shorter
proprioceptive delay (used only to notice contact).

Population values (means; each virtual subject draws every value from a +-25 % uniform
spread, so a seed gives a distinct subject). They are order-of-magnitude values, not a fit:
  m_h = 0.4 kg, b_h = 8 N s/m, k_h = 400 N/m   arm and hand holding a stylus handle; in the
      range of Dolan, Friedman & Nagurka (1993, IEEE SMC 23(3)) for the arm (stiffness
      hundreds of N/m, damping several N s/m) and Hajian & Howe (1997, J. Biomech. Eng.)
      for the finger (damping 1-5 N s/m).
  visual delay 0.18 s   human visuo-motor delay in continuous tracking, about 0.1-0.2 s
      (McRuer & Jex 1967, IEEE THFE 8(3)).
  proprioceptive delay 0.05 s   long-latency stretch response, 50-100 ms (Kandel,
      Principles of Neural Science).
  force-regulation gain 3 mm/(N s), capped at 20 mm/s; approach 10 mm/s; release 20 mm/s;
      slide 25 mm/s (200 mm in 8 s)  assumed: slow enough to stay stable through 0.7 s of
      loop delay (250 ms each way plus the reaction delay).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from bridge.control.tasks import Phase, Task
from bridge.wire.units import MM, NS_PER_S

Vec3 = tuple[float, float, float]

# The phases as module constants: the planner compares them every millisecond of simulated
# time, and reading an Enum member through its class costs about 0.1 us in CPython 3.11.
_APPROACH, _PRESS, _HOLD, _SLIDE, _RELEASE, _DONE = (
    Phase.APPROACH,
    Phase.PRESS,
    Phase.HOLD,
    Phase.SLIDE,
    Phase.RELEASE,
    Phase.DONE,
)


@dataclass(slots=True)
class Subject:
    """One virtual subject's parameters (SI units)."""

    hand_mass: float = 0.4
    hand_damping: float = 8.0
    hand_stiffness: float = 400.0
    visual_delay: float = 0.18
    proprio_delay: float = 0.05
    gain: float = 3 * MM
    v_reg_max: float = 20 * MM
    v_approach: float = 10 * MM
    v_release: float = 20 * MM
    v_slide: float = 25 * MM
    hold_s: float = 5.0

    def __post_init__(self) -> None:
        # wide enough for any person and any study design; values outside are typos
        ranges = {
            "hand_mass": (1e-3, 10.0, "kg"),
            "hand_damping": (0.0, 1000.0, "N s/m"),
            "hand_stiffness": (1e-3, 1e5, "N/m"),
            "visual_delay": (0.0, 2.0, "s"),
            "proprio_delay": (0.0, 2.0, "s"),
            "gain": (1e-6, 1.0, "m/(N s)"),
            "v_reg_max": (1e-6, 1.0, "m/s"),
            "v_approach": (1e-6, 1.0, "m/s"),
            "v_release": (1e-6, 1.0, "m/s"),
            "v_slide": (1e-6, 1.0, "m/s"),
            "hold_s": (0.1, 600.0, "s"),
        }
        for name, (lo, hi, unit) in ranges.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
                raise ValueError(
                    f"{name} = {v!r}: must be a finite number in [{lo:g}, {hi:g}] {unit}"
                )

    @classmethod
    def sample(cls, rng: np.random.Generator, spread: float = 0.25) -> Subject:
        """A subject drawn from the population (every field mean * U(1-spread, 1+spread);
        the hold time is not varied: the task asks for at least 4 s)."""
        base = cls()
        values = {}
        for f in fields(cls):
            mean = getattr(base, f.name)
            values[f.name] = (
                mean
                if f.name == "hold_s"
                else float(mean * rng.uniform(1.0 - spread, 1.0 + spread))
            )
        return cls(**values)


class SimOperator:
    """`hand_force` every master sample (cheap); `plan` at the planning rate."""

    def __init__(self, subject: Subject, task: Task, plan_dt: float = 1e-3) -> None:
        self.s = subject
        self.task = task
        self.plan_dt = plan_dt
        self.p_hd: Vec3 = task.start
        self.phase = _APPROACH
        self._window_phase = _SLIDE if task.slide_to is not None else _HOLD
        self.hold_until_ns: int | None = None
        self.settle_until_ns: int | None = None
        n = int(math.ceil(max(subject.visual_delay, subject.proprio_delay) / plan_dt)) + 2
        self._buf_seen = [0.0] * n
        self._buf_felt = [0.0] * n
        self._i = 0
        self._lag_v = int(round(subject.visual_delay / plan_dt))
        self._lag_p = int(round(subject.proprio_delay / plan_dt))

    def hand_force(self, p_m: Vec3, v_m: Vec3) -> Vec3:
        s = self.s
        k, b = s.hand_stiffness, s.hand_damping
        hx, hy, hz = self.p_hd
        px, py, pz = p_m
        vx, vy, vz = v_m
        return (k * (hx - px) - b * vx, k * (hy - py) - b * vy, k * (hz - pz) - b * vz)

    @property
    def in_task_window(self) -> bool:
        """The samples the task's metrics are computed over (the hold, or the slide)."""
        return self.phase is self._window_phase

    def plan(self, t_ns: int, p_m: Vec3, f_seen: float, f_felt: float) -> None:
        """Perceive (f_seen: the displayed f_e; f_felt: the rendered force, both now) and
        move the intent."""
        buf_n = len(self._buf_seen)
        i = self._i
        self._buf_seen[i % buf_n] = f_seen
        self._buf_felt[i % buf_n] = f_felt
        seen = self._buf_seen[(i - self._lag_v) % buf_n] if i >= self._lag_v else 0.0
        felt = self._buf_felt[(i - self._lag_p) % buf_n] if i >= self._lag_p else 0.0
        self._i = i + 1
        s, dt, task = self.s, self.plan_dt, self.task
        x, y, z = self.p_hd
        ph = self.phase
        if ph is _APPROACH:
            z -= s.v_approach * dt
            if seen > 0.25 or felt > 0.25:
                self.phase = _PRESS
        elif ph is _PRESS or ph is _HOLD or ph is _SLIDE:
            v = s.gain * (task.f_target - seen)
            z -= min(max(v, -s.v_reg_max), s.v_reg_max) * dt
            if ph is _PRESS and seen >= 0.9 * task.f_target:
                self.phase = _HOLD
                self.hold_until_ns = t_ns + int(s.hold_s * NS_PER_S)
                self.settle_until_ns = t_ns + NS_PER_S
            elif ph is _HOLD:
                # both set on entering HOLD
                assert self.settle_until_ns is not None and self.hold_until_ns is not None
                if task.slide_to is not None:
                    if t_ns >= self.settle_until_ns:
                        self.phase = _SLIDE
                elif t_ns >= self.hold_until_ns:
                    self.phase = _RELEASE
            elif ph is _SLIDE:
                x += s.v_slide * dt
                assert task.slide_to is not None  # only a slide task enters _SLIDE
                if p_m[0] >= task.slide_to:
                    self.phase = _RELEASE
        elif ph is _RELEASE:
            z += s.v_release * dt
            if z >= task.start[2]:
                z = task.start[2]
                self.phase = _DONE
        self.p_hd = (x, y, z)
