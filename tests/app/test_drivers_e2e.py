"""The real drivers in the services: configs that swap them in, the protocol stand-ins,
`ammt devices check`, and the one-line errors of missing hardware.

Ports: no test here binds a fixed port on a shared address. The stand-ins and the drivers
take their ports from the config, so each test writes a copy of configs/slave-sim-fri.toml
with free ones (`bridge.app.demo.standin_config`, which `ammt demo` uses too); the test of
`ammt standins` on its default ports (30200, 49152) runs in a private network namespace.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from bridge.app.demo import free_port, standin_config
from bridge.control.params import ControlParams

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SLAVE_FRI = CONFIGS / "slave-sim-fri.toml"

pytestmark = pytest.mark.slow  # every test here starts other processes


def cli(*args: str, timeout: float = 150, env: dict | None = None):
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def free_config(tmp_path: Path) -> tuple[Path, dict]:
    """configs/slave-sim-fri.toml with free FRI and Net F/T ports."""
    return standin_config(SLAVE_FRI, tmp_path / "slave-sim-fri.toml")


def wait_for(path: Path, needle: str, proc: subprocess.Popen, timeout: float = 30) -> None:
    t_end = time.monotonic() + timeout
    while needle not in (path.read_text() if path.exists() else ""):
        assert time.monotonic() < t_end and proc.poll() is None, path.read_text()
        time.sleep(0.05)


def test_demo_with_the_slave_on_the_fri_and_netft_drivers(tmp_path):
    p = cli("demo", "--slave-config", str(SLAVE_FRI), "--json", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr + (tmp_path / "slave.log").read_text()[-2000:]
    s = json.loads(p.stdout)
    assert s["stable"] is True, p.stdout
    assert s["max_force_jump_N"] < 1e-9
    assert s["mean_force_window_N"] > 3.0  # the press reached and held about 4 N
    st = (tmp_path / "standins.log").read_text()
    assert "ready:" in st and "stopped" in st
    # the stand-ins and the drivers ran on free ports, not the config's 30200 and 49152
    cfg = (tmp_path / "slave-standins.toml").read_text()
    assert "port = 30200" not in cfg and "port = 49152" not in cfg
    assert "FRI controller on 127.0.0.2:" in st and ":30200 " not in st
    slave = json.loads((tmp_path / "slave" / "summary.json").read_text())
    assert slave["episode"] >= 1 and slave["segment"] > 10  # it estimated through the drivers
    # where SCHED_FIFO is granted the drivers' I/O threads and the stand-ins' run at it
    # (the machine's load starved them: repeated samples); where not, each says so
    sv = slave["servo"]
    if sv["sched"].startswith("SCHED_FIFO"):
        io = sv["io_threads"]
        assert io.startswith("SCHED_FIFO 69: "), sv
        # the two the drivers declare, no other thread of the servo's process
        names = sorted(n.split("-")[0] for n in io.removeprefix("SCHED_FIFO 69: ").split(", "))
        assert names == ["fri", "netft"], sv
        assert "threads: SCHED_FIFO 40" in st, st
    else:
        assert "io_threads" not in sv and "threads: SCHED_OTHER" in st, (sv, st)


def test_devices_check_reports_each_device(tmp_path):
    p = cli("devices", "check", "-c", str(CONFIGS / "slave.toml"))
    assert p.returncode == 0 and p.stdout.count(" ok ") == 2, p.stdout
    cfg, ports = free_config(tmp_path)
    # nothing is listening: one clear line per device, non-zero exit, no traceback
    p = cli("devices", "check", "-c", str(cfg))
    assert p.returncode == 1
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 2 and all("FAIL" in ln for ln in lines)
    assert f"no FRI controller message on 127.0.0.1:{ports['fri_port']}" in lines[0]
    assert "Net F/T" in lines[1]
    assert "Traceback" not in p.stderr
    # with the stand-ins running, both drivers come up
    log_path = tmp_path / "standins.log"
    log = open(log_path, "w")
    hw = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "standins", "-c", str(cfg)], stdout=log, stderr=log
    )
    try:
        wait_for(log_path, "ready:", hw)
        assert f"FRI controller on 127.0.0.2:{ports['fri_port']} sending to 127.0.0.1:" in (
            log_path.read_text()
        )
        p = cli("devices", "check", "-c", str(cfg))
        assert p.returncode == 0, p.stdout + p.stderr
        assert "session" in p.stdout and "Hz" in p.stdout
        # a real controller's session: it starts in MONITORING_WAIT, never IDLE
        assert "session IDLE" not in p.stdout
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


def test_fri_controller_that_never_answers_is_one_line(tmp_path):
    cfg, ports = free_config(tmp_path)
    p = cli(
        "slave",
        "-c",
        str(cfg),
        "--no-log",
        "--insecure",
        "--listen",
        f"tcp/127.0.0.1:{free_port()}",
    )
    assert p.returncode == 1
    assert f"no FRI controller message on 127.0.0.1:{ports['fri_port']} within 2 s" in p.stderr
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


def _private_network() -> str | None:
    """Why a private network namespace cannot be made here (None: it can)."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip not installed"
    p = subprocess.run(
        ["unshare", "--net", "ip", "link", "set", "lo", "up"], capture_output=True, text=True
    )
    return None if p.returncode == 0 else f"no private network namespace: {p.stderr.strip()}"


IN_NAMESPACE = textwrap.dedent(
    """
    import json, socket, subprocess, sys, time
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    cfg, out, log_path = sys.argv[1:4]
    log = open(log_path, "w")
    hw = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "standins", "-c", cfg], stdout=log, stderr=log
    )
    result = {}
    try:
        t_end = time.monotonic() + 30
        while "ready:" not in open(log_path).read():
            if time.monotonic() > t_end or hw.poll() is not None:
                raise SystemExit("ammt standins did not start: " + open(log_path).read())
            time.sleep(0.05)
        held = []  # the default ports are taken by the running stand-ins
        for host, port in (("127.0.0.2", 30200), ("127.0.0.1", 49152)):
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                try:
                    s.bind((host, port))
                except OSError:
                    held.append(f"{host}:{port}")
        result["held"] = held
        p = subprocess.run(
            [sys.executable, "-m", "bridge.cli", "demo", "--slave-config", cfg, "--json",
             "--out", out],
            capture_output=True, text=True, timeout=200,
        )
        result.update(rc=p.returncode, stdout=p.stdout, stderr=p.stderr[-3000:])
        result["standins_alive"] = hw.poll() is None
    finally:
        hw.send_signal(2)
        hw.wait(10)
        log.close()
    print(json.dumps(result))
    """
)


def test_demo_runs_while_ammt_standins_holds_the_default_ports(tmp_path):
    """`ammt standins -c configs/slave-sim-fri.toml` on its default ports (127.0.0.2:30200,
    127.0.0.1:49152) and the demo with its own stand-ins next to it: the demo picks free
    ports and passes them to the slave's drivers. In a private network namespace, so that
    the default ports are bound on nobody else's loopback."""
    why = _private_network()
    if why is not None:
        pytest.skip(why)
    log_path = tmp_path / "standins-default.log"
    p = subprocess.run(
        [
            "unshare",
            "--net",
            sys.executable,
            "-c",
            IN_NAMESPACE,
            str(SLAVE_FRI),
            str(tmp_path / "demo"),
            str(log_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=Path(__file__).resolve().parents[2],
    )
    assert p.returncode == 0, p.stdout + p.stderr
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["held"] == ["127.0.0.2:30200", "127.0.0.1:49152"]
    assert r["standins_alive"], log_path.read_text()
    assert r["rc"] == 0, r["stderr"] + (tmp_path / "demo" / "slave.log").read_text()[-2000:]
    s = json.loads(r["stdout"])
    # the press ran through the demo's own stand-ins, within the master's force cap. Not
    # its stability: with two stand-ins, the demo and another test on two cores, the
    # simulated hardware was starved in some CI runs (FRI quality POOR, most readings
    # repeats; before the stand-ins and the drivers' I/O threads ran at SCHED_FIFO, and
    # the hypervisor's steal time still can); the stand-ins demo test above checks that.
    assert s["task_completed"] is True and s["mean_force_window_N"] > 2.0, r["stdout"]
    assert s["max_abs_force_N"] <= ControlParams().f_max, r["stdout"]
    # the running stand-ins saw no client of the demo's: their controller never got an answer
    default = log_path.read_text()
    assert "ready: FRI controller on 127.0.0.2:30200 sending to 127.0.0.1:30200" in default
    assert "FRI stand-in: 0 answers" in default and "session MONITORING_WAIT" in default
    demo_st = (tmp_path / "demo" / "standins.log").read_text()
    assert "ready:" in demo_st and "127.0.0.2:30200" not in demo_st
    m = re.search(r"FRI stand-in: (\d+) answers .*, (\d+) commands applied", demo_st)
    assert m and int(m.group(1)) > 1000 and int(m.group(2)) > 100, demo_st
