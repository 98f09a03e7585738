"""`ammt experiment jnd`: the stiffness-discrimination experiment of Sec. VI-B in simulation.

Per virtual subject, delay and rendering one staircase (`bridge.study.staircase`, the
paper's weighted 1-up/4-down) is run; each of its trials presents two eq. (36) quadratic
objects, the reference (0.025 N/mm^2) and the comparison (reference + the staircase's
difference), on a side drawn at random per trial. The subject explores each object by a
few presses (`sim_backends.explorer`: target force and speed drawn per press) and answers
with the observer of `bridge.study.psychophysics`, which sees only the master's felt force
and hand position, never k.

Renderings:
- "mmt-fmu", "adaptive": the teleoperation loop (`bridge.sim.simulator.simulate`) with
  the scheme, the one-way delay, the object at the slave and the slave of `slave`
  ("ideal": x_s = x_sd, f_e = f_sd as in the paper's CHAI3D study; "iiwa": the robot
  model of Sec. V). Each object is one run from a fresh controller (as if the model had
  to be learned again on moving to the other object).
- "ideal": the control. The master renders the object itself, f_m = k_e d^2 at the
  handle, in a small local loop (`explore_ideal`); no network, so no delay can reach it:
  the delay only labels the condition (its random stream differs).

Rates: the master and the explorer's planner run at 1 kHz for this experiment (the
paper's Sec. VI runs in CHAI3D [45], whose haptic loop typically runs at about 1 kHz;
Sec. V's 4 kHz is the Delta3 in the contact experiment), the device physics in 0.25 ms
substeps as everywhere, the series recorded at 500 Hz. The cost: ~60 trials x 2 objects x
~2-4 s simulated per staircase.

Exploration plan, drawn per press (assumed, no study gives these for this task): target
force U(2.5, 3.5) N (a few N, like the force task's 4 N; the spread is kept narrow because
on a quadratic object the felt slope grows with the force pressed to, sqrt(k_e f), so a
wide spread would swamp the comparison), intent speed U(20, 40) mm/s (slow, deliberate
presses; through the v2 hand's normal stiffness of a few hundred N/m the force rate on a
stiff object is then about 5-25 N/s). The subjects' hands are the v2 population
(`SubjectV2`), the same subject index is the same hand in every condition.

Controls (deliverable 6): the ideal rendering at each delay (JND independent of delay:
Wilcoxon p > 0.05), zero stiffness difference (P(choose the comparison) = 50 %: a binomial
test), and with `sweeps` the orderings under Weber fractions x0.5 / x2 and 1 vs 3 presses.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bridge.control.params import ControlParams, Scheme
from bridge.control.tasks import Phase
from bridge.study.psychophysics import Observer, Percept, choose_first, perceive
from bridge.study.staircase import Staircase, StaircaseSettings
from bridge.wire.units import N_PER_MM2, NS_PER_S
from sim_backends.environments import QuadraticObject
from sim_backends.explorer import Explorer, exploration_time
from sim_backends.haptic import SimHapticDevice
from sim_backends.operator import SubjectV2

_DONE = Phase.DONE
SCHEMES = ("mmt-fmu", "adaptive")
DELAYS_MS = (1.0, 100.0)
RENDERINGS = (*SCHEMES, "ideal")
SUBJECTS = 21
JND_MASTER_RATE_HZ = 1000.0
JND_RECORD_RATE_HZ = 500.0
FMU_RATE_N_PER_S = ControlParams().fmu_rate_N_per_s
"""mmt-fmu's force-update rate by default, the control parameters' (`--fmu-rate`)."""
F_PRESS_RANGE = (2.5, 3.5)
V_PRESS_RANGE = (0.020, 0.040)
N_PRESSES = 2
SUBJECT_SPREAD = 0.25
"""Each subject's Weber fractions are the calibrated ones times U(0.75, 1.25): the same
+-25 % spread as the population of `sim_backends.operator` (assumed)."""
ZERO_TRIALS = 20
"""Trials per subject of the zero-difference control."""

PAPER_TABLE5 = {1.0: (0.0958, 164.0), 100.0: (0.0142, 46.0)}
"""Table 5: (p, signed-rank) of the Wilcoxon test between the schemes' JNDs per delay."""
PAPER_TABLE6 = {"mmt-fmu": (0.7096, 1.431e-07), "adaptive": (0.3223, 0.0374)}
"""Table 6: (rho, p) of the Spearman correlation of JND with delay, n = 42."""


@dataclass(frozen=True)
class Item:
    """One staircase (one pool item): a subject under one rendering and delay."""

    rendering: str
    delay_ms: float
    subject: int
    seed: int = 0
    presses: int = N_PRESSES
    weber_scale: float = 1.0
    slave: str = "ideal"
    staircase: StaircaseSettings = field(default_factory=StaircaseSettings)
    zero_trials: int = 0
    """> 0: the zero-difference control: this many trials at difference 0, no staircase."""
    keep_trials: bool = True
    master_rate_hz: float = JND_MASTER_RATE_HZ
    record_rate_hz: float = JND_RECORD_RATE_HZ
    fmu_rate_N_per_s: float = FMU_RATE_N_PER_S
    """mmt-fmu's limit on how fast the rendered force follows a model update
    (`ControlParams.fmu_rate_N_per_s`); the other renderings ignore it."""


@dataclass
class TrialRecord:
    """A trial as the experiment saw it."""

    index: int
    difference: float
    """N/m^2."""
    comparison_first: bool
    chose_first: bool
    correct: bool
    direction: int
    reversal: bool
    slope_first: float
    """The observer's mean log-slope estimate of each object (log N/m)."""
    slope_second: float
    presses_first: int
    presses_second: int
    unfinished: int
    """Explorations whose plan had not finished when the run ended."""


@dataclass
class ItemResult:
    item: Item
    jnd: float
    """N/m^2 (nan for the zero-difference control)."""
    stop: str
    reversals: list[float]
    trials: list[TrialRecord]
    n_trials: int
    chose_comparison: int = 0
    """Zero-difference control: answers that named the comparison."""
    unfinished: int = 0


def subject_of(seed: int, index: int) -> tuple[SubjectV2, float]:
    """The subject `index` of the experiment's seed: the hand (the v2 population,
    `SubjectV2.sample`) and a multiplier of the Weber fractions; the same in every
    condition (a paired design)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, 7]))
    subject = SubjectV2.sample(rng)
    return subject, float(rng.uniform(1.0 - SUBJECT_SPREAD, 1.0 + SUBJECT_SPREAD))


def draw_plan(rng: np.random.Generator, n: int) -> list[tuple[float, float]]:
    """n presses: (target force N, intent speed m/s), each drawn from the module's ranges."""
    return [
        (float(rng.uniform(*F_PRESS_RANGE)), float(rng.uniform(*V_PRESS_RANGE))) for _ in range(n)
    ]


def explore_ideal(
    subject: SubjectV2,
    k_e: float,
    presses: Sequence[tuple[float, float]],
    rate_hz: float = JND_MASTER_RATE_HZ,
    record_every: int = 2,
    start: tuple[float, float, float] = (0.0, 0.0, 0.010),
    max_s: float = 30.0,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """The control's rendering: the master renders the quadratic object itself (f_m =
    k_e d^2 at the handle, eq. (36) at the master), the explorer presses it. Returns the
    felt force f_m (N) and the handle height x_m (m) every `record_every` ticks, and
    whether the plan finished.

    The device is `SimHapticDevice` (its default residual mass and damping) held by
    `Explorer.hand_force`, stepped in 0.25 ms substeps by the semi-implicit Euler of
    `SimHapticDevice.advance`, inlined here on local floats in the x-z plane (y carries
    no force: the hand's y stiffness acts on a zero offset): the ideal control costs a few
    ms per object instead of tens (tests/study/test_jnd.py checks the two agree)."""
    from bridge.control.tasks import PressTask

    task = PressTask()
    task.start = start
    op = Explorer(subject, task, 1.0 / rate_hz, {"presses": list(presses)})
    dev = SimHapticDevice(p0=start)  # only for its parameters
    m = dev.mass + op.hand_mass
    b = dev.damping
    kxx, kxz, kzz = op.kxx, op.kxz, op.kzz
    bxx, bxz, bzz = op.bxx, op.bxz, op.bzz
    surface = QuadraticObject().surface
    dt_ns = int(round(NS_PER_S / rate_hz))
    sub = max(1, int(round(dt_ns / 250_000)))
    h = dt_ns * 1e-9 / sub
    px, py, pz = start
    vx = vz = 0.0
    fs: list[float] = []
    xs: list[float] = []
    n_max = int(max_s * rate_hz)
    f = 0.0
    i = 0
    plan = op.plan
    while i < n_max and op.phase is not _DONE:
        plan(i * dt_ns, (px, py, pz), 0.0, f)
        d = surface - pz
        f = k_e * d * d if d > 0.0 else 0.0
        if i % record_every == 0:
            fs.append(f)
            xs.append(pz)
        hx, _, hz = op.p_hd
        for _ in range(sub):
            ex, ez = hx - px, hz - pz
            fhx = kxx * ex + kxz * ez - (bxx * vx + bxz * vz)
            fhz = kxz * ex + kzz * ez - (bxz * vx + bzz * vz)
            vx += (fhx - b * vx) / m * h
            vz += (fhz + f - b * vz) / m * h
            px += vx * h
            pz += vz * h
        i += 1
    return np.array(fs), np.array(xs), op.phase is _DONE


def explore_sim(
    item: Item,
    subject: SubjectV2,
    k_e: float,
    presses: Sequence[tuple[float, float]],
    seed: int,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """One object through the teleoperation loop: the scheme, the delay, the object at the
    slave, the explorer at the master. Returns (f_m, x_m, finished)."""
    from bridge.sim.simulator import SimConfig, simulate

    duration = exploration_time(presses, k_e, subject.stiffness()[2], 0.010)
    duration += len(presses) * 8.0 * item.delay_ms * 1e-3
    scheme = Scheme(item.rendering)
    cfg = SimConfig(
        scheme=scheme,
        params=ControlParams(scheme=scheme, fmu_rate_N_per_s=item.fmu_rate_N_per_s),
        task="press",
        environment=QuadraticObject(k_e=k_e),
        delay_ms=item.delay_ms,
        duration_s=round(duration, 3),
        seed=seed,
        master_rate_hz=item.master_rate_hz,
        record_rate_hz=item.record_rate_hz,
        subject=subject,
        operator="explorer",
        operator_params={"presses": [list(p) for p in presses]},
        slave=item.slave,
    )
    r = simulate(cfg)
    phase = r.series["phase"]
    finished = bool(len(phase)) and int(phase[-1]) == int(_DONE)
    return r.series["f_m"], r.series["x_m"], finished


def _explore(
    item: Item, subject: SubjectV2, k_e: float, presses: list[tuple[float, float]], seed: int
) -> tuple[np.ndarray, np.ndarray, bool]:
    if item.rendering == "ideal":
        every = max(1, int(round(item.master_rate_hz / item.record_rate_hz)))
        return explore_ideal(subject, k_e, presses, item.master_rate_hz, every)
    return explore_sim(item, subject, k_e, presses, seed)


_RENDER_CODE = {"ideal": 0, "mmt-fmu": 1, "adaptive": 2}


def run_item(item: Item) -> ItemResult:
    """One staircase (or the zero-difference control's trials): a pure function of the
    item, so the pool's order does not matter."""
    subject, mult = subject_of(item.seed, item.subject)
    obs = Observer.scaled(_calibrated_scale() * item.weber_scale * mult)
    code = _RENDER_CODE.get(item.rendering, 9)
    ss = np.random.SeedSequence(
        [
            item.seed,
            item.subject,
            code,
            int(round(item.delay_ms * 1000)),
            item.presses,
            int(round(item.weber_scale * 1000)),
            1 if item.zero_trials else 0,
        ]
    )
    rng = np.random.default_rng(ss)
    k_ref = item.staircase.k_reference
    sc = Staircase(item.staircase)
    trials: list[TrialRecord] = []
    chose_comp = 0
    unfinished_total = 0
    n = 0
    while True:
        if item.zero_trials:
            if n >= item.zero_trials:
                break
            diff = 0.0
        else:
            if sc.done:
                break
            diff = sc.difference
        comp_first = bool(rng.random() < 0.5)
        ks = (k_ref + diff, k_ref) if comp_first else (k_ref, k_ref + diff)
        percepts: list[Percept] = []
        unfinished = 0
        for k in ks:
            plan = draw_plan(rng, item.presses)
            f, x, done = _explore(item, subject, k, plan, int(rng.integers(2**62)))
            unfinished += 0 if done else 1
            percepts.append(perceive(f, x, obs, rng, dt=1.0 / item.record_rate_hz))
        chose_first = choose_first(percepts[0], percepts[1], obs, rng)
        unfinished_total += unfinished
        if item.zero_trials:
            correct = chose_first == comp_first
            chose_comp += int(correct)
            direction, reversal = 0, False
        else:
            t = sc.record(comp_first, chose_first)
            correct, direction, reversal = t.correct, t.direction, t.reversal
        if item.keep_trials:
            trials.append(
                TrialRecord(
                    n,
                    diff,
                    comp_first,
                    chose_first,
                    correct,
                    direction,
                    reversal,
                    percepts[0].log_stiffness,
                    percepts[1].log_stiffness,
                    len(percepts[0].presses),
                    len(percepts[1].presses),
                    unfinished,
                )
            )
        n += 1
    if item.zero_trials:
        return ItemResult(item, math.nan, "zero", [], trials, n, chose_comp, unfinished_total)
    r = sc.result()
    return ItemResult(item, r.jnd, r.stop, r.reversals, trials, n, 0, unfinished_total)


def _calibrated_scale() -> float:
    from bridge.study import psychophysics

    return psychophysics.CALIBRATED_SCALE


# ---------------------------------------------------------------- the experiment


@dataclass
class JndConfig:
    subjects: int = SUBJECTS
    seed: int = 0
    delays_ms: tuple[float, ...] = DELAYS_MS
    schemes: tuple[str, ...] = SCHEMES
    slave: str = "ideal"
    presses: int = N_PRESSES
    controls: bool = True
    sweeps: bool = False
    series: bool = False
    plots: bool = True
    jobs: int | None = None
    show_bar: bool = True
    staircase: StaircaseSettings = field(default_factory=StaircaseSettings)
    fmu_rate_N_per_s: float = FMU_RATE_N_PER_S

    def __post_init__(self) -> None:
        ControlParams(fmu_rate_N_per_s=self.fmu_rate_N_per_s)  # its range, checked there
        if self.subjects < 1:
            raise ValueError(f"subjects = {self.subjects}: must be at least 1")
        if not self.delays_ms:
            raise ValueError("no delay given")
        for d in self.delays_ms:
            if not (math.isfinite(d) and 0.0 <= d <= 10_000.0):
                raise ValueError(f"delay {d!r} ms: must be in [0, 10000]")
        if not self.schemes:
            raise ValueError("no scheme given")
        bad = [s for s in self.schemes if s not in RENDERINGS]
        if bad:
            raise ValueError(f"unknown scheme {', '.join(bad)}; allowed: {', '.join(RENDERINGS)}")
        if self.slave not in ("ideal", "iiwa"):
            raise ValueError(f"unknown slave {self.slave!r}; allowed: ideal, iiwa")
        if not 1 <= self.presses <= 10:
            raise ValueError(f"presses = {self.presses}: must be 1 to 10")


def _grid(cfg: JndConfig, renderings: Sequence[str], **kw: object) -> list[Item]:
    return [
        Item(
            rendering=r,
            delay_ms=d,
            subject=i,
            seed=cfg.seed,
            presses=int(kw.get("presses", cfg.presses)),  # type: ignore[call-overload]
            weber_scale=float(kw.get("weber_scale", 1.0)),  # type: ignore[arg-type]
            slave=cfg.slave,
            staircase=cfg.staircase,
            keep_trials=True,
            fmu_rate_N_per_s=cfg.fmu_rate_N_per_s,
        )
        for r in renderings
        for d in cfg.delays_ms
        for i in range(cfg.subjects)
    ]


def jnd_table(results: Sequence[ItemResult]) -> dict[tuple[str, float], np.ndarray]:
    """JNDs (N/m^2) by (rendering, delay), in subject order."""
    out: dict[tuple[str, float], list[tuple[int, float]]] = {}
    for r in results:
        out.setdefault((r.item.rendering, r.item.delay_ms), []).append((r.item.subject, r.jnd))
    return {k: np.array([j for _, j in sorted(v)]) for k, v in out.items()}


def analyse(
    table: dict[tuple[str, float], np.ndarray], schemes: Sequence[str], delays: Sequence[float]
) -> dict:
    """Tables 5-6 analogues and Fig. 19's medians/IQR (JNDs in N/mm^2)."""
    from bridge.study.stats import signed_rank, spearman

    out: dict = {"medians": {}, "table5": {}, "table6": {}}
    for (r, d), v in sorted(table.items()):
        q1, med, q3 = np.percentile(v / N_PER_MM2, [25, 50, 75])
        out["medians"][f"{r}@{d:g}"] = {
            "rendering": r,
            "delay_ms": d,
            "median": float(med),
            "q1": float(q1),
            "q3": float(q3),
            "n": int(len(v)),
            "capped": int(np.sum(v >= 0.999 * 100 * N_PER_MM2)),
        }
    if "mmt-fmu" in schemes and "adaptive" in schemes:
        for d in delays:
            a, b = table.get(("mmt-fmu", d)), table.get(("adaptive", d))
            if a is None or b is None or len(a) < 1:
                continue
            sr = signed_rank(a, b)
            out["table5"][f"{d:g}"] = {
                "delay_ms": d,
                "p": sr.p,
                "w_plus": sr.w_plus,
                "w_minus": sr.w_minus,
                "method": sr.method,
                "n": sr.n,
            }
    if len(delays) >= 2:
        for s in schemes:
            xs: list[float] = []
            ys: list[float] = []
            for d in delays:
                vs = table.get((s, d))
                if vs is not None:
                    xs += [d] * len(vs)
                    ys += list(vs)
            if len(xs) >= 3:
                sp = spearman(xs, ys)
                out["table6"][s] = {"rho": sp.rho, "p": sp.p, "n": sp.n}
    return out


def control_ideal(table: dict[tuple[str, float], np.ndarray], delays: Sequence[float]) -> dict:
    """The ideal rendering's JND does not depend on the delay label: the Wilcoxon p
    between the first two delays' JNDs (pass: p > 0.05)."""
    from bridge.study.stats import signed_rank

    if len(delays) < 2 or ("ideal", delays[0]) not in table:
        return {}
    a, b = table[("ideal", delays[0])], table[("ideal", delays[-1])]
    sr = signed_rank(a, b)
    med = float(np.median(np.concatenate([a, b]))) / N_PER_MM2
    return {
        "delays_ms": [delays[0], delays[-1]],
        "p": sr.p,
        "w_plus": sr.w_plus,
        "pass": bool(sr.p > 0.05),
        "median_jnd": med,
        "weber_fraction": med * N_PER_MM2 / StaircaseSettings().k_reference,
    }


def control_zero(results: Sequence[ItemResult]) -> dict:
    """Zero difference: P(choose the comparison) against 1/2 (exact binomial test)."""
    from scipy.stats import binomtest

    n = sum(r.n_trials for r in results)
    k = sum(r.chose_comparison for r in results)
    if n == 0:
        return {}
    p = binomtest(k, n, 0.5).pvalue
    half = 1.96 * math.sqrt(0.25 / n)
    return {
        "trials": n,
        "chose_comparison": k,
        "p_hat": k / n,
        "p": float(p),
        "tolerance_95": half,
        "pass": bool(p > 0.05),
    }


def _orderings(an: dict, delays: Sequence[float]) -> dict:
    """What a sweep is read for: which scheme has the lower median JND per delay, the
    Wilcoxon p, and the sign of each scheme's correlation with delay."""
    out: dict = {}
    med = an["medians"]
    for d in delays:
        a, b = med.get(f"mmt-fmu@{d:g}"), med.get(f"adaptive@{d:g}")
        if a and b:
            t5 = an["table5"].get(f"{d:g}", {})
            out[f"{d:g}"] = {
                "lower": "adaptive" if b["median"] < a["median"] else "mmt-fmu",
                "fmu": a["median"],
                "adaptive": b["median"],
                "p": t5.get("p"),
            }
    for s, t in an["table6"].items():
        out[f"rho_{s}"] = t["rho"]
        out[f"p_{s}"] = t["p"]
    return out


def run_experiment(cfg: JndConfig, out: Path) -> dict:
    """Everything: the main grid, the controls and, with `sweeps`, the sensitivity runs;
    writes results.json, results.md, figures (and trials.csv with `series`)."""
    from bridge.sim.pool import map_runs

    items = _grid(cfg, cfg.schemes)
    controls: list[Item] = []
    zero: list[Item] = []
    if cfg.controls:
        controls = _grid(cfg, ["ideal"]) if "ideal" not in cfg.schemes else []
        zero = [
            Item(
                "ideal",
                cfg.delays_ms[0],
                i,
                cfg.seed,
                cfg.presses,
                slave=cfg.slave,
                staircase=cfg.staircase,
                zero_trials=ZERO_TRIALS,
                fmu_rate_N_per_s=cfg.fmu_rate_N_per_s,
            )
            for i in range(cfg.subjects)
        ]
    sweep_items: dict[str, list[Item]] = {}
    if cfg.sweeps:
        for name, kw in (
            ("weber x0.5", {"weber_scale": 0.5}),
            ("weber x2", {"weber_scale": 2.0}),
            ("1 press", {"presses": 1}),
            ("3 presses", {"presses": 3}),
        ):
            sweep_items[name] = _grid(cfg, cfg.schemes, **kw)
    everything = items + controls + zero + [x for v in sweep_items.values() for x in v]
    results = map_runs(
        run_item, everything, jobs=cfg.jobs, desc="staircases", show_bar=cfg.show_bar
    )
    res_main = results[: len(items)]
    pos = len(items)
    res_ctrl = results[pos : pos + len(controls)]
    pos += len(controls)
    res_zero = results[pos : pos + len(zero)]
    pos += len(zero)
    table = jnd_table(res_main + res_ctrl)
    an = analyse(jnd_table(res_main), cfg.schemes, cfg.delays_ms)
    summary: dict = {
        "config": {
            "subjects": cfg.subjects,
            "seed": cfg.seed,
            "delays_ms": list(cfg.delays_ms),
            "schemes": list(cfg.schemes),
            "slave": cfg.slave,
            "presses": cfg.presses,
            "fmu_rate_N_per_s": cfg.fmu_rate_N_per_s,
            "master_rate_hz": JND_MASTER_RATE_HZ,
            "record_rate_hz": JND_RECORD_RATE_HZ,
            "staircase": dataclasses.asdict(cfg.staircase),
            "weber_scale_calibrated": _calibrated_scale(),
        },
        "jnd_n_per_mm2": {
            f"{r}@{d:g}": [float(x) / N_PER_MM2 for x in v] for (r, d), v in table.items()
        },
        **an,
        "paper": {
            "table5": {f"{d:g}": {"p": p, "w_plus": w} for d, (p, w) in PAPER_TABLE5.items()},
            "table6": {s: {"rho": r, "p": p} for s, (r, p) in PAPER_TABLE6.items()},
        },
        "stops": _stops(res_main + res_ctrl),
        "trials_per_staircase": _trial_counts(res_main + res_ctrl),
        "unfinished_explorations": int(sum(r.unfinished for r in results)),
    }
    if cfg.controls:
        ideal_an = analyse(
            {k: v for k, v in table.items() if k[0] == "ideal"}, ["ideal"], cfg.delays_ms
        )
        summary["control_ideal"] = control_ideal(table, cfg.delays_ms)
        summary["control_ideal"]["medians"] = ideal_an["medians"]
        summary["control_zero"] = control_zero(res_zero)
    if cfg.sweeps:
        summary["sweeps"] = {}
        for name, its in sweep_items.items():
            rs = results[pos : pos + len(its)]
            pos += len(its)
            san = analyse(jnd_table(rs), cfg.schemes, cfg.delays_ms)
            summary["sweeps"][name] = {"orderings": _orderings(san, cfg.delays_ms), **san}
    summary["orderings"] = _orderings(an, cfg.delays_ms)
    summary["felt"] = felt_table(cfg)
    fig18 = next((r for r in res_main if r.trials), None)
    if fig18 is not None:
        summary["fig18"] = {
            "rendering": fig18.item.rendering,
            "delay_ms": fig18.item.delay_ms,
            "subject": fig18.item.subject,
            "differences": [t.difference / N_PER_MM2 for t in fig18.trials],
            "reversal": [t.reversal for t in fig18.trials],
            "correct": [t.correct for t in fig18.trials],
            "jnd": fig18.jnd / N_PER_MM2,
        }
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(_finite(summary), indent=1))
    (out / "results.md").write_text(render_markdown(summary))
    if cfg.series:
        write_trials(out / "trials.csv", results)
    if cfg.plots:
        plot_fig18(summary, out / "fig18_staircase.png")
        plot_fig19(summary, out / "fig19_jnd.png")
    return summary


FELT_K_N_PER_MM2 = (0.025, 0.03, 0.05, 0.2, 2.0, 20.0)
"""The objects of the felt-stiffness table: the reference, near-JND comparisons, the
first comparison (2 N/mm^2) and one 10x stiffer."""


def _felt_row(args: tuple[str, float, str, int, float]) -> list[float]:
    rendering, delay, slave, seed, fmu_rate = args
    subject, _ = subject_of(seed, 0)
    item = Item(rendering, delay, 0, seed=seed, slave=slave, fmu_rate_N_per_s=fmu_rate)
    row = []
    for k in FELT_K_N_PER_MM2:
        f, x, _ = _explore(item, subject, k * N_PER_MM2, [(3.0, 0.03), (3.0, 0.03)], 1)
        p = perceive(f, x, Observer(), None, dt=1.0 / item.record_rate_hz)
        row.append(math.exp(p.log_stiffness) if math.isfinite(p.log_stiffness) else math.nan)
    return row


def felt_table(cfg: JndConfig) -> dict:
    """What the observer feels, without noise: the mean felt slope (N/m) of two presses at
    3 N and 30 mm/s by subject 0, per rendering, delay and object. It explains the JNDs:
    a rendering that maps stiffer objects to a smaller felt slope cannot be discriminated
    there, whatever the observer's noise."""
    from bridge.sim.pool import map_runs

    keys = [("ideal", cfg.delays_ms[0])] + [(s, d) for s in cfg.schemes for d in cfg.delays_ms]
    keys = list(dict.fromkeys(keys))
    rows = map_runs(
        _felt_row,
        [(r, d, cfg.slave, cfg.seed, cfg.fmu_rate_N_per_s) for r, d in keys],
        jobs=cfg.jobs,
        show_bar=False,
    )
    return {
        "k_n_per_mm2": list(FELT_K_N_PER_MM2),
        "rows": [
            {"rendering": r, "delay_ms": d, "slopes": row}
            for (r, d), row in zip(keys, rows, strict=True)
        ],
    }


def _stops(results: Sequence[ItemResult]) -> dict[str, int]:
    c: dict[str, int] = {}
    for r in results:
        c[r.stop] = c.get(r.stop, 0) + 1
    return c


def _trial_counts(results: Sequence[ItemResult]) -> dict[str, float]:
    n = [r.n_trials for r in results]
    return {"median": float(np.median(n)), "min": float(min(n)), "max": float(max(n))} if n else {}


def _finite(x: object) -> object:
    """JSON without NaN: None instead."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def write_trials(path: Path, results: Sequence[ItemResult]) -> None:
    """Trial-level detail (only with --series)."""
    import csv

    names = [f.name for f in dataclasses.fields(TrialRecord)]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["rendering", "delay_ms", "subject", "presses", "weber_scale", "zero", *names])
        for r in results:
            it = r.item
            for t in r.trials:
                row = dataclasses.astuple(t)
                w.writerow(
                    [
                        it.rendering,
                        it.delay_ms,
                        it.subject,
                        it.presses,
                        it.weber_scale,
                        int(bool(it.zero_trials)),
                        *row,
                    ]
                )


def _fmt_p(p: float | None) -> str:
    if p is None or not math.isfinite(p):
        return "-"
    return f"{p:.4g}"


def render_markdown(s: dict) -> str:
    """The paper-style tables, with the paper's numbers beside the simulation's."""
    c = s["config"]
    lines = [
        "# Stiffness discrimination (Sec. VI-B) in simulation",
        "",
        f"{c['subjects']} subjects, seed {c['seed']}, delays "
        f"{', '.join(f'{d:g}' for d in c['delays_ms'])} ms, "
        f"schemes {', '.join(c['schemes'])}, slave {c['slave']}, {c['presses']} presses per "
        f"object, master {c['master_rate_hz']:g} Hz"
        + (
            f", mmt-fmu rate {c['fmu_rate_N_per_s']:g} N/s."
            if "mmt-fmu" in c["schemes"] and "fmu_rate_N_per_s" in c
            else "."
        ),
        "",
        "## JND medians and IQR (Fig. 19 analogue), N/mm^2",
        "",
        "| rendering | delay (ms) | median | Q1 | Q3 | n | at cap |",
        "|---|---|---|---|---|---|---|",
    ]
    meds = dict(s["medians"])
    meds.update(s.get("control_ideal", {}).get("medians", {}))
    for m in meds.values():
        lines.append(
            f"| {m['rendering']} | {m['delay_ms']:g} | {m['median']:.4g} | {m['q1']:.4g} | "
            f"{m['q3']:.4g} | {m['n']} | {m['capped']} |"
        )
    lines += [
        "",
        "## Table 5 analogue: Wilcoxon signed-rank, mmt-fmu vs adaptive (x - y = fmu - adaptive)",
        "",
        "| delay (ms) | p (sim) | W+ (sim) | p (paper) | signed-rank (paper) |",
        "|---|---|---|---|---|",
    ]
    for key, t in s["table5"].items():
        pp = s["paper"]["table5"].get(key, {})
        lines.append(
            f"| {key} | {_fmt_p(t['p'])} | {t['w_plus']:g} | {_fmt_p(pp.get('p'))} | "
            f"{pp.get('w_plus', '-')} |"
        )
    lines += [
        "",
        "## Table 6 analogue: Spearman of JND with delay (pooled)",
        "",
        "| scheme | rho (sim) | p (sim) | n | rho (paper) | p (paper) |",
        "|---|---|---|---|---|---|",
    ]
    for sch, t in s["table6"].items():
        pp = s["paper"]["table6"].get(sch, {})
        rho = "-" if t["rho"] is None or not math.isfinite(t["rho"]) else f"{t['rho']:.4f}"
        lines.append(
            f"| {sch} | {rho} | {_fmt_p(t['p'])} | {t['n']} | {pp.get('rho', '-')} | "
            f"{_fmt_p(pp.get('p'))} |"
        )
    ci, cz = s.get("control_ideal"), s.get("control_zero")
    if ci or cz:
        lines += ["", "## Controls", ""]
    if ci and "delays_ms" not in ci:  # its medians only: one delay was run
        lines.append(
            "- ideal rendering: not compared across delays (one delay run; the control "
            "needs two, e.g. --delays 1,100)"
        )
    elif ci:
        lines.append(
            f"- ideal rendering, {ci['delays_ms'][0]:g} vs {ci['delays_ms'][1]:g} ms: Wilcoxon "
            f"p = {_fmt_p(ci['p'])} ({'pass' if ci['pass'] else 'FAIL'}: p > 0.05 wanted); "
            f"median JND {ci['median_jnd']:.4g} N/mm^2 = {100 * ci['weber_fraction']:.1f} % of "
            "the reference (calibration target 23 %, Jones & Hunter 1990)"
        )
    if cz:
        lines.append(
            f"- zero difference: comparison chosen {cz['chose_comparison']}/{cz['trials']} = "
            f"{100 * cz['p_hat']:.1f} % (95 % band 50 +- {100 * cz['tolerance_95']:.1f} %), "
            f"binomial p = {_fmt_p(cz['p'])} ({'pass' if cz['pass'] else 'FAIL'})"
        )
    if "sweeps" in s:
        lines += [
            "",
            "## Sweeps: orderings (lower median JND per delay, Wilcoxon p; Spearman rho)",
            "",
            "| variant | "
            + " | ".join(f"{d:g} ms" for d in c["delays_ms"])
            + " | rho fmu | rho adaptive |",
            "|---|" + "---|" * (len(c["delays_ms"]) + 2),
        ]
        for name, sw in [("default", {"orderings": s["orderings"]}), *s["sweeps"].items()]:
            o = sw["orderings"]
            cells = []
            for d in c["delays_ms"]:
                x = o.get(f"{d:g}")
                cells.append(
                    "-"
                    if not x
                    else f"{x['lower']} ({x['fmu']:.3g} / {x['adaptive']:.3g}, p {_fmt_p(x['p'])})"
                )
            rf, ra = o.get("rho_mmt-fmu"), o.get("rho_adaptive")
            lines.append(
                f"| {name} | "
                + " | ".join(cells)
                + f" | {'-' if rf is None else f'{rf:.3f}'}"
                + f" | {'-' if ra is None else f'{ra:.3f}'} |"
            )
    felt = s.get("felt")
    if felt:
        lines += [
            "",
            "## Felt stiffness (noiseless observer: mean Theil-Sen slope, N/m; subject 0, "
            "2 presses at 3 N, 30 mm/s)",
            "",
            "| rendering | delay (ms) | "
            + " | ".join(f"k_e {k:g}" for k in felt["k_n_per_mm2"])
            + " |",
            "|---|---|" + "---|" * len(felt["k_n_per_mm2"]),
        ]
        for row in felt["rows"]:
            cells = [
                "-" if v is None or not math.isfinite(v) else f"{v:.0f}" for v in row["slopes"]
            ]
            lines.append(
                f"| {row['rendering']} | {row['delay_ms']:g} | " + " | ".join(cells) + " |"
            )
    lines += [
        "",
        f"Staircase stops: {s['stops']}; trials per staircase {s['trials_per_staircase']}; "
        f"unfinished explorations {s['unfinished_explorations']}.",
        "",
    ]
    return "\n".join(lines)


def plot_fig18(s: dict, path: Path) -> None:
    """One staircase's differences, reversals circled, log axis (Fig. 18 analogue)."""
    f18 = s.get("fig18")
    if not f18:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = np.array(f18["differences"])
    rev = np.array(f18["reversal"], dtype=bool)
    ok = np.array(f18["correct"], dtype=bool)
    i = np.arange(1, len(d) + 1)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(i, d, "-", color="0.6", lw=1)
    ax.plot(i[ok], d[ok], "o", ms=4, color="tab:blue", label="correct")
    ax.plot(i[~ok], d[~ok], "x", ms=6, color="tab:red", label="wrong")
    ax.plot(i[rev], d[rev], "o", ms=12, mfc="none", mec="k", ls="none", label="reversal")
    ax.axhline(f18["jnd"], color="k", ls="--", lw=1, label=f"JND {f18['jnd']:.3g}")
    ax.set_yscale("log")
    ax.set_xlabel("trial")
    ax.set_ylabel("stiffness difference (N/mm$^2$)")
    ax.set_title(
        f"{f18['rendering']}, {f18['delay_ms']:g} ms, subject {f18['subject']}", fontsize=10
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_fig19(s: dict, path: Path) -> None:
    """Medians and IQR of the JNDs per rendering and delay (Fig. 19 analogue)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meds = dict(s["medians"])
    meds.update(s.get("control_ideal", {}).get("medians", {}))
    rend = sorted({m["rendering"] for m in meds.values()}, key=lambda r: RENDERINGS.index(r))
    delays = sorted({m["delay_ms"] for m in meds.values()})
    fig, ax = plt.subplots(figsize=(6, 3.5))
    w = 0.8 / max(1, len(rend))
    for j, r in enumerate(rend):
        for k, d in enumerate(delays):
            m = meds.get(f"{r}@{d:g}")
            if not m:
                continue
            x = k + (j - (len(rend) - 1) / 2) * w
            ax.errorbar(
                [x],
                [m["median"]],
                yerr=[[m["median"] - m["q1"]], [m["q3"] - m["median"]]],
                fmt="o",
                capsize=4,
                color=f"C{j}",
                label=r if k == 0 else None,
            )
    ax.set_xticks(range(len(delays)), [f"{d:g} ms" for d in delays])
    ax.set_yscale("log")
    ax.set_ylabel("JND (N/mm$^2$)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
