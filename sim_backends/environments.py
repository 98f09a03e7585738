"""Environments: the objects the slave touches.

An environment is anything with `force(p, v) -> Vec3`: the force it applies to the tool at
position p (m) moving at v (m/s). Write your own and pass it to the simulator. The built-in
ones are a half-space (or a box, with `extent`) below a surface at height `surface` along
`normal`; they push along +normal with a scalar law of the penetration d = surface - n.p >= 0
and its rate d_dot (the paper's f_e = -k (x - x*) sign convention, `bridge.control`).
"""

from __future__ import annotations

import math
from typing import Protocol

from bridge.wire.units import K_ENV_QUADRATIC, MM

Vec3 = tuple[float, float, float]
_ZERO: Vec3 = (0.0, 0.0, 0.0)


class Environment(Protocol):
    def force(self, p: Vec3, v: Vec3) -> Vec3: ...


class NormalContact:
    """Base class: contact along one normal, optional tangential box extent."""

    name = "contact"

    def __init__(
        self,
        surface: float = 0.0,
        normal: Vec3 = (0.0, 0.0, 1.0),
        extent: tuple[float, float] | None = None,
    ) -> None:
        """extent: (x_min, x_max) along world x where the object exists (None: everywhere)."""
        self.surface = surface
        self.normal = normal
        self.extent = extent

    def normal_force(self, d: float, d_dot: float) -> float:
        raise NotImplementedError

    def force(self, p: Vec3, v: Vec3) -> Vec3:
        n = self.normal
        d = self.surface - (n[0] * p[0] + n[1] * p[1] + n[2] * p[2])
        if d <= 0.0:
            return _ZERO
        if self.extent is not None and not (self.extent[0] <= p[0] <= self.extent[1]):
            return _ZERO
        d_dot = -(n[0] * v[0] + n[1] * v[1] + n[2] * v[2])
        f = self.normal_force(d, d_dot)
        if f <= 0.0:  # a contact cannot pull
            return _ZERO
        return (f * n[0], f * n[1], f * n[2])


class LinearSpring(NormalContact):
    """f = k d. Default k = 0.3 N/mm (4 N at 13 mm, comparable to the quadratic object)."""

    name = "linear"

    def __init__(self, k: float = 300.0, **kw) -> None:
        super().__init__(**kw)
        self.k = k

    def normal_force(self, d: float, d_dot: float) -> float:
        return self.k * d


class QuadraticObject(NormalContact):
    """Eq. (36): f_e = k_e (x_s - x_s*)^2 inside, 0 outside; k_e = 0.025 N/mm^2, x_s* = 0."""

    name = "quadratic"

    def __init__(self, k_e: float = K_ENV_QUADRATIC, **kw) -> None:
        super().__init__(**kw)
        self.k_e = k_e

    def normal_force(self, d: float, d_dot: float) -> float:
        return self.k_e * d * d


class HuntCrossley(NormalContact):
    """Hunt & Crossley (1975), in the form of Marhefka & Orin (1999):
    f = k d^n (1 + alpha d_dot). Defaults k = 8e3 N/m^n, n = 1.6 (about 5 N at 10 mm),
    alpha = 1.5 s/m: a viscoelastic contact whose loading and unloading curves differ."""

    name = "hunt-crossley"

    def __init__(self, k: float = 8e3, n: float = 1.6, alpha: float = 1.5, **kw) -> None:
        super().__init__(**kw)
        self.k, self.n, self.alpha = k, n, alpha

    def normal_force(self, d: float, d_dot: float) -> float:
        return self.k * d**self.n * (1.0 + self.alpha * d_dot)


class SiliconeBlock(HuntCrossley):
    """A soft silicone block pressed by a spherical tool tip: Hertzian contact
    f = (4/3) E* sqrt(R) d^1.5 (Johnson, Contact Mechanics, 1985) with Hunt-Crossley damping.
    E = 25 kPa (soft platinum silicone such as Ecoflex 00-30 is of this order; manufacturers
    quote 100% moduli of 10 to 70 kPa), Poisson ratio 0.5, tip radius R = 10 mm, alpha =
    0.5 s/m. About 4.4 N at 10 mm."""

    name = "silicone"

    def __init__(
        self,
        youngs: float = 25e3,
        poisson: float = 0.5,
        radius: float = 10 * MM,
        alpha: float = 0.5,
        **kw,
    ) -> None:
        e_star = youngs / (1.0 - poisson * poisson)
        super().__init__(k=4.0 / 3.0 * e_star * math.sqrt(radius), n=1.5, alpha=alpha, **kw)


ENVIRONMENTS: dict[str, type[NormalContact]] = {
    c.name: c for c in (LinearSpring, QuadraticObject, HuntCrossley, SiliconeBlock)
}


def make_environment(name: str, **kw) -> NormalContact:
    try:
        cls = ENVIRONMENTS[name]
    except KeyError:
        raise ValueError(
            f"unknown environment {name!r}; choose one of {', '.join(ENVIRONMENTS)}"
        ) from None
    return cls(**kw)
