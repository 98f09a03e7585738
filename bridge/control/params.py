"""Control parameters shared by the master and the slave, with their sources."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from functools import partial
from operator import itemgetter

from bridge.wire.units import K_F_FORCE_GAIN, K_RLS_INITIAL, RLS_FORGETTING

SENSOR_NOISE_STD_N = 0.01
"""Simulated F/T noise (1 sigma) along the normal; the ATI Gamma's Fz resolution is
1/80 N = 0.0125 N (SI-65-5 calibration), so 0.01 N is the order of a real sensor's noise."""


def f_sn_for_noise(sigma: float, z: float = 10.0) -> float:
    """The stiffness-update threshold f_sn for sensor noise sigma (the paper gives no number).

    f_sn = z sigma. Two samples' noise differs with std sqrt(2) sigma, so with z = 10 noise
    alone crosses f_sn with probability P(|N(0,1)| > 7.07) ~ 1.5e-12 per sample: every update
    is caused by a real force change, and a 4 N press is cut into about 40 segments.
    """
    return z * sigma


class Scheme(str, Enum):
    ADAPTIVE = "adaptive"
    """The proposed method: adaptive reference point, segment estimator, mode switching."""
    MMT = "mmt"
    """Previous MMT: fixed reference at the contact point, RLS stiffness, position tracking."""
    MMT_FMU = "mmt-fmu"
    """Previous MMT with the force-update rate limit (FMU) on the master."""
    DIRECT = "direct"
    """Direct force reflection: the master renders the delayed measured force."""


@dataclass(slots=True)
class ControlParams:
    scheme: Scheme = Scheme.ADAPTIVE
    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Contact normal (unit vector, out of the object); models act along it."""
    f_sn: float = field(default_factory=lambda: f_sn_for_noise(SENSOR_NOISE_STD_N))
    """Stiffness-update threshold and contact threshold (N)."""
    k_f: float = K_F_FORCE_GAIN
    """Slave force-control gain (m/(N s)), Sec. V."""
    rls_lambda: float = RLS_FORGETTING
    """Forgetting factor of both RLS estimators, Sec. V."""
    k0: float = K_RLS_INITIAL
    """Initial RLS stiffness (N/m), Sec. V."""
    k_rate_hz: float = 100.0
    """How often the previous MMT's slave sends its RLS estimate (the paper gives no rate)."""
    fmu_rate_N_per_s: float = 10.0
    """FMU: the largest rate of change of the rendered force (N/s); per master sample it is
    this times the master period. The paper gives no number (ref. [37] limits per sample)."""
    reach_tol: float = 2e-4
    """How close x_sd must come to x_s to count as reached (m), Sec. III mode switch."""
    k_min: float = 10.0
    k_max: float = 1e5
    """Plausible stiffness range (N/m); estimates outside are not sent."""
    f_max: float = 20.0
    """Safety cap on the force rendered to the master (N)."""

    def __post_init__(self) -> None:
        from bridge.wire.config import check_number

        self.scheme = Scheme(self.scheme)
        if len(self.normal) != 3:
            raise ValueError(f"normal must be a non-zero 3-vector, got {self.normal}")
        for c in self.normal:
            try:
                check_number("normal", c)
            except ValueError:
                raise ValueError(
                    f"normal = {self.normal}: each component must be a finite number"
                ) from None
        n = tuple(float(c) for c in self.normal)
        norm = math.sqrt(sum(c * c for c in n))
        if not norm > 0 or not math.isfinite(norm):
            raise ValueError(f"normal must be a non-zero 3-vector, got {self.normal}")
        self.normal = (n[0] / norm, n[1] / norm, n[2] / norm)
        # each range holds the defaults with a wide margin: a value outside it is a typo or
        # a unit mistake (reach_tol in mm, f_max in mN), not a setting
        check_number("f_sn", self.f_sn, 0.0, 1000.0, lo_open=True, unit="N")
        check_number("k_f", self.k_f, 0.0, 1.0, lo_open=True, unit="m/(N s)")
        check_number("rls_lambda", self.rls_lambda, 0.0, 1.0, lo_open=True)
        check_number("k_min", self.k_min, 0.0, 1e9, lo_open=True, unit="N/m")
        check_number(
            "k_max", self.k_max, self.k_min, 1e9, lo_open=True, unit="N/m", lo_name="k_min"
        )
        check_number(
            "k0", self.k0, self.k_min, self.k_max, unit="N/m", lo_name="k_min", hi_name="k_max"
        )
        check_number("k_rate_hz", self.k_rate_hz, 0.1, 10_000.0, unit="Hz")
        check_number("fmu_rate_N_per_s", self.fmu_rate_N_per_s, 0.0, 1e6, lo_open=True, unit="N/s")
        check_number("reach_tol", self.reach_tol, 0.0, 0.1, lo_open=True, unit="m")
        check_number("f_max", self.f_max, 0.0, 500.0, lo_open=True, unit="N")


def along(normal: tuple[float, float, float], p: tuple[float, float, float]) -> float:
    """Normal coordinate of a 3-vector."""
    return normal[0] * p[0] + normal[1] * p[1] + normal[2] * p[2]


_AXES = {(1.0, 0.0, 0.0): 0, (0.0, 1.0, 0.0): 1, (0.0, 0.0, 1.0): 2}


def along_fn(normal: tuple[float, float, float]) -> Callable[[tuple[float, float, float]], float]:
    """`along` with `normal` bound, for loops that take the coordinate every period.

    Along a world axis (+x, +y, +z; the tasks' normal is +z) it is that component itself,
    read without the three products: for every finite vector the same float as the dot
    product (0 * p_x + 0 * p_y + p_z is p_z), but for the sign of a zero component, which
    the dot product may turn from -0.0 into 0.0 and this keeps; a non-finite component
    off the axis, which would make the dot product NaN, does not reach it. Any other normal
    gets `along` itself.
    """
    axis = _AXES.get(normal)
    if axis is None:
        return partial(along, normal)
    return itemgetter(axis)


def with_normal(
    normal: tuple[float, float, float], p: tuple[float, float, float], x_n: float
) -> tuple[float, float, float]:
    """p with its normal coordinate replaced by x_n (tangential components kept)."""
    d = x_n - along(normal, p)
    return (p[0] + d * normal[0], p[1] + d * normal[1], p[2] + d * normal[2])
