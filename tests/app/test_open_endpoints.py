"""A service without a pair key or TLS stays on this host: an endpoint off loopback is
refused at start with one line (exit 2) unless --insecure."""

from __future__ import annotations

import subprocess
import sys

import pytest

from bridge.app.demo import free_port
from bridge.net.transport import on_loopback
from bridge.wire.auth import generate_key


@pytest.mark.parametrize(
    ("ep", "loopback"),
    [
        ("tcp/127.0.0.1:0", True),
        ("tcp/127.0.0.2:0", True),
        ("tcp/[::1]:0", True),
        ("tcp/localhost:0", True),
        ("unixsock-stream//tmp/x.sock", True),
        ("tcp/0.0.0.0:0", False),
        ("tcp/[::]:0", False),
        ("tcp/192.0.2.20:0", False),
        ("tls/robot-pc:0", False),
    ],
)
def test_on_loopback(ep, loopback):
    assert on_loopback(ep) is loopback


def slave(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", "slave", "--no-log", "--duration", "0.5", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_an_endpoint_off_this_host_without_key_or_tls_exits_2():
    p = slave("--listen", "tcp/192.0.2.20:7447")
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "tcp/192.0.2.20:7447" in lines[0], p.stderr
    assert "ammt key" in lines[0] and "ammt certs init" in lines[0] and "--insecure" in lines[0]


@pytest.mark.slow
def test_with_insecure_or_a_key_it_starts(tmp_path):
    """0.0.0.0 is off loopback too; with --insecure (or a key) the slave starts there, and
    says who can reach it. Port 0: nobody else's port is taken."""
    wide = f"tcp/0.0.0.0:{free_port()}"
    p = slave("--listen", wide, "--insecure", "--pair", f"oe{free_port()}")
    assert p.returncode == 0, p.stderr
    assert "listens on every interface" in p.stderr and "unauthenticated" in p.stderr
    key = generate_key(tmp_path / "pair.key")
    p = slave("--listen", wide, "--key", str(key), "--pair", f"oe{free_port()}")
    assert p.returncode == 0, p.stderr
    assert "listens on every interface" in p.stderr and "refuses what it sends" in p.stderr
