"""`ammt experiment jnd`: the stiffness-discrimination staircase of Sec. VI-B in simulation
(`bridge.study.jnd`)."""

from __future__ import annotations

import argparse
import sys

from bridge.app.cli.common import (
    add_jobs_arg,
    add_output_dir_arg,
    check_flags,
    delays_flag,
    finite_float,
    integer,
    names_flag,
    output_dir,
)
from bridge.wire.config import ConfigError

MAX_SUBJECTS = 1000


def cmd_jnd(args: argparse.Namespace) -> int:
    from bridge.study.jnd import DELAYS_MS, RENDERINGS, SCHEMES, JndConfig, run_experiment

    delays = delays_flag(args.delays, "1,100") or DELAYS_MS
    schemes = names_flag("--schemes", args.schemes, RENDERINGS, "scheme") or SCHEMES
    from bridge.study.staircase import StaircaseSettings
    from bridge.wire.units import N_PER_MM2

    def load(ns: argparse.Namespace) -> JndConfig:
        try:
            staircase = StaircaseSettings(
                first_difference=ns.first_difference * N_PER_MM2
                if ns.first_difference is not None
                else StaircaseSettings().first_difference
            )
            return JndConfig(
                subjects=ns.subjects,
                seed=ns.seed,
                delays_ms=delays,
                schemes=schemes,
                slave=ns.slave,
                presses=ns.presses,
                sweeps=ns.sweeps,
                series=ns.series,
                plots=not ns.no_plot,
                jobs=ns.jobs,
                staircase=staircase,
                **({} if ns.fmu_rate is None else {"fmu_rate_N_per_s": ns.fmu_rate}),
            )
        except ValueError as e:
            raise ConfigError(f"ammt experiment jnd: {e}", detail=str(e)) from None

    # --fmu-rate's range is ControlParams's: the error names the flag that broke it
    cfg = check_flags(load, args, {"fmu_rate": "--fmu-rate"})
    with output_dir("jnd", args.out, args.force) as out:
        run_experiment(cfg, out)
    print((out / "results.md").read_text())
    print(f"wrote {out}/results.md, results.json", file=sys.stderr)
    return 0


def add_jnd_parser(esub: argparse._SubParsersAction) -> None:
    """`ammt experiment jnd`."""
    j = esub.add_parser(
        "jnd",
        help="Sec. VI-B: stiffness JND by the weighted 1-up/4-down staircase",
        description="The stiffness-discrimination experiment of Sec. VI-B: one staircase "
        "per virtual subject, delay and scheme on two eq. (36) objects per trial; with the "
        "controls (ideal rendering at each delay, zero difference). Writes results.md, "
        "results.json, fig18_staircase.png and fig19_jnd.png; prints the tables.",
    )
    add_output_dir_arg(j, "a new runs/jnd-<date>-<time>-<pid>[-n], printed on stderr")
    j.add_argument(
        "--subjects",
        type=integer(1, MAX_SUBJECTS),
        default=21,
        help="virtual subjects (default 21, as the paper)",
    )
    j.add_argument(
        "--seed", type=integer(0, 2**62), default=0, help="first seed, an index (default 0)"
    )
    j.add_argument(
        "--delays",
        nargs="+",
        metavar="MS",
        help="one-way delays, ms, comma- or space-separated (default 1,100)",
    )
    j.add_argument(
        "--schemes",
        nargs="+",
        metavar="SCHEME",
        help="mmt-fmu, adaptive (default both); ideal: the master renders the object itself",
    )
    j.add_argument(
        "--slave",
        choices=("ideal", "iiwa"),
        default="ideal",
        help="ideal: x_s = x_sd, f_e = f_sd as in the paper's CHAI3D study (default); "
        "iiwa: the robot model of Sec. V",
    )
    j.add_argument(
        "--presses", type=integer(1, 10), default=2, help="presses per object (default 2)"
    )
    add_jobs_arg(j)
    j.add_argument(
        "--first-difference",
        dest="first_difference",
        type=finite_float(0.0, 100.0, lo_open=True, of="N/mm^2"),
        metavar="N_PER_MM2",
        help="the staircase's first stiffness difference, N/mm^2 (default 1.975, the paper's; "
        "at most the 100 N/mm^2 cap)",
    )
    j.add_argument(
        "--fmu-rate",
        dest="fmu_rate",
        type=finite_float(of="N/s"),  # the range: ControlParams's, through JndConfig
        metavar="N_PER_S",
        help="mmt-fmu's force-update rate: how fast its rendered force follows a model "
        "update, N/s (default 10, the [control] fmu_rate_N_per_s of `ammt sim`)",
    )
    j.add_argument("--series", action="store_true", help="also write trials.csv (every trial)")
    j.add_argument(
        "--sweeps",
        action="store_true",
        help="also run the sensitivity sweeps: Weber fractions x0.5 / x2, 1 and 3 presses",
    )
    j.add_argument("--no-plot", action="store_true", help="skip the figures")
    j.set_defaults(func=cmd_jnd)
