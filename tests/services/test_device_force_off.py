"""A haptic device that turns its forces off by itself (the force button, its firmware
watchdog) in the middle of contact: the operator feels nothing from then on, so the master
must command the slave no force either. Master and slave services in this process (their
loops in servo processes), the slave on the simulated robot, the master on the simulated
device wrapped so that its forces go off when the test writes a file."""

from __future__ import annotations

import functools
import os
import threading
import time

import numpy as np
import pytest

from bridge.app import registry
from bridge.app.demo import free_port
from bridge.services.config import MasterServiceConfig, SlaveServiceConfig
from bridge.services.master import MasterService
from bridge.services.slave import SlaveService

pytestmark = pytest.mark.slow


class ForcesGoOff:
    """The simulated device, whose forces go off (and stay off) once the file `flag`
    exists (the device lives in the servo process: the test reaches it through a file)."""

    def __init__(self, inner, flag: str) -> None:
        self.inner = inner
        self.flag = flag
        self._off = False

    def _is_off(self) -> bool:
        self._off = self._off or os.path.exists(self.flag)
        return self._off

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def __enter__(self):
        self.inner.__enter__()
        return self

    def __exit__(self, *exc):
        return self.inner.__exit__(*exc)

    @property
    def forces_enabled(self) -> bool:
        return not self._is_off()

    def set_force(self, f) -> None:
        self.inner.set_force((0.0, 0.0, 0.0) if self._is_off() else f)


def make_forces_go_off(m_cfg: MasterServiceConfig, flag: str) -> ForcesGoOff:
    return ForcesGoOff(registry.make_haptic(m_cfg.device, registry.sim_context(m_cfg)), flag)


def test_a_device_side_force_off_commands_the_slave_no_force(tmp_path):
    port = free_port()
    pair = f"fo{port}"
    ep = f"tcp/127.0.0.1:{port}"
    overrides = {"transport": {"pair": pair}, "link": {"delay_ms": 10.0}}
    s_cfg = registry.load_config(
        SlaveServiceConfig,
        None,
        {
            **overrides,
            "transport": {"pair": pair, "listen": [ep]},
        },
    )
    m_cfg = registry.load_config(
        MasterServiceConfig,
        None,
        {
            **overrides,
            "transport": {"pair": pair, "connect": [ep]},
            "master": {"duration_s": 14.0},
        },
    )
    flag = tmp_path / "forces-off"
    slave = SlaveService(
        s_cfg,
        functools.partial(
            registry.make_robot_and_sensor, s_cfg.robot, s_cfg.sensor, registry.sim_context(s_cfg)
        ),
        out=tmp_path / "slave",
    )
    master = MasterService(
        m_cfg, functools.partial(make_forces_go_off, m_cfg, str(flag)), out=tmp_path / "master"
    )
    stop_s, stop_m = threading.Event(), threading.Event()
    results: dict = {}
    ts = threading.Thread(target=lambda: results.update(slave=slave.run(stop_s)))
    ts.start()
    try:
        t_end = time.monotonic() + 30
        while slave.state != "running":
            assert time.monotonic() < t_end and ts.is_alive()
            time.sleep(0.05)
        tm = threading.Thread(target=lambda: results.update(master=master.run(stop_m)))
        tm.start()
        t_end = time.monotonic() + 40
        while not (master.state == "running" and master.status()["f_md"] > 3.0):  # pressing
            assert time.monotonic() < t_end and tm.is_alive()
            time.sleep(0.02)
        flag.touch()
        t_off = time.monotonic()
        time.sleep(1.5)
        f_e_after = slave.status()["f_e"]
        stop_m.set()
        tm.join(20)
        assert not tm.is_alive()
    finally:
        stop_m.set()
        stop_s.set()
        ts.join(20)
    assert time.monotonic() - t_off > 1.0
    s = np.loadtxt(tmp_path / "slave" / "series.csv", delimiter=",", skiprows=1, ndmin=2)
    m = np.loadtxt(tmp_path / "master" / "series.csv", delimiter=",", skiprows=1, ndmin=2)
    assert m[:, 3].max() > 3.0  # f_md reached the press before
    # after the force-off the master sends f_md * 0 and the slave lets go: its measured
    # force falls from the press (about 4 N) to near zero within the 30 N/s rate limit
    assert f_e_after < 0.5, f_e_after
    assert s[:, 3].max() < 7.5
