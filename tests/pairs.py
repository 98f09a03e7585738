"""Starting master and slave services as subprocesses on 127.0.0.1 for the two-process
tests, and a Zenoh session of the test's own to query and poke them.

Two topologies: "peer" (the README's: the slave listens on the pair's endpoint, the master
connects to it) and "router" (`ammt router` listens on the endpoint, master and slave
connect to it as clients).

The test's own session: through a router, a client of it, as the tools are. In the peer
set-up a client of the slave reaches the master only through the slave, which the tests
kill and stall; so there the master also listens on a second loopback endpoint
(`master_endpoint`) and the test's session is a peer connected to both. `master_listens=
False` keeps the README's set-up exactly (the master listens nowhere), and the test's
session is then a client of the slave, as `ammt status` is."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from bridge.app.demo import free_port
from bridge.net.transport import TransportConfig, open_session, query_control
from bridge.wire.auth import load_key
from bridge.wire.control import ControlAuth


class Pair:
    def __init__(
        self,
        tmp: Path,
        scheme: str = "adaptive",
        delay_ms: float = 50.0,
        duration_s: float = 20.0,
        extra_master: list[str] | None = None,
        extra_slave: list[str] | None = None,
        topology: str = "peer",
        master_listens: bool = True,
        key: Path | None = None,
    ) -> None:
        """`key`: the pair key file both services get (`--key`); the test's status and link
        queries are then sealed with it, as `ammt status --key` does."""
        assert topology in TOPOLOGIES, topology
        self.topology = topology
        self.master_listens = master_listens and topology == "peer"
        self.router: subprocess.Popen | None = None
        self.tmp = tmp
        self.port = free_port()
        self.pair = f"t{os.getpid()}x{self.port}"
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.master_endpoint: str | None = None
        if self.master_listens:
            port = free_port()
            while port == self.port:
                port = free_port()
            self.master_endpoint = f"tcp/127.0.0.1:{port}"
        self.scheme, self.delay_ms, self.duration_s = scheme, delay_ms, duration_s
        self.extra_master, self.extra_slave = extra_master or [], extra_slave or []
        self.key = key
        self.control = None
        if key is not None:
            self.control = ControlAuth(load_key(key), self.pair)
            self.extra_master = ["--key", str(key), *self.extra_master]
            self.extra_slave = ["--key", str(key), *self.extra_slave]
        self.master: subprocess.Popen | None = None
        self.slave: subprocess.Popen | None = None
        self.session: zenoh.Session | None = None
        self.n_slave = 0

    def _spawn(self, role: str, args: list[str], log: Path) -> subprocess.Popen:
        fh = open(log, "w")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        p = subprocess.Popen(
            [sys.executable, "-m", "bridge.cli", role, *args],
            stdout=fh,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
        )
        fh.close()
        return p

    def common(self) -> list[str]:
        return ["--pair", self.pair, "--scheme", self.scheme, "--delay-ms", str(self.delay_ms)]

    def start_router(self, timeout_s: float = 30.0) -> None:
        """`ammt router` listening on the pair's endpoint (started by the first service of a
        "router" pair)."""
        log = self.tmp / "router.log"
        self.router = self._spawn(
            "router", ["--listen", self.endpoint, "--name", f"r{self.port}"], log
        )
        wait_for(
            lambda: "ready: router" in log.read_text(),
            timeout_s,
            lambda: f"router did not start: {log.read_text()[-2000:]}",
        )

    def _endpoints(self, role: str) -> list[str]:
        if self.topology == "router":
            if self.router is None:
                self.start_router()
            return ["--mode", "client", "--connect", self.endpoint]
        if role == "slave":
            return ["--listen", self.endpoint]
        listen = ["--listen", self.master_endpoint] if self.master_endpoint else []
        return ["--connect", self.endpoint, *listen]

    def start_slave(self, timeout_s: float = 30.0) -> None:
        self.n_slave += 1
        log = self.tmp / f"slave{self.n_slave}.log"
        self.slave = self._spawn(
            "slave",
            [
                *self.common(),
                *self._endpoints("slave"),
                "--out",
                str(self.tmp / f"slave{self.n_slave}"),
                "--log",
                str(self.tmp / f"slave{self.n_slave}.mcap"),
                *self.extra_slave,
            ],
            log,
        )
        wait_for(
            lambda: "ready on" in log.read_text(),
            timeout_s,
            lambda: f"slave did not start: {log.read_text()[-2000:]}",
        )

    def start_master(self) -> None:
        self.master = self._spawn(
            "master",
            [
                *self.common(),
                *self._endpoints("master"),
                "--duration",
                str(self.duration_s),
                "--out",
                str(self.tmp / "master"),
                "--log",
                str(self.tmp / "master.mcap"),
                *self.extra_master,
            ],
            self.tmp / "master.log",
        )

    def open_session(self) -> zenoh.Session:
        """The test's session: a peer connected to the slave and the master when the master
        listens, else a client of the pair's endpoint (the slave's or the router's), like the
        tools (a peer there would see only what it is connected to directly)."""
        if self.session is None:
            if self.master_endpoint:
                tc = TransportConfig(pair=self.pair, connect=(self.endpoint, self.master_endpoint))
            else:
                tc = TransportConfig(pair=self.pair, mode="client", connect=(self.endpoint,))
            self.session = open_session(tc)
        return self.session

    def query(self, selector: str, timeout: float = 2.0) -> dict | None:
        """The first answer to a status or link query (an error reply as {"error": ...}),
        None when nobody answered. On a keyed pair it is sealed, as `ammt link --key`
        seals it (`query_control`)."""
        purpose = selector.partition("?")[0].rsplit("/", 1)[-1]
        for _, ok, value in query_control(
            self.open_session(), selector, purpose, self.control, timeout=timeout
        ):
            return value if ok else {"error": value}
        return None

    def status(self, role: str) -> dict | None:
        return self.query(f"ammt/{self.pair}/{role}/status")

    def wait_master_state(self, pred, timeout_s: float, what: str) -> dict:
        box: dict = {}

        def check() -> bool:
            st = self.status("master")
            if st is not None and pred(st):
                box.update(st)
                return True
            return False

        wait_for(
            check,
            timeout_s,
            lambda: f"master never reached {what}: {(self.tmp / 'master.log').read_text()[-2000:]}",
        )
        return box

    def stop(self, role: str, timeout_s: float = 15.0) -> int:
        p = {"master": self.master, "slave": self.slave, "router": self.router}[role]
        if p is None:
            return 0
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
        try:
            return p.wait(timeout_s)
        except subprocess.TimeoutExpired:  # a hung session: the failure the tests look for
            p.kill()
            p.wait()
            raise AssertionError(f"{role} did not exit within {timeout_s} s of SIGINT") from None

    def wait_master(self, timeout_s: float) -> int:
        assert self.master is not None
        try:
            return self.master.wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"master still running after {timeout_s} s") from None

    def summary(self, role: str, n: int | None = None) -> dict:
        d = self.tmp / ("master" if role == "master" else f"slave{n or self.n_slave}")
        return json.loads((d / "summary.json").read_text())

    def close(self) -> None:
        if self.session is not None:  # first: the router it is connected to goes next
            self.session.close()
            self.session = None
        for p in (self.master, self.slave, self.router):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()


def pair_params_digest() -> str:
    """The parameter digest of the default [control] settings, the pair's: an outsider
    needs no refusal to know it (the defaults are public)."""
    from bridge.logs.session import jsonable
    from bridge.net.pairing import status_digest
    from bridge.services.config import SlaveServiceConfig

    return status_digest(jsonable(SlaveServiceConfig().control))


TOPOLOGIES = ("peer", "router")


def listening(pid: int) -> set[str]:
    """The TCP addresses process `pid` listens on ("127.0.0.1:7447", "[::]:0"...), from
    /proc (the sockets of the network namespace whose inode is one of the process's fds)."""
    inodes = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in fd_dir.iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = set()
    for name, family in (("tcp", socket.AF_INET), ("tcp6", socket.AF_INET6)):
        path = Path(f"/proc/{pid}/net/{name}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            f = line.split()
            if f[3] != "0A" or f[9] not in inodes:  # 0A: LISTEN
                continue
            hexaddr, hexport = f[1].split(":")
            raw = bytes.fromhex(hexaddr)
            if sys.byteorder == "little":  # /proc prints each 32-bit word in host order
                raw = b"".join(raw[i : i + 4][::-1] for i in range(0, len(raw), 4))
            host = socket.inet_ntop(family, raw)
            out.add(f"{host if family == socket.AF_INET else f'[{host}]'}:{int(hexport, 16)}")
    return out


def wait_for(pred, timeout_s: float, message) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            if pred():
                return
        except (OSError, ValueError, TypeError, KeyError):
            pass  # a status query unanswered (None) on a loaded machine: asked again
        time.sleep(0.05)
    raise AssertionError(message())


def matched_publisher(session: zenoh.Session, key: str, timeout_s: float = 30.0):
    """A publisher on `key` once a subscriber has been seen for it: a put before the
    subscriber's declaration has reached this session goes nowhere (a fixed pause was
    not enough on a loaded machine: a test's 1000 puts all lost)."""
    pub = session.declare_publisher(key)
    wait_for(
        lambda: pub.matching_status.matching,
        timeout_s,
        lambda: f"no subscriber for {key} seen in {timeout_s} s",
    )
    return pub
