"""`ammt experiment force-task`: the paper's force-applying experiment (Sec. VI-A)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from bridge.app.cli.common import (
    add_jobs_arg,
    add_output_dir_arg,
    delays_flag,
    integer,
    names_flag,
    output_dir,
)
from bridge.control.params import Scheme
from bridge.wire.config import ConfigError, show

MAX_SUBJECTS = 100_000
SIM_KEYS = ("slave", "operator", "env", "duration_s")
"""The [sim] keys a -c file may set for this experiment (the experiment sets the scheme,
task, delay and seed of each run)."""


def _from_file(path: str) -> dict[str, Any]:
    """The -c file's [sim] (SIM_KEYS), [control], [subject] and [operator] tables, checked
    for their names (the values are checked by the dataclasses)."""
    from bridge.wire.config import load_toml

    doc = load_toml(path)
    allowed = {"sim", "control", "subject", "operator"}
    unknown = set(doc) - allowed
    if unknown:
        raise ConfigError(
            f"{path}: unknown table(s) {', '.join(sorted(unknown))}; allowed: "
            + ", ".join(sorted(allowed))
        )
    for name in allowed:
        if not isinstance(doc.get(name, {}), dict):
            raise ConfigError(f"{path}: {name} = {show(doc[name])}: must be a table")
    sim = dict(doc.get("sim", {}))
    bad = set(sim) - set(SIM_KEYS)
    if bad:
        raise ConfigError(
            f"{path} [sim]: key(s) {', '.join(sorted(bad))} not used by force-task (it sets "
            f"scheme, task, delay and seed per run); allowed: {', '.join(SIM_KEYS)}"
        )
    control = dict(doc.get("control", {}))
    if "scheme" in control:
        raise ConfigError(f"{path} [control]: scheme: set by --schemes, not the file")
    return {
        "sim": sim,
        "control": control,
        "subject": dict(doc.get("subject", {})),
        "operator": dict(doc.get("operator", {})),
    }


def force_task_config(args: argparse.Namespace) -> Any:
    """The `ForceTaskConfig` of the flags and the -c file (flags win); a `ConfigError`
    naming the flag or the file's table on bad input."""
    from bridge.control.params import ControlParams
    from bridge.study.force_task import ForceTaskConfig
    from bridge.wire.config import build

    kw: dict[str, Any] = {}
    where = str(args.config) if args.config else ""
    if args.config:
        doc = _from_file(args.config)
        for k, v in doc["sim"].items():
            kw[k] = v
        if doc["control"]:
            kw["params"] = build(
                ControlParams, {"scheme": "adaptive", **doc["control"]}, f"{where} [control]"
            )
        if doc["subject"]:
            kw["subject_overrides"] = doc["subject"]
        if doc["operator"]:
            kw["operator_params"] = doc["operator"]
    delays = delays_flag(args.delays, "1,25,50,100")
    schemes = names_flag("--schemes", args.schemes, [m.value for m in Scheme], "scheme")
    flags: dict[str, tuple[str, Any]] = {
        "subjects": ("--subjects", args.subjects),
        "seed": ("--seed", args.seed),
        "delays_ms": ("--delays", delays),
        "schemes": ("--schemes", schemes),
        "slave": ("--slave", args.slave),
        "operator": ("--operator", args.operator),
    }
    for key, (_, v) in flags.items():
        if v is not None:
            kw[key] = v
    try:
        return ForceTaskConfig(**kw)
    except (TypeError, ValueError) as e:
        first = str(e)
    # name the culprit: the file alone, then each flag alone
    file_kw = {k: v for k, v in kw.items() if k not in flags or flags[k][1] is None}
    try:
        ForceTaskConfig(**file_kw)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where or 'config'}: {e}", detail=str(e)) from None
    for key, (flag, v) in flags.items():
        if v is None:
            continue
        try:
            ForceTaskConfig(**{**file_kw, key: v})
        except (TypeError, ValueError) as e:
            raise ConfigError(f"argument {flag}: {e}", detail=str(e)) from None
    raise ConfigError(first)


def _command(cfg: Any, config_file: str | None) -> str:
    """The command that reruns `cfg` (shown above the tables in results.md)."""
    parts = [
        "ammt experiment force-task",
        f"--subjects {cfg.subjects}",
        f"--seed {cfg.seed}",
        "--delays " + ",".join(f"{d:g}" for d in cfg.delays_ms),
        "--schemes " + ",".join(cfg.schemes),
        f"--slave {cfg.slave}",
        f"--operator {cfg.operator}",
    ]
    if config_file:
        parts.insert(1, f"-c {config_file}")
    return " ".join(parts)


def cmd_force_task(args: argparse.Namespace) -> int:
    from bridge.study.force_task import run_force_task

    cfg = force_task_config(args)
    n = cfg.subjects * len(cfg.delays_ms) * len(cfg.schemes)
    with output_dir("force-task", args.out, args.force) as out:
        print(
            f"force task: {cfg.subjects} subjects x {len(cfg.delays_ms)} delays x "
            f"{len(cfg.schemes)} schemes = {n} runs, slave {cfg.slave}, operator {cfg.operator}",
            file=sys.stderr,
        )
        res = run_force_task(
            cfg,
            out,
            jobs=args.jobs,
            series=args.series,
            plot=not args.no_plot,
            command=_command(cfg, args.config),
        )
    print(res.markdown)
    print(f"wrote {out}/{', '.join(res.wrote)} ({len(res.rows)} runs)", file=sys.stderr)
    return 0


def add_force_task_parser(esub: argparse._SubParsersAction) -> None:
    """`ammt experiment force-task`."""
    from bridge.study.force_task import FORCE_DELAYS_MS, FORCE_SCHEMES, SLAVES, SUBJECTS

    p = esub.add_parser(
        "force-task",
        help="Sec. VI-A: slide across a box at 4 N, virtual subjects x delays x schemes",
        description="The force-applying experiment of the paper's user study (Sec. VI-A): "
        "each virtual subject slides the slave across the 200 mm box on the quadratic "
        "object of eq. (36) holding 4 N, at each delay with each scheme (the same subject "
        "in every condition). Per run: e_em (eq. 37, master vs the noise-free environment "
        "force) and e_te (eq. 38, environment force vs the 4 N target) over the window "
        "from the slave crossing a marker 10 mm inside the left edge to one 10 mm inside "
        "the right edge while pressing. Then the paper's statistics: Kolmogorov-Smirnov "
        "normality per group, Wilcoxon signed-rank between the schemes per delay "
        "(Tables 1-2), Spearman correlation with delay per scheme (Tables 3-4), and a "
        "Fig. 16-style figure. Writes results.json, results.md and fig16.png into the "
        "output directory and prints the tables; deterministic for a seed, whatever --jobs.",
    )
    add_output_dir_arg(p, "a new runs/force-task-<date>-<time>-<pid>[-n], printed on stderr")
    p.add_argument(
        "-c",
        "--config",
        metavar="FILE",
        help="TOML file: [sim] with slave, operator, env, duration_s; [control] for every "
        "run (not scheme); [subject] fixes those fields of every drawn subject; "
        "[operator] parameters of the operator model. Flags override it (default: none)",
    )
    p.add_argument(
        "--subjects",
        type=integer(1, MAX_SUBJECTS),
        help=f"virtual subjects, seeds seed .. seed+N-1 (default {SUBJECTS}, as the paper)",
    )
    p.add_argument(
        "--seed", type=integer(0, 2**62), help="first virtual subject, an index (default 0)"
    )
    p.add_argument(
        "--delays",
        nargs="+",
        metavar="MS",
        help="one-way delays, ms, comma- or space-separated (default "
        + ",".join(f"{d:g}" for d in FORCE_DELAYS_MS)
        + ", as the paper)",
    )
    p.add_argument(
        "--schemes",
        nargs="+",
        metavar="SCHEME",
        help="schemes, comma- or space-separated; the first is the reference of the "
        f"signed-rank tests (default {','.join(FORCE_SCHEMES)}, as the paper)",
    )
    p.add_argument(
        "--slave",
        choices=list(SLAVES),
        help="ideal: x_s = x_sd and f_e = f_sd, the paper's Sec. VI virtual slave "
        "(default); iiwa: the Sec. V robot with its lag and noisy force sensor",
    )
    p.add_argument(
        "--operator",
        choices=["v2", "v1"],
        help="virtual subject model: v2 (felt-force regulation, motor noise, tremor; "
        "default) or v1 (the earlier operator, for its numbers)",
    )
    add_jobs_arg(p)
    p.add_argument(
        "--series",
        action="store_true",
        help="also write every run's full time series as series/<scheme>_<delay>ms_seed<k>.csv "
        "(about 2.5 MB a run; off by default)",
    )
    p.add_argument("--no-plot", action="store_true", help="skip fig16.png")
    p.set_defaults(func=cmd_force_task)


__all__ = ["add_force_task_parser", "cmd_force_task", "force_task_config"]
