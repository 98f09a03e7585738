"""Mutual TLS and access control for a pair's Zenoh network (the `[security]` table).

With security on, every link is TLS with mutual authentication: each side proves its
identity with a certificate signed by the deployment's CA (`bridge.net.certs`), and each
Zenoh session filters the messages on each of its links by the remote certificate's common
name (`<role>.<pair>.ammt`) with one table of rules, `RULES`, default deny. docs/security.md
explains the design and the measurements behind it.

`apply_security(conf, sec, pair, listen, connect)` is the one call that puts all of it into
a `zenoh.Config`; with `SecurityConfig()` (all paths "") it changes nothing.
"""

from __future__ import annotations

import datetime as dt
import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import zenoh

from bridge.net.certs import (
    ROLES,
    CertError,
    cert_common_name,
    check_cert,
    common_name,
    key_matches_cert,
    load_cert,
    parse_common_name,
)
from bridge.wire.auth import key_file_is_private
from bridge.wire.config import ConfigError, build, show

FORWARDER = "router"
"""The role whose links carry other roles' messages: allowed as a sender and as a receiver
of every rule (it enforces the same table on its own links)."""
SECURE_PROTOCOLS = ("tls",)

ALL = ROLES
ROUTER_STATUS = "ammt/@router/*/status"
"""The routers' own status (bridge.net.router, `ammt status router`): outside every pair's
keys, `@router` is a verbatim chunk that no `ammt/<pair>/...` rule matches."""


class Rule(NamedTuple):
    """One kind of traffic: who may send which messages on which keys, and who may receive
    them. `{root}` in a key is ammt/<pair>. A rule matches a message only when one of its
    keys *includes* the message's key: a subscriber on ammt/<pair>/** needs a rule on
    ammt/<pair>/**, a query on ammt/<pair>/*/status one on ammt/<pair>/*/status."""

    id: str
    messages: tuple[str, ...]
    keys: tuple[str, ...]
    senders: tuple[str, ...]
    receivers: tuple[str, ...]


# The one table. Each row becomes an ingress rule for its senders (what a session accepts
# on a link whose remote certificate is a sender's) and an egress rule for its receivers
# (what it sends on a link to a receiver). The forwarder is added to both sides of every
# row. Everything else is denied.
RULES: tuple[Rule, ...] = (
    # control data: only the master commands, only the slave reports; both recordable
    Rule("m2s", ("put",), ("{root}/m2s/**",), ("master",), ("slave", "operator", "monitor")),
    Rule("s2m", ("put",), ("{root}/s2m/**",), ("slave",), ("master", "operator", "monitor")),
    # who may subscribe to what (a subscription is declared towards the publishers)
    Rule("sub-m2s", ("declare_subscriber",), ("{root}/m2s/**",), ("slave",), ALL),
    Rule("sub-s2m", ("declare_subscriber",), ("{root}/s2m/**",), ("master",), ALL),
    Rule("sub-record", ("declare_subscriber",), ("{root}/**",), ("operator", "monitor"), ALL),
    # the queryables master and slave declare, known to everyone so queries can be routed
    Rule(
        "qbl-master",
        ("declare_queryable",),
        ("{root}/master/status", "{root}/master/link"),
        ("master",),
        ALL,
    ),
    Rule(
        "qbl-slave",
        ("declare_queryable",),
        ("{root}/slave/status", "{root}/slave/link", "{root}/slave/pair"),
        ("slave",),
        ALL,
    ),
    # the pairing handshake: the master asks, the slave answers
    Rule("pair-query", ("query",), ("{root}/slave/pair",), ("master",), ("slave",)),
    Rule("pair-reply", ("reply",), ("{root}/slave/pair",), ("slave",), ("master",)),
    # link settings (a query may change them): the operator only
    Rule("link-query", ("query",), ("{root}/*/link",), ("operator",), ("master", "slave")),
    Rule("link-reply", ("reply",), ("{root}/*/link",), ("master", "slave"), ("operator",)),
    # status: operator and monitor
    Rule(
        "status-query",
        ("query",),
        ("{root}/*/status",),
        ("operator", "monitor"),
        ("master", "slave"),
    ),
    Rule(
        "status-reply",
        ("reply",),
        ("{root}/*/status",),
        ("master", "slave"),
        ("operator", "monitor"),
    ),
    Rule("router-status-query", ("query",), (ROUTER_STATUS,), ("operator", "monitor"), ()),
    Rule("router-status-reply", ("reply",), (ROUTER_STATUS,), (), ("operator", "monitor")),
    # liveliness: master and slave hold their own token; everyone may ask and watch
    Rule("token-master", ("liveliness_token",), ("{root}/master/alive",), ("master",), ALL),
    Rule("token-slave", ("liveliness_token",), ("{root}/slave/alive",), ("slave",), ALL),
    Rule(
        "liveliness",
        ("liveliness_query", "declare_liveliness_subscriber"),
        ("{root}/*/alive",),
        ALL,
        ALL,
    ),
)


def _with_forwarder(roles: Sequence[str]) -> list[str]:
    return list(dict.fromkeys([*roles, FORWARDER]))


def acl_config(pair: str) -> dict[str, Any]:
    """The `access_control` table of a Zenoh config for `pair`: subjects by certificate
    common name, one ingress and one egress rule per row of `RULES`, default deny."""
    subjects = [{"id": role, "cert_common_names": [common_name(role, pair)]} for role in ROLES]
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    root = f"ammt/{pair}"
    for rid, messages, keys, senders, receivers in RULES:
        key_exprs = [k.format(root=root) for k in keys]
        for flow, roles in (("ingress", senders), ("egress", receivers)):
            rules.append(
                {
                    "id": f"{rid}-{flow}",
                    "messages": list(messages),
                    "flows": [flow],
                    "permission": "allow",
                    "key_exprs": key_exprs,
                }
            )
            policies.append(
                {
                    "id": f"{rid}-{flow}",
                    "rules": [f"{rid}-{flow}"],
                    "subjects": _with_forwarder(roles),
                }
            )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


@dataclass
class SecurityConfig:
    """The `[security]` table: PEM files of the CA, this process's certificate and its key.
    All "" (the default): security off, plain links. Checked on construction: the files
    exist and are readable, the key belongs to the certificate, the CA signed it and both
    are valid now."""

    ca: str = ""
    """The CA certificate (ca.pem from `ammt certs init`)."""
    cert: str = ""
    """This process's certificate (e.g. master.pem)."""
    key: str = ""
    """This process's private key (e.g. master.key, mode 0600)."""
    access_control: bool = True
    """Filter every link's messages by the remote certificate's role (RULES, default deny);
    false: mutual TLS only (any certificate of the CA may do anything)."""

    def __post_init__(self) -> None:
        for name in ("ca", "cert", "key"):
            v = getattr(self, name)
            if not isinstance(v, (str, os.PathLike)):
                raise ValueError(f"{name} must be a file path (a string), got {v!r}")
            setattr(self, name, os.fspath(v))
        if not isinstance(self.access_control, bool):
            raise ValueError(f"access_control must be true or false, got {self.access_control!r}")
        given = [n for n in ("ca", "cert", "key") if getattr(self, n)]
        if not given:
            return
        missing = [n for n in ("ca", "cert", "key") if not getattr(self, n)]
        if missing:
            raise ValueError(
                f"ca, cert and key go together: {', '.join(given)} given, "
                f'{", ".join(missing)} missing (all "" turns security off)'
            )
        try:
            check_cert(self.cert, self.ca)
            key_matches_cert(self.key, self.cert)
        except CertError as e:
            raise ValueError(str(e)) from None

    @property
    def enabled(self) -> bool:
        return bool(self.ca)

    @property
    def common_name(self) -> str:
        """The certificate's common name ("" with security off)."""
        return cert_common_name(self.cert) if self.enabled else ""

    def warnings(self, soon_days: int = 30) -> list[str]:
        """Things worth a log line at start: the key readable by others, the certificate
        expiring within `soon_days` (the link closes when it does)."""
        if not self.enabled:
            return []
        out = []
        if not key_file_is_private(self.key):
            out.append(f"key {self.key} is readable by group or others (chmod 600 it)")
        end = load_cert(self.cert).not_valid_after_utc
        left = end - dt.datetime.now(dt.timezone.utc)
        if left < dt.timedelta(days=soon_days):
            out.append(
                f"certificate {self.cert} expires on {end:%Y-%m-%d %H:%M} UTC "
                f"(links close then; renew with `ammt certs init --force`)"
            )
        return out


def check_identity(
    sec: SecurityConfig, pair: str | None = None, role: str | None = None
) -> tuple[str, str]:
    """(role, pair) of the certificate, after checking that it is one of `pair` and of
    `role` (each when given): a certificate of another pair would be refused by every
    peer's rules, so it fails here with one line instead."""
    cn = sec.common_name
    parsed = parse_common_name(cn)
    if parsed is None:
        raise ValueError(
            f"certificate {sec.cert} has common name {cn!r}, not <role>.<pair>.ammt "
            f"(make certificates with `ammt certs init`)"
        )
    if pair is not None and parsed[1] != pair:
        raise ValueError(f"certificate {sec.cert} ({cn}) is for pair {parsed[1]!r}, not {pair!r}")
    if role is not None and parsed[0] != role:
        raise ValueError(f"certificate {sec.cert} ({cn}) is a {parsed[0]}'s, not a {role}'s")
    return parsed


def apply_security(
    conf: zenoh.Config,
    sec: SecurityConfig,
    pair: str | None,
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    role: str | None = None,
) -> None:
    """Put mutual TLS and (with `sec.access_control`) the pair's access control into
    `conf`; `listen` and `connect` are the session's endpoints. Nothing changes when
    security is off.

    `pair` None: the pair the certificate names (a router, which belongs to no pair of
    its own, gets its pair from its certificate, router.<pair>.ammt). ValueError (one
    line) when an endpoint is not TLS, or the certificate is not one of `pair` (or of
    `role`, when given)."""
    if not sec.enabled:
        return
    listen, connect = list(listen), list(connect)
    for ep in [*listen, *connect]:
        if not ep.startswith(tuple(f"{p}/" for p in SECURE_PROTOCOLS)):
            raise ValueError(
                f"endpoint {ep!r}: with [security] every endpoint must be tls/HOST:PORT"
            )
    _, pair = check_identity(sec, pair, role)
    ca, cert, key = (str(Path(p).resolve()) for p in (sec.ca, sec.cert, sec.key))
    tls = {
        "root_ca_certificate": ca,
        "listen_private_key": key,
        "listen_certificate": cert,
        "connect_private_key": key,
        "connect_certificate": cert,
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }
    for k, v in tls.items():
        conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    conf.insert_json5("transport/link/protocols", json.dumps(list(SECURE_PROTOCOLS)))
    if not listen:
        # Zenoh's default listen endpoint (tcp/[::]:0 for a peer, tcp/[::]:7447 for a
        # router) is not TLS: with the protocols above it would fail to open
        conf.insert_json5("listen/endpoints", "[]")
    if sec.access_control:
        conf.insert_json5("access_control", json.dumps(acl_config(pair)))


def security_table(
    doc: dict[str, Any], overrides: dict[str, Any], path: str | Path | None, where: str
) -> SecurityConfig | None:
    """The `[security]` table (None when absent): its file paths relative to the config
    file's folder, the flags' (`overrides`) as given, that is relative to the working
    directory."""
    raw = doc.get("security", {})
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: security = {show(raw)}: must be a table")
    if not raw and not overrides:
        return None
    table = dict(raw)
    base = Path(path).resolve().parent if path else Path.cwd()
    for k in ("ca", "cert", "key"):
        v = table.get(k)
        if isinstance(v, str) and v and not Path(v).is_absolute():
            table[k] = str(base / v)
    table.update(overrides)
    return build(SecurityConfig, table, f"{where} [security]")


def probe_tls(endpoint: str, sec: SecurityConfig, timeout_s: float = 2.0) -> str | None:
    """Why this process cannot link to `endpoint` (tls/HOST:PORT) with `sec`'s files, in
    words, or None when a TLS handshake with it succeeds (or it is not a TLS endpoint).

    Zenoh retries a failed link without telling its caller, so a wrong CA or a certificate
    without the host's name looked like a peer that never came; this handshake, made as
    Zenoh makes it (the CA, this process's certificate, the host's name checked), tells
    them apart: nothing listening, the other side's certificate not verifying against the
    CA (another CA, another name), or the other side refusing this one's certificate."""
    import socket
    import ssl

    proto, _, addr = endpoint.partition("/")
    if proto != "tls" or not sec.enabled:
        return None
    host, _, port = addr.rpartition(":")
    host = host.strip("[]")
    where = f"{host}:{port}"
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.load_verify_locations(sec.ca)
    ctx.load_cert_chain(sec.cert, sec.key)
    try:
        raw = socket.create_connection((host, int(port)), timeout=timeout_s)
    except OSError as e:
        return f"nothing answers on {where} ({e.strerror or e}): is the other side running?"
    try:
        with ctx.wrap_socket(raw, server_hostname=host) as tls:
            # TLS 1.3: a server that refuses the client's certificate says so after the
            # client's side of the handshake, in an alert on the first read
            tls.settimeout(0.5)
            try:
                tls.recv(1)
            except TimeoutError:
                pass
    except ssl.SSLCertVerificationError as e:
        if e.verify_code in (62, 64):  # X509_V_ERR_HOSTNAME_MISMATCH, _IP_ADDRESS_MISMATCH
            why = f"it is not made for {host!r} (`ammt certs init --host {host}`)"
        else:
            why = f"it is not signed by the CA in {sec.ca}"
        return f"TLS: the certificate {where} presents does not verify ({e.verify_message}): {why}"
    except ssl.SSLError as e:
        return (
            f"TLS: {where} refused this process's certificate {sec.cert} "
            f"({e.reason or e}): not signed by the CA it trusts?"
        )
    except OSError as e:
        return f"TLS: the handshake with {where} failed ({e.strerror or e})"
    finally:
        raw.close()
    return None


def tls_diagnosis(endpoints: Iterable[str], sec: SecurityConfig | None) -> str:
    """`probe_tls` of each endpoint as one clause to end an error with ("" when every
    handshake succeeds or security is off)."""
    if sec is None or not sec.enabled:
        return ""
    found = [m for m in (probe_tls(e, sec) for e in endpoints) if m]
    return ("; " + "; ".join(found)) if found else ""
