"""`ammt devices check`: open the devices a master or slave config names."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from bridge.wire.config import ConfigError, build, load_toml, show

if TYPE_CHECKING:
    from bridge.app.cli.common import Subparsers


def cmd_devices(args: argparse.Namespace) -> int:
    from bridge.app.check import check
    from bridge.services.config import SimWorldConfig

    doc = load_toml(args.config)
    for name in ("device", "robot", "sensor", "sim"):
        if name in doc and not isinstance(doc[name], dict):
            raise ConfigError(f"{args.config}: {name} = {show(doc[name])}: must be a table")
    if "sim" in doc:  # the simulated drivers' task, object and seed
        build(SimWorldConfig, doc["sim"], f"{args.config} [sim]")
    try:
        results = check(doc)
    except ValueError as e:
        raise ConfigError(f"{args.config}: {e}") from None
    for kind, driver, ok, msg in results:
        print(f"{kind:7s} {driver:15s} {'ok  ' if ok else 'FAIL'} {msg}")
    return 0 if all(ok for _, _, ok, _ in results) else 1


def add_parsers(sub: Subparsers) -> None:
    """ammt devices check."""
    dv = sub.add_parser(
        "devices",
        help="check the devices a config names",
        description="Work with the devices of a master or slave config.",
    )
    dsub = dv.add_subparsers(dest="devices_command", metavar="COMMAND", required=True)
    dc = dsub.add_parser(
        "check",
        help="open each configured device and report",
        description="Open each device of the config's [device], [robot] and "
        "[sensor] tables and print what it found (type, rate, "
        "status) or one line on what is wrong. Exit 0 when all "
        "are fine, 1 otherwise.",
    )
    dc.add_argument("-c", "--config", required=True, help="the TOML config whose devices to check")
    dc.set_defaults(func=cmd_devices)
