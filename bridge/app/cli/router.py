"""`ammt router`: a Zenoh router (a zenoh-python session in router mode) for master, slave
and tools that connect through it instead of to each other."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bridge.app.cli.common import add_security_args, security_overrides
from bridge.net.security import security_table
from bridge.wire.config import ConfigError, build, load_toml, show

if TYPE_CHECKING:
    from bridge.app.cli.common import Subparsers
    from bridge.net.router import RouterConfig
    from bridge.net.transport import TransportConfig

TABLES = ("transport", "router", "security")
"""The tables of a router config; `[security]`: mutual TLS and access control with the
router's certificate (`bridge.net.security`; its pair comes from the certificate)."""


def load_router_config(
    path: str | Path | None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    name: str | None = None,
    security: dict[str, str] | None = None,
) -> tuple[TransportConfig, RouterConfig]:
    """`[transport]` (listen, connect, lease_ms, multicast_scouting; mode is "router") and
    `[router]` (name) of a router config, the flags replacing the file's lists. Every error
    is one `ConfigError` line naming the file, table and key (or the flag)."""
    from bridge.net.router import DEFAULT_LISTEN, RouterConfig
    from bridge.net.transport import TransportConfig

    doc = load_toml(path) if path else {}
    where = str(path) if path else "defaults"
    unknown = sorted(set(doc) - set(TABLES))
    if unknown:
        raise ConfigError(
            f"{where}: unknown table(s) {', '.join(unknown)}; allowed: {', '.join(TABLES)}"
        )
    tables: dict[str, dict[str, Any]] = {}
    for t in TABLES:
        raw = doc.get(t, {})
        if not isinstance(raw, dict):
            raise ConfigError(f"{where}: {t} = {show(raw)}: must be a table")
        tables[t] = dict(raw)
    tr = tables["transport"]
    if tr.setdefault("mode", "router") != "router":
        raise ConfigError(
            f"{where} [transport]: mode = {show(tr['mode'])}: `ammt router` runs a router "
            f'(mode = "router"); a peer or client is `ammt master` / `ammt slave`'
        )
    tr.setdefault("listen", list(DEFAULT_LISTEN))
    flags = {}
    if listen:
        flags["listen"] = ("--listen", list(listen))
    if connect:
        flags["connect"] = ("--connect", list(connect))
    # the file's own errors first, then a flag's, named after the flag
    tc: TransportConfig = build(TransportConfig, tr, f"{where} [transport]", skip=("pair",))
    for key, (flag, value) in flags.items():
        try:
            tc = build(TransportConfig, {**tr, key: value}, f"{where} [transport]", ("pair",))
        except ConfigError as e:
            raise ConfigError(f"argument {flag}: {e.detail}", detail=e.detail) from None
        tr[key] = value
    sec = security_table(doc, security or {}, path, where)
    if sec is not None:
        try:
            tc = dataclasses.replace(tc, security=sec)
        except ValueError as e:
            raise ConfigError(f"{where} [transport]: {e}", detail=str(e)) from None
    rt = tables["router"]
    if name is not None:
        rt["name"] = name
    rc: RouterConfig = build(RouterConfig, rt, f"{where} [router]")
    return tc, rc


def cmd_router(args: argparse.Namespace) -> int:
    from bridge.net.router import ROUTER_ROOT, Router
    from bridge.net.transport import TransportError, listens_everywhere
    from bridge.services.common import setup_logging, stop_on_signals

    tc, rc = load_router_config(
        args.config, args.listen, args.connect, args.name, security_overrides(args)
    )
    log = setup_logging("router", args.verbose)
    stop = stop_on_signals()
    try:
        router = Router(tc, rc)
    except TransportError as e:
        print(f"ammt router: {e}", file=sys.stderr)
        return 1
    with router:
        wide = [ep for ep in tc.listen if listens_everywhere(ep)]
        if wide:
            log.warning("listening on every interface (%s), as configured", ", ".join(wide))
        log.info(
            "ready: router %s listening on %s%s; status on %s/%s/status",
            router.name,
            ", ".join(tc.listen) or "nothing",
            f", connecting to {', '.join(tc.connect)}" if tc.connect else "",
            ROUTER_ROOT,
            router.name,
        )
        router.run(stop)
    log.info("stopped")
    return 0


def add_parsers(sub: Subparsers) -> None:
    """ammt router."""
    p = sub.add_parser(
        "router",
        help="run a Zenoh router for master, slave and tools",
        description="Run a Zenoh router (a zenoh-python session in router mode) until SIGINT "
        "or SIGTERM. Master and slave connect to it with `--mode client --connect "
        'ENDPOINT` ([transport] mode = "client"), the tools with `--connect ENDPOINT`; '
        "routers reach each other through [transport] connect. Config: configs/router.toml "
        "([transport] listen, connect, lease_ms; [router] name); flags replace its lists. "
        "Listens on tcp/127.0.0.1:7447 unless told otherwise. Its status: `ammt status "
        "router`, key ammt/@router/<name>/status. Exit 0 on a clean stop, 1 when it cannot "
        "listen or connect, 2 on a bad config.",
    )
    p.add_argument(
        "-c", "--config", help="TOML config, see configs/router.toml (default: none, built-in)"
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="listen here instead of the config's endpoints (repeatable), e.g. "
        "tcp/192.0.2.1:7447 (default: the config's, else tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="another router to connect to, instead of the config's (repeatable; default: "
        "the config's, else none)",
    )
    p.add_argument("--name", help="the router's name in its status key (default: its Zenoh id)")
    add_security_args(p)
    p.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG (default INFO)")
    p.set_defaults(func=cmd_router)
