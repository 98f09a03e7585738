"""The real drivers in the services: configs that swap them in, the protocol stand-ins,
`ammt devices check`, and the one-line errors of missing hardware."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bridge.app.demo import free_port

CONFIGS = Path(__file__).resolve().parents[2] / "configs"

pytestmark = pytest.mark.slow  # every test here starts other processes


def cli(*args: str, timeout: float = 150, env: dict | None = None):
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def test_demo_with_the_slave_on_the_fri_and_netft_drivers(tmp_path):
    p = cli(
        "demo",
        "--slave-config",
        str(CONFIGS / "slave-sim-fri.toml"),
        "--json",
        "--out",
        str(tmp_path),
    )
    assert p.returncode == 0, p.stderr + (tmp_path / "slave.log").read_text()[-2000:]
    s = json.loads(p.stdout)
    assert s["stable"] is True
    assert s["max_force_jump_N"] < 1e-9
    assert s["mean_force_window_N"] > 3.0  # the press reached and held about 4 N
    st = (tmp_path / "standins.log").read_text()
    assert "ready:" in st and "stopped" in st
    slave = json.loads((tmp_path / "slave" / "summary.json").read_text())
    assert slave["episode"] >= 1 and slave["segment"] > 10  # it estimated through the drivers


def test_devices_check_reports_each_device(tmp_path):
    p = cli("devices", "check", "-c", str(CONFIGS / "slave.toml"))
    assert p.returncode == 0 and p.stdout.count(" ok ") == 2, p.stdout
    # nothing is listening: one clear line per device, non-zero exit, no traceback
    p = cli("devices", "check", "-c", str(CONFIGS / "slave-sim-fri.toml"))
    assert p.returncode == 1
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 2 and all("FAIL" in ln for ln in lines)
    assert "no FRI controller message on 127.0.0.1:30200" in lines[0]
    assert "Net F/T" in lines[1]
    assert "Traceback" not in p.stderr
    # with the stand-ins running, both drivers come up
    log = open(tmp_path / "standins.log", "w")
    hw = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "standins", "-c", str(CONFIGS / "slave-sim-fri.toml")],
        stdout=log,
        stderr=log,
    )
    try:
        t_end = time.monotonic() + 20
        while "ready:" not in (tmp_path / "standins.log").read_text():
            assert time.monotonic() < t_end and hw.poll() is None
            time.sleep(0.05)
        p = cli("devices", "check", "-c", str(CONFIGS / "slave-sim-fri.toml"))
        assert p.returncode == 0, p.stdout + p.stderr
        assert "session" in p.stdout and "Hz" in p.stdout
    finally:
        hw.send_signal(2)
        hw.wait(10)
        log.close()


def test_missing_force_dimension_sdk_is_one_line(tmp_path):
    env = {**os.environ, "FDSDK": str(tmp_path), "HOME": str(tmp_path)}
    if Path("/usr/local/lib/libdrd.so").exists():
        pytest.skip("a real libdrd is installed in /usr/local/lib")
    p = cli("master", "-c", str(CONFIGS / "master-delta3.toml"), "--no-log", "--insecure", env=env)
    assert p.returncode == 1
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("ammt master:")]
    assert len(lines) == 1 and "Force Dimension" in lines[0]
    assert "Traceback" not in p.stderr


def test_fri_controller_that_never_answers_is_one_line():
    p = cli(
        "slave",
        "-c",
        str(CONFIGS / "slave-sim-fri.toml"),
        "--no-log",
        "--insecure",
        "--listen",
        f"tcp/127.0.0.1:{free_port()}",
    )
    assert p.returncode == 1
    assert "no FRI controller message on 127.0.0.1:30200 within 2 s" in p.stderr
    assert "Traceback" not in p.stderr


def test_mismatched_sim_and_real_drivers_are_refused(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('[robot]\ndriver = "fri"\n')
    p = cli(
        "slave",
        "-c",
        str(cfg),
        "--no-log",
        "--insecure",
        "--listen",
        f"tcp/127.0.0.1:{free_port()}",
    )
    assert p.returncode == 1 and "simulated sensor" in p.stderr
    cfg.write_text('[robot]\ndriver = "fri"\nspeed = 3\n')
    p = cli("slave", "-c", str(cfg), "--no-log", "--insecure")
    assert p.returncode == 2 and "'speed' is not an option of driver 'fri'" in p.stderr
    cfg.write_text('[device]\ndriver = "haptx"\n')
    p = cli("master", "-c", str(cfg), "--no-log", "--insecure")
    assert p.returncode == 2 and "available: sim, forcedimension" in p.stderr
