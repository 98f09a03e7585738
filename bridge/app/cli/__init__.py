"""The `ammt` command line.

One module per command group, each adding its commands with `add_parsers(sub)` and holding
their `cmd_*` functions (which import what they need when they run, so `ammt --help` stays
quick): `sim` (sim, experiment), `services` (master, slave, status, link, standins, demo),
`logs` (log, record, replay, report), `devices` (devices check); `common` has what they share.
"""

from __future__ import annotations

import argparse
import errno
import sys

from bridge import __version__
from bridge.app.cli import devices, logs, services, sim
from bridge.app.cli.common import Parser
from bridge.app.cli.devices import cmd_devices
from bridge.app.cli.logs import cmd_log, cmd_record, cmd_replay, cmd_report
from bridge.app.cli.services import cmd_demo, cmd_query, cmd_service, cmd_standins
from bridge.app.cli.sim import SIM_FLAGS, cmd_experiment, cmd_sim
from bridge.wire.config import ConfigError

__all__ = [
    "SIM_FLAGS",
    "build_parser",
    "cmd_demo",
    "cmd_devices",
    "cmd_experiment",
    "cmd_log",
    "cmd_query",
    "cmd_record",
    "cmd_replay",
    "cmd_report",
    "cmd_service",
    "cmd_sim",
    "cmd_standins",
    "main",
]


def build_parser() -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = Parser(
        prog="ammt",
        description="Adaptive model-mediated teleoperation (Kim & Lee, IEEE Access 2021): "
        "master and slave services over Zenoh, a netem-like link shim, MCAP "
        "logs, simulated devices and a deterministic simulator. Start with "
        "`ammt demo`.",
    )
    p.add_argument("--version", action="version", version=f"ammt {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    # the order of `ammt --help`: sim experiment master slave status link log record replay
    # report devices standins demo
    sim.add_parsers(sub)
    services.add_parsers(sub)
    from bridge.app.cli import router  # ammt router

    router.add_parsers(sub)
    logs.add_parsers(sub)
    devices.add_parsers(sub)
    services.add_demo_parsers(sub)
    from bridge.app.cli import certs

    certs.add_parsers(sub)
    from bridge.app.cli import load  # ammt load

    load.add_parsers(sub)
    from bridge.app.cli.examples import add_examples

    add_examples(p)
    return p


def _subparser(p: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.ArgumentParser:
    """The deepest subcommand's parser `args` went through (`ammt experiment contact`: the
    contact parser), whose usage an error prints."""
    while True:
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        name = getattr(args, subs[0].dest, None) if subs else None
        if name is None or name not in subs[0].choices:
            return p
        p = subs[0].choices[name]


INTERMIXED = ("link",)
"""Commands whose positionals may come after their options (`ammt link slave --pair X
delay_ms=100`): parsed again with `parse_intermixed_args`."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """`ammt`'s arguments; an unknown option is an error of the subcommand (its usage, exit
    2), not of `ammt`."""
    argv = list(sys.argv[1:] if argv is None else argv)
    p = build_parser()
    args, extra = p.parse_known_args(argv)
    sp = _subparser(p, args)
    if args.command in INTERMIXED and args.command in argv:
        rest = argv[argv.index(args.command) + 1 :]
        func = args.func
        args = sp.parse_intermixed_args(rest)  # errors (unknown options) from the subparser
        args.command, args.func = sp.prog.split()[-1], func
        return args
    if extra:
        sp.error(f"unrecognized arguments: {' '.join(extra)}")
    return args


OS_ERROR_HINTS = {
    errno.EACCES: "choose a folder you may write to (-o), or change its permissions",
    errno.EPERM: "choose a folder you may write to (-o), or change its permissions",
    errno.EROFS: "the file system is read-only: choose another folder (-o)",
    errno.ENOSPC: "the disk is full: free some space or choose another disk (-o)",
    errno.ENOENT: "check the path",
    errno.EADDRINUSE: "another process has that port: choose another endpoint",
}


def os_error_line(e: OSError) -> str:
    """An OSError in words: the path (or paths), what went wrong, what to do."""
    what = (e.strerror or str(e)).lower()
    where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f is not None)
    hint = OS_ERROR_HINTS.get(e.errno or 0)
    return (f"{where}: " if where else "") + what + (f" ({hint})" if hint else "")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        return int(args.func(args))
    except ConfigError as e:
        print(f"ammt: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a path that cannot be written, a port in use, ...
        print(f"ammt: {os_error_line(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("ammt: interrupted", file=sys.stderr)
        return 130
