"""Master and slave with mutual TLS and access control (real certificates from
`bridge.net.certs`): sessions without a certificate, or with another role's, never reach
the slave's m2s; the secure demo runs as the plain one does."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
import zenoh
from pairs import wait_for

from bridge.app.demo import free_port
from bridge.net.certs import init_certs
from bridge.net.pairing import REJECT_KINDS
from bridge.net.security import SecurityConfig
from bridge.net.transport import TransportConfig, TransportError, open_session

pytestmark = pytest.mark.slow


def tls_flags(certs, role: str) -> list[str]:
    return [
        "--tls-ca",
        str(certs / "ca.pem"),
        "--tls-cert",
        str(certs / f"{role}.pem"),
        "--tls-key",
        str(certs / f"{role}.key"),
    ]


def session(pair: str, endpoint: str, certs, role: str | None) -> zenoh.Session:
    sec = (
        SecurityConfig(
            str(certs / "ca.pem"), str(certs / f"{role}.pem"), str(certs / f"{role}.key")
        )
        if role
        else SecurityConfig()
    )
    return open_session(
        TransportConfig(pair=pair, mode="client", connect=(endpoint,), security=sec)
    )


def status(s: zenoh.Session, pair: str, role: str) -> dict | None:
    for r in s.get(f"ammt/{pair}/{role}/status", timeout=2.0):
        if r.ok is not None:
            return json.loads(r.ok.payload.to_bytes())
    return None


def wire_rejects(inbox: dict) -> int:
    """Rejects by the wire check and the MAC (kinds outside the pairing rules)."""
    return sum(n for k, n in inbox["rejected"].items() if k not in REJECT_KINDS)


def test_only_the_master_certificate_reaches_the_slave(tmp_path):
    port = free_port()
    pair = f"sec{port}"
    endpoint = f"tls/127.0.0.1:{port}"
    certs = tmp_path / "certs"
    init_certs(certs, pair, hosts=("127.0.0.1",))
    common = ["--pair", pair, "--no-log", "--delay-ms", "10"]
    logs = {r: open(tmp_path / f"{r}.log", "w") for r in ("slave", "master")}
    procs = []
    try:
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "bridge.cli", "slave", *common, "--listen", endpoint]
                + tls_flags(certs, "slave"),
                stdout=logs["slave"],
                stderr=subprocess.STDOUT,
            )
        )
        wait_for(
            lambda: "ready on" in (tmp_path / "slave.log").read_text(),
            30,
            lambda: (tmp_path / "slave.log").read_text(),
        )
        procs.append(
            subprocess.Popen(
                [sys.executable, "-m", "bridge.cli", "master", *common, "--connect", endpoint]
                + ["--duration", "30"]
                + tls_flags(certs, "master"),
                stdout=logs["master"],
                stderr=subprocess.STDOUT,
            )
        )
        op = session(pair, endpoint, certs, "operator")
        try:
            box: dict = {}

            def paired() -> bool:
                st = status(op, pair, "slave")
                box.update(st or {})
                return bool(st and st["m2s"]["received"] > 500)

            wait_for(paired, 30, lambda: (tmp_path / "master.log").read_text()[-2000:])
            before = box["m2s"]
            # no certificate: no TLS session at all
            with pytest.raises(TransportError):
                session(pair, endpoint, certs, None).close()
            # a plain TCP endpoint to a TLS listener does not open either
            with pytest.raises(TransportError):
                open_session(
                    TransportConfig(pair=pair, mode="client", connect=(f"tcp/127.0.0.1:{port}",))
                ).close()
            # valid certificates of other roles: their m2s never reaches the slave
            forged = b"\x00" * 40  # a reject of any kind would be counted if it arrived
            # (not the router's: the forwarder is trusted by design, docs/security.md)
            for role in ("slave", "operator", "monitor"):
                s = session(pair, endpoint, certs, role)
                try:
                    pub = s.declare_publisher(f"ammt/{pair}/m2s/state")
                    time.sleep(0.3)
                    for _ in range(200):
                        pub.put(forged)
                    time.sleep(0.3)
                finally:
                    s.close()
            after = status(op, pair, "slave")
            assert after is not None
            # the forged bytes would be rejected by the wire check (undecodable), never by
            # the pairing rules: those count the real master's messages, of which a loaded
            # machine can drop some (a fresh-clone run had one "seq-jump" of 2597)
            rej_before = wire_rejects(before)
            rej_after = wire_rejects(after["m2s"])
            assert rej_after == rej_before, after["m2s"]  # not one of the 600 arrived
            assert after["m2s"]["received"] > before["received"]  # the master's still do
        finally:
            op.close()
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(2)
        for p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for fh in logs.values():
            fh.close()


def demos(tmp_path, runs: dict[str, tuple[str, ...]]) -> dict[str, dict]:
    """`ammt demo --json` once per entry (name -> its flags), all at the same time: they
    see the same machine, so their delays can be compared."""
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-m", "bridge.cli", "demo", "--json", "--out", str(tmp_path / name)]
            + list(flags),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name, flags in runs.items()
    }
    out = {}
    for name, p in procs.items():
        stdout, stderr = p.communicate(timeout=240)
        assert p.returncode == 0, stderr[-2000:]
        out[name] = json.loads(stdout)
    return out


TIMING_KINDS = {"unpaired", "before-pairing", "overtaken", "stale", "old"}
"""Rejects a loaded machine causes (a message late or reordered), not the link's security."""


def test_the_secure_demo_is_stable_with_the_plain_demo_s_delays(tmp_path):
    runs = demos(tmp_path, {"plain": (), "secure": ("--secure",)})
    plain, secure = runs["plain"], runs["secure"]
    assert (tmp_path / "secure" / "certs" / "ca.pem").exists()
    assert secure["stable"] and secure["max_force_jump_N"] < 1e-9
    for role, way in (("master", "s2m"), ("slave", "m2s")):
        summary = json.loads((tmp_path / "secure" / role / "summary.json").read_text())
        kinds = set(summary[way]["rejected"])
        assert kinds <= TIMING_KINDS, summary[way]["rejected"]
    for k in ("delay_m2s_ms_p50", "delay_s2m_ms_p50"):
        # never before the shim's 50 ms; TLS and the MAC cost microseconds
        # (benchmarks/latency.py), so the secure run's delay is the plain one's, measured
        # at the same time on the same machine (one after the other on a loaded machine
        # they differed by milliseconds either way: CI plain 55.6 / secure 52.0 ms, plain
        # 51.7 / secure 56.4 ms)
        assert plain[k] > 49.0 and secure[k] > 49.0, (k, secure[k], plain[k])
        assert secure[k] < plain[k] + 2.0, (k, secure[k], plain[k])
    print(
        "plain m2s/s2m p50 {:.2f}/{:.2f} ms, secure {:.2f}/{:.2f} ms".format(
            plain["delay_m2s_ms_p50"],
            plain["delay_s2m_ms_p50"],
            secure["delay_m2s_ms_p50"],
            secure["delay_s2m_ms_p50"],
        )
    )
