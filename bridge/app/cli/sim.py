"""`ammt sim` and `ammt experiment`: the lockstep simulator from the command line."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from bridge.app.cli.common import (
    add_jobs_arg,
    add_output_dir_arg,
    check_flags,
    comma_list,
    finite_float,
    integer,
    output_dir,
)
from bridge.control.params import ControlParams, Scheme
from bridge.control.tasks import TASKS
from bridge.sim import SimConfig, simulate
from bridge.sim.output import plot_run, write_csv, write_summary
from bridge.wire.config import ConfigError, build, load_toml, show
from sim_backends.drivers import SLAVES
from sim_backends.environments import ENVIRONMENTS
from sim_backends.operators import OPERATORS

if TYPE_CHECKING:
    from bridge.app.cli.common import Subparsers
    from bridge.app.experiments import SweepAxis


def _sim_config(args: argparse.Namespace, flags: dict[str, str]) -> SimConfig:
    """SimConfig from the optional TOML file (-c) with the given flags overriding [sim]."""
    table: dict = {}
    control: dict = {}
    subject: dict = {}
    if args.config:
        doc = load_toml(args.config)
        unknown = set(doc) - {"sim", "control", "subject"}
        if unknown:
            raise ConfigError(
                f"{args.config}: unknown table(s) {', '.join(sorted(unknown))}; "
                "allowed: sim, control, subject"
            )
        for name in ("sim", "control", "subject"):
            if not isinstance(doc.get(name, {}), dict):
                raise ConfigError(f"{args.config}: {name} = {show(doc[name])}: must be a table")
        table = dict(doc.get("sim", {}))
        control = dict(doc.get("control", {}))
        subject = dict(doc.get("subject", {}))
    for key, flag in flags.items():
        v = getattr(args, flag, None)
        if v is not None:
            table[key] = v
    where = str(args.config or "options")
    params = build(
        ControlParams, {"scheme": table.get("scheme", "adaptive"), **control}, f"{where} [control]"
    )
    sim = build(
        SimConfig,
        table,
        f"{where} [sim]",
        skip=("params", "subject", "subject_overrides", "environment"),
    )
    sim.params = params
    if subject:
        # validates names, types, values against the chosen operator's subject fields
        build(OPERATORS[sim.operator].subject_type, subject, f"{where} [subject]")
        sim.subject_overrides = subject
    return sim


"""`ammt experiment contact --jobs`: at most this many worker processes."""

MAX_SUBJECTS = 100_000
"""`ammt experiment contact --subjects`: at most this many virtual subjects."""

SIM_FLAGS = {
    "scheme": "scheme",
    "task": "task",
    "env": "env",
    "delay_ms": "delay_ms",
    "duration_s": "duration",
    "seed": "seed",
    "slave": "slave",
    "operator": "operator",
}


def sim_config(args: argparse.Namespace, flags: dict[str, str]) -> SimConfig:
    """`_sim_config`, an error caused by a flag naming the flag (`check_flags`)."""
    return check_flags(
        lambda ns: _sim_config(ns, flags),
        args,
        {dest: "--" + dest.replace("_", "-") for dest in flags.values()},
    )


class _SimBar:
    """A tqdm bar of simulated seconds on stderr (`enabled`, else nothing)."""

    def __init__(self, total_s: float, enabled: bool) -> None:
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(
                total=total_s,
                desc="sim",
                file=sys.stderr,
                bar_format="{desc}: {bar}| {n:.0f}/{total:.0f} simulated s [{elapsed}]",
                leave=False,
                delay=2,
            )

    def at(self, t_s: float) -> None:
        if self.bar is not None:
            self.bar.update(min(t_s, self.bar.total) - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def cmd_sim(args: argparse.Namespace) -> int:
    cfg = sim_config(args, SIM_FLAGS)
    with output_dir("sim", args.out, args.force) as out:
        if not args.json:
            print(
                f"simulating {cfg.scheme.value} / {cfg.task} / {cfg.env}, "
                f"{cfg.delay_ms:g} ms one way, {cfg.duration_s:g} s, seed {cfg.seed} ...",
                file=sys.stderr,
            )
        log_path = None if args.no_log else Path(args.log) if args.log else out / "run.mcap"
        # a bar of simulated seconds, on a terminal only and after 2 s (a short run shows none)
        bar = _SimBar(cfg.duration_s or 0.0, enabled=sys.stderr.isatty())
        try:
            result = simulate(cfg, log_path=log_path, progress=bar.at)
        except BaseException:
            if log_path is not None and log_path.is_file() and log_path.stat().st_size == 0:
                log_path.unlink()
            raise
        finally:
            bar.close()
        write_csv(result, out / "series.csv")
        write_summary(result, out / "summary.json")
        wrote = ["series.csv", "summary.json"]
        if not args.no_plot:
            try:
                plot_run(result, out / "figure.png")
                wrote.append("figure.png")
            except ImportError:  # matplotlib is a dependency; a broken install, then
                print(
                    "ammt: matplotlib cannot be imported, no figure written "
                    "(pip install matplotlib)",
                    file=sys.stderr,
                )
    summary = {**result.summary(), "output": str(out)}
    if log_path is not None:
        summary["log"] = str(log_path)
    if args.json:
        print(json.dumps(summary))
    else:
        for k, v in summary.items():
            print(f"  {k:22s} {v}")
        print(
            f"wrote {out}/{', '.join(wrote)}" + (f", {log_path}" if log_path else ""),
            file=sys.stderr,
        )
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from bridge.app.experiments import CONTACT_DELAYS_MS, run_contact

    delays: tuple[float, ...] = CONTACT_DELAYS_MS
    if args.delays:
        given = comma_list(args.delays) or []
        try:
            delays = tuple(float(x) for x in given)
        except ValueError:
            raise ConfigError(
                f"argument --delays: {' '.join(args.delays)!r}: expected numbers like 0,50,250 "
                "or 0 50 250"
            ) from None
        if not delays:
            raise ConfigError("argument --delays: no delay given")
    if args.subjects < 1:
        raise ConfigError(f"argument --subjects: {args.subjects}: must be at least 1")
    base = sim_config(
        args, {k: k for k in ("env", "seed", "slave", "operator") if hasattr(args, k)}
    )
    # every run's config is checked before the first run: each delay, the last seed
    for d in delays:
        try:
            dataclasses.replace(base, delay_ms=d, duration_s=None)
        except ValueError as e:
            raise ConfigError(f"argument --delays: {e}", detail=str(e)) from None
    try:
        dataclasses.replace(base, seed=base.seed + args.subjects - 1, duration_s=None)
    except ValueError as e:
        raise ConfigError(
            f"argument --subjects: seeds {base.seed} to {base.seed + args.subjects - 1}: {e}"
        ) from None
    schemes = tuple(Scheme)
    names = comma_list(args.schemes)
    if names is not None:
        bad = [x for x in names if x not in {m.value for m in Scheme}]
        if bad:
            raise ConfigError(
                f"argument --schemes: unknown {', '.join(bad)}; allowed: "
                + ", ".join(m.value for m in Scheme)
            )
        schemes = tuple(Scheme(x) for x in names)
    if names == []:
        raise ConfigError("argument --schemes: no scheme given")
    sweeps = _sweeps(args.sweep or [], base)
    with output_dir("contact", args.out, args.force) as out:
        rows = run_contact(
            out,
            base,
            delays=delays,
            schemes=schemes,
            subjects=args.subjects,
            plots=not args.no_plot,
            series=args.series,
            jobs=args.jobs,
            sweeps=sweeps,
        )
    print((out / "results.md").read_text())
    wrote = "results.md, results.json" + (", series/*.csv" if args.series else "")
    print(f"wrote {out}/{wrote} ({len(rows)} runs)", file=sys.stderr)
    return 0


def _sweeps(texts: list[str], base: SimConfig) -> list[SweepAxis]:
    """The --sweep options, each parsed and every value checked against `base` before the
    first run (a bad one is a ConfigError naming the option, the key and the value)."""
    from bridge.app.experiments import apply_sweep, parse_sweep

    axes: list[SweepAxis] = []
    for text in texts:
        try:
            axis = parse_sweep(text, getattr(base, "operator", "v1"))
        except ValueError as e:
            raise ConfigError(f"argument --sweep: {e}", detail=str(e)) from None
        if any(a.key == axis.key for a in axes):
            raise ConfigError(f"argument --sweep: {axis.key} is swept twice; give it once")
        for v in axis.values:
            try:
                apply_sweep(base, axis, v)
            except ValueError as e:
                raise ConfigError(f"argument --sweep {axis.key}: {e}", detail=str(e)) from None
        axes.append(axis)
    return axes


def add_slave_operator_flags(p: argparse.ArgumentParser) -> None:
    """--slave and --operator (`ammt sim` and the experiments)."""
    p.add_argument(
        "--slave",
        choices=list(SLAVES),
        help="iiwa: the 30 ms-lag robot, noisy tared sensor, force controller (Sec. V); "
        "ideal: the paper's Sec. VI virtual slave, x_s = x_sd and f_e = f_sd (default iiwa)",
    )
    p.add_argument(
        "--operator",
        choices=list(OPERATORS),
        help="virtual operator model: v1, visual force regulation (issue 2); v2, felt-force "
        "regulation with a visual supervisory loop, motor noise, tremor, coupled hand "
        "impedance (default v1)",
    )


def add_parsers(sub: Subparsers) -> None:
    """ammt sim, ammt experiment contact."""
    s = sub.add_parser(
        "sim",
        help="simulate one teleoperation session in virtual time",
        description="Run one session in the lockstep simulator (master 4 kHz, slave 450 Hz, "
        "a constant one-way delay each direction) and write series.csv, "
        "summary.json and figure.png (panels like the paper's Figs. 8-14) into "
        "--out. The same seed gives the same result, bit for bit.",
    )
    s.add_argument(
        "-c",
        "--config",
        help="TOML file with [sim], [control], [subject] tables "
        "(see configs/sim.toml); flags override it (default: none, the built-in defaults)",
    )
    s.add_argument(
        "--scheme",
        choices=[m.value for m in Scheme],
        help="adaptive: the paper's method; mmt: previous MMT (fixed reference, "
        "RLS); mmt-fmu: with force-update limit; direct: force reflection "
        "(default adaptive)",
    )
    s.add_argument(
        "--task",
        choices=list(TASKS),
        help="press: 4 N held 5 s (Sec. V); slide: "
        "across a 200 mm box at 4 N (Sec. VI-A) (default press)",
    )
    s.add_argument(
        "--env", choices=list(ENVIRONMENTS), help="the object (default quadratic, eq. (36))"
    )
    s.add_argument(
        "--delay-ms",
        dest="delay_ms",
        type=finite_float(of="ms"),
        help="one-way delay in each direction, ms, 0 to 10000 (default 50)",
    )
    s.add_argument(
        "--duration",
        type=finite_float(of="seconds"),
        help="virtual time to simulate, seconds, up to 1e5 (default: press 14, slide 18)",
    )
    s.add_argument(
        "--seed", type=integer(), help="virtual subject and sensor noise, >= 0 (default 0)"
    )
    add_slave_operator_flags(s)
    add_output_dir_arg(
        s, 'a new runs/sim-<date>-<time>-<pid>[-n], printed on stderr and in the JSON as "output"'
    )
    s.add_argument(
        "--json",
        action="store_true",
        help="print the summary as one JSON object on stdout, nothing else",
    )
    s.add_argument("--no-plot", action="store_true", help="skip figure.png")
    s.add_argument("--log", help="MCAP log of every exchange (default <out>/run.mcap)")
    s.add_argument("--no-log", action="store_true", help="do not write the MCAP log")
    s.set_defaults(func=cmd_sim)

    e = sub.add_parser(
        "experiment",
        help="reproduce one of the paper's experiments",
        description="Reproduce an experiment of the paper in the simulator.",
    )
    esub = e.add_subparsers(dest="experiment", metavar="NAME", required=True)
    c = esub.add_parser(
        "contact",
        help="Sec. V: every scheme at 0, 50, 250 ms on the quadratic object",
        description="The contact experiment of Sec. V: press to 4 N and hold, for the four "
        "schemes at 0, 50 and 250 ms one-way delay on the quadratic object, on every core. "
        "Writes results.md (the tables), results.json (a row per run) and a figure per run of "
        "the first subject; the runs' time series only with --series. Deterministic for a "
        "seed, whatever --jobs.",
    )
    add_output_dir_arg(c, "a new runs/contact-<date>-<time>-<pid>[-n], printed on stderr")
    c.add_argument(
        "-c",
        "--config",
        help="TOML file: [control] and [subject] apply to every "
        "run ([subject] keys fix those fields of every drawn subject; default: none)",
    )
    c.add_argument("--seed", type=integer(), help="first virtual subject, an index (default 0)")
    c.add_argument(
        "--subjects",
        type=integer(1, MAX_SUBJECTS),
        default=1,
        help="virtual subjects (seeds seed .. seed+N-1); with N > 1 the table "
        "counts stable runs and gives medians (default 1)",
    )
    c.add_argument("--env", choices=list(ENVIRONMENTS), help="the object (default quadratic)")
    add_slave_operator_flags(c)
    c.add_argument(
        "--delays",
        nargs="+",
        metavar="MS",
        help="one-way delays, ms, comma- or space-separated (--delays 0,50 or --delays 0 50; "
        "default 0,50,250)",
    )
    c.add_argument(
        "--schemes",
        nargs="+",
        metavar="SCHEME",
        help="schemes to run, comma- or space-separated (--schemes adaptive,mmt or "
        "--schemes adaptive mmt; default: all four): " + ", ".join(m.value for m in Scheme),
    )
    add_jobs_arg(c)
    c.add_argument(
        "--series",
        action="store_true",
        help="also write every run's full time series as series/<scheme>_<delay>ms_seed<k>.csv "
        "(about 1.5 MB a run; off by default)",
    )
    c.add_argument(
        "--sweep",
        action="append",
        metavar="KEY=V1,V2,...",
        help="rerun the grid once per value of KEY and write a sensitivity table (rows: scheme "
        "x delay, columns: the values, cells: stable n/N, median e_em); KEY is a numeric "
        "[control] field (mmt_rls_lambda, fmu_rate_N_per_s, ...) or subject.<field> "
        "(subject.hand_damping, ...). Repeatable: each KEY is swept alone from the config "
        "(default: no sweep)",
    )
    c.add_argument("--no-plot", action="store_true", help="skip the figures")
    c.set_defaults(func=cmd_experiment)

    from bridge.app.cli.study import add_experiment_parsers

    add_experiment_parsers(esub)
