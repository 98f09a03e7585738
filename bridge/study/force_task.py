"""The force-applying experiment of the paper's user study (Sec. VI-A) in the simulator.

In the paper, 21 subjects slide the slave across a 200 mm box on the quadratic object of
eq. (36) (k_e = 0.025 N/mm^2) while holding 4 N on a visual gauge, at 1, 25, 50 and 100 ms
one-way delay, with the previous MMT with FMU and the proposed method, against a virtual
slave that tracks exactly (x_s = x_sd, f_e = f_sd). Two errors are measured over the slide,
from the slave passing the box's left edge to its right edge while pressing: e_em (eq. 37),
how well the master renders the environment force, and e_te (eq. 38), how well the
operator holds the target. The paper tests normality (Kolmogorov-Smirnov), compares the two
schemes per delay (Wilcoxon signed-rank, Tables 1-2) and correlates each error with delay
(Spearman, Tables 3-4); Fig. 16 shows medians and interquartile ranges.

Here every subject is a virtual one (`sim_backends.operators.OPERATORS`: seed k is subject
k, the same subject in every condition, as the paper's within-subject design), the slave
is the ideal one by default, and every run is one `bridge.sim.simulate` of the slide task.

The metric window (i_l, i_r of eqs. (37)-(38)). The simulated slide (`SlideTask`) starts
5 mm inside the left edge and ends 5 mm inside the right one, so the slave never crosses
the edges themselves. The window markers are therefore placed `EDGE_MARGIN_M` = 10 mm
inside each edge (x = -90 and +90 mm, 180 of the 200 mm): 5 mm past the start and end
points, so each marker is crossed while the slave moves at the slide speed and not while
it stands at the start or end, where a small lateral drift could cross back and forth.
i_l is the first sample at which the slave's tangential position crosses the left marker
(from below) while pressing, i_r the first later sample at or beyond the right marker
while pressing; "pressing" is a true contact force of at least `PRESS_FRACTION` = 10 % of
the 4 N target (0.4 N: the slave is on the object, not grazing it). Every sample between
i_l and i_r counts, also a moment of lost contact, as the paper's sums run over every time
step between the two.

The forces. e_em and e_te use the noise-free environment force (`f_e_true` of the series,
the object's force at the slave's position): the paper's virtual environment computes its
force without a sensor. f_m is the force the master renders. Both are along the object
normal and positive when pushing (`bridge.control` convention: checked on a run, f_m and
f_e_true are both about +4 N during the slide). With the iiwa-like slave the measured f_e
also has 0.01 N noise and a tare offset; its e_em is reported beside (`e_em_measured`).

Nothing here is tuned to match the paper; `docs/user_study.md` sets the results beside it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bridge.control.metrics import e_em as eq37_e_em
from bridge.control.metrics import e_te as eq38_e_te
from bridge.control.params import ControlParams, Scheme
from bridge.control.tasks import SlideTask
from bridge.sim import SimConfig, simulate
from bridge.sim.pool import map_runs
from bridge.wire.units import BOX_WIDTH, F_TARGET, MM

if TYPE_CHECKING:  # scipy is imported when the statistics are computed, not by `ammt --help`
    from bridge.study.stats import KSResult, SignedRankResult, SpearmanResult

FORCE_DELAYS_MS: tuple[float, ...] = (1.0, 25.0, 50.0, 100.0)
"""Sec. VI-A: "four different time delay conditions, 1 ms, 25 ms, 50 ms, and 100 ms one
way"."""

FORCE_SCHEMES: tuple[str, ...] = (Scheme.MMT_FMU.value, Scheme.ADAPTIVE.value)
"""Sec. VI-A: the previous MMT with FMU against the proposed method (the previous MMT
without FMU "was excluded from the experiment since a preliminary test showed poor
stability"). The first is the reference of the signed-rank tests (x - y = first - other)."""

SUBJECTS = 21
"""Sec. VI: "Twenty-one subjects"."""

EDGE_MARGIN_M = 10 * MM
"""The window markers' distance inside each box edge (see the module doc)."""

PRESS_FRACTION = 0.1
""""While pressing": true contact force at least this fraction of the target."""

METRICS = ("e_em", "e_te")

SLAVES = ("ideal", "iiwa")
OPERATOR_NAMES = ("v2", "v1")

PAPER_TABLE1 = {1.0: (9.537e-07, 231), 25.0: (9.537e-07, 231), 50.0: (9.537e-07, 231)}
PAPER_TABLE1[100.0] = (9.537e-07, 226)  # inconsistent pair: 226 gives 9.537e-06
"""Table 1, Wilcoxon signed-rank of e_em, MMT w/ FMU vs proposed: delay -> (p, W+)."""

PAPER_TABLE2 = {1.0: (0.6578, 129), 25.0: (0.0049, 194), 50.0: (4.101e-05, 221)}
PAPER_TABLE2[100.0] = (0.0005, 209)
"""Table 2, the same for e_te."""

PAPER_TABLE3 = {"mmt-fmu": (0.8563, 2.991e-25), "adaptive": (0.9073, 1.371e-32)}
"""Table 3, Spearman rho and p of e_em against delay (pooled, n = 84)."""

PAPER_TABLE4 = {"mmt-fmu": (0.3702, 0.0005), "adaptive": (0.4787, 0.6655)}
"""Table 4, the same for e_te (the adaptive pair is inconsistent: see bridge.study.stats)."""

PAPER_KS = ("e_em", "mmt-fmu", 1.0, 0.3685, 0.0046)
"""Sec. VI-A: the one group reported as not normal (metric, scheme, delay, D, p)."""

SCHEME_LABEL = {"mmt-fmu": "MMT w/ FMU", "adaptive": "proposed", "mmt": "MMT", "direct": "direct"}


@dataclass(frozen=True)
class ForceTaskConfig:
    """What `run_force_task` runs: subjects (seeds seed .. seed+subjects-1) x delays x
    schemes, on the slide task."""

    subjects: int = SUBJECTS
    seed: int = 0
    delays_ms: tuple[float, ...] = FORCE_DELAYS_MS
    schemes: tuple[str, ...] = FORCE_SCHEMES
    slave: str = "ideal"
    """"ideal": the paper's Sec. VI virtual slave (x_s = x_sd, f_e = f_sd); "iiwa": the
    Sec. V robot (30 ms lag, force controller, noisy tared sensor)."""
    operator: str = "v2"
    """The virtual subject model: "v2" (felt-force regulation, motor noise, tremor,
    cross-coupled hand) by default; "v1" keeps the earlier operator's numbers reproducible."""
    operator_params: dict | None = None
    env: str = "quadratic"
    """Eq. (36), the paper's object."""
    duration_s: float | None = None
    """None: the slide task's default (18 s)."""
    params: ControlParams | None = None
    """Controller parameters for every run (scheme set per run); None: the defaults."""
    subject_overrides: dict | None = None
    edge_margin_m: float = EDGE_MARGIN_M

    def __post_init__(self) -> None:
        from bridge.wire.config import check_number

        check_number("subjects", self.subjects, 1, 100_000, integer=True)
        check_number("seed", self.seed, 0, 2**63 - 100_001, integer=True)
        if not self.delays_ms:
            raise ValueError("delays_ms: no delay given")
        for d in self.delays_ms:
            check_number("delay_ms", d, 0.0, 10_000.0, unit="ms")
        if len(set(self.delays_ms)) != len(self.delays_ms):
            raise ValueError(f"delays_ms = {list(self.delays_ms)}: a delay is given twice")
        if not self.schemes:
            raise ValueError("schemes: no scheme given")
        known = [m.value for m in Scheme]
        for s in self.schemes:
            if s not in known:
                raise ValueError(f"unknown scheme {s!r}; choose from {', '.join(known)}")
        if len(set(self.schemes)) != len(self.schemes):
            raise ValueError(f"schemes = {list(self.schemes)}: a scheme is given twice")
        if self.slave not in SLAVES:
            raise ValueError(f"unknown slave {self.slave!r}; choose one of {', '.join(SLAVES)}")
        half = BOX_WIDTH / 2
        start_in = SlideTask.start[0] + half  # the slide starts this far inside the edge
        check_number(
            "edge_margin_m", self.edge_margin_m, start_in, half * 0.5, lo_open=True, unit="m"
        )
        # every run's config is checked now, before the first run
        for scheme in self.schemes:
            for d in self.delays_ms:
                self.sim_config(scheme, d, self.seed)
        self.sim_config(self.schemes[0], self.delays_ms[0], self.seed + self.subjects - 1)
        self._check_subject()

    @property
    def markers(self) -> tuple[float, float]:
        """The window's left and right markers along the slide (m)."""
        half = BOX_WIDTH / 2
        return (-half + self.edge_margin_m, half - self.edge_margin_m)

    def sim_config(self, scheme: str, delay_ms: float, seed: int) -> SimConfig:
        """The run of `scheme` at `delay_ms` for subject `seed`."""
        params = None
        if self.params is not None:
            params = dataclasses.replace(self.params, scheme=Scheme(scheme))
        return SimConfig(
            scheme=Scheme(scheme),
            task="slide",
            env=self.env,
            delay_ms=float(delay_ms),
            duration_s=self.duration_s,
            seed=int(seed),
            params=params,
            subject_overrides=dict(self.subject_overrides) if self.subject_overrides else None,
            slave=self.slave,
            operator=self.operator,
            operator_params=dict(self.operator_params) if self.operator_params else None,
        )

    def _check_subject(self) -> None:
        """The overrides' values on the first subject (`SimConfig` checks their names;
        `simulate` would only meet a bad value in a worker)."""
        if not self.subject_overrides:
            return
        import numpy as np

        from sim_backends.operators import OPERATORS

        rng = np.random.default_rng(np.random.SeedSequence(self.seed).spawn(1)[0])
        subject = OPERATORS[self.operator].sample(rng)
        try:
            dataclasses.replace(subject, **self.subject_overrides)
        except (TypeError, ValueError) as e:
            raise ValueError(f"subject_overrides: {e}") from None

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["params"] = None if self.params is None else dataclasses.asdict(self.params)
        if d["params"] is not None:
            d["params"] = {k: getattr(v, "value", v) for k, v in d["params"].items()}
        d["markers_m"] = list(self.markers)
        return d


@dataclass(frozen=True)
class EdgeWindow:
    """The samples i_l .. i_r (inclusive) of eqs. (37)-(38)."""

    i_l: int
    i_r: int

    @property
    def mask_len(self) -> int:
        return self.i_r - self.i_l + 1


def edge_window(
    x_tan: np.ndarray,
    f_e: np.ndarray,
    x_left: float,
    x_right: float,
    f_press: float,
) -> EdgeWindow | None:
    """i_l: the first sample where `x_tan` crosses `x_left` from below (x[i-1] < x_left <=
    x[i]) with f_e >= f_press; i_r: the first later sample with x_tan >= x_right and
    f_e >= f_press. None when either is never reached (the slide not finished in time, or
    the slave not pressing at a marker)."""
    x = np.asarray(x_tan, dtype=float)
    f = np.asarray(f_e, dtype=float)
    if len(x) != len(f):
        raise ValueError(f"x_tan and f_e differ in length ({len(x)}, {len(f)})")
    if not x_left < x_right:
        raise ValueError(f"x_left = {x_left} must be left of x_right = {x_right}")
    pressing = f >= f_press
    cross = np.flatnonzero((x[1:] >= x_left) & (x[:-1] < x_left) & pressing[1:]) + 1
    if len(cross) == 0:
        return None
    i_l = int(cross[0])
    right = np.flatnonzero((x[i_l + 1 :] >= x_right) & pressing[i_l + 1 :])
    if len(right) == 0:
        return None
    return EdgeWindow(i_l, i_l + 1 + int(right[0]))


def window_errors(
    f_e: np.ndarray, f_m: np.ndarray, window: EdgeWindow, f_target: float = F_TARGET
) -> tuple[float, float]:
    """(e_em, e_te) of eqs. (37)-(38) over the window: f_e the environment force, f_m the
    master's."""
    sl = slice(window.i_l, window.i_r + 1)
    fe = np.asarray(f_e, dtype=float)[sl]
    return eq37_e_em(fe, np.asarray(f_m, dtype=float)[sl]), eq38_e_te(fe, f_target)


@dataclass
class RunRow:
    """One run's outcome (results.json has one per run)."""

    scheme: str
    delay_ms: float
    seed: int
    e_em: float | None
    """Eq. (37) with the noise-free f_e; None: the window was not reached."""
    e_te: float | None
    e_em_measured: float | None
    """Eq. (37) with the measured f_e (the sensor's noise and tare offset; equal to e_em
    with the ideal slave, which has a perfect sensor)."""
    window_found: bool
    t_l: float | None
    t_r: float | None
    mean_force_N: float | None
    contact_lost_s: float
    """Time in the window with the true force under the pressing threshold."""
    stable: bool
    """The simulator's verdict (`bridge.control.metrics`)."""
    wall_s: float
    series_csv: str | None = None


@dataclass(frozen=True)
class _Job:
    cfg: SimConfig
    markers: tuple[float, float]
    series_dir: str | None


def _r(v: float) -> float | None:
    return round(v, 9) if math.isfinite(v) else None


def run_one(job: _Job) -> RunRow:
    """One run and its metrics (a module-level function: `map_runs` sends it to workers)."""
    res = simulate(job.cfg)
    s = res.series
    f_true = s["f_e_true"]
    f_press = PRESS_FRACTION * F_TARGET
    w = edge_window(s["x_s_tan"], f_true, job.markers[0], job.markers[1], f_press)
    c = job.cfg
    name = f"{c.scheme.value}_{c.delay_ms:g}ms_seed{c.seed}"
    csv_name = None
    if job.series_dir is not None:
        from bridge.sim.output import write_csv

        csv_name = f"{name}.csv"
        write_csv(res, Path(job.series_dir) / csv_name)
    if w is None:
        return RunRow(
            c.scheme.value,
            c.delay_ms,
            c.seed,
            None,
            None,
            None,
            False,
            None,
            None,
            None,
            0.0,
            res.metrics.stable,
            round(res.wall_s, 4),
            csv_name,
        )
    em, te = window_errors(f_true, s["f_m"], w)
    em_meas, _ = window_errors(s["f_e"], s["f_m"], w)
    sl = slice(w.i_l, w.i_r + 1)
    t = s["t_s"]
    dt = float(t[1] - t[0])
    return RunRow(
        scheme=c.scheme.value,
        delay_ms=c.delay_ms,
        seed=c.seed,
        e_em=_r(em),
        e_te=_r(te),
        e_em_measured=_r(em_meas),
        window_found=True,
        t_l=round(float(t[w.i_l]), 6),
        t_r=round(float(t[w.i_r]), 6),
        mean_force_N=_r(float(np.mean(f_true[sl]))),
        contact_lost_s=round(float(np.count_nonzero(f_true[sl] < f_press)) * dt, 6),
        stable=bool(res.metrics.stable),
        wall_s=round(res.wall_s, 4),
        series_csv=csv_name,
    )


# ---------------------------------------------------------------------------------------
# statistics


@dataclass(frozen=True)
class GroupSummary:
    """One scheme x delay over the subjects whose window was found."""

    scheme: str
    delay_ms: float
    metric: str
    n: int
    runs: int
    median: float
    q25: float
    q75: float
    ks: KSResult | None


@dataclass(frozen=True)
class PairedTest:
    """Signed-rank test of reference (x) against other (y) at one delay, on the subjects
    with a window in both."""

    metric: str
    delay_ms: float
    reference: str
    other: str
    result: SignedRankResult


@dataclass(frozen=True)
class DelayCorrelation:
    """Spearman of a metric against delay for one scheme, pooled over subjects x delays."""

    metric: str
    scheme: str
    result: SpearmanResult


@dataclass
class ForceTaskAnalysis:
    groups: list[GroupSummary] = field(default_factory=list)
    paired: list[PairedTest] = field(default_factory=list)
    correlations: list[DelayCorrelation] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        def clean(v: Any) -> Any:
            if isinstance(v, float):
                return v if math.isfinite(v) else None
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, list):
                return [clean(x) for x in v]
            return v

        return clean(dataclasses.asdict(self))


def analyse(rows: Sequence[RunRow], cfg: ForceTaskConfig) -> ForceTaskAnalysis:
    """The paper's statistics of the runs: per group medians, IQR and the K-S check; the
    signed-rank test of the first scheme against each other one per delay and metric; the
    Spearman correlation with delay per scheme and metric."""
    from bridge.study.stats import ks_normality, signed_rank, spearman

    out = ForceTaskAnalysis()
    by: dict[tuple[str, float, int], RunRow] = {(r.scheme, r.delay_ms, r.seed): r for r in rows}
    seeds = sorted({r.seed for r in rows})
    for metric in METRICS:
        for scheme in cfg.schemes:
            for d in cfg.delays_ms:
                vals = [getattr(by[(scheme, d, s)], metric) for s in seeds if (scheme, d, s) in by]
                runs = len(vals)
                v = np.array([x for x in vals if x is not None], dtype=float)
                if len(v):
                    q25, med, q75 = (float(q) for q in np.percentile(v, [25, 50, 75]))
                else:
                    q25 = med = q75 = math.nan
                ks = ks_normality(v) if len(v) >= 3 else None
                out.groups.append(GroupSummary(scheme, d, metric, len(v), runs, med, q25, q75, ks))
        ref = cfg.schemes[0]
        for other in cfg.schemes[1:]:
            for d in cfg.delays_ms:
                xs, ys = [], []
                for s in seeds:
                    a, b = by.get((ref, d, s)), by.get((other, d, s))
                    if a is None or b is None:
                        continue
                    va, vb = getattr(a, metric), getattr(b, metric)
                    if va is not None and vb is not None:
                        xs.append(va)
                        ys.append(vb)
                if xs:
                    out.paired.append(PairedTest(metric, d, ref, other, signed_rank(xs, ys)))
        if len(cfg.delays_ms) >= 2:
            for scheme in cfg.schemes:
                pts = [
                    (r.delay_ms, getattr(r, metric))
                    for r in rows
                    if r.scheme == scheme and getattr(r, metric) is not None
                ]
                if len(pts) >= 3:
                    dl, ev = zip(*pts, strict=True)
                    out.correlations.append(DelayCorrelation(metric, scheme, spearman(dl, ev)))
    return out


# ---------------------------------------------------------------------------------------
# the report


def _g(v: float | None, spec: str = ".4g") -> str:
    return "n/a" if v is None or not math.isfinite(v) else format(v, spec)


def _p(v: float | None) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    return f"{v:.4g}" if v >= 1e-3 else f"{v:.3e}"


def _w(v: float) -> str:
    return f"{v:g}"


def results_markdown(
    rows: Sequence[RunRow], an: ForceTaskAnalysis, cfg: ForceTaskConfig, command: str = ""
) -> str:
    """results.md: the summaries, the K-S checks and the analogues of Tables 1-4, with the
    paper's numbers beside them where the conditions are the paper's."""
    left, right = (m / MM for m in cfg.markers)
    n_found = sum(r.window_found for r in rows)
    lines = [
        "# Force-applying experiment (Sec. VI-A) in the simulator",
        "",
        *([f"`{command}`", ""] if command else []),
        f"{cfg.subjects} virtual subjects (seeds {cfg.seed} to {cfg.seed + cfg.subjects - 1}), "
        f"operator {cfg.operator}, slave {cfg.slave}, object {cfg.env}; delays "
        f"{', '.join(_w(d) for d in cfg.delays_ms)} ms one way; schemes "
        f"{', '.join(cfg.schemes)}. Window: the slave crossing x = {left:g} mm and "
        f"x = {right:g} mm while pressing (f_e >= {PRESS_FRACTION * F_TARGET:g} N); "
        f"errors with the noise-free f_e. Windows found: {n_found} of {len(rows)} runs; "
        f"stable (simulator verdict): {sum(r.stable for r in rows)} of {len(rows)}.",
        "",
        "## Medians and interquartile ranges (Fig. 16)",
        "",
        "| metric | scheme | delay (ms) | n | median | IQR (q25 - q75) | K-S D | K-S p "
        "| Lilliefors p |",
        "|---|---|---:|---:|---:|---|---:|---:|---:|",
    ]
    for g in an.groups:
        ks = g.ks
        lines.append(
            f"| {g.metric} | {g.scheme} | {_w(g.delay_ms)} | {g.n}/{g.runs} | {_g(g.median)} | "
            f"{_g(g.q25)} - {_g(g.q75)} | {_g(ks.statistic if ks else None, '.4f')} | "
            f"{_p(ks.p if ks else None)} | {_p(ks.p_lilliefors if ks else None)} |"
        )
    non_normal = [g for g in an.groups if g.ks is not None and g.ks.p < 0.05]
    pm, ps, pd, p_d, p_p = PAPER_KS
    lines += [
        "",
        "Groups not normal by K-S (p < 0.05): "
        + (
            ", ".join(f"{g.metric} {g.scheme} {_w(g.delay_ms)} ms" for g in non_normal)
            if non_normal
            else "none"
        )
        + f". Paper: only {pm} {ps} at {_w(pd)} ms (D = {p_d}, p = {p_p}).",
        "",
    ]
    tables = {"e_em": ("Table 1", PAPER_TABLE1), "e_te": ("Table 2", PAPER_TABLE2)}
    for metric in METRICS:
        label, paper = tables[metric]
        tests = [t for t in an.paired if t.metric == metric]
        if not tests:
            continue
        lines += [
            f"## {label}: Wilcoxon signed-rank of {metric}, {tests[0].reference} vs "
            f"{', '.join(sorted({t.other for t in tests}))}",
            "",
            "W+: the sum of the ranks of the positive differences reference - other (large: "
            "the other scheme's error is smaller; 'smaller error': the scheme W+ vs W- "
            "favours, significant or not)."
            + (
                " The paper's W+ of 231 (the maximum for n = 21): the proposed method's error "
                "was the smaller for every subject."
                if metric == "e_em"
                else ""
            ),
            "",
            "| delay (ms) | other | n | p | W+ | method | smaller error | paper p | paper W+ |",
            "|---:|---|---:|---:|---:|---|---|---:|---:|",
        ]
        for t in tests:
            r = t.result
            pp = paper.get(t.delay_ms) if (t.reference, t.other) == FORCE_SCHEMES else None
            better = (
                "-" if r.w_plus == r.w_minus else t.other if r.w_plus > r.w_minus else t.reference
            )
            lines.append(
                f"| {_w(t.delay_ms)} | {t.other} | {r.n} | {_p(r.p)} | {_w(r.w_plus)} | "
                f"{r.method} | {better} | {_p(pp[0]) if pp else '-'} | {pp[1] if pp else '-'} |"
            )
        lines.append("")
    ctables = {"e_em": ("Table 3", PAPER_TABLE3), "e_te": ("Table 4", PAPER_TABLE4)}
    paper_delays = set(cfg.delays_ms) == set(FORCE_DELAYS_MS)
    for metric in METRICS:
        clabel, cpaper = ctables[metric]
        cs = [c for c in an.correlations if c.metric == metric]
        if not cs:
            continue
        lines += [
            f"## {clabel}: Spearman correlation of {metric} with delay "
            "(pooled over subjects x delays)",
            "",
            "| scheme | n | rho | p | paper rho | paper p |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for c in cs:
            sp = c.result
            cp = cpaper.get(c.scheme) if paper_delays else None
            lines.append(
                f"| {c.scheme} | {sp.n} | {_g(sp.rho)} | {_p(sp.p)} | "
                f"{_g(cp[0]) if cp else '-'} | {_p(cp[1]) if cp else '-'} |"
            )
        lines.append("")
    return "\n".join(lines)


def plot_fig16(an: ForceTaskAnalysis, cfg: ForceTaskConfig, path: Path) -> Path:
    """Fig. 16's layout: (a) e_em of the first scheme, (b) of the second, (c) e_te of the
    first, (d) of the second (one column per scheme when there are more), each the median
    against delay with the interquartile range as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncol = len(cfg.schemes)
    fig, axes = plt.subplots(2, ncol, figsize=(4.2 * ncol, 6.4), squeeze=False, sharex=True)
    letters = "abcdefghijklmnop"
    for i, metric in enumerate(METRICS):
        top = max(
            (g.q75 for g in an.groups if g.metric == metric and math.isfinite(g.q75)),
            default=1.0,
        )
        for j, scheme in enumerate(cfg.schemes):
            ax = axes[i][j]
            gs = [g for g in an.groups if g.metric == metric and g.scheme == scheme]
            d = np.array([g.delay_ms for g in gs])
            med = np.array([g.median for g in gs])
            lo = med - np.array([g.q25 for g in gs])
            hi = np.array([g.q75 for g in gs]) - med
            ax.errorbar(d, med, yerr=[lo, hi], fmt="o-", capsize=4, color="k", lw=1)
            ax.set_xticks(list(cfg.delays_ms))
            ax.set_ylim(0, top * 1.15 if top > 0 else 1.0)
            ax.grid(alpha=0.3)
            if i == len(METRICS) - 1:
                ax.set_xlabel("time delay (ms, one way)")
            sub = "em" if metric == "e_em" else "te"
            ax.set_ylabel(f"$e_{{{sub}}}$")
            ax.set_title(
                f"({letters[i * ncol + j]}) $e_{{{sub}}}$, {SCHEME_LABEL.get(scheme, scheme)}",
                fontsize=10,
            )
    fig.suptitle(
        f"Force task: medians and IQR, {cfg.subjects} virtual subjects "
        f"(operator {cfg.operator}, slave {cfg.slave})",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


@dataclass
class ForceTaskResult:
    config: ForceTaskConfig
    rows: list[RunRow]
    analysis: ForceTaskAnalysis
    markdown: str
    wrote: list[str]


def jobs_of(cfg: ForceTaskConfig, series_dir: Path | None = None) -> list[_Job]:
    """Every run, subject-major (subject, scheme, delay)."""
    sd = None if series_dir is None else str(series_dir)
    return [
        _Job(cfg.sim_config(scheme, d, seed), cfg.markers, sd)
        for seed in range(cfg.seed, cfg.seed + cfg.subjects)
        for scheme in cfg.schemes
        for d in cfg.delays_ms
    ]


def run_force_task(
    cfg: ForceTaskConfig,
    out: Path | None = None,
    jobs: int | None = None,
    series: bool = False,
    plot: bool = True,
    show_bar: bool = True,
    command: str = "",
) -> ForceTaskResult:
    """Run the experiment on `jobs` processes (None: every core) and, with `out`, write
    results.json (the config, a row per run, the statistics), results.md, fig16.png
    (unless not `plot`) and, with `series`, a CSV of every run under series/."""
    series_dir = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        if series:
            series_dir = out / "series"
            series_dir.mkdir(exist_ok=True)
    elif series:
        raise ValueError("series=True needs an output directory")
    rows = map_runs(
        run_one, jobs_of(cfg, series_dir), jobs=jobs, desc="force-task", show_bar=show_bar
    )
    an = analyse(rows, cfg)
    md = results_markdown(rows, an, cfg, command)
    wrote: list[str] = []
    if out is not None:
        doc = {
            "config": cfg.as_dict(),
            "runs": [dataclasses.asdict(r) for r in rows],
            "statistics": an.as_dict(),
        }
        (out / "results.json").write_text(json.dumps(doc, indent=1) + "\n")
        (out / "results.md").write_text(md)
        wrote += ["results.json", "results.md"]
        if plot:
            try:
                plot_fig16(an, cfg, out / "fig16.png")
                wrote.append("fig16.png")
            except ImportError:  # pragma: no cover - matplotlib is a dependency
                print("ammt: matplotlib cannot be imported, no figure written", file=sys.stderr)
        if series:
            wrote.append("series/")
    return ForceTaskResult(cfg, rows, an, md, wrote)
