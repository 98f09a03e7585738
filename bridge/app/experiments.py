"""The paper's experiments, reproduced in the simulator.

`contact`: Sec. V, Figs. 8-14. The press task (4 N, held) on the quadratic object of
eq. (36) for every scheme at 0, 50 and 250 ms one-way delay; one virtual subject per seed.
The runs are independent (each a pure function of its config and seed), so they go through
`bridge.sim.pool.map_runs`: the results do not depend on the number of worker processes.

A sweep (`SweepAxis`) reruns the whole grid once per value of one free parameter (a
`[control]` field such as the previous MMT's forgetting factor, or a `[subject]` field such
as the hand damping) and tabulates stability and e_em against it: the paper does not give
these values (issue 12), so each conclusion is reported with the range it holds in.
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from bridge.control.params import ControlParams, Scheme
from bridge.sim import SimConfig, simulate
from bridge.sim.output import plot_run, write_csv
from bridge.sim.pool import map_runs
from sim_backends.operators import OPERATORS

CONTACT_DELAYS_MS = (0.0, 50.0, 250.0)

WALL_FIELDS = ("realtime_factor", "wall_time_s")
"""Summary fields that measure this machine, not the run: left out of results.json, so the
file is the same bit for bit whatever the worker count or the load."""

_NOT_SWEPT = {"scheme", "normal"}
"""[control] fields a sweep cannot take: the scheme is a grid axis; the normal a vector."""


def _numeric_fields(cls: type) -> list[str]:
    return [
        f.name
        for f in dataclasses.fields(cls)
        if isinstance(f.default, (int, float)) and not isinstance(f.default, bool)
    ]


def _subject_type(operator: str) -> type:
    """The subject dataclass of an operator model (`sim_backends.operators.OPERATORS`)."""
    return OPERATORS[operator].subject_type


def sweep_keys(operator: str = "v1") -> list[str]:
    """What `--sweep` accepts: the numeric [control] fields by name, the numeric [subject]
    fields of the operator model's subject as subject.<name>."""
    control = [k for k in _numeric_fields(ControlParams) if k not in _NOT_SWEPT]
    # f_sn's default comes from a factory: numeric too
    if "f_sn" not in control:
        control.insert(0, "f_sn")
    return control + [f"subject.{k}" for k in _numeric_fields(_subject_type(operator))]


@dataclasses.dataclass(frozen=True, slots=True)
class SweepAxis:
    """One swept parameter: `key` as `--sweep` names it, and its values in the given order."""

    key: str
    values: tuple[float, ...]

    @property
    def table(self) -> str:
        """ "control" or "subject": where the value goes."""
        return "subject" if self.key.startswith("subject.") else "control"

    @property
    def field(self) -> str:
        return self.key.split(".", 1)[1] if "." in self.key else self.key


def parse_sweep(text: str, operator: str = "v1") -> SweepAxis:
    """`KEY=V1,V2,...` -> SweepAxis; ValueError naming what is wrong (the key, a value).
    subject.<field> must be a field of the operator model's subject."""
    key, sep, rest = text.partition("=")
    key = key.strip()
    if key.startswith("control."):
        key = key.removeprefix("control.")
    if not sep or not key:
        raise ValueError(f"{text!r}: expected KEY=V1,V2,... (e.g. mmt_rls_lambda=0.1,0.99)")
    allowed = sweep_keys(operator)
    if key not in allowed:
        raise ValueError(f"{key!r} cannot be swept; sweepable keys: {', '.join(allowed)}")
    values: list[float] = []
    for v in (x.strip() for x in rest.split(",")):
        if not v:
            continue
        try:
            x = float(v)
        except ValueError:
            raise ValueError(f"{key}={rest}: {v!r} is not a number") from None
        if not math.isfinite(x):
            raise ValueError(f"{key}={rest}: {v!r} is not a finite number")
        if x in values:
            raise ValueError(f"{key}={rest}: {v!r} is given twice")
        values.append(x)
    if not values:
        raise ValueError(f"{key}: no value given (e.g. {key}=1,2)")
    return SweepAxis(key, tuple(values))


def apply_sweep(base: SimConfig, axis: SweepAxis, value: float) -> SimConfig:
    """`base` with the axis's field set to `value`; ValueError (naming the field, the value and
    the allowed range) if the dataclass refuses it."""
    if axis.table == "control":
        params = base.params or ControlParams(scheme=base.scheme)
        changes: dict[str, Any] = {axis.field: value}
        return dataclasses.replace(base, params=dataclasses.replace(params, **changes))
    # validates the value against the ranges of the operator model's subject
    _subject_type(getattr(base, "operator", "v1"))(**{axis.field: value})
    overrides = {**(base.subject_overrides or {}), axis.field: value}
    return dataclasses.replace(base, subject_overrides=overrides)


def _fmt(v: float | None, spec: str = ".3g") -> str:
    return "n/a" if v is None else format(v, spec)


def _median(rs: Sequence[dict], key: str, scale: float = 1.0) -> str:
    vals = [r[key] * scale for r in rs if r[key] is not None]
    return _fmt(statistics.median(vals)) if vals else "n/a"


def contact_table(rows: Sequence[dict]) -> str:
    """One row per run."""
    head = (
        "| scheme | delay (ms) | stable | e_em | e_te | max force jump (N) | "
        "peak E_m (mJ) | final E_m (mJ) | osc. RMS (N) | contact losses | updates |\n"
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    lines = [
        f"| {r['scheme']} | {r['delay_ms']:g} | {'yes' if r['stable'] else '**no**'} | "
        f"{_fmt(r['e_em'])} | {_fmt(r['e_te'])} | {_fmt(r['max_force_jump_N'])} | "
        f"{_fmt(r['peak_energy_J'] * 1e3)} | {_fmt(r['energy_J'] * 1e3)} | "
        f"{_fmt(r['osc_rms_N'])} | {r['contact_losses']} | {r['model_updates']} |"
        for r in rows
    ]
    return head + "\n".join(lines) + "\n"


def _groups(rows: Sequence[dict]) -> dict[tuple[str, float], list[dict]]:
    groups: dict[tuple[str, float], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["scheme"], r["delay_ms"]), []).append(r)
    return groups


def population_table(rows: Sequence[dict]) -> str:
    """One row per scheme and delay over all subjects: stable count and medians."""
    head = (
        "| scheme | delay (ms) | stable | median e_em | median e_te | "
        "median max jump (N) | worst max jump (N) | median final E_m (mJ) |\n"
        "|---|---:|---:|---:|---:|---:|---:|---:|\n"
    )
    lines = []
    for (scheme, d), rs in _groups(rows).items():
        n_ok = sum(r["stable"] for r in rs)
        worst = max(r["max_force_jump_N"] for r in rs)
        lines.append(
            f"| {scheme} | {d:g} | {n_ok}/{len(rs)} | {_median(rs, 'e_em')} | "
            f"{_median(rs, 'e_te')} | {_median(rs, 'max_force_jump_N')} | {_fmt(worst)} | "
            f"{_median(rs, 'energy_J', 1e3)} |"
        )
    return head + "\n".join(lines) + "\n"


def sensitivity_table(rows: Sequence[dict], axis: SweepAxis) -> str:
    """Rows: scheme x delay; columns: the axis's values; cells "stable n/N, median e_em"
    over the subjects run at that value."""
    mine = [r for r in rows if r.get("sweep_key") == axis.key]
    cells: dict[tuple[str, float], dict[float, list[dict]]] = {}
    for r in mine:
        cells.setdefault((r["scheme"], r["delay_ms"]), {}).setdefault(r["sweep_value"], []).append(
            r
        )
    head = (
        f"| scheme | delay (ms) | {' | '.join(f'{axis.key} = {v:g}' for v in axis.values)} |\n"
        "|---|---:|" + "---:|" * len(axis.values) + "\n"
    )
    lines = []
    for (scheme, d), by_value in cells.items():
        out = []
        for v in axis.values:
            rs = by_value.get(v, [])
            n_ok = sum(r["stable"] for r in rs)
            out.append(f"{n_ok}/{len(rs)}, {_median(rs, 'e_em')}" if rs else "n/a")
        lines.append(f"| {scheme} | {d:g} | " + " | ".join(out) + " |")
    return head + "\n".join(lines) + "\n"


@dataclasses.dataclass(frozen=True, slots=True)
class ContactRun:
    """One run of the grid, as it crosses to a worker process."""

    cfg: SimConfig
    name: str
    csv: Path | None = None
    """Write the run's full time series here (`--series`); None: not."""
    png: Path | None = None
    """Write the run's figure here; None: not."""
    sweep: tuple[str, float] | None = None
    """(key, value) of the sweep this run belongs to, recorded in its row."""


def contact_run(run: ContactRun) -> tuple[dict, float]:
    """Simulate one run, write its files; (its summary without the wall-time fields, the
    realtime factor). Module-level: `map_runs` sends it to the workers."""
    r = simulate(run.cfg)
    if run.csv is not None:
        run.csv.parent.mkdir(parents=True, exist_ok=True)
        write_csv(r, run.csv)
    if run.png is not None:
        plot_run(r, run.png)
    s = r.summary()
    rt = s.get("realtime_factor", math.nan)
    for k in WALL_FIELDS:
        s.pop(k, None)
    if run.sweep is not None:
        s["sweep_key"], s["sweep_value"] = run.sweep
    return s, rt


def contact_runs(
    out: Path,
    base: SimConfig,
    delays: Sequence[float],
    schemes: Sequence[Scheme],
    subjects: int,
    plots: bool,
    series: bool,
    sweeps: Sequence[SweepAxis] = (),
) -> list[ContactRun]:
    """The grid in its order: per sweep value (or once without a sweep), per subject, per
    scheme, per delay."""
    points: list[tuple[SimConfig, tuple[str, float] | None, str]] = []
    if sweeps:
        for axis in sweeps:
            for v in axis.values:
                points.append((apply_sweep(base, axis, v), (axis.key, v), f"_{axis.field}={v:g}"))
    else:
        points.append((base, None, ""))
    runs = []
    for cfg0, sweep, suffix in points:
        for seed in range(base.seed, base.seed + subjects):
            for scheme in schemes:
                for d in delays:
                    params = cfg0.params
                    cfg = dataclasses.replace(
                        cfg0,
                        scheme=scheme,
                        task="press",
                        delay_ms=d,
                        seed=seed,
                        duration_s=None,
                        params=dataclasses.replace(params, scheme=scheme) if params else None,
                    )
                    name = f"{scheme.value}_{d:g}ms_seed{seed}{suffix}"
                    runs.append(
                        ContactRun(
                            cfg,
                            name,
                            csv=out / "series" / f"{name}.csv" if series else None,
                            png=out / f"{name}.png" if plots and seed == base.seed else None,
                            sweep=sweep,
                        )
                    )
    return runs


def run_contact(
    out: Path,
    base: SimConfig | None = None,
    delays: Sequence[float] = CONTACT_DELAYS_MS,
    schemes: Sequence[Scheme] = tuple(Scheme),
    subjects: int = 1,
    plots: bool = True,
    progress: Callable[[str], None] | None = None,
    show_bar: bool = True,
    series: bool = False,
    jobs: int | None = None,
    sweeps: Sequence[SweepAxis] = (),
) -> list[dict]:
    """Run the grid for `subjects` seeds starting at base.seed on `jobs` worker processes
    (default every core; 1: in this process), once per value of each sweep axis (none: once).
    Writes results.json (a row per run, in grid order) and results.md (the first subject's
    table and, with more subjects, the population's; with sweeps a sensitivity table per
    axis), a figure per run of the first subject with `plots`, the full series of every run
    as series/<run>.csv only with `series`. A line per finished run to `progress` (default
    stderr, above a tqdm bar of the runs when stderr is a terminal and `show_bar`)."""
    base = base or SimConfig(env="quadratic")
    out.mkdir(parents=True, exist_ok=True)
    runs = contact_runs(out, base, delays, schemes, subjects, plots, series, sweeps)
    total = len(runs)
    if progress is not None:
        say = progress
    elif show_bar and sys.stderr.isatty():
        from tqdm import tqdm

        def say(s: str) -> None:
            tqdm.write(s, file=sys.stderr)  # above the bar map_runs draws

    else:

        def say(s: str) -> None:
            print(s, file=sys.stderr, flush=True)

    done = 0

    def report(i: int, res: tuple[dict, float]) -> None:
        nonlocal done
        done += 1
        s, rt = res
        say(
            f"[{done}/{total}] {runs[i].name}: {'stable' if s['stable'] else 'UNSTABLE'}, "
            f"max jump {s['max_force_jump_N']:.3g} N, e_em {_fmt(s['e_em'])}, "
            f"{rt:.0f}x real time"
        )

    t0 = time.perf_counter()
    results = map_runs(
        contact_run, runs, jobs=jobs, desc="contact", show_bar=show_bar, on_result=report
    )
    rows = [s for s, _ in results]
    say(f"{total} runs in {time.perf_counter() - t0:.1f} s")
    (out / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
    (out / "results.md").write_text(contact_markdown(rows, base, subjects, sweeps))
    return rows


def contact_markdown(
    rows: Sequence[dict], base: SimConfig, subjects: int, sweeps: Sequence[SweepAxis] = ()
) -> str:
    """results.md: the tables of `run_contact`."""
    title = f"# Contact experiment (Sec. V), {base.env_name} object\n\n"
    seeds = f"seeds {base.seed} to {base.seed + subjects - 1}"
    if not sweeps:
        first = [r for r in rows if r["seed"] == base.seed]
        text = title + f"## Subject seed {base.seed}\n\n" + contact_table(first)
        if subjects > 1:
            text += f"\n## {subjects} virtual subjects ({seeds})\n\n" + population_table(rows)
        return text
    text = title
    plural = "s" if subjects > 1 else ""
    for axis in sweeps:
        text += (
            f"## Sensitivity to {axis.key} ({subjects} virtual subject{plural}, {seeds})\n\n"
            "Each cell: stable runs / runs, median e_em.\n\n" + sensitivity_table(rows, axis)
        )
        for v in axis.values:
            rs = [r for r in rows if r.get("sweep_key") == axis.key and r["sweep_value"] == v]
            text += f"\n### {axis.key} = {v:g}\n\n" + population_table(rs)
        text += "\n"
    return text
