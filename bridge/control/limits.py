"""Receive-side limits: what each side bounds before it acts on what the other side sent.

Each side trusts nothing it receives. The wire check (`bridge.wire.messages`) rejects what is
not a number or is physically absurd; the limits here bound what passes to what this task can
need, on the side that acts on it:

  slave   `ForceCommandLimit`  the force command f_sd (= the master's f_md): level and rate
          `WorkspaceLimit`     the position command x_sd: a workspace box and a speed limit
          `ContactForceCeiling` the measured force: above the limit, no command goes deeper
  master  `StiffnessLimit`     a received stiffness k: into [k_min, k_max], nonsense ignored
          `ModelRateLimit`     how fast the rendered model force may change (N/s)

`SafetyLimits` gathers their defaults, each with its reason, and builds them.

In the style of lbr_fri_ros2_stack's command guard (and `devices.fri.guard.CommandGuard`):
each limit is a class of its own and pure (explicit state; values and time steps in, values
out; no I/O, no clock, no logging), and every clamp is counted in a public integer counter,
so a caller can report how often a limit acted. Counters count calls, not components: one
`WorkspaceLimit.step` that clamps three axes adds one to `box_clamps`.

Bad *inputs* (what came over the wire) never raise: a non-finite force fails towards zero
force, a non-finite position holds the previous command, a non-finite stiffness is ignored,
each counted in `non_finite` / `ignored`. Caller errors raise ValueError: invalid
constructor arguments, a time step that is not finite and >= 0, a non-finite reset position
(there is nothing safe to start from). A time step of 0 allows no change.

Rate guarantees hold exactly in floating point: |out - previous| <= rate * dt as Python
computes both sides (`math.dist` for vectors), so a test can assert them with `<=`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bridge.wire.messages import FORCE_MAX, POS_MAX, VEL_MAX, Vec3
from bridge.wire.units import F_TARGET

__all__ = [
    "ContactForceCeiling",
    "ForceCommandLimit",
    "ModelRateLimit",
    "SafetyLimits",
    "StiffnessLimit",
    "WorkspaceLimit",
]


def _positive(name: str, v: float) -> float:
    """v as a float if it is finite and > 0, else ValueError naming it."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{name} must be a number, got {v!r}")
    f = float(v)
    if not (math.isfinite(f) and f > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {v!r}")
    return f


def _vec(name: str, v: Vec3) -> Vec3:
    """v as a 3-tuple of finite floats, else ValueError naming it."""
    try:
        t = tuple(float(c) for c in v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 3 numbers, got {v!r}") from None
    if len(t) != 3 or not all(math.isfinite(c) for c in t):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    return (t[0], t[1], t[2])


def _max_step(rate: float, dt: float) -> float:
    """rate * dt for a time step dt that is finite and >= 0 (ValueError otherwise)."""
    if not (math.isfinite(dt) and dt >= 0.0):
        raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
    return rate * dt


def _rate_step(prev: float, target: float, max_step: float) -> tuple[float, bool]:
    """From prev towards target by at most max_step: (value, whether it was limited).

    The limited value lies between prev and target and |value - prev| <= max_step in
    floating point (prev + max_step can round one ulp too far; it is then pulled back)."""
    d = target - prev
    if -max_step <= d <= max_step:
        return target, False
    out = prev + max_step if d > 0.0 else prev - max_step
    for _ in range(4):
        if abs(out - prev) <= max_step:
            return out, True
        out = math.nextafter(out, prev)
    return prev, True


class ForceCommandLimit:
    """Slave side: bounds the force command the slave acts on (f_sd, the master's f_md).

    Args:
        f_limit: the largest force command (N), > 0: f_md is clipped into [0, f_limit].
        rate_N_per_s: the largest change of the command (N/s), > 0: per control period of
            dt seconds the command moves at most rate_N_per_s * dt from the previous one.

    `step(f_md, dt)` returns the command to act on:
      1. f_md not finite: the target is 0 N (fail towards zero force), `non_finite` counts;
      2. level: the target is clipped into [0, f_limit], `level_clamps` counts;
      3. rate: the command moves from the previous one towards the target by at most
         rate_N_per_s * dt, `rate_clamps` counts when it had to be limited. Down as well as
         up: a release at once followed by the master's ramp back up makes the force
         controller swing past the target (measured: 5.6 N for a 3.8 N command after a
         0.5 s stall), so the command changes smoothly both ways.
    An f_md within [0, f_limit] and within reach is returned unchanged (the same float).

    `reset(f_measured)` restarts the rate limiter from the measured contact force: call it
    when force control starts, and when it resumes after a stall or the master's silence,
    so the command starts from what the robot is pressing and can never jump to a stale or
    forged f_md. The start is clipped into [0, f_limit] (above f_limit counts a level clamp;
    a measurement below 0 N is sensor noise around no contact and is not counted); a
    non-finite measurement starts from 0 N and counts in `non_finite`. A new limit starts
    as after `reset(0.0)`.

    Guarantees: the output is always in [0, f_limit], and |output - previous output| <=
    rate_N_per_s * dt (exactly in floating point) for every step after a reset.
    """

    __slots__ = ("f_limit", "rate_N_per_s", "f_cmd", "level_clamps", "rate_clamps", "non_finite")

    def __init__(self, f_limit: float, rate_N_per_s: float) -> None:
        self.f_limit = _positive("f_limit", f_limit)
        self.rate_N_per_s = _positive("rate_N_per_s", rate_N_per_s)
        self.f_cmd = 0.0
        """The last command (N); the rate limiter's state."""
        self.level_clamps = 0
        self.rate_clamps = 0
        self.non_finite = 0

    def reset(self, f_measured: float) -> None:
        if not math.isfinite(f_measured):
            self.non_finite += 1
            f = 0.0
        elif f_measured > self.f_limit:
            self.level_clamps += 1
            f = self.f_limit
        elif f_measured < 0.0:
            f = 0.0
        else:
            f = float(f_measured)
        self.f_cmd = f

    def step(self, f_md: float, dt: float) -> float:
        max_step = _max_step(self.rate_N_per_s, dt)
        if math.isfinite(f_md):
            target = f_md
        else:
            self.non_finite += 1
            target = 0.0
        if target < 0.0:
            self.level_clamps += 1
            target = 0.0
        elif target > self.f_limit:
            self.level_clamps += 1
            target = self.f_limit
        out, limited = _rate_step(self.f_cmd, target, max_step)
        if limited:
            self.rate_clamps += 1
        self.f_cmd = out
        return out

    def counts(self) -> dict[str, int]:
        """The counters: level_clamps, rate_clamps, non_finite."""
        return {
            "level_clamps": self.level_clamps,
            "rate_clamps": self.rate_clamps,
            "non_finite": self.non_finite,
        }


class WorkspaceLimit:
    """Slave side: keeps the position command x_sd in a workspace box and below a speed.

    Args:
        lo, hi: the box's corners (m, world frame, per axis), finite, lo < hi on every axis.
        v_max: the largest speed of the command (m/s), > 0.

    `reset(p_measured)` starts the command where the robot is; call it before the first
    `step` and whenever the robot was moved or held by something else. `step` before any
    `reset` raises RuntimeError (there is no safe previous command to limit from).

    `step(x_sd, dt)` returns the position command to send:
      1. any component of x_sd not finite: the previous command is held (returned again),
         `non_finite` counts;
      2. box: every axis is clipped into [lo, hi], `box_clamps` counts;
      3. speed: if the clipped target is further than v_max * dt from the previous command
         (Euclidean), the whole step is scaled down, so its direction is kept, to length
         v_max * dt; `speed_clamps` counts. A target within reach is returned unchanged (the
         same tuple), so repeated steps towards a fixed target arrive at it exactly.

    Guarantees: math.dist(output, previous) <= v_max * dt (exactly in floating point); and
    when the previous command is inside the box, so is the output. A reset point outside the
    box (the robot is outside it) is not jumped from: the command moves back towards the box
    at most at v_max, never moving further outside it on any axis (each axis' distance to
    the box never grows), and once inside it stays inside.
    """

    __slots__ = ("lo", "hi", "v_max", "x_cmd", "box_clamps", "speed_clamps", "non_finite")

    def __init__(self, lo: Vec3, hi: Vec3, v_max: float) -> None:
        self.lo = _vec("lo", lo)
        self.hi = _vec("hi", hi)
        for i in range(3):
            if not self.lo[i] < self.hi[i]:
                raise ValueError(
                    f"need lo < hi on every axis, axis {i} has {self.lo[i]!r} >= {self.hi[i]!r}"
                )
        self.v_max = _positive("v_max", v_max)
        self.x_cmd: Vec3 | None = None
        """The last command (m); the speed limiter's state. None before the first reset."""
        self.box_clamps = 0
        self.speed_clamps = 0
        self.non_finite = 0

    def inside(self, p: Vec3) -> bool:
        """Whether p is inside the box (bounds included); False for a non-finite p."""
        lo, hi = self.lo, self.hi
        return lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2]

    def clip(self, p: Vec3) -> Vec3:
        """p clipped into the box per axis (not counted; p must be finite)."""
        lo, hi = self.lo, self.hi
        return (
            min(max(p[0], lo[0]), hi[0]),
            min(max(p[1], lo[1]), hi[1]),
            min(max(p[2], lo[2]), hi[2]),
        )

    def reset(self, p_measured: Vec3) -> None:
        self.x_cmd = _vec("p_measured", p_measured)

    def step(self, x_sd: Vec3, dt: float) -> Vec3:
        prev = self.x_cmd
        if prev is None:
            raise RuntimeError("WorkspaceLimit.step before reset(): start from the robot")
        max_step = _max_step(self.v_max, dt)
        if not (math.isfinite(x_sd[0]) and math.isfinite(x_sd[1]) and math.isfinite(x_sd[2])):
            self.non_finite += 1
            return prev
        target = self.clip(x_sd)
        if target != tuple(x_sd):
            self.box_clamps += 1
        else:
            target = x_sd  # the caller's tuple itself: unchanged means the same object
        dist = math.dist(target, prev)
        if dist <= max_step:
            self.x_cmd = target
            return target
        self.speed_clamps += 1
        if not math.isfinite(dist):  # only an absurd reset point: nothing sane to move by
            self.non_finite += 1
            return prev
        r = max_step / dist
        shrink = 0.0
        for k in range(8):
            # rounding can leave the scaled step an ulp longer than max_step: shorten it by
            # 2^-40, 2^-35, ... 2^-10 of its length until it is not (far below any effect)
            out = self._towards(prev, target, r * (1.0 - shrink))
            if math.dist(out, prev) <= max_step:
                self.x_cmd = out
                return out
            shrink = 2.0 ** (5 * k - 40)
        return prev  # only when the step is below the rounding of the previous command

    def _towards(self, prev: Vec3, target: Vec3, r: float) -> Vec3:
        """prev + r (target - prev), kept (against rounding) within the box, or where prev
        is outside the box on an axis, not further out than prev on it."""
        lo, hi = self.lo, self.hi
        out: list[float] = []
        for i in range(3):
            p = prev[i]
            x = p + (target[i] - p) * r
            out.append(min(max(x, min(lo[i], p)), max(hi[i], p)))
        return (out[0], out[1], out[2])

    def counts(self) -> dict[str, int]:
        """The counters: box_clamps, speed_clamps, non_finite."""
        return {
            "box_clamps": self.box_clamps,
            "speed_clamps": self.speed_clamps,
            "non_finite": self.non_finite,
        }


class ContactForceCeiling:
    """Slave side: bounds the force the robot presses with in every mode, position control
    included, by what it measures.

    `ForceCommandLimit` bounds force control's command, but in position control (the
    adaptive scheme's FREE mode, the previous MMT and direct reflection throughout) the
    robot follows the master's position into the object, and the force is the object's
    stiffness times the depth: the previous MMT with its force model update at 100 ms
    pressed a stiff object with tens of newtons while the operator felt the 4 N task.

    Args:
        f_max: the largest measured normal force (N), > 0, at which the robot may still be
            commanded deeper into the object.
        normal: the contact normal (unit, pointing out of the object): deeper is against it.

    `step(cmd, p_s, f_e)` returns the position command to act on: while f_e > f_max (or f_e
    is not finite), a command deeper along the normal than the robot's measured position
    p_s is moved back onto it along the normal (the tangential part is kept), and `clamps`
    counts; a command at or above the robot's depth, or any command while f_e <= f_max, is
    returned unchanged (the same tuple). The robot then holds its depth, and any command out
    of the object (a release, force control backing off) goes through.

    Guarantee: while f_e > f_max, the output is never deeper along the normal than p_s:
    exactly for a normal along a world axis (the tasks'), within rounding otherwise.
    """

    __slots__ = ("f_max", "normal", "clamps", "_axis")

    def __init__(self, f_max: float, normal: Vec3) -> None:
        self.f_max = _positive("f_max", f_max)
        n = _vec("normal", normal)
        norm = math.hypot(n[0], n[1], n[2])
        if abs(norm - 1.0) > 1e-9:
            raise ValueError(f"normal must be a unit vector, got {normal!r}")
        self.normal = n
        self.clamps = 0
        axes = [i for i in range(3) if n[i] != 0.0]
        self._axis = axes[0] if len(axes) == 1 else None
        """The normal's world axis, if it is one: the depth is then held exactly."""

    def step(self, cmd: Vec3, p_s: Vec3, f_e: float) -> Vec3:
        if -math.inf < f_e <= self.f_max:
            return cmd
        n = self.normal
        depth = (cmd[0] - p_s[0]) * n[0] + (cmd[1] - p_s[1]) * n[1] + (cmd[2] - p_s[2]) * n[2]
        if depth >= 0.0:
            return cmd
        self.clamps += 1
        if not math.isfinite(depth):
            return p_s
        a = self._axis
        if a is not None:
            out = list(cmd)
            out[a] = p_s[a]
            return (out[0], out[1], out[2])
        return (cmd[0] - depth * n[0], cmd[1] - depth * n[1], cmd[2] - depth * n[2])

    def counts(self) -> dict[str, int]:
        """The counter: clamps."""
        return {"clamps": self.clamps}


class StiffnessLimit:
    """Master side: what a received stiffness estimate may be before the model applies it.

    Args:
        k_min, k_max: the plausible stiffness range (N/m), finite, 0 < k_min <= k_max; use the
            slave's (`ControlParams.k_min`, `k_max`): its estimators never send outside it, so
            a value outside is a configuration mismatch or a forgery.

    `apply(k)` returns the stiffness to apply, or None to apply nothing:
      - k not finite, or k <= 0 (no spring pulls, and 0 is what the slave sends before its
        first estimate): None, `ignored` counts;
      - k outside [k_min, k_max]: the nearest bound, `clamps` counts;
      - otherwise k unchanged.
    Call it for an estimate the master is about to apply (a new (episode, segment)), not for
    every message, or `ignored` counts the slave's k = 0 of every message before contact.
    """

    __slots__ = ("k_min", "k_max", "clamps", "ignored")

    def __init__(self, k_min: float, k_max: float) -> None:
        self.k_min = _positive("k_min", k_min)
        self.k_max = _positive("k_max", k_max)
        if not self.k_min <= self.k_max:
            raise ValueError(f"need k_min <= k_max, got {k_min!r} > {k_max!r}")
        self.clamps = 0
        self.ignored = 0

    def apply(self, k: float) -> float | None:
        if not (math.isfinite(k) and k > 0.0):
            self.ignored += 1
            return None
        if k < self.k_min:
            self.clamps += 1
            return self.k_min
        if k > self.k_max:
            self.clamps += 1
            return self.k_max
        return k

    def counts(self) -> dict[str, int]:
        """The counters: clamps, ignored."""
        return {"clamps": self.clamps, "ignored": self.ignored}


class ModelRateLimit:
    """Master side: a bound on how fast the rendered model force may change (N/s).

    Args:
        rate_N_per_s: the largest change of the rendered force (N/s), > 0; per master sample
            of dt seconds the force moves at most rate_N_per_s * dt.

    A safety bound above which nothing passes, for the adaptive and the previous-MMT models:
    whatever a received stiffness does to the model (a forged k = 1e7 N/m steps the force
    from 0 N to the master's cap in one sample), the operator's hand feels the force change
    no faster than this. It is not the FMU scheme (`force_models.rate_limit`, 10 N/s by
    default, `ControlParams.fmu_rate_N_per_s`), which shapes every update on purpose and is
    one of the compared methods; its default (`SafetyLimits.model_rate_N_per_s`) is far
    above the FMU's, so with FMU on this limit never acts, and it is applied after the
    master's level cap (f_max) and FMU. It does not clip the level: [0, f_max] is the
    master's `_render`.

    `step(f, dt)` returns the force to render: f moved to from the previous output by at most
    rate_N_per_s * dt (`clamps` counts when limited); a non-finite f is taken as 0 N (fail
    towards no force) and counted in `non_finite`. `reset(f)` restarts from f (non-finite:
    from 0 N, counted): call it when the master starts rendering from a known force. A new
    limit starts as after `reset(0.0)` (the master renders nothing before its first model).

    Guarantee: |output - previous output| <= rate_N_per_s * dt, exactly in floating point.
    """

    __slots__ = ("rate_N_per_s", "f", "clamps", "non_finite")

    def __init__(self, rate_N_per_s: float) -> None:
        self.rate_N_per_s = _positive("rate_N_per_s", rate_N_per_s)
        self.f = 0.0
        """The last output (N); the limiter's state."""
        self.clamps = 0
        self.non_finite = 0

    def reset(self, f: float) -> None:
        if math.isfinite(f):
            self.f = float(f)
        else:
            self.non_finite += 1
            self.f = 0.0

    def step(self, f: float, dt: float) -> float:
        max_step = _max_step(self.rate_N_per_s, dt)
        if not math.isfinite(f):
            self.non_finite += 1
            f = 0.0
        out, limited = _rate_step(self.f, f, max_step)
        if limited:
            self.clamps += 1
        self.f = out
        return out

    def counts(self) -> dict[str, int]:
        """The counters: clamps, non_finite."""
        return {"clamps": self.clamps, "non_finite": self.non_finite}


FORCE_MARGIN_N = 3.0
"""How much harder than the task's target force the slave may press (N). The virtual
operator of the simulator overshoots the 4 N target by at most 0.07 N in force control (the
adaptive scheme's 96 goldens runs: f_md <= 4.07 N), a real operator by more (force
regulation by eye through 0.25 s of delay); 3 N (75 % of the target) leaves room for that,
while a forged or runaway command cannot press with more than 7 N instead of 30 N."""

LATERAL_HALF_WIDTH = 0.3
"""Half-width of the workspace box across the normal (m). The slide task spans 200 mm
(x in [-0.095, 0.095] m) and a delta.3-size master's workspace is of the order of 0.4 m
across, so +-0.3 m never clips a position the master can command in this task; a forged
position of several decimetres sideways, or a mapping error, is stopped at the box's wall."""

BELOW_SURFACE = 0.1
"""How far below the workspace centre along the normal the box reaches (m), i.e. into the
object when the centre is on its surface. The softest simulated object (the linear 300 N/m
spring) is 23 mm deep at the 7 N force limit; 0.1 m leaves room for a surface whose height is
known only roughly and for thicker soft objects. Pressing force is bounded by
`ForceCommandLimit` and `ContactForceCeiling`, not by this wall; the wall stops gross errors
(a table or the robot's own base below)."""

ABOVE_SURFACE = 0.3
"""How far above the centre along the normal the box reaches (m): the tasks start 10 to 20 mm
above the surface, and a delta.3-size master's vertical range is of the order of 0.25 m, so
0.3 m is never the limit in a session."""

V_MAX = 0.25
"""Largest speed of the slave's position command (m/s): ISO 10218-1's reduced speed for
collaborative operation and KUKA's T1 mode (250 mm/s), the FRI driver's default
`max_cart_speed` and the simulated robot's speed limit. The operator moves at 10 to 25 mm/s
in the tasks; only the transients of a released handle are faster, and the robot cannot
follow them anyway."""

V_CONTACT = 0.02
"""m/s. In contact, force control presses (moves into the object) at most this fast; it
releases at full speed. The operator's presses move at 10-20 mm/s, and a faster catch-up
after an outage (measured: 80 mm/s against a 30 ms robot lag) overshoots the commanded
force by more than 1 N."""

FORCE_RATE_N_PER_S = 30.0
"""Largest change of the slave's force command (N/s). The fastest legitimate f_md change the
slave acts on in the adaptive goldens runs is 18 N/s (a 4 N press built up in about 0.3 s);
30 N/s passes that and a faster real operator's press to 4 N in 0.13 s, and a forged step
from 4 N to the 7 N limit takes 0.1 s instead of one period."""

MODEL_RATE_N_PER_S = 400.0
"""Largest change of the rendered model force (N/s): 0.1 N per 4 kHz master sample, the
master's 20 N cap reached in 50 ms rather than in one sample. The fastest continuous change
of the rendered force in the goldens runs (between model updates) is 14 N/s for the adaptive
scheme and 74 N/s for the previous MMT at 250 ms (operator moving into the spring); 400 N/s
is over five times that and 40 times the FMU's 10 N/s. It does act on steps within one
sample: the previous MMT's model jumps at a stiffness update (up to 3.4 N in one sample in
the goldens, the effect the paper measures) and the adaptive model's reset when the slave
leaves contact (up to 0.5 N): applied to those, it spreads them over a few milliseconds."""


@dataclass(frozen=True)
class SafetyLimits:
    """The receive-side limits' numbers, with their reasons (the module constants above).

    f_limit: the slave's force command limit (N): the task's target plus `FORCE_MARGIN_N`.
    force_rate_N_per_s: the slave's force command rate limit (N/s), `FORCE_RATE_N_PER_S`.
    box_lo, box_hi: the slave's workspace box (m, world frame): `LATERAL_HALF_WIDTH` across
        the normal, `BELOW_SURFACE` below and `ABOVE_SURFACE` above the centre along it.
    v_max: the slave's position command speed limit (m/s), `V_MAX`.
    model_rate_N_per_s: the master's model force rate limit (N/s), `MODEL_RATE_N_PER_S`.

    The master's stiffness range is the slave's estimator range (`ControlParams.k_min`,
    `k_max`), not a number of its own: see `StiffnessLimit`.

    Validated on construction (ValueError): every number finite and > 0, the box finite
    with lo < hi on every axis and inside the wire's position range, f_limit within the
    wire's force range, v_max within its velocity range.
    """

    f_limit: float = F_TARGET + FORCE_MARGIN_N
    force_rate_N_per_s: float = FORCE_RATE_N_PER_S
    box_lo: Vec3 = (-LATERAL_HALF_WIDTH, -LATERAL_HALF_WIDTH, -BELOW_SURFACE)
    box_hi: Vec3 = (LATERAL_HALF_WIDTH, LATERAL_HALF_WIDTH, ABOVE_SURFACE)
    v_max: float = V_MAX
    model_rate_N_per_s: float = MODEL_RATE_N_PER_S
    v_contact: float = V_CONTACT
    """The slave's force-control speed along the normal (m/s), `V_CONTACT`."""

    def __post_init__(self) -> None:
        for name in ("f_limit", "force_rate_N_per_s", "v_max", "model_rate_N_per_s", "v_contact"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        lo = _vec("box_lo", self.box_lo)
        hi = _vec("box_hi", self.box_hi)
        object.__setattr__(self, "box_lo", lo)
        object.__setattr__(self, "box_hi", hi)
        for i in range(3):
            if not lo[i] < hi[i]:
                raise ValueError(f"need box_lo < box_hi, axis {i} has {lo[i]!r} >= {hi[i]!r}")
            if not (-POS_MAX <= lo[i] and hi[i] <= POS_MAX):
                raise ValueError(
                    f"the workspace box must lie within the wire's +-{POS_MAX} m, "
                    f"axis {i} is [{lo[i]!r}, {hi[i]!r}]"
                )
        if self.f_limit > FORCE_MAX:
            raise ValueError(f"f_limit {self.f_limit!r} N is above the wire's {FORCE_MAX} N")
        if self.v_max > VEL_MAX:
            raise ValueError(f"v_max {self.v_max!r} m/s is above the wire's {VEL_MAX} m/s")

    @classmethod
    def from_task(
        cls,
        f_target: float = F_TARGET,
        centre: Vec3 = (0.0, 0.0, 0.0),
        normal: Vec3 = (0.0, 0.0, 1.0),
        *,
        margin_N: float = FORCE_MARGIN_N,
        lateral: float = LATERAL_HALF_WIDTH,
        below: float = BELOW_SURFACE,
        above: float = ABOVE_SURFACE,
        force_rate_N_per_s: float = FORCE_RATE_N_PER_S,
        v_max: float = V_MAX,
        model_rate_N_per_s: float = MODEL_RATE_N_PER_S,
        v_contact: float = V_CONTACT,
    ) -> SafetyLimits:
        """The limits for a task pressing at f_target (N) around `centre` (m, world frame;
        the object's surface point the task works at), with the contact normal `normal`.

        f_limit = f_target + margin_N. The box is `lateral` across the normal on each side,
        from `below` under the centre to `above` over it along the normal. The box is
        axis-aligned, so `normal` must be a world axis (+-x, +-y or +-z; ValueError
        otherwise: give box_lo and box_hi to the constructor instead)."""
        f_target = _positive("f_target", f_target)
        c = _vec("centre", centre)
        n = _vec("normal", normal)
        axis = [i for i in range(3) if n[i] != 0.0]
        if len(axis) != 1:
            raise ValueError(f"normal must be a world axis (+-x, +-y, +-z), got {normal!r}")
        a = axis[0]
        sign = 1.0 if n[a] > 0.0 else -1.0
        lateral = _positive("lateral", lateral)
        below = _positive("below", below)
        above = _positive("above", above)
        lo = [c[i] - lateral for i in range(3)]
        hi = [c[i] + lateral for i in range(3)]
        if sign > 0.0:
            lo[a], hi[a] = c[a] - below, c[a] + above
        else:
            lo[a], hi[a] = c[a] - above, c[a] + below
        return cls(
            f_limit=f_target + _positive("margin_N", margin_N),
            force_rate_N_per_s=force_rate_N_per_s,
            box_lo=(lo[0], lo[1], lo[2]),
            box_hi=(hi[0], hi[1], hi[2]),
            v_max=v_max,
            model_rate_N_per_s=model_rate_N_per_s,
            v_contact=v_contact,
        )

    def force_command_limit(self) -> ForceCommandLimit:
        """A new slave force command limit with these numbers."""
        return ForceCommandLimit(self.f_limit, self.force_rate_N_per_s)

    def contact_force_ceiling(self, normal: Vec3) -> ContactForceCeiling:
        """A new slave contact force ceiling at f_limit along `normal`."""
        return ContactForceCeiling(self.f_limit, normal)

    def workspace_limit(self) -> WorkspaceLimit:
        """A new slave workspace limit with these numbers (call its `reset` before use)."""
        return WorkspaceLimit(self.box_lo, self.box_hi, self.v_max)

    def model_rate_limit(self) -> ModelRateLimit:
        """A new master model rate limit with these numbers."""
        return ModelRateLimit(self.model_rate_N_per_s)
