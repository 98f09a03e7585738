"""The last check on a joint-position command before the FRI driver sends it.

`CommandGuard` takes the joints last commanded, the joints now wanted and the answer period,
and returns the joints to command: inside the joint position limits (optionally shrunk by a
safety margin) and no further from the previous command than the joint velocity limits allow
over that period. It is pure (no I/O, no clock, no threads): the caller passes the time step,
and the only state is the clamp counters, so it can be tested on its own and reused by anything
that commands joint positions. `JointLimits` holds the numbers; `IIWA14_LIMITS` and
`IIWA7_LIMITS` are the data-sheet values of `devices.fri.kinematics` (the same ones the driver
uses by default): check them against your robot and its safety configuration.

The idea of keeping the limits and their check in a class of their own, apart from the client,
follows lbr_fri_ros2_stack's `CommandGuard`; that one rejects an out-of-limit command, this one
clamps it, because the FRI driver must answer every period and holds rather than falls silent.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeAlias

import numpy as np
from numpy.typing import NDArray

from devices.fri.kinematics import IIWA7, IIWA14, IiwaModel, get_model

FloatArray = NDArray[np.float64]
JointVector: TypeAlias = Sequence[float] | NDArray[np.floating[Any]]
"""Joint values, one per joint: a sequence of floats or a numpy array."""


@dataclass(frozen=True)
class JointLimits:
    """Per-joint position and velocity limits.

    Attributes:
        q_min, q_max: joint position limits (rad), q_min <= q_max.
        qd_max: joint velocity limits (rad/s), > 0.

    All three must have the same length (the number of joints) and be finite; the values
    are stored as tuples of Python floats. Raises ValueError otherwise.
    """

    q_min: tuple[float, ...]
    q_max: tuple[float, ...]
    qd_max: tuple[float, ...]

    def __post_init__(self) -> None:
        n = len(self.q_min)
        for name in ("q_min", "q_max", "qd_max"):
            values = tuple(float(x) for x in getattr(self, name))
            if len(values) != n or n == 0:
                raise ValueError(
                    f"joint limits need the same number (> 0) of q_min, q_max and qd_max "
                    f"values, got {len(self.q_min)}, {len(self.q_max)}, {len(self.qd_max)}"
                )
            if not all(math.isfinite(x) for x in values):
                raise ValueError(f"{name} must be finite, got {values!r}")
            object.__setattr__(self, name, values)
        for i, (lo, hi, qd) in enumerate(zip(self.q_min, self.q_max, self.qd_max, strict=True)):
            if lo > hi:
                raise ValueError(f"need q_min <= q_max, joint {i + 1} has {lo!r} > {hi!r}")
            if not qd > 0.0:
                raise ValueError(f"need qd_max > 0, joint {i + 1} has {qd!r}")

    @classmethod
    def from_model(cls, model: str | IiwaModel) -> JointLimits:
        """The published limits of an iiwa model ("iiwa14", "iiwa7" or an `IiwaModel`)."""
        m = get_model(model)
        return cls(
            tuple(float(x) for x in m.q_min),
            tuple(float(x) for x in m.q_max),
            tuple(float(x) for x in m.qd_max),
        )

    @property
    def n_joints(self) -> int:
        return len(self.q_min)


IIWA14_LIMITS = JointLimits.from_model(IIWA14)
"""LBR iiwa 14 R820: +-170, +-120, +-170, +-120, +-170, +-120, +-175 deg;
85, 85, 100, 75, 130, 135, 135 deg/s."""
IIWA7_LIMITS = JointLimits.from_model(IIWA7)
"""LBR iiwa 7 R800: the iiwa 14's position limits; 98, 98, 100, 130, 140, 180, 180 deg/s."""


class CommandGuard:
    """Clamps joint-position commands into position limits and rate-limits them.

    Args:
        limits: the joint limits (default the iiwa 14's).
        margin: a safety margin (rad, >= 0; one value for all joints or one per joint) kept
            inside the position limits: commands stay within
            [q_min + margin, q_max - margin]. The velocity limits have no margin.

    `apply(previous, desired, dt)` returns the joints to command, in this order:

    1. `desired` not finite (NaN or inf in any joint): the command is held, i.e. `previous`
       is returned (a copy) and `non_finite_holds` counts it. This is the FRI driver's
       fault behaviour: in COMMANDING_ACTIVE the controller expects a command every period,
       so a bad set point makes the robot hold still rather than stop the answers (an
       exception would end the driver's receive thread and with it the overlay).
    2. Position: every joint is clamped into [lower, upper]; `position_clamps` counts the
       calls in which at least one joint was clamped.
    3. Velocity: if some joint would move more than `qd_max * dt` from `previous`, the whole
       step is scaled down (all joints by the same factor, so the joint-space direction is
       kept) until the fastest joint moves exactly its limit; `velocity_clamps` counts the
       calls in which that happened. A target within reach is returned as is, so repeated
       calls with the same `desired` arrive at it exactly.

    Guarantees: the result is finite (a step that overflows, which only an absurdly large
    `previous` can cause, is held like a non-finite `desired`); |result - previous| <=
    qd_max * dt for every joint (exactly, in floating point); and, whenever `previous` is
    within [lower, upper], so is the result. A `previous` outside them (a robot anchored
    beyond the limits) is brought back towards them no faster than the velocity limit
    allows, never in a jump; callers that must not move in that case check
    `within_limits(previous)` first, as the driver does.

    Caller errors raise ValueError and leave the counters as they were: a wrong number of
    joints, a non-finite `previous` (there is nothing safe to hold), or a `dt` that is not
    finite and > 0 (or so small that qd_max * dt rounds to 0).

    A counter counts calls, not joints: one call that clamps three joints adds one.
    `counts()` returns them as a dict, `reset_counts()` zeroes them.
    """

    def __init__(
        self, limits: JointLimits = IIWA14_LIMITS, margin: float | Sequence[float] = 0.0
    ) -> None:
        n = limits.n_joints
        m = np.array(margin, dtype=np.float64).reshape(-1)
        if m.shape == (1,):
            m = np.full(n, m[0])
        if m.shape != (n,) or not np.all(np.isfinite(m)) or np.any(m < 0.0):
            raise ValueError(f"margin must be one or {n} finite values >= 0, got {margin!r}")
        lo = np.array(limits.q_min, dtype=np.float64) + m
        hi = np.array(limits.q_max, dtype=np.float64) - m
        if np.any(lo > hi):
            i = int(np.argmax(lo - hi))
            raise ValueError(f"margin {m[i]!r} leaves no room between the limits of joint {i + 1}")
        for a in (lo, hi):
            a.flags.writeable = False
        self.limits = limits
        self.margin: tuple[float, ...] = tuple(float(x) for x in m)
        self._lo: FloatArray = lo
        self._hi: FloatArray = hi
        self._qd: FloatArray = np.array(limits.qd_max, dtype=np.float64)
        self.position_clamps = 0
        self.velocity_clamps = 0
        self.non_finite_holds = 0

    @property
    def n_joints(self) -> int:
        return self.limits.n_joints

    @property
    def lower(self) -> FloatArray:
        """The lowest joint positions commanded (rad): q_min + margin."""
        return self._lo.copy()

    @property
    def upper(self) -> FloatArray:
        """The highest joint positions commanded (rad): q_max - margin."""
        return self._hi.copy()

    def within_limits(self, q: JointVector, tol: float = 0.0) -> bool:
        """Whether all joints of `q` are finite and within [lower - tol, upper + tol]."""
        qa = self._joints(q, "q")
        return bool((qa >= self._lo - tol).all() and (qa <= self._hi + tol).all())

    def max_step(self, dt: float) -> FloatArray:
        """The largest move of each joint (rad) allowed in `dt` seconds: qd_max * dt."""
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a finite number > 0, got {dt!r}")
        step: FloatArray = self._qd * dt
        if not (step > 0.0).all():
            raise ValueError(f"dt {dt!r} is too small to move at all")
        return step

    def apply(self, previous: JointVector, desired: JointVector, dt: float) -> FloatArray:
        """The joints to command (rad, a new array) after `previous`, going for `desired`,
        `dt` seconds later. See the class docstring for the rules."""
        # (array methods and minimum/maximum rather than np.all/np.clip: this runs every
        # send period, and those are several times slower on 7 elements)
        prev = self._joints(previous, "previous")
        if not np.isfinite(prev).all():
            raise ValueError(f"previous must be finite, got {previous!r}")
        step = self.max_step(dt)
        want = self._joints(desired, "desired")
        if not np.isfinite(want).all():
            self.non_finite_holds += 1
            return prev.copy()
        lo, hi = self._lo, self._hi
        target: FloatArray = np.minimum(np.maximum(want, lo), hi)
        if (target != want).any():
            self.position_clamps += 1
        dq = target - prev
        if (np.abs(dq) <= step).all():
            return target
        self.velocity_clamps += 1
        with np.errstate(over="ignore", invalid="ignore"):  # only an absurd `previous`
            dq /= float((np.abs(dq) / step).max())
            np.minimum(np.maximum(dq, -step, out=dq), step, out=dq)
            out: FloatArray = prev + dq
        if not np.isfinite(out).all():  # overflowed: hold
            self.non_finite_holds += 1
            return prev.copy()
        # rounding only: keep inside the limits (or not beyond `previous` where it is outside
        # them), then within one step of `previous` (an ulp or so, toward `previous`)
        np.minimum(np.maximum(out, np.minimum(lo, prev), out=out), np.maximum(hi, prev), out=out)
        for _ in range(4):
            over = np.abs(out - prev) > step
            if not over.any():
                return out
            out[over] = np.nextafter(out[over], prev[over])
        over = np.abs(out - prev) > step
        out[over] = prev[over]
        return out

    def counts(self) -> dict[str, int]:
        """The clamp counters: position_clamps, velocity_clamps, non_finite_holds."""
        return {
            "position_clamps": self.position_clamps,
            "velocity_clamps": self.velocity_clamps,
            "non_finite_holds": self.non_finite_holds,
        }

    def reset_counts(self) -> None:
        self.position_clamps = self.velocity_clamps = self.non_finite_holds = 0

    def _joints(self, q: JointVector, what: str) -> FloatArray:
        try:
            a = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{what} must be {self.n_joints} numbers, got {q!r}") from None
        if a.shape != (self.n_joints,):
            raise ValueError(f"{what} must be {self.n_joints} numbers, got shape {a.shape}")
        return a
