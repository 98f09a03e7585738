"""What the command groups of the `ammt` command line share."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from typing import TypeAlias

    # what `ArgumentParser.add_subparsers()` returns; each group adds its commands to it
    Subparsers: TypeAlias = argparse._SubParsersAction[argparse.ArgumentParser]


def default_out(kind: str) -> Path:
    """The default output directory of a run: runs/<kind>-<time>."""
    return Path("runs") / f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}"


def add_zenoh_args(p: argparse.ArgumentParser, connect_help: str) -> None:
    """--connect, --listen and --mode, shared by the services, record and replay."""
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help=connect_help)
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    p.add_argument("--mode", choices=["peer", "client", "router"], help="Zenoh mode")
