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

That is operator model "v1" (`SimOperator`, `Subject`), unchanged since issue 2 so that old
results stay reproducible. Model "v2" (`SimOperatorV2`, `SubjectV2`, issue 12) regulates
the FELT force after a proprioceptive delay under a slower visual supervisory loop, has
signal-dependent motor noise and physiological tremor, and a hand impedance with cross
terms between the lateral and normal axes; its docstrings give each behaviour's source.
`sim_backends.operators.OPERATORS` names the models (`SimConfig.operator`, `ammt sim
--operator`); a model is an
`OperatorModel`: `sample(rng)` draws a subject, `build(subject, task, plan_dt, params)`
makes the operator the simulated station drives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Protocol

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
    """`hand_force` every master sample (cheap); `plan` at the planning rate.

    The hand is diagonal (the same k_h, b_h on every axis): `diagonal_hand` tells the
    station to step the device with the fused `SimHapticDevice.advance_held`."""

    diagonal_hand: ClassVar[bool] = True

    @property
    def hand_mass(self) -> float:
        return self.s.hand_mass

    @property
    def hand_stiffness(self) -> float:
        return self.s.hand_stiffness

    @property
    def hand_damping(self) -> float:
        return self.s.hand_damping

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


# ---------------------------------------------------------------------------------------
# Virtual subjects v2 (issue 12)
# ---------------------------------------------------------------------------------------

DEVICE_MASS = 0.05
"""The master's residual moving mass (`SimHapticDevice` default, kg): the tremor drive is
scaled through the hand-plus-device mechanics (`SubjectV2`, `tremor_amp`)."""

DEVICE_DAMPING = 0.5
"""The master's residual damping (`SimHapticDevice` default, N s/m)."""

TREMOR_BANDWIDTH_HZ = 1.5
"""Bandwidth parameter of each of the two resonators the tremor drive passes (assumed):
physiological tremor spectra show a peak one to a few hertz wide, from a single sharp peak
to several broad ones (Elble & Koller 1990, "Tremor", ch. 2; Lakie et al. 2015, J.
Physiol. 593(19)). Two cascaded second-order resonators (a fourth-order band-pass, half
power about +-0.5 Hz) keep the drive's tails from exciting the hand-device resonance
(3-6 Hz with these masses and stiffnesses) more than the tremor peak itself."""

F_DETECT = 0.25
"""Contact is noticed when the felt or the displayed force exceeds this (N): v1's value
(assumed; a few tenths of a newton, well above the sensor noise and the tremor force)."""

# the population of v2: field -> (low, high) of the uniform draw, with the reason
V2_RANGES: dict[str, tuple[float, float]] = {
    "hand_mass": (0.3, 0.5),
    "k_major": (300.0, 700.0),
    "k_ratio": (2.0, 4.0),
    "b_major": (5.0, 12.0),
    "b_ratio": (1.2, 3.0),
    "hand_angle_deg": (20.0, 70.0),
    "proprio_delay": (0.05, 0.10),
    "visual_delay": (0.15, 0.25),
    "felt_gain": (5e-3, 15e-3),
    "v_reg_max": (20e-3, 40e-3),
    "visual_gain": (0.3, 1.0),
    "pos_gain": (2.0, 5.0),
    "motor_cv": (0.01, 0.03),
    "noise_bw_hz": (2.0, 6.0),
    "tremor_hz": (8.0, 12.0),
    "tremor_amp": (20e-6, 60e-6),
    "v_approach": (7.5e-3, 12.5e-3),
    "v_release": (15e-3, 25e-3),
    "v_slide": (18.75e-3, 31.25e-3),
}


@dataclass(slots=True)
class SubjectV2:
    """One v2 virtual subject (SI units). `sample` draws every field uniformly from
    `V2_RANGES`; the defaults are the ranges' midpoints (angle: +45 deg). Sources:

    Hand impedance (Mussa-Ivaldi, Hogan & Bizzi 1985, J. Neurosci. 5(10); Tsuji et al.
    1995, Biol. Cybern. 72): the hand's stiffness is an ellipse, not a circle, with a
    major-to-minor axis ratio of about 2-4 and its major axis along the shoulder-hand
    line (ratios read from their figures; some subjects' ellipses are longer); damping
    ellipses have a similar orientation. Here in the master's x-z plane
    (lateral x, normal z): `k_major` (N/m) along an axis at `hand_angle_deg` from +x
    towards +z, `k_major / k_ratio` across it; y (unused by the tasks) gets the geometric
    mean. Damping `b_major`, `b_major / b_ratio` on the same axes. The magnitudes are a
    light stylus grip (v1's 400 N/m, 8 N s/m inside the ranges; Dolan, Friedman & Nagurka
    1993, IEEE SMC 23(3): hundreds of N/m, several N s/m). The orientation of the ellipse
    in a vertical plane, and its sign (`hand_angle_deg` may be negative: a posture mirror
    image), are assumed. An angle of 0 or 90 deg, or ratios of 1, uncouple x and z.
    `hand_mass`: arm and hand at the handle, v1's 0.4 kg +-25 %.

    Force regulation (Jones 2000, Exp. Brain Res. 130: force is held with haptic feedback
    alone, less accurately than with vision; McRuer & Jex 1967 for the visuo-motor delay):
    an inner loop moves the intent at `felt_gain` (m/(N s)) times the error of the FELT
    force against a set point, seen after `proprio_delay` (50-100 ms: long-latency
    responses, Matthews 1991, Trends Neurosci. 14(3)), capped at `v_reg_max`; an outer,
    slower loop moves the set point at `visual_gain` (1/s) times the error of the
    DISPLAYED force against the target, seen after `visual_delay` (150-250 ms). The two
    gains are assumed: through the series stiffness of hand and object (a few hundred
    N/m) the inner loop has a time constant of about 0.3-1.5 s (a press to 4 N takes
    1-4 s), and the outer loop (1-3 s) is slower than it. Neither is fitted to anything.

    Lateral position (x) is held on the task's path by a proprioceptive position loop:
    the intent moves at `pos_gain` (1/s) times the error of the handle's x, felt after
    `proprio_delay`, against the planned x (the start, then the slide at `v_slide`, fed
    forward). Without it, the cross terms would push the handle sideways off the box
    while pressing (nothing renders a lateral force). 2-5 1/s is the crossover of human
    position tracking (McRuer & Jex 1967: 2-6 rad/s).

    Motor noise (Harris & Wolpert 1998, Nature 394; Jones, Hamilton & Wolpert 2002, J.
    Neurophysiol. 88; Slifkin & Newell 1999, J. Exp. Psychol. HPP 25(3)): the hand's
    muscle force has a standard deviation proportional to its mean, `motor_cv` = 1-3 %,
    low-pass filtered (first order, `noise_bw_hz` 2-6 Hz: force fluctuations hold most of
    their power below about 5 Hz; Sutton & Sykes 1967, J. Physiol. 191, found the RMS
    force error growing linearly with the force held).

    Physiological tremor (Elble & Koller 1990; McAuley & Marsden 2000, Brain 123): a
    narrow-band oscillation at `tremor_hz` (8-12 Hz), `tremor_amp` the RMS displacement
    of the free hand (m) per axis: 20-60 um (Growdon et al. 2000, Electromyogr. Clin.
    Neurophysiol. 40(5): about 30 um at rest, doubled holding a posture). It drives the
    intent, scaled by the hand-device mechanics at that frequency so the free hand moves
    by `tremor_amp`; a hand pressing an object then presses with a tremor force.

    Speeds: v1's +-25 % (assumed). `hold_s`: 5 s (the task asks at least 4). `noise_seed`:
    the seed of this subject's noise and tremor (drawn with the subject).
    """

    hand_mass: float = 0.4
    k_major: float = 500.0
    k_ratio: float = 3.0
    b_major: float = 8.5
    b_ratio: float = 2.1
    hand_angle_deg: float = 45.0
    proprio_delay: float = 0.075
    visual_delay: float = 0.2
    felt_gain: float = 10e-3
    v_reg_max: float = 30e-3
    visual_gain: float = 0.65
    pos_gain: float = 3.5
    motor_cv: float = 0.02
    noise_bw_hz: float = 4.0
    tremor_hz: float = 10.0
    tremor_amp: float = 40e-6
    v_approach: float = 10e-3
    v_release: float = 20e-3
    v_slide: float = 25e-3
    hold_s: float = 5.0
    noise_seed: int = 0

    def __post_init__(self) -> None:
        # wide enough for any person and any ablation; values outside are typos
        ranges = {
            "hand_mass": (1e-3, 10.0, "kg"),
            "k_major": (1e-3, 1e5, "N/m"),
            "k_ratio": (1.0, 100.0, ""),
            "b_major": (0.0, 1000.0, "N s/m"),
            "b_ratio": (1.0, 100.0, ""),
            "hand_angle_deg": (-90.0, 90.0, "deg"),
            "proprio_delay": (0.0, 2.0, "s"),
            "visual_delay": (0.0, 2.0, "s"),
            "felt_gain": (0.0, 1.0, "m/(N s)"),
            "v_reg_max": (1e-6, 1.0, "m/s"),
            "visual_gain": (0.0, 100.0, "1/s"),
            "pos_gain": (0.0, 100.0, "1/s"),
            "motor_cv": (0.0, 0.5, ""),
            "noise_bw_hz": (0.01, 200.0, "Hz"),
            "tremor_hz": (0.5, 100.0, "Hz"),
            "tremor_amp": (0.0, 0.01, "m"),
            "v_approach": (1e-6, 1.0, "m/s"),
            "v_release": (1e-6, 1.0, "m/s"),
            "v_slide": (1e-6, 1.0, "m/s"),
            "hold_s": (0.1, 600.0, "s"),
            "noise_seed": (0, 2**63 - 1, ""),
        }
        for name, (lo, hi, unit) in ranges.items():
            v = getattr(self, name)
            ok_type = isinstance(v, int) if name == "noise_seed" else isinstance(v, (int, float))
            if isinstance(v, bool) or not ok_type or not lo <= v <= hi:
                kind = "an integer" if name == "noise_seed" else "a finite number"
                raise ValueError(
                    f"{name} = {v!r}: must be {kind} in [{lo:g}, {hi:g}]"
                    + (f" {unit}" if unit else "")
                )

    @classmethod
    def sample(cls, rng: np.random.Generator) -> SubjectV2:
        """A subject drawn from the population: each field of `V2_RANGES` uniform in its
        range (the angle's sign too), in the order of the fields; the noise seed last."""
        values: dict[str, Any] = {}
        for f in fields(cls):
            if f.name in V2_RANGES:
                lo, hi = V2_RANGES[f.name]
                values[f.name] = float(rng.uniform(lo, hi))
        if rng.random() < 0.5:
            values["hand_angle_deg"] = -values["hand_angle_deg"]
        values["noise_seed"] = int(rng.integers(0, 2**63 - 1))
        return cls(**values)

    def stiffness(self) -> tuple[float, float, float, float]:
        """(k_xx, k_xz, k_zz, k_yy) of the stiffness ellipse, N/m."""
        return _ellipse(self.k_major, self.k_ratio, self.hand_angle_deg)

    def damping(self) -> tuple[float, float, float, float]:
        """(b_xx, b_xz, b_zz, b_yy) of the damping ellipse, N s/m."""
        return _ellipse(self.b_major, self.b_ratio, self.hand_angle_deg)


def _ellipse(major: float, ratio: float, angle_deg: float) -> tuple[float, float, float, float]:
    """R diag(major, major / ratio) R^T in the x-z plane, and the geometric mean for y."""
    minor = major / ratio
    th = math.radians(angle_deg)
    c, s = math.cos(th), math.sin(th)
    return (
        major * c * c + minor * s * s,
        (major - minor) * s * c,
        major * s * s + minor * c * c,
        math.sqrt(major * minor),
    )


V2_PARAMS = ("visual", "motor_noise", "tremor")
"""`operator_params` of v2 (each a bool, default True): switch off the visual supervisory
loop, the motor noise or the tremor (ablations and controls)."""


class SimOperatorV2:
    """The v2 operator (`SubjectV2`): felt-force regulation under a visual supervisory
    loop, signal-dependent motor noise, tremor, and a hand impedance with x-z cross terms.

    The task logic is v1's: approach until a force is noticed, press, hold (press task:
    `hold_s`; slide: 1 s, then slide to the far edge), release. `plan` runs at the
    planning rate (1 kHz): it updates the delayed percepts, the set point, the intent and
    the noise; `hand_force` (every master sample) is the impedance around the intent
    plus tremor, with the noise multiplying the muscle (elastic) force.
    """

    diagonal_hand: ClassVar[bool] = False

    def __init__(
        self,
        subject: SubjectV2,
        task: Task,
        plan_dt: float = 1e-3,
        visual: bool = True,
        motor_noise: bool = True,
        tremor: bool = True,
    ) -> None:
        s = self.s = subject
        self.task = task
        self.plan_dt = plan_dt
        self.p_hd: Vec3 = task.start
        self.phase = _APPROACH
        self._window_phase = _SLIDE if task.slide_to is not None else _HOLD
        self.hold_until_ns: int | None = None
        self.settle_until_ns: int | None = None
        self.f_ref = task.f_target
        """The felt-force set point, corrected by the visual loop."""
        self.visual = visual
        n = int(math.ceil(max(s.visual_delay, s.proprio_delay) / plan_dt)) + 2
        self._buf_seen = [0.0] * n
        self._buf_felt = [0.0] * n
        self._buf_x = [task.start[0]] * n
        self._i = 0
        self._lag_v = int(round(s.visual_delay / plan_dt))
        self._lag_p = int(round(s.proprio_delay / plan_dt))
        self.x_plan = task.start[0]
        """Where the operator means the handle to be along x (the slide moves it)."""
        self.kxx, self.kxz, self.kzz, self.kyy = s.stiffness()
        self.bxx, self.bxz, self.bzz, self.byy = s.damping()
        self.hand_mass = s.hand_mass
        self.rng = np.random.default_rng(s.noise_seed)
        self._noise: list[list[float]] = []
        self._j = 0
        # motor noise: unit-variance first-order low-pass of white noise, times the CV
        self._cv = s.motor_cv if motor_noise else 0.0
        self._a1 = math.exp(-2.0 * math.pi * s.noise_bw_hz * plan_dt)
        self._s1 = math.sqrt(1.0 - self._a1 * self._a1)
        self._ex = self._ez = 0.0
        # tremor: white noise through two resonators at tremor_hz, scaled per axis so that
        # the free hand (hand + device mass, the axis's stiffness and damping) moves
        # tremor_amp RMS
        r = math.exp(-math.pi * TREMOR_BANDWIDTH_HZ * plan_dt)
        phi1 = 2.0 * r * math.cos(2.0 * math.pi * s.tremor_hz * plan_dt)
        phi2 = -r * r
        self._phi1, self._phi2 = phi1, phi2
        amp = s.tremor_amp if tremor else 0.0
        self._ax = amp / _tremor_gain(phi1, phi2, plan_dt, self.kxx, self.bxx, s.hand_mass)
        self._az = amp / _tremor_gain(phi1, phi2, plan_dt, self.kzz, self.bzz, s.hand_mass)
        # (first resonator, its last value; second, its last two) per axis
        self._ux = self._ux1 = self._tx = self._tx1 = 0.0
        self._uz = self._uz1 = self._tz = self._tz1 = 0.0
        self._q: Vec3 = task.start
        """The intent the hand pulls towards this sample: p_hd plus the tremor drive."""
        self._gx = self._gz = 1.0
        """1 + the motor noise: multiplies the muscle force on x and z."""

    @property
    def in_task_window(self) -> bool:
        return self.phase is self._window_phase

    def hand_force(self, p_m: Vec3, v_m: Vec3) -> Vec3:
        qx, qy, qz = self._q
        px, py, pz = p_m
        vx, vy, vz = v_m
        dx, dz = qx - px, qz - pz
        return (
            self._gx * (self.kxx * dx + self.kxz * dz) - (self.bxx * vx + self.bxz * vz),
            self.kyy * (qy - py) - self.byy * vy,
            self._gz * (self.kxz * dx + self.kzz * dz) - (self.bxz * vx + self.bzz * vz),
        )

    def _draw(self) -> list[float]:
        if self._j >= len(self._noise):
            self._noise = self.rng.standard_normal((4096, 4)).tolist()
            self._j = 0
        w = self._noise[self._j]
        self._j += 1
        return w

    def plan(self, t_ns: int, p_m: Vec3, f_seen: float, f_felt: float) -> None:
        """Perceive (f_seen: the displayed f_e; f_felt: the force the master renders, both
        now), regulate, move the intent and update the noise."""
        buf_n = len(self._buf_seen)
        i = self._i
        self._buf_seen[i % buf_n] = f_seen
        self._buf_felt[i % buf_n] = f_felt
        self._buf_x[i % buf_n] = p_m[0]
        seen = self._buf_seen[(i - self._lag_v) % buf_n] if i >= self._lag_v else 0.0
        j = (i - self._lag_p) % buf_n
        felt = self._buf_felt[j] if i >= self._lag_p else 0.0
        x_felt = self._buf_x[j]
        self._i = i + 1
        s, dt, task = self.s, self.plan_dt, self.task
        x, y, z = self.p_hd
        ph = self.phase
        if ph is _SLIDE:
            self.x_plan += s.v_slide * dt
            x += s.v_slide * dt
        x += s.pos_gain * (self.x_plan - x_felt) * dt
        if ph is _APPROACH:
            z -= s.v_approach * dt
            if seen > F_DETECT or felt > F_DETECT:
                self.phase = _PRESS
        elif ph is _PRESS or ph is _HOLD or ph is _SLIDE:
            if ph is not _PRESS and self.visual:
                # supervisory loop: the gauge corrects the felt-force set point
                f_ref = self.f_ref + s.visual_gain * (task.f_target - seen) * dt
                lo, hi = 0.25 * task.f_target, 2.0 * task.f_target
                self.f_ref = lo if f_ref < lo else hi if f_ref > hi else f_ref
            v = s.felt_gain * (self.f_ref - felt)
            z -= min(max(v, -s.v_reg_max), s.v_reg_max) * dt
            if ph is _PRESS:
                if seen >= 0.9 * task.f_target or felt >= 0.9 * self.f_ref:
                    self.phase = _HOLD
                    self.hold_until_ns = t_ns + int(s.hold_s * NS_PER_S)
                    self.settle_until_ns = t_ns + NS_PER_S
            elif ph is _HOLD:
                assert self.settle_until_ns is not None and self.hold_until_ns is not None
                if task.slide_to is not None:
                    if t_ns >= self.settle_until_ns:
                        self.phase = _SLIDE
                elif t_ns >= self.hold_until_ns:
                    self.phase = _RELEASE
            else:
                assert task.slide_to is not None  # only a slide task enters _SLIDE
                if p_m[0] >= task.slide_to:
                    self.phase = _RELEASE
        elif ph is _RELEASE:
            z += s.v_release * dt
            if z >= task.start[2]:
                z = task.start[2]
                self.phase = _DONE
        self.p_hd = (x, y, z)
        wx, wz, ux, uz = self._draw()
        a1, s1 = self._a1, self._s1
        self._ex = ex = a1 * self._ex + s1 * wx
        self._ez = ez = a1 * self._ez + s1 * wz
        cv = self._cv
        self._gx, self._gz = 1.0 + cv * ex, 1.0 + cv * ez
        phi1, phi2 = self._phi1, self._phi2
        ux = phi1 * self._ux + phi2 * self._ux1 + ux
        uz = phi1 * self._uz + phi2 * self._uz1 + uz
        self._ux1, self._ux, self._uz1, self._uz = self._ux, ux, self._uz, uz
        tx = phi1 * self._tx + phi2 * self._tx1 + ux
        tz = phi1 * self._tz + phi2 * self._tz1 + uz
        self._tx1, self._tx, self._tz1, self._tz = self._tx, tx, self._tz, tz
        self._q = (x + self._ax * tx, y, z + self._az * tz)


def _tremor_gain(phi1: float, phi2: float, dt: float, k: float, b: float, m_hand: float) -> float:
    """RMS displacement of the free hand holding the device when the tremor drive (unit
    white noise through the two resonators 1 / (1 - phi1 z^-1 - phi2 z^-2)) moves its
    intent: the variance is the mean over frequency of the drive's spectrum times
    |H|^2, H = k / (k - m w^2 + i b w) with the hand's and the device's mass and damping."""
    f = np.linspace(0.0, 0.5 / dt, 16385)[1:]
    z = np.exp(-2j * np.pi * f * dt)
    drive = 1.0 / np.abs(1.0 - phi1 * z - phi2 * z * z) ** 4
    w = 2.0 * np.pi * f
    h2 = k * k / np.abs(k - (m_hand + DEVICE_MASS) * w * w + 1j * (b + DEVICE_DAMPING) * w) ** 2
    return float(np.sqrt(np.mean(drive * h2)))


# ---------------------------------------------------------------------------------------
# The registry
# ---------------------------------------------------------------------------------------


class Operator(Protocol):
    """What the station needs of an operator. `diagonal_hand` operators also have
    `hand_stiffness` and `hand_damping` (the same on every axis) and are stepped with the
    fused `SimHapticDevice.advance_held`, those two and `hand_mass` read once, when the
    station is built (a hand whose parameters change during a run is not diagonal); the
    others with `hand_force` + `advance`."""

    phase: Phase
    p_hd: Vec3
    diagonal_hand: ClassVar[bool]

    @property
    def in_task_window(self) -> bool: ...

    @property
    def hand_mass(self) -> float: ...

    def plan(self, t_ns: int, p_m: Vec3, f_seen: float, f_felt: float) -> None: ...

    def hand_force(self, p_m: Vec3, v_m: Vec3) -> Vec3: ...


class OperatorModel:
    """A family of virtual subjects: `sample` draws a subject from the rng; `build` makes
    the operator who does `task` (planning every `plan_dt` s) with `params` (the model's
    options, `params_allowed`; picklable values). Subclass and add an instance to
    `sim_backends.operators.OPERATORS`."""

    name: str = ""
    subject_type: type = object
    params_allowed: tuple[str, ...] = ()

    def sample(self, rng: np.random.Generator) -> Any:
        raise NotImplementedError

    def build(self, subject: Any, task: Task, plan_dt: float, params: dict | None) -> Operator:
        raise NotImplementedError

    def check_params(self, params: dict | None) -> None:
        """Raise ValueError for a key not in `params_allowed` (values: the model's own
        checks)."""
        if params is None:
            return
        if not isinstance(params, dict):
            raise ValueError(f"operator_params must be a table (dict), got {params!r}")
        bad = sorted(set(params) - set(self.params_allowed))
        if bad:
            allowed = ", ".join(self.params_allowed) or "none"
            raise ValueError(
                f"operator_params: unknown key(s) {', '.join(map(repr, bad))} for operator "
                f"{self.name!r}; allowed: {allowed}"
            )


class V1Model(OperatorModel):
    """The operator of issue 2 (`SimOperator`, `Subject`): visual force regulation only,
    deterministic. Kept unchanged so old results stay reproducible."""

    name = "v1"
    subject_type = Subject

    def sample(self, rng: np.random.Generator) -> Subject:
        return Subject.sample(rng)

    def build(
        self, subject: Subject, task: Task, plan_dt: float, params: dict | None
    ) -> SimOperator:
        self.check_params(params)
        return SimOperator(subject, task, plan_dt)


class V2Model(OperatorModel):
    """`SimOperatorV2` with `SubjectV2`; params: `V2_PARAMS` (bools)."""

    name = "v2"
    subject_type = SubjectV2
    params_allowed = V2_PARAMS

    def check_params(self, params: dict | None) -> None:
        super().check_params(params)
        for k, v in (params or {}).items():
            if not isinstance(v, bool):
                raise ValueError(f"operator_params: {k} = {v!r}: must be true or false")

    def sample(self, rng: np.random.Generator) -> SubjectV2:
        return SubjectV2.sample(rng)

    def build(
        self, subject: SubjectV2, task: Task, plan_dt: float, params: dict | None
    ) -> SimOperatorV2:
        self.check_params(params)
        return SimOperatorV2(subject, task, plan_dt, **(params or {}))
