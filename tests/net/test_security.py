"""Mutual TLS and access control by certificate common name, with real certificates
(`init_certs` in tmp_path) and real Zenoh sessions on 127.0.0.1.

Every "cannot" is checked against a positive control in the same window: the forbidden
sender's messages are interleaved with the allowed sender's, and the check ends only after
the allowed ones have arrived (and some rounds more), so a broken link fails the test
instead of passing it. Waits are bounded polling loops, never sleeps used as assertions.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import stat
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from bridge.app.demo import free_port
from bridge.net.certs import (
    ROLES,
    CertError,
    cert_common_name,
    cert_hosts,
    check_cert,
    common_name,
    init_certs,
    issue_cert,
    key_matches_cert,
    parse_common_name,
)
from bridge.net.pairing import PairingServer, PairRequest, request_pairing
from bridge.net.security import (
    ROUTER_STATUS,
    RULES,
    SecurityConfig,
    acl_config,
    apply_security,
    check_identity,
    probe_tls,
    tls_diagnosis,
)

PAIR = "sec"
ROOT = f"ammt/{PAIR}"
M2S = f"{ROOT}/m2s/state"
S2M = f"{ROOT}/s2m/state"
WAIT_S = 5.0
"""Bound on every wait for something that must happen (it normally takes milliseconds)."""


# ------------------------------------------------------------------------------ helpers


def until(pred: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    end = time.monotonic() + timeout_s
    while True:
        if pred():
            return True
        if time.monotonic() > end:
            return False
        time.sleep(0.02)


def sec(d: Path, role: str, acl: bool = True) -> SecurityConfig:
    return SecurityConfig(
        ca=str(d / "ca.pem"),
        cert=str(d / f"{role}.pem"),
        key=str(d / f"{role}.key"),
        access_control=acl,
    )


def config(
    mode: str,
    listen: tuple[str, ...] = (),
    connect: tuple[str, ...] = (),
    security: SecurityConfig | None = None,
    pair: str = PAIR,
) -> zenoh.Config:
    """What `bridge.net.transport.zenoh_config` builds, plus `apply_security`."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
        retry = {"period_init_ms": 100, "period_max_ms": 200, "period_increase_factor": 2}
        c.insert_json5("connect/retry", json.dumps(retry))
    if security is not None:
        apply_security(c, security, pair, listen, connect)
    return c


class Collector:
    """A subscriber that keeps the payloads it receives."""

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.payloads: set[bytes] = set()
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.payloads.add(sample.payload.to_bytes())

    def has(self, payload: bytes) -> bool:
        with self._lock:
            return payload in self.payloads


def race(
    key: str,
    receiver: Collector,
    allowed: zenoh.Session,
    others: dict[str, zenoh.Session],
    rounds_after: int = 15,
) -> set[str]:
    """Each sender puts its own payloads on `key`, interleaved; ends `rounds_after` rounds
    after a payload of `allowed` arrived (fails if none does within WAIT_S). Returns the
    names of the other senders any of whose payloads arrived."""
    tags: dict[str, list[bytes]] = {name: [] for name in others}
    end = time.monotonic() + WAIT_S
    arrived = False
    left = rounds_after
    while left > 0:
        for name, s in others.items():
            p = f"{name}-{uuid.uuid4().hex}".encode()
            tags[name].append(p)
            s.put(key, p)
        good = f"allowed-{uuid.uuid4().hex}".encode()
        allowed.put(key, good)
        if until(lambda g=good: receiver.has(g), 0.1):  # noqa: B023
            arrived = True
        if arrived:
            left -= 1
        elif time.monotonic() > end:
            pytest.fail(f"the allowed sender's puts on {key} never arrived (positive control)")
    return {n for n, ps in tags.items() if any(receiver.has(p) for p in ps)}


def replies(session: zenoh.Session, key: str, timeout_s: float = 1.0) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=timeout_s) if r.ok]


def answer(session: zenoh.Session, key: str, body: bytes) -> zenoh.Queryable:
    return session.declare_queryable(key, lambda q: q.reply(key, body))


def alive(session: zenoh.Session, role: str) -> bool:
    key = f"{ROOT}/{role}/alive"
    return any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5))


# ------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    init_certs(d, PAIR)
    return d


@pytest.fixture(scope="module")
def other_ca(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Certificates with the same names, signed by another CA."""
    d = tmp_path_factory.mktemp("other-ca")
    init_certs(d, PAIR)
    return d


class Net:
    def __init__(self, stack: ExitStack, certs: Path, endpoint: str) -> None:
        self.stack, self.certs, self.endpoint = stack, certs, endpoint
        self.s: dict[str, zenoh.Session] = {}

    def open(self, role: str, mode: str = "client", **kw) -> zenoh.Session:
        s = zenoh.open(config(mode, connect=(self.endpoint,), security=sec(self.certs, role), **kw))
        self.stack.callback(s.close)
        return s


@pytest.fixture(scope="module")
def routed(certs: Path) -> Iterator[Net]:
    """A router (mode "router", TLS listener, the pair's rules) and one client session per
    role connected to it; every session applies the same rules."""
    with ExitStack() as stack:
        ep = f"tls/127.0.0.1:{free_port()}"
        router = zenoh.open(config("router", listen=(ep,), security=sec(certs, "router")))
        stack.callback(router.close)
        net = Net(stack, certs, ep)
        net.s["router"] = router
        for role in ("master", "slave", "operator", "monitor"):
            net.s[role] = net.open(role)
        net.s["slave2"] = net.open("slave")  # another holder of the slave's certificate
        s = net.s
        # what master and slave declare (keys as bridge.net.transport.Keys)
        for role in ("master", "slave"):
            stack.callback(s[role].liveliness().declare_token(f"{ROOT}/{role}/alive").undeclare)
            for what in ("status", "link"):
                q = answer(s[role], f"{ROOT}/{role}/{what}", f"{role}-{what}".encode())
                stack.callback(q.undeclare)
        # the router's own status (bridge.net.router answers it like this)
        stack.callback(answer(router, "ammt/@router/rt/status", b"router-status").undeclare)
        yield net


# ------------------------------------------------------------------------------ certificates


def test_init_certs_writes_a_ca_and_a_signed_certificate_per_role(tmp_path: Path) -> None:
    d = tmp_path / "c"
    written = init_certs(d, "p-1", hosts=("127.0.0.1", "robot.lan", "::1"), days=30)
    assert {p.name for p in written} == {"ca.pem", "ca.key"} | {
        f"{r}.{ext}" for r in ROLES for ext in ("pem", "key")
    }
    for p in written:
        mode = stat.S_IMODE(p.stat().st_mode)
        assert mode == (0o600 if p.suffix == ".key" else 0o644), p
    cns = set()
    for role in ROLES:
        cert = check_cert(d / f"{role}.pem", d / "ca.pem")
        key_matches_cert(d / f"{role}.key", d / f"{role}.pem")
        cn = cert_common_name(cert)
        assert parse_common_name(cn) == (role, "p-1")
        assert cert_hosts(cert) == ["127.0.0.1", "::1", "robot.lan"]
        assert cert.not_valid_after_utc - cert.not_valid_before_utc <= dt.timedelta(days=30.01)
        cns.add(cn)
    assert len(cns) == len(ROLES)  # the rules can tell every role apart
    assert common_name("master", "p-1") != common_name("master", "p-2")


def test_init_certs_refuses_to_overwrite_without_force(tmp_path: Path) -> None:
    init_certs(tmp_path, PAIR)
    before = (tmp_path / "master.pem").read_bytes()
    with pytest.raises(CertError, match=r"ca\.pem exists .*--force"):
        init_certs(tmp_path, PAIR)
    assert (tmp_path / "master.pem").read_bytes() == before
    init_certs(tmp_path, PAIR, force=True)
    assert (tmp_path / "master.pem").read_bytes() != before
    assert stat.S_IMODE((tmp_path / "master.key").stat().st_mode) == 0o600


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"hosts": ("1.2.3",)}, "neither an IP address nor a DNS name"),
        ({"hosts": ("bad host",)}, "neither an IP address nor a DNS name"),
        ({"hosts": ()}, "at least one host"),
        ({"days": 0}, "days must be"),
        ({"pair": "a/b"}, "pair 'a/b'"),
    ],
)
def test_init_certs_bad_input_writes_nothing(tmp_path: Path, kw: dict, match: str) -> None:
    args = {"pair": PAIR, **kw}
    pair = args.pop("pair")
    with pytest.raises(CertError, match=match):
        init_certs(tmp_path / "c", pair, **args)
    assert not (tmp_path / "c").exists()


def test_check_cert_one_line_errors(certs: Path, other_ca: Path) -> None:
    with pytest.raises(CertError, match="not signed by the CA") as e:
        check_cert(other_ca / "master.pem", certs / "ca.pem")
    assert "\n" not in str(e.value)
    later = dt.datetime.now(dt.timezone.utc) + dt.timedelta(days=400)
    with pytest.raises(CertError, match="expired on"):
        check_cert(certs / "master.pem", certs / "ca.pem", now=later)
    earlier = dt.datetime.now(dt.timezone.utc) - dt.timedelta(days=1)
    with pytest.raises(CertError, match="not valid before"):
        check_cert(certs / "master.pem", certs / "ca.pem", now=earlier)
    with pytest.raises(CertError, match="not a CA certificate"):
        check_cert(certs / "slave.pem", certs / "master.pem")
    with pytest.raises(CertError, match="no such file"):
        check_cert(certs / "nope.pem", certs / "ca.pem")
    with pytest.raises(CertError, match="does not belong"):
        key_matches_cert(certs / "slave.key", certs / "master.pem")


def test_security_config_validation(certs: Path, other_ca: Path, tmp_path: Path) -> None:
    assert not SecurityConfig().enabled
    s = sec(certs, "master")
    assert s.enabled and s.common_name == "master.sec.ammt"
    assert s.warnings() == []
    bad = [
        ({"ca": str(certs / "ca.pem")}, "cert, key missing"),
        ({"cert": str(tmp_path / "x.pem")}, "ca, key missing"),
        (
            {"ca": str(certs / "ca.pem"), "cert": str(tmp_path / "x.pem"), "key": "k"},
            "no such file",
        ),
        (
            {
                "ca": str(certs / "ca.pem"),
                "cert": str(certs / "master.pem"),
                "key": str(certs / "slave.key"),
            },
            "does not belong",
        ),
        (
            {
                "ca": str(certs / "ca.pem"),
                "cert": str(other_ca / "master.pem"),
                "key": str(other_ca / "master.key"),
            },
            "not signed by the CA",
        ),
    ]
    for kw, match in bad:
        with pytest.raises(ValueError, match=match) as e:
            SecurityConfig(**kw)
        assert "\n" not in str(e.value)
    unreadable = tmp_path / "open.key"
    unreadable.write_bytes((certs / "master.key").read_bytes())
    os.chmod(unreadable, 0o644)
    s2 = SecurityConfig(str(certs / "ca.pem"), str(certs / "master.pem"), str(unreadable))
    assert any("readable by group or others" in w for w in s2.warnings())


def test_identity_must_match_pair_and_role(certs: Path) -> None:
    s = sec(certs, "slave")
    assert check_identity(s, PAIR, "slave") == ("slave", PAIR)
    assert check_identity(s) == ("slave", PAIR)
    with pytest.raises(ValueError, match="is for pair 'sec', not 'other'"):
        check_identity(s, "other")
    with pytest.raises(ValueError, match="a slave's, not a master's"):
        check_identity(s, PAIR, "master")
    with pytest.raises(ValueError, match="for pair 'sec', not 'other'"):
        apply_security(zenoh.Config(), s, "other")


def test_apply_security_keys_and_refusals(certs: Path) -> None:
    off = zenoh.Config()
    apply_security(off, SecurityConfig(), PAIR, ("tcp/127.0.0.1:1",))
    assert str(off) == str(zenoh.Config())  # security off: nothing changes
    with pytest.raises(ValueError, match="must be tls/HOST:PORT"):
        apply_security(zenoh.Config(), sec(certs, "master"), PAIR, (), ("tcp/127.0.0.1:1",))
    c = zenoh.Config()
    apply_security(c, sec(certs, "master"), PAIR, (), ("tls/127.0.0.1:1",), role="master")
    tls = json.loads(c.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert tls["root_ca_certificate"] == str((certs / "ca.pem").resolve())
    assert tls["connect_certificate"] == tls["listen_certificate"]
    assert json.loads(c.get_json("transport/link/protocols")) == ["tls"]
    acl = json.loads(c.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    no_acl = zenoh.Config()
    apply_security(no_acl, sec(certs, "master", acl=False), PAIR, (), ("tls/127.0.0.1:1",))
    assert json.loads(no_acl.get_json("access_control"))["enabled"] is False


def test_acl_config_is_one_table_with_the_router_on_every_rule() -> None:
    acl = acl_config(PAIR)
    rule_ids = {r["id"] for r in acl["rules"]}
    subject_ids = {s["id"] for s in acl["subjects"]}
    assert subject_ids == set(ROLES)
    assert {s["cert_common_names"][0] for s in acl["subjects"]} == {
        common_name(r, PAIR) for r in ROLES
    }
    assert len(acl["rules"]) == 2 * len(RULES) == len(acl["policies"])
    for p in acl["policies"]:
        assert set(p["rules"]) <= rule_ids and set(p["subjects"]) <= subject_ids
        assert "router" in p["subjects"]
    for r in acl["rules"]:
        assert r["permission"] == "allow"
        assert all(k.startswith((f"ammt/{PAIR}/", "ammt/@router/")) for k in r["key_exprs"])
    assert acl_config("b")["rules"] != acl["rules"]


# ------------------------------------------------------------------------------ TLS


def test_no_certificate_cannot_get_in(routed: Net, certs: Path) -> None:
    sub = Collector(routed.s["slave"], f"{ROOT}/m2s/**")
    try:
        # a client that trusts the CA but has no certificate of its own: mTLS refuses it
        c = config("client", connect=(routed.endpoint,))
        c.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
        with pytest.raises(zenoh.ZError):
            zenoh.open(c)
        # plain TCP to the TLS port
        tcp = routed.endpoint.replace("tls/", "tcp/")
        with pytest.raises(zenoh.ZError):
            zenoh.open(config("client", connect=(tcp,)))
        # a peer retries in the background instead of failing: it opens, but nothing of it
        # ever arrives
        p = config("peer", connect=(routed.endpoint,))
        p.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
        with zenoh.open(p) as anon:
            got = race(f"{ROOT}/m2s/state", sub, routed.s["master"], {"anonymous": anon})
        assert got == set()
    finally:
        sub.sub.undeclare()


def test_a_certificate_of_another_ca_is_refused(routed: Net, other_ca: Path) -> None:
    c = config("client", connect=(routed.endpoint,), security=sec(other_ca, "master"))
    with pytest.raises(zenoh.ZError):
        zenoh.open(c)
    # its certificate presented while trusting our CA: refused too
    c = config("client", connect=(routed.endpoint,))
    tls = {
        "root_ca_certificate": str(routed.certs / "ca.pem"),
        "connect_certificate": str(other_ca / "master.pem"),
        "connect_private_key": str(other_ca / "master.key"),
    }
    for k, v in tls.items():
        c.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    with pytest.raises(zenoh.ZError):
        zenoh.open(c)


def test_name_verification_uses_the_hosts(routed: Net, tmp_path: Path) -> None:
    """Each host given to init_certs is a SAN: connecting by 127.0.0.1 (the fixture) and by
    localhost works; a router whose certificate names only another host is refused."""
    port = routed.endpoint.rsplit(":", 1)[1]
    c = config("client", connect=(f"tls/localhost:{port}",), security=sec(routed.certs, "master"))
    with zenoh.open(c):
        pass
    d = tmp_path / "elsewhere"
    init_certs(d, PAIR, hosts=("example.org",))
    ep = f"tls/127.0.0.1:{free_port()}"
    with zenoh.open(config("router", listen=(ep,), security=sec(d, "router"))):
        with pytest.raises(zenoh.ZError):
            zenoh.open(config("client", connect=(ep,), security=sec(d, "master")))


# ------------------------------------------------------------------------------ access control


def test_only_the_master_may_put_m2s(routed: Net) -> None:
    s = routed.s
    sub = Collector(s["slave"], f"{ROOT}/m2s/**")
    try:
        others = {r: s[r] for r in ("slave2", "operator", "monitor")}
        assert race(M2S, sub, s["master"], others) == set()
    finally:
        sub.sub.undeclare()


def test_only_the_slave_may_put_s2m(routed: Net) -> None:
    s = routed.s
    sub = Collector(s["master"], f"{ROOT}/s2m/**")
    try:
        others = {r: s[r] for r in ("operator", "monitor")}
        assert race(S2M, sub, s["slave"], others) == set()
    finally:
        sub.sub.undeclare()


def test_same_ca_other_pair_matches_no_rule(routed: Net, tmp_path: Path) -> None:
    """One CA may sign several pairs: pair "b"'s master passes TLS but no rule of "sec"."""
    issue_cert(routed.certs, "master", "b", out_dir=tmp_path)
    (tmp_path / "ca.pem").write_bytes((routed.certs / "ca.pem").read_bytes())
    sub = Collector(routed.s["slave"], f"{ROOT}/m2s/**")
    try:
        c = config("client", connect=(routed.endpoint,), security=sec(tmp_path, "master"), pair="b")
        with zenoh.open(c) as other_pair:
            assert race(M2S, sub, routed.s["master"], {"b-master": other_pair}) == set()
    finally:
        sub.sub.undeclare()


def test_operator_and_monitor_may_record_everything(routed: Net) -> None:
    s = routed.s
    for role in ("operator", "monitor"):
        rec = Collector(s[role], f"{ROOT}/**")
        try:
            assert race(M2S, rec, s["master"], {}) == set()
            assert race(S2M, rec, s["slave"], {}) == set()
        finally:
            rec.sub.undeclare()


def test_link_only_for_the_operator_status_also_for_the_monitor(routed: Net) -> None:
    s = routed.s
    for role in ("master", "slave"):
        link, status = f"{ROOT}/{role}/link", f"{ROOT}/{role}/status"
        assert until(lambda k=link: replies(s["operator"], k) == [f"{role}-link".encode()])  # noqa: B023
        assert replies(s["operator"], status) == [f"{role}-status".encode()]
        assert replies(s["monitor"], status) == [f"{role}-status".encode()]
        assert replies(s["monitor"], link) == []
    assert replies(s["monitor"], f"{ROOT}/*/status") != []  # the wildcard rule
    assert replies(s["monitor"], f"{ROOT}/*/link") == []
    # the services may not query each other's link either
    assert replies(s["slave"], f"{ROOT}/master/link") == []
    assert replies(s["master"], f"{ROOT}/slave/link") == []


def test_router_status_for_operator_and_monitor(routed: Net) -> None:
    s = routed.s
    assert replies(s["operator"], ROUTER_STATUS) == [b"router-status"]
    assert replies(s["monitor"], ROUTER_STATUS) == [b"router-status"]
    assert replies(s["master"], ROUTER_STATUS) == []
    router = pytest.importorskip("bridge.net.router")
    assert router.ROUTER_STATUS_QUERY == ROUTER_STATUS


def test_pairing_handshake_through_the_router(routed: Net) -> None:
    s = routed.s
    paired: list[tuple[int, int]] = []
    server = PairingServer(
        s["slave"],
        ROOT,
        slave_boot=22,
        scheme="adaptive",
        params="p",
        peer_alive=lambda: False,
        on_paired=lambda b, n: paired.append((b, n)),
        next_seq=lambda: 5,
    )
    try:
        req = PairRequest(master_boot=11, scheme="adaptive", params="p", next_seq=3)
        reply = None
        end = time.monotonic() + WAIT_S
        while reply is None and time.monotonic() < end:
            reply = request_pairing(s["master"], ROOT, req)
        assert reply is not None and reply.slave_boot == 22 and paired[-1] == (11, 3)
        n = len(paired)
        for role in ("operator", "monitor", "slave2"):
            assert request_pairing(s[role], ROOT, req, timeout_s=0.5) is None, role
        assert len(paired) == n  # the slave never saw their requests
    finally:
        server.undeclare()


def test_liveliness_tokens(routed: Net) -> None:
    s = routed.s
    for role in ("master", "slave", "operator", "monitor"):
        assert until(lambda r=role: alive(s[r], "master") and alive(s[r], "slave")), role  # noqa: B023


def test_a_slave_certificate_cannot_pretend_a_master_is_alive(certs: Path) -> None:
    """Its token on master/alive never reaches the monitor: the monitor sees the real
    master's token come and, once it is undeclared, go, while the fake one stays."""
    ep = f"tls/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        router = zenoh.open(config("router", listen=(ep,), security=sec(certs, "router")))
        stack.callback(router.close)
        net = Net(stack, certs, ep)
        slave, master, monitor = (net.open(r) for r in ("slave", "master", "monitor"))
        stack.callback(slave.liveliness().declare_token(f"{ROOT}/master/alive").undeclare)
        stack.callback(slave.liveliness().declare_token(f"{ROOT}/operator/alive").undeclare)
        token = master.liveliness().declare_token(f"{ROOT}/master/alive")
        assert until(lambda: alive(monitor, "master"))
        token.undeclare()
        assert until(lambda: not alive(monitor, "master"))
        assert not alive(monitor, "operator")


# ------------------------------------------------------------------------------ peer topology


def test_direct_peer_topology(certs: Path) -> None:
    """No router: the slave listens on TLS, the master, operator and monitor connect to it
    in peer mode. Each session enforces the rules on its own links. (Peers do not forward:
    an operator connected to the slave reaches the slave's keys only.)"""
    ep = f"tls/127.0.0.1:{free_port()}"
    with ExitStack() as stack:

        def peer(role: str, **kw) -> zenoh.Session:
            s = zenoh.open(config("peer", security=sec(certs, role), **kw))
            stack.callback(s.close)
            return s

        slave = peer("slave", listen=(ep,))
        master, op, mon = (peer(r, connect=(ep,)) for r in ("master", "operator", "monitor"))
        for what in ("status", "link"):
            stack.callback(answer(slave, f"{ROOT}/slave/{what}", what.encode()).undeclare)
        sub = Collector(slave, f"{ROOT}/m2s/**")
        assert race(M2S, sub, master, {"operator": op, "monitor": mon}) == set()
        rec = Collector(mon, f"{ROOT}/**")
        assert race(S2M, rec, slave, {}) == set()
        assert until(lambda: replies(op, f"{ROOT}/slave/link") == [b"link"])
        assert replies(mon, f"{ROOT}/slave/status") == [b"status"]
        assert replies(mon, f"{ROOT}/slave/link") == []
        assert replies(master, f"{ROOT}/slave/link") == []


# ------------------------------------------------------------------------------ diagnosis


def test_a_tls_failure_is_named_as_one(routed: Net, certs: Path, other_ca: Path, tmp_path: Path):
    """`probe_tls` tells a working TLS link from a wrong CA, a certificate without the
    host's name and nothing listening (Zenoh itself only retries, silently)."""
    assert probe_tls(routed.endpoint, sec(certs, "master")) is None  # the positive control
    wrong_ca = probe_tls(routed.endpoint, sec(other_ca, "master"))
    assert wrong_ca and wrong_ca.startswith("TLS:") and "not signed by the CA" in wrong_ca, wrong_ca
    d = tmp_path / "elsewhere"
    init_certs(d, PAIR, hosts=("example.org",))
    ep = f"tls/127.0.0.1:{free_port()}"
    with zenoh.open(config("router", listen=(ep,), security=sec(d, "router"))):
        named = probe_tls(ep, sec(d, "master"))
        assert named and named.startswith("TLS:") and "not made for '127.0.0.1'" in named, named
        assert probe_tls(ep.replace("127.0.0.1", "localhost"), sec(d, "master"))
    gone = probe_tls(f"tls/127.0.0.1:{free_port()}", sec(certs, "master"))
    assert gone and gone.startswith("nothing answers on 127.0.0.1:"), gone
    assert probe_tls(f"tcp/127.0.0.1:{free_port()}", sec(certs, "master")) is None  # not TLS
    assert tls_diagnosis([routed.endpoint], sec(certs, "master")) == ""
    assert tls_diagnosis([routed.endpoint], sec(other_ca, "master")).startswith("; TLS:")


def test_the_services_and_tools_say_tls_when_tls_fails(routed: Net, other_ca: Path) -> None:
    """A client (the tools) with another CA's files cannot open its session: the error says
    TLS; a peer (the services) opens one, and its wait for the other side ends with it."""
    from bridge.net.endpoint import Endpoint
    from bridge.net.transport import TransportConfig, TransportError, open_session
    from bridge.wire.link import LinkSettings

    wrong = sec(other_ca, "master")
    client = TransportConfig(pair=PAIR, mode="client", connect=(routed.endpoint,), security=wrong)
    with pytest.raises(TransportError, match="TLS: the certificate .* not signed by the CA"):
        open_session(client)
    peer = TransportConfig(pair=PAIR, mode="peer", connect=(routed.endpoint,), security=wrong)
    with Endpoint("master", peer, f"{ROOT}/m2s/state", LinkSettings(), dict) as ep:
        with pytest.raises(TransportError) as e:
            ep.wait_peer("slave", 0.5, threading.Event())
    assert "no slave answered" in str(e.value) and "; TLS: the certificate" in str(e.value)
