"""`ammt certs init`: a CA and a certificate per role for mutual TLS (docs/security.md)."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from bridge.wire.config import ConfigError

if TYPE_CHECKING:
    from bridge.app.cli.common import Subparsers

ROLE_HELP = {
    "master": "the master service",
    "slave": "the slave service",
    "router": 'a Zenoh router between them (`mode = "router"`)',
    "operator": "ammt status / link / record (may change link settings)",
    "monitor": "ammt status / record (reads only)",
}


def _days(text: str) -> int:
    from bridge.net.certs import MAX_DAYS

    try:
        days = int(text)
    except ValueError:
        raise ConfigError(f"--days {text!r}: must be a whole number of days") from None
    if not 1 <= days <= MAX_DAYS:
        raise ConfigError(f"--days {days}: must be in [1, {MAX_DAYS}]")
    return days


def cmd_certs_init(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from bridge.net.certs import DEFAULT_HOSTS, ROLES, CertError, cert_files, init_certs

    days = _days(args.days)
    hosts = args.host or list(DEFAULT_HOSTS)
    try:
        written = init_certs(args.out, args.pair, hosts=hosts, days=days, force=args.force)
    except CertError as e:
        raise ConfigError(str(e)) from None
    out = Path(args.out).resolve()
    print(f"wrote a CA and certificates for pair {args.pair!r} to {out} (valid {days} days):")
    for p in written:
        mode = "  (private: mode 0600)" if p.suffix == ".key" else ""
        print(f"  {p.name}{mode}")
    print(f"hosts in every certificate: {', '.join(hosts)}")
    print(
        "Keep ca.key offline: it makes new certificates. Copy ca.pem and each role's .pem "
        "and .key to the host that runs it, then put its table into that config:"
    )
    for role in ROLES:
        cert, key = cert_files(out, role)
        print()
        print(f"# {role}: {ROLE_HELP[role]}")
        print("[security]")
        # a JSON string is a TOML basic string (quotes and backslashes escaped)
        print(f"ca = {json.dumps(str(out / 'ca.pem'))}")
        print(f"cert = {json.dumps(str(cert))}")
        print(f"key = {json.dumps(str(key))}")
        if role in ("operator", "monitor"):
            print(
                f"# the tools take no config: --tls-ca {out / 'ca.pem'} --tls-cert {cert} "
                f"--tls-key {key}"
            )
    print()
    print(
        f"Endpoints must then be tls/HOST:PORT with HOST one of the hosts above; "
        f"certificates of pair {args.pair!r} are refused by any other pair's rules."
    )
    return 0


def add_parsers(sub: Subparsers) -> None:
    """ammt certs init."""
    c = sub.add_parser(
        "certs",
        help="make certificates for mutual TLS",
        description="Certificates for mutual TLS and Zenoh access control (docs/security.md).",
    )
    csub = c.add_subparsers(dest="certs_command", metavar="COMMAND", required=True)
    ci = csub.add_parser(
        "init",
        help="make a CA and a certificate per role",
        description="Make a CA (ca.pem, ca.key) and, signed by it, a key and certificate "
        "for each role (master, slave, router, operator, monitor) with common name "
        "<role>.<pair>.ammt and a subject alternative name per --host. Print the "
        "[security] table of each role's config. Refuses to overwrite files without "
        "--force.",
    )
    ci.add_argument(
        "-o",
        "--output",
        "--out",
        dest="out",
        required=True,
        metavar="DIR",
        help="directory to write to (no default: it holds private keys); --out is an alias",
    )
    ci.add_argument("--pair", default="demo", help="pair name (default demo)")
    ci.add_argument(
        "--host",
        action="append",
        metavar="HOST",
        help="an IP address or DNS name the services are reached at (repeatable; "
        "default 127.0.0.1 and localhost)",
    )
    ci.add_argument("--days", default="365", metavar="N", help="validity in days (default 365)")
    ci.add_argument("--force", action="store_true", help="overwrite existing files")
    ci.set_defaults(func=cmd_certs_init)
