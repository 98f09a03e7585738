"""Master-side force models: what the haptic device renders from the slave's estimates.

All models share one small interface (`ForceModel`): `on_update` applies a stiffness
estimate received at master position x_m, `force(x_m)` evaluates the model spring (eq. (6)
form, not clamped), `reset` forgets the contact; two class flags say how the master applies
the slave's messages to it. The master controller applies the unilateral clamp (a contact
only pushes) and, for FMU, the rate limit `rate_limit`.
"""

from __future__ import annotations

from typing import ClassVar, Protocol


class ForceModel(Protocol):
    per_message: ClassVar[bool]
    """True: the model renders what each slave message carries (no contact model): every
    message updates it, and the master never resets it."""
    forgets_contact: ClassVar[bool]
    """True: the model describes one contact: it is reset when the slave leaves contact and
    when a new contact episode starts. False: the surface persists after the contact."""
    active: bool
    """True once the model has a stiffness to render."""
    k: float
    """The rendered stiffness k_md (N/m); 0 before the first update."""
    updates: int
    """Updates applied since the last reset."""

    @property
    def x_ref(self) -> float:
        """The reference point x*_md: where the current spring is at rest (m)."""
        ...

    def on_update(self, k: float, x_m: float, x_contact: float, f_e: float) -> None:
        """Apply a new estimate k (N/m) received while the master is at x_m."""

    def force(self, x_m: float) -> float:
        """The model force f_md at master position x_m (N, along the normal)."""

    def reset(self) -> None:
        """Forget the contact: render nothing until the next update."""


class AdaptiveSpring:
    """The proposed method's spring with a floating reference point, eq. (6) to (8).

    f_md = -k_md,k (x_m - x*_md,k)                                   (6)
    k_md,k = k_hat_e,k                                               (7)
    x*_md,k = x_th_k - (1/k_md,k) sum_{j<k} k_md,j (x_th_{j+1} - x_th_j)   (8)

    Stored in the equivalent form of eq. (9): f_md = f_th - k (x_m - x_th), with f_th the
    model force at x_th (the sum in (8) times -1). An update at x_m sets x_th = x_m and
    f_th = the force the old spring gives there (eq. (11)), so the force before and after
    is the same float (eq. (12)): the update cannot change what the operator feels.
    """

    __slots__ = ("k", "x_th", "f_th", "active", "updates")
    per_message: ClassVar[bool] = False
    forgets_contact: ClassVar[bool] = True

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.k = 0.0
        self.x_th = 0.0
        self.f_th = 0.0
        self.active = False
        self.updates = 0

    def on_update(self, k: float, x_m: float, x_contact: float, f_e: float) -> None:
        # The first stiffness starts the spring at zero force where the master is now
        # (x_th_1, eq. (8) with an empty sum); later ones continue from the current force.
        self.f_th = self.force(x_m) if self.active else 0.0
        self.x_th = x_m
        self.k = k
        self.active = True
        self.updates += 1

    def force(self, x_m: float) -> float:
        if not self.active:
            return 0.0
        return self.f_th - self.k * (x_m - self.x_th)

    @property
    def x_ref(self) -> float:
        """The reference point x*_md of eq. (8) (where the current spring is at rest)."""
        return self.x_th + self.f_th / self.k if self.active and self.k else self.x_th


class FixedReferenceSpring:
    """The previous MMT's linear spring with its reference at the contact position.

    f_md = -k_md (x_m - x*_c), with x*_c the slave's contact position and k_md the latest
    (RLS) estimate. A change of k at x_m changes the force by -(k_new - k_old)(x_m - x*_c):
    the model jump of Fig. 2(a). The surface model persists after the slave leaves contact
    (that is what lets classic MMT render a contact locally, without delay).
    """

    __slots__ = ("k", "x_ref", "active", "updates")
    per_message: ClassVar[bool] = False
    forgets_contact: ClassVar[bool] = False

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.k = 0.0
        self.x_ref = 0.0
        self.active = False
        self.updates = 0

    def on_update(self, k: float, x_m: float, x_contact: float, f_e: float) -> None:
        self.k = k
        self.x_ref = x_contact
        self.active = True
        self.updates += 1

    def force(self, x_m: float) -> float:
        if not self.active:
            return 0.0
        return -self.k * (x_m - self.x_ref)


class DirectReflection:
    """Classic direct force reflection: no model, the master renders the delayed f_e."""

    __slots__ = ("f_e", "active", "updates", "k")
    per_message: ClassVar[bool] = True
    forgets_contact: ClassVar[bool] = False

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.f_e = 0.0
        self.k = 0.0
        self.active = False
        self.updates = 0

    def on_update(self, k: float, x_m: float, x_contact: float, f_e: float) -> None:
        self.f_e = f_e
        self.active = True
        self.updates += 1

    def force(self, x_m: float) -> float:
        return self.f_e

    @property
    def x_ref(self) -> float:
        return 0.0


def rate_limit(f_prev: float, f_target: float, max_step: float) -> float:
    """FMU (force-magnitude update limit, Song et al., ref. [37]): the rendered force moves
    towards the model force by at most `max_step` newtons per master sample."""
    d = f_target - f_prev
    if d > max_step:
        return f_prev + max_step
    if d < -max_step:
        return f_prev - max_step
    return f_target
