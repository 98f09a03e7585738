"""Performance and stability metrics of a run (pure functions of recorded series).

max_force_jump_N: the largest change of the rendered force caused by a stiffness update at an
unchanged master position (a model jump, Fig. 2); resets are reported apart.

E_m, eq. (30): energy the master absorbed, E_m(t) = int_0^t -f_m v_m dt (accumulated by the
loop that knows f_m and v_m at every sample). Positive: the operator put energy into the
model; a passive interaction returns to about zero after release; negative: the model gave
out more than it received (it generated energy).

e_em, eq. (37): relative RMS error between the environment force and the master force over
the task window; e_te, eq. (38): relative RMS error between the target and f_e there. The
task window is the hold of the press task, and the slide (slave inside the box) of the slide
task. A run that never reached the window uses every in-contact sample instead.

Stability verdict (not defined in the paper; written down here):
a run is UNSTABLE when any of
  1. runaway: |f_m| or |f_e| reaches `f_runaway` = 15 N (3.75 times the 4 N target);
  2. sustained oscillation of the contact force: in the task window, the RMS of f_e minus its
     0.5 s centred moving average exceeds `osc_rms_max` = 0.4 N (10 % of the target);
     a human holding a force drifts slowly, which the moving average removes;
  3. bouncing: the slave loses contact (f_e drops below f_sn) inside the task window.
Otherwise it is stable. Each criterion's value is reported, so a reader can apply their own.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

F_RUNAWAY_N = 15.0
OSC_RMS_MAX_N = 0.4
OSC_WINDOW_S = 0.5


class EnergyMeter:
    """Eq. (30), E_m(t) = int_0^t -f_m v_m dt, accumulated sample by sample (rectangle rule)
    by the loop that renders f_m and reads v_m: the simulator and the master service both use
    this one."""

    __slots__ = ("e_m",)

    def __init__(self) -> None:
        self.e_m = 0.0

    def step(self, f_m: float, v_m: float, dt: float) -> float:
        """f_m: rendered force along the normal (N), v_m: master velocity along it (m/s)."""
        self.e_m -= f_m * v_m * dt
        return self.e_m


@dataclass
class Metrics:
    stable: bool
    task_completed: bool
    max_force_jump_N: float
    model_updates: int
    max_reset_jump_N: float
    """Change of the rendered force when the model is reset (slave left contact)."""
    e_em: float
    e_te: float
    energy_J: float
    """Final E_m."""
    peak_energy_J: float
    min_energy_J: float
    max_abs_force_N: float
    osc_rms_N: float
    contact_losses: int
    mean_force_window_N: float
    window_s: float

    def as_dict(self) -> dict[str, Any]:
        return _rounded(self)


def _rounded(m: Any) -> dict[str, Any]:
    """A metrics dataclass as a dict, floats to 9 decimals, non-finite ones as None."""
    d = asdict(m)
    for k, v in d.items():
        if isinstance(v, float):
            d[k] = round(v, 9) if math.isfinite(v) else None
    return d


def e_em(f_e: np.ndarray, f_m: np.ndarray) -> float:
    """Eq. (37): sqrt(sum (f_e - f_m)^2 / sum f_e^2)."""
    den = float(np.sum(f_e * f_e))
    return math.sqrt(float(np.sum((f_e - f_m) ** 2)) / den) if den > 0 else math.nan


def e_te(f_e: np.ndarray, f_target: float) -> float:
    """Eq. (38): sqrt(sum (f_target - f_e)^2 / sum f_target^2)."""
    if len(f_e) == 0:
        return math.nan
    return math.sqrt(float(np.sum((f_target - f_e) ** 2)) / (len(f_e) * f_target * f_target))


def oscillation_rms(f: np.ndarray, dt: float, window_s: float = OSC_WINDOW_S) -> float:
    """RMS of f minus its centred moving average over window_s (edges excluded)."""
    w = max(1, int(round(window_s / dt))) | 1  # odd, so the average is centred exactly
    if len(f) <= w:
        return 0.0
    avg = np.convolve(f, np.ones(w) / w, mode="valid")
    half = (w - 1) // 2
    resid = f[half : half + len(avg)] - avg
    return float(np.sqrt(np.mean(resid * resid)))


def contact_losses(f_e: np.ndarray, f_sn: float) -> int:
    """How many times the force drops below f_sn (contact lost) within the series."""
    c = f_e >= f_sn
    return int(np.count_nonzero(c[:-1] & ~c[1:]))


def longest_stretch(mask: np.ndarray) -> slice | None:
    """The longest run of consecutive True in `mask` (the first of equal ones); None when
    there is none."""
    idx = np.flatnonzero(mask)
    if not len(idx):
        return None
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.r_[idx[0], idx[breaks + 1]]
    ends = np.r_[idx[breaks], idx[-1]]
    j = int(np.argmax(ends - starts))
    return slice(int(starts[j]), int(ends[j]) + 1)


def _stretch_oscillation(
    f_e: np.ndarray, mask: np.ndarray, f_sn: float, dt: float
) -> tuple[float, int]:
    """Oscillation RMS and contact losses of f_e over the longest stretch of `mask`."""
    part = longest_stretch(mask)
    if part is None:
        return 0.0, 0
    return oscillation_rms(f_e[part], dt), contact_losses(f_e[part], f_sn)


def compute_metrics(
    series: dict[str, np.ndarray],
    jumps: np.ndarray,
    resets: np.ndarray,
    f_target: float,
    f_sn: float,
    completed: bool,
) -> Metrics:
    """Metrics of one run. jumps, resets: (t_s, jump_N) rows of the rendered-force change at
    each stiffness update and at each model reset."""
    t, f_e, f_m, e_m = series["t_s"], series["f_e"], series["f_m"], series["E_m"]
    dt = float(t[1] - t[0]) if len(t) > 1 else 1e-3
    win = series["window"] > 0.5
    if not win.any():
        win = f_e >= f_sn
    fe_w, fm_w = f_e[win], f_m[win]
    osc, losses = _stretch_oscillation(f_e, win, f_sn, dt)
    max_abs = float(max(np.max(np.abs(f_m), initial=0.0), np.max(np.abs(f_e), initial=0.0)))
    stable = max_abs < F_RUNAWAY_N and osc <= OSC_RMS_MAX_N and losses == 0
    return Metrics(
        stable=bool(stable),
        task_completed=bool(completed),
        max_force_jump_N=float(np.max(np.abs(jumps[:, 1]), initial=0.0)),
        model_updates=int(len(jumps)),
        max_reset_jump_N=float(np.max(np.abs(resets[:, 1]), initial=0.0)),
        e_em=e_em(fe_w, fm_w),
        e_te=e_te(fe_w, f_target),
        energy_J=float(e_m[-1]) if len(e_m) else 0.0,
        peak_energy_J=float(np.max(e_m, initial=0.0)),
        min_energy_J=float(np.min(e_m, initial=0.0)),
        max_abs_force_N=max_abs,
        osc_rms_N=osc,
        contact_losses=losses,
        mean_force_window_N=float(np.mean(fe_w)) if len(fe_w) else math.nan,
        window_s=float(np.count_nonzero(win)) * dt,
    )


@dataclass
class SlaveMetrics:
    """What a slave's own log says of a run: the contact force it measured, the stiffness
    estimates it sent, how long it held for the master's silence. The slave does not know
    the operator's task window, so its verdict looks at the longest contact instead."""

    stable: bool
    """No runaway force, and no oscillation above `OSC_RMS_MAX_N` over the longest
    contact (f_e >= f_sn)."""
    max_abs_force_N: float
    osc_rms_N: float
    """Over the longest contact."""
    contact_s: float
    """Length of the longest contact."""
    stiffness_estimates: int
    """How many times the estimate changed (each one is sent to the master)."""
    holding_s: float
    """Time spent holding the robot because the master was silent."""

    def as_dict(self) -> dict[str, Any]:
        return _rounded(self)


def slave_metrics(
    t_s: np.ndarray, f_e: np.ndarray, k: np.ndarray, holding: np.ndarray, f_sn: float
) -> SlaveMetrics:
    """`SlaveMetrics` of a slave's tick series (t_s, f_e in N, the estimate k, holding)."""
    dt = float(np.median(np.diff(t_s))) if len(t_s) > 1 else 1e-3
    contact = f_e >= f_sn
    part = longest_stretch(contact)
    osc = 0.0 if part is None else oscillation_rms(f_e[part], dt)
    max_abs = float(np.max(np.abs(f_e), initial=0.0))
    k_known = np.where(np.isfinite(k), k, 0.0)
    return SlaveMetrics(
        stable=bool(max_abs < F_RUNAWAY_N and osc <= OSC_RMS_MAX_N),
        max_abs_force_N=max_abs,
        osc_rms_N=osc,
        contact_s=0.0 if part is None else (part.stop - part.start) * dt,
        stiffness_estimates=int(np.count_nonzero(np.diff(k_known) != 0)),
        holding_s=float(np.count_nonzero(holding)) * dt,
    )
