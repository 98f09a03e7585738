"""Starting master and slave services as subprocesses on 127.0.0.1 for the two-process
tests, and a Zenoh session of the test's own to query and poke them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from bridge.app.demo import free_port
from bridge.net.transport import TransportConfig, open_session


class Pair:
    def __init__(
        self,
        tmp: Path,
        scheme: str = "adaptive",
        delay_ms: float = 50.0,
        duration_s: float = 20.0,
        extra_master: list[str] | None = None,
        extra_slave: list[str] | None = None,
    ) -> None:
        self.tmp = tmp
        self.port = free_port()
        self.pair = f"t{os.getpid()}x{self.port}"
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.scheme, self.delay_ms, self.duration_s = scheme, delay_ms, duration_s
        self.extra_master, self.extra_slave = extra_master or [], extra_slave or []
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

    def start_slave(self, timeout_s: float = 30.0) -> None:
        self.n_slave += 1
        log = self.tmp / f"slave{self.n_slave}.log"
        self.slave = self._spawn(
            "slave",
            [
                *self.common(),
                "--listen",
                self.endpoint,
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
                "--connect",
                self.endpoint,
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
        if self.session is None:
            self.session = open_session(TransportConfig(pair=self.pair, connect=(self.endpoint,)))
        return self.session

    def query(self, key: str, timeout: float = 2.0) -> dict | None:
        for r in self.open_session().get(key, timeout=timeout):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
            return {"error": json.loads(r.err.payload.to_bytes())}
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
        p = self.master if role == "master" else self.slave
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
        for p in (self.master, self.slave):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        if self.session is not None:
            self.session.close()
            self.session = None


def wait_for(pred, timeout_s: float, message) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            if pred():
                return
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    raise AssertionError(message())
