"""The master side: which model renders, when it updates, what goes to the slave.

Mode logic of Sec. III on the master: nothing is rendered before the first stiffness
arrives; each new stiffness updates the model at the current master position; when the
slave reports that it left contact, the adaptive model is reset. The previous-MMT models
keep their surface after contact (classic MMT renders a known surface locally).
"""

from __future__ import annotations

from enum import Enum, IntEnum

from bridge.control.force_models import (
    AdaptiveSpring,
    DirectReflection,
    FixedReferenceSpring,
    ForceModel,
    rate_limit,
)
from bridge.control.limits import ModelRateLimit, SafetyLimits, StiffnessLimit
from bridge.control.params import ControlParams, Scheme, along_fn
from bridge.wire.messages import MasterToSlave, SlaveToMaster, Vec3


class ModelChange(Enum):
    UPDATE = "update"
    """A new stiffness (a model update, eq. (7)-(8))."""
    RESET = "reset"
    """The model forgot its contact (the slave left it, or restarted)."""


class MasterMode(IntEnum):
    IDLE = 0
    """No model: the master renders no force."""
    RENDERING = 1


_MODE_OF_ACTIVE = (MasterMode.IDLE, MasterMode.RENDERING)
"""The mode by `model.active` (False, True), read once here: an Enum member read through its
class costs about 0.1 us in CPython 3.11, and the mode is recorded every period."""


class MasterController:
    """One master control period per `step`; pure (time and inputs in, force out).

    After `step`, `f_m` is the rendered normal force, `f_md` the model force, `jump` the
    change of the rendered force that a stiffness update caused in this period at unchanged
    x_m (None when no update arrived), and `reset_jump` the same for a model reset (the
    slave left contact), which is not a stiffness update.
    """

    def __init__(self, params: ControlParams, dt: float, boot: int = 0) -> None:
        self.p = params
        self.boot = boot
        self.peer_boot: int | None = None
        self.dt = dt
        self.n = params.normal
        self._along = along_fn(self.n)
        s = params.scheme
        self.model: ForceModel = (
            AdaptiveSpring()
            if s is Scheme.ADAPTIVE
            else DirectReflection()
            if s is Scheme.DIRECT
            else FixedReferenceSpring()
        )
        self.fmu_step = params.fmu_rate_N_per_s * dt if s is Scheme.MMT_FMU else None
        self.f_max = params.f_max
        self.last_seq = -1
        self.applied = (-1, -1)
        self.f_m = 0.0
        self.f_md = 0.0
        self.jump: float | None = None
        self.reset_jump: float | None = None
        self.x_m = 0.0
        self.v_n = 0.0
        """Master velocity along the normal."""
        self.p_m: Vec3 = (0.0, 0.0, 0.0)
        self.v_m: Vec3 = (0.0, 0.0, 0.0)
        self.seq = 0
        self.rejected_stale = 0
        self.k_limit: StiffnessLimit | None = None
        self.model_rate: ModelRateLimit | None = None

    @property
    def mode(self) -> MasterMode:
        return _MODE_OF_ACTIVE[self.model.active]

    @property
    def local_model(self) -> bool:
        """Whether this scheme's model can be rendered without the slave's messages: a
        spring of the handle's position (adaptive eq. (6)-(9), the previous MMT's), which
        the master renders through a silence of the slave (`bridge.control.watchdog`).
        Direct reflection has none: it renders the last f_e the slave sent, a force that
        does not depend on where the handle is."""
        return not self.model.per_message

    def _render(self, f_model: float) -> float:
        # a contact only pushes; safety cap
        f = 0.0 if f_model < 0.0 else self.f_max if f_model > self.f_max else f_model
        if self.fmu_step is not None:
            f = rate_limit(self.f_m, f, self.fmu_step)
        return f

    def set_limits(self, limits: SafetyLimits) -> None:
        """Guard this master with receive-side limits (`bridge.control.limits`): a received
        stiffness is clamped into [k_min, k_max] (non-finite or <= 0: ignored), and the
        rendered force changes by at most the model rate limit per sample. The jumps
        reported are the model's, before the rate limit."""
        self.k_limit = StiffnessLimit(self.p.k_min, self.p.k_max)
        self.model_rate = limits.model_rate_limit()

    def limit_counts(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict[str, int]] = {}
        if self.k_limit is not None:
            out["stiffness"] = self.k_limit.counts()
        if self.model_rate is not None:
            out["model_rate"] = self.model_rate.counts()
        return out

    def _apply(self, msg: SlaveToMaster, x_m: float) -> ModelChange | None:
        """Apply one slave message to the model; what it changed, if anything."""
        m = self.model
        if m.per_message:
            m.on_update(msg.k, x_m, msg.x_contact, msg.f_e)
            return ModelChange.UPDATE
        if not msg.contact:
            if m.forgets_contact and m.active:
                m.reset()
                return ModelChange.RESET
            return None
        key = (msg.episode, msg.segment)
        if key == self.applied or msg.segment < 1:
            return None
        k = msg.k
        if self.k_limit is not None:
            limited = self.k_limit.apply(k)
            if limited is None:
                return None
            k = limited
        if m.forgets_contact and msg.episode != self.applied[0]:
            m.reset()
        self.applied = key
        m.on_update(k, x_m, msg.x_contact, msg.f_e)
        return ModelChange.UPDATE

    def step(self, p_m: Vec3, v_m: Vec3, msg: SlaveToMaster | None) -> Vec3:
        """Inputs: device position and velocity, the latest slave message (or None).
        Returns the force vector for the device (N)."""
        x_m = self._along(p_m)
        self.v_n = self._along(v_m)
        self.x_m, self.p_m, self.v_m = x_m, p_m, v_m
        self.jump = self.reset_jump = None
        if msg is not None:
            if msg.boot != self.peer_boot:
                # A (re)started slave: its numbering starts over, and whatever contact the
                # model described is gone with the old incarnation.
                self.peer_boot = msg.boot
                self.last_seq = -1
                self.applied = (-1, -1)
                if self.model.active and not self.model.per_message:
                    before = self.model.force(x_m)
                    self.model.reset()
                    self.reset_jump = -self._render(before)
            if msg.seq <= self.last_seq:
                self.rejected_stale += 1
            else:
                self.last_seq = msg.seq
                before = self.model.force(x_m)
                change = self._apply(msg, x_m)
                if change is not None:
                    d = self._render(self.model.force(x_m)) - self._render(before)
                    if change is ModelChange.UPDATE:
                        self.jump = d
                    else:
                        self.reset_jump = d
        f_md = self.f_md = self.model.force(x_m)
        f = self._render(f_md)
        if self.model_rate is not None:
            f = self.model_rate.step(f, self.dt)
        self.f_m = f
        n = self.n
        return (f * n[0], f * n[1], f * n[2])

    def message(self, t_ns: int, scale: float = 1.0) -> MasterToSlave:
        """The m2s message for the state after the last `step`. `scale` is the share of the
        force the device renders (the master's watchdog ramps it down when the slave falls
        silent): the force command carries the same share, so the slave is never asked for
        a force the operator does not feel, and the message carries `scale`, so that the slave
        can tell this from the operator letting go."""
        self.seq += 1
        f_md = min(max(self.f_md, 0.0), self.f_max)
        return MasterToSlave(
            self.seq,
            t_ns,
            self.p_m,
            self.v_m,
            f_md if scale == 1.0 else f_md * scale,
            self.model.active,
            self.boot,
            0,
            0,
            scale,
        )
