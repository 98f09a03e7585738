"""`ammt demo`: master and slave as two processes on loopback, then a summary.

It starts `ammt slave` and `ammt master` (simulated drivers, a fresh pair name and a free
port on 127.0.0.1), waits for the master's operator to finish the task, stops the slave
with SIGINT, and merges the two services' summaries. Nothing outside this machine is used.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port(*hosts: str) -> int:
    """A UDP port that is free on every one of `hosts` (default 127.0.0.1) right now: the
    first host's free port, checked by binding it on the others too."""
    hosts = hosts or ("127.0.0.1",)
    for _ in range(200):
        socks: list[socket.socket] = []
        try:
            first = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(first)
            first.bind((hosts[0], 0))
            port = first.getsockname()[1]
            for h in hosts[1:]:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((h, port))
            return port
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError(f"no UDP port free on all of {', '.join(hosts)}")


def _toml_key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "-_" for c in k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != v:
            return "nan"
        if v in (float("inf"), float("-inf")):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def toml_dumps(doc: dict[str, Any]) -> str:
    """A config document (what `tomllib` reads: tables, strings, numbers, booleans, arrays)
    as TOML text that reads back equal."""
    out: list[str] = []

    def table(d: dict[str, Any], path: list[str]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if path and (scalars or not any(isinstance(v, dict) for v in d.values())):
            out.append("[" + ".".join(_toml_key(k) for k in path) + "]")
        out.extend(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in scalars.items())
        if scalars or path:
            out.append("")
        for k, v in d.items():
            if isinstance(v, dict):
                table(v, [*path, k])

    table(doc, [])
    return "\n".join(out).rstrip() + "\n"


def standin_config(
    slave_config: str | Path,
    path: Path,
    fri_port: int | None = None,
    netft_port: int | None = None,
) -> tuple[Path, dict[str, Any]]:
    """Write to `path` a copy of a slave config for the FRI and Net F/T stand-ins whose
    ports are free ones (or the given ones): [robot] port (free on the driver's bind_host and
    on the stand-in controller's controller_host; a controller_port of the table gets a free
    one of its own) and [sensor] port. Returns the path and {"fri_port", "controller_host",
    "controller_port", "client_host", "netft_port"}; `ammt standins` and the slave both read
    the copy, so the drivers and the stand-ins agree and none of the config's fixed ports is
    bound (another `ammt standins` may hold them)."""
    from bridge.wire.config import load_toml
    from sim_backends.standins.fri import CONTROLLER_LOOPBACK

    doc = load_toml(slave_config)
    robot = dict(doc.get("robot", {}))
    sensor = dict(doc.get("sensor", {}))
    client = str(robot.get("bind_host", "127.0.0.1"))
    controller = str(robot.get("controller_host", CONTROLLER_LOOPBACK))
    if controller == client and "controller_port" not in robot:
        controller = CONTROLLER_LOOPBACK  # the stand-in needs an address of its own
    robot["controller_host"] = controller
    robot["port"] = fri_port or free_udp_port(client, controller)
    if "controller_port" in robot:
        robot["controller_port"] = free_udp_port(controller)
    sensor["port"] = netft_port or free_udp_port(str(sensor.get("host", "127.0.0.1")))
    doc = {**doc, "robot": robot, "sensor": sensor}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        f"# {slave_config} with free ports for the stand-ins (written by ammt demo)\n"
        + toml_dumps(doc)
    )
    return path, {
        "fri_port": robot["port"],
        "client_host": client,
        "controller_host": controller,
        "controller_port": robot.get("controller_port", robot["port"]),
        "netft_port": sensor["port"],
    }


class _Clock:
    """A tqdm bar of seconds elapsed on stderr (`enabled`, else nothing): `at(t)` moves it."""

    def __init__(self, desc: str, total: float | None, enabled: bool) -> None:
        self.bar = None
        if enabled:
            from tqdm import tqdm

            fmt = "{desc}: {bar}| {n:.0f}/{total:.0f} s" if total else "{desc}: {n:.0f} s"
            self.bar = tqdm(
                total=total, desc=desc, file=sys.stderr, bar_format=fmt, leave=False, delay=2
            )

    def at(self, t: float) -> None:
        if self.bar is not None:
            t = min(t, self.bar.total) if self.bar.total else t
            self.bar.update(t - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _wait_for_line(
    path: Path,
    needle: str,
    proc: subprocess.Popen,
    timeout_s: float,
    clock: _Clock | None = None,
) -> bool:
    t0 = time.monotonic()
    t_end = t0 + timeout_s
    try:
        while time.monotonic() < t_end:
            if path.exists() and needle in path.read_text(errors="replace"):
                return True
            if proc.poll() is not None:
                return False
            if clock is not None:
                clock.at(time.monotonic() - t0)
            time.sleep(0.05)
        return False
    finally:
        if clock is not None:
            clock.close()


def _stop(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return -9
    return proc.returncode


def _last_line(path: Path) -> str:
    lines = (
        [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
        if path.exists()
        else []
    )
    return lines[-1] if lines else "(no output)"


def _wants_standins(slave_config: str) -> bool:
    from bridge.wire.config import load_toml

    st = load_toml(slave_config).get("standins", {})
    return bool(st.get("fri") or st.get("netft"))


def service_cmd(role: str, args: list[str]) -> list[str]:
    return [sys.executable, "-m", "bridge.cli", role, *args]


def _service_args(
    pair: str,
    endpoint: str,
    out: Path,
    scheme: str,
    delay_ms: float,
    task: str,
    duration_s: float,
    seed: int,
    master_rate_hz: float,
    master_config: str | None,
    slave_config: str | None,
    extra_master: list[str] | None,
    extra_slave: list[str] | None,
) -> tuple[list[str], list[str]]:
    """The command lines of `ammt slave` and `ammt master` (without the command). Both get
    the run's fresh pair key (`out/pair.key`, made by `run_demo`)."""
    common = [
        "--key",
        str(out / "pair.key"),
        "--pair",
        pair,
        "--scheme",
        scheme,
        "--delay-ms",
        str(delay_ms),
        "--task",
        task,
        "--seed",
        str(seed),
    ]
    slave_args = [
        *(["-c", slave_config] if slave_config else []),
        *common,
        "--listen",
        endpoint,
        "--out",
        str(out / "slave"),
        "--log",
        str(out / "slave.mcap"),
        *(extra_slave or []),
    ]
    master_args = [
        *(["-c", master_config] if master_config else []),
        *common,
        "--connect",
        endpoint,
        "--rate-hz",
        str(master_rate_hz),
        "--duration",
        str(duration_s),
        "--out",
        str(out / "master"),
        "--log",
        str(out / "master.mcap"),
        *(extra_master or []),
    ]
    return slave_args, master_args


def check_demo(
    scheme: str = "adaptive",
    delay_ms: float = 50.0,
    task: str = "press",
    duration_s: float = 20.0,
    seed: int = 0,
    master_rate_hz: float = 1000.0,
    master_config: str | None = None,
    slave_config: str | None = None,
    extra_master: list[str] | None = None,
    extra_slave: list[str] | None = None,
    *,
    service_config: Callable[[str, list[str]], Any],
) -> None:
    """Load the slave's and the master's configs as their processes will, and the
    stand-ins' when the slave config wants them: `ConfigError` before anything starts,
    nothing written, no socket. `service_config(role, argv)` is the config `ammt <role>
    argv` runs with (the app's: `bridge.app.cli.services.service_config_of`)."""
    from bridge.wire.config import ConfigError

    slave_args, master_args = _service_args(
        "demo",
        "tcp/127.0.0.1:7447",  # a placeholder: run_demo picks a free port after the check
        Path("demo-out"),
        scheme,
        delay_ms,
        task,
        duration_s,
        seed,
        master_rate_hz,
        master_config,
        slave_config,
        extra_master,
        extra_slave,
    )
    cfgs = {}
    for role, argv in (("slave", slave_args), ("master", master_args)):
        try:
            cfgs[role] = service_config(role, argv)
        except ConfigError as e:  # "command line: ..." or "config: ..."
            raise ConfigError(f"the {role}'s {e}", detail=f"the {role}'s {e.detail}") from None
    if slave_config and _wants_standins(slave_config):
        robot, sensor = cfgs["slave"].robot.driver, cfgs["slave"].sensor.driver
        if robot != "fri" or sensor != "netft":
            raise ConfigError(
                f'{slave_config}: [standins] are for [robot] driver = "fri" and [sensor] '
                f'driver = "netft" (got {robot}, {sensor})'
            )


def run_demo(
    out: Path,
    scheme: str = "adaptive",
    delay_ms: float = 50.0,
    task: str = "press",
    duration_s: float = 20.0,
    seed: int = 0,
    master_rate_hz: float = 1000.0,
    master_config: str | None = None,
    slave_config: str | None = None,
    extra_master: list[str] | None = None,
    extra_slave: list[str] | None = None,
    secure: bool = False,
    say=lambda s: print(s, file=sys.stderr, flush=True),
    progress: bool = False,
    *,
    service_config: Callable[[str, list[str]], Any],
) -> tuple[int, dict]:
    """Run the demo; returns (exit code, summary). Logs and per-service outputs go to out/.
    Both services' configs are checked first (`check_demo`: `ConfigError`, nothing started).
    `secure`: a fresh CA and certificates in out/certs (`ammt certs init`), the link TLS
    with mutual authentication and access control. `service_config`: as in
    `check_demo`."""
    settings: dict[str, Any] = dict(
        scheme=scheme,
        delay_ms=delay_ms,
        task=task,
        duration_s=duration_s,
        seed=seed,
        master_rate_hz=master_rate_hz,
        master_config=master_config,
        slave_config=slave_config,
        extra_master=extra_master,
        extra_slave=extra_slave,
    )
    check_demo(**settings, service_config=service_config)
    out.mkdir(parents=True, exist_ok=True)
    from bridge.wire.auth import generate_key

    generate_key(out / "pair.key")  # a fresh pair key per run: every message authenticated
    port = free_port()
    pair = f"demo{os.getpid()}x{port}"
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}"
    standin_cfg = None
    if slave_config and _wants_standins(slave_config):
        # the stand-ins and the slave's drivers on free ports (a copy of the slave config),
        # never the config's fixed ones: another `ammt standins` may be running on those
        standin_cfg, ports = standin_config(slave_config, out / "slave-standins.toml")
        settings["slave_config"] = str(standin_cfg)
    slave_args, master_args = _service_args(pair, endpoint, out, **settings)
    if secure:
        from bridge.net.certs import init_certs

        certs = out / "certs"
        init_certs(certs, pair, hosts=("127.0.0.1",), force=True)
        for role, argv in (("slave", slave_args), ("master", master_args)):
            argv += [
                "--tls-ca",
                str(certs / "ca.pem"),
                "--tls-cert",
                str(certs / f"{role}.pem"),
                "--tls-key",
                str(certs / f"{role}.key"),
            ]
        say(f"demo: mutual TLS with access control, certificates in {certs}")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    slave_log, master_log = out / "slave.log", out / "master.log"
    standins = None
    if standin_cfg is not None:
        st_log = out / "standins.log"
        with open(st_log, "w") as fh:
            standins = subprocess.Popen(
                service_cmd(
                    "standins", ["-c", str(standin_cfg), "--task", task, "--seed", str(seed)]
                ),
                stdout=fh,
                stderr=fh,
                env=env,
                stdin=subprocess.DEVNULL,
            )
        if not _wait_for_line(st_log, "ready:", standins, 30.0):
            say(f"demo: the hardware stand-ins did not start: {_last_line(st_log)}")
            _stop(standins)
            return 1, {}
        say(
            f"demo: FRI and Net F/T stand-ins ready (FRI controller "
            f"{ports['controller_host']}:{ports['controller_port']} to the driver on "
            f"{ports['client_host']}:{ports['fri_port']}, Net F/T on UDP {ports['netft_port']}; "
            "the slave runs the real fri and netft drivers against them)"
        )
    say(f"demo: slave on {endpoint} (pair {pair}), {scheme}, {delay_ms:g} ms each way, task {task}")
    with open(slave_log, "w") as fs:
        slave = subprocess.Popen(
            service_cmd("slave", slave_args),
            stdout=fs,
            stderr=fs,
            env=env,
            stdin=subprocess.DEVNULL,
        )
    master = None
    try:
        if not _wait_for_line(
            slave_log, "ready on", slave, 30.0, _Clock("demo: starting the slave", None, progress)
        ):
            say(f"demo: the slave did not start: {_last_line(slave_log)}")
            return 1, {}
        say(
            "demo: slave ready; starting the master (the simulated operator presses, holds, "
            "lets go)"
        )
        with open(master_log, "w") as fm:
            master = subprocess.Popen(
                service_cmd("master", master_args),
                stdout=fm,
                stderr=fm,
                env=env,
                stdin=subprocess.DEVNULL,
            )
        t0 = time.monotonic()
        last = -1
        # on a terminal a bar of the run's seconds (pairing, then the task), else a line
        # every 2 s
        clock = _Clock("demo: running", duration_s, progress)
        try:
            while master.poll() is None:
                el = time.monotonic() - t0
                if clock.bar is not None:
                    clock.at(el)
                elif int(el) != last and int(el) % 2 == 0:
                    say(f"demo: {int(el)} s ...")
                    last = int(el)
                if el > duration_s + 60:
                    say("demo: the master did not finish; stopping it")
                    break
                time.sleep(0.1)
        finally:
            clock.close()
        rc_master = _stop(master)
    finally:
        rc_slave = _stop(slave)
        if master is not None and master.poll() is None:
            _stop(master)
        if standins is not None:
            _stop(standins)
    try:
        ms = json.loads((out / "master" / "summary.json").read_text())
        ss = json.loads((out / "slave" / "summary.json").read_text())
    except (OSError, ValueError):
        say(f"demo: no summary; master: {_last_line(master_log)}; slave: {_last_line(slave_log)}")
        return 1, {}
    summary = merge_summaries(
        ms,
        ss,
        scheme,
        delay_ms,
        task,
        env=_demo_env(slave_config, extra_slave),
        seed=seed,
        out_dir=out,
        master_rate_hz=master_rate_hz,
    )
    summary["master_exit"], summary["slave_exit"] = rc_master, rc_slave
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    series = _master_series(out / "master" / "series.csv")
    if series is not None:
        write_series_csv(series, out / "series.csv")
        try:
            from bridge.sim.output import plot_series, run_identity

            ident = run_identity(scheme, task, summary["env"], delay_ms, seed)
            plot_series(
                series,
                out / "figure.png",
                f"demo: {ident}",
                stable=summary.get("stable"),
                max_force_jump_N=summary.get("max_force_jump_N"),
                e_em=summary.get("e_em"),
                e_te=summary.get("e_te"),
            )
        except ImportError:
            say("demo: matplotlib is not installed, no figure written")
    summary["report_command"] = report_command(out)
    ok = rc_master == 0 and rc_slave == 0
    if not ok:
        say(
            f"demo: a service failed (master exit {rc_master}, slave exit {rc_slave}); "
            f"logs in {out}"
        )
        return 1, summary
    failures = summary["failures"] = demo_failures(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return (1 if failures else 0), summary


def _demo_env(slave_config: str | Path | None, extra_slave: list[str] | None = None) -> str:
    """The simulated object the slave touches: --env among its flags, else its config's
    [sim] env (default quadratic)."""
    flags = list(extra_slave or [])
    if "--env" in flags[:-1]:
        return flags[flags.index("--env") + 1]
    if slave_config:
        from bridge.wire.config import load_toml

        with contextlib.suppress(Exception):
            return str(load_toml(slave_config).get("sim", {}).get("env", "quadratic"))
    return "quadratic"


def _master_series(path: Path) -> dict[str, np.ndarray] | None:
    """The master's series.csv as columns, or None when there is none (or no rows)."""
    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError:
        return None
    if len(rows) < 2:
        return None
    arr = np.array(rows[1:], dtype=float)
    return {c: arr[:, j] for j, c in enumerate(rows[0])}


def write_series_csv(series: dict[str, np.ndarray], path: Path) -> Path:
    """The demo's series.csv: `ammt sim`'s columns (bridge.sim.simulator.COLUMNS) in its order
    where the master has them, then the master's own (watchdog_scale)."""
    from bridge.sim.simulator import COLUMNS as SIM_COLUMNS

    cols = [c for c in SIM_COLUMNS if c in series] + [c for c in series if c not in SIM_COLUMNS]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for row in zip(*(series[c] for c in cols), strict=True):
            w.writerow([f"{v:.9g}" for v in row])
    return path


RATE_MIN_FRACTION = 0.95
"""The verdict's WARN threshold: the master's loop rate under this fraction of its target."""
LATENESS_MAX_US = 1000.0
"""The verdict's WARN threshold: the master's lateness p99 over this (1 ms)."""
OVERRUN_MAX_FRACTION = 0.001
"""The verdict's WARN threshold: the master's overruns over this fraction of its periods
(issue 14's 4 kHz target: < 0.1 %)."""


def timing_verdict(summary: dict, target_hz: float) -> tuple[str, list[str]]:
    """("OK", []) or ("WARN", reasons): the master's rate under 95 % of `target_hz`, its
    lateness p99 over 1 ms, its overruns over 0.1 % of its periods, or any watchdog
    event."""
    reasons = []
    rate = summary.get("master_rate_hz")
    if rate is not None and rate < RATE_MIN_FRACTION * target_hz:
        reasons.append(f"master rate {rate:.4g} Hz < {RATE_MIN_FRACTION:.0%} of {target_hz:g} Hz")
    late = summary.get("master_lateness_us_p99")
    if late is not None and late > LATENESS_MAX_US:
        reasons.append(f"master lateness p99 {late / 1e3:.3g} ms > {LATENESS_MAX_US / 1e3:g} ms")
    over = summary.get("master_overrun_fraction")
    if over is not None and over > OVERRUN_MAX_FRACTION:
        reasons.append(
            f"master overruns {over:.2%} of periods > {OVERRUN_MAX_FRACTION:.1%}"
            f" ({summary.get('master_overruns')})"
        )
    worst = summary.get("master_worst_second") or {}
    if reasons and worst.get("steal_ms"):
        reasons.append(
            f"in the worst second (t={worst.get('t_s', 0):.0f} s) the hypervisor ran other"
            f" guests for {worst['steal_ms']:.0f} ms of this machine's CPU time (steal)"
        )
    events = summary.get("watchdog_events") or 0
    if events > 0:
        reasons.append(f"{events} watchdog event{'s' if events != 1 else ''}")
    return ("WARN" if reasons else "OK"), reasons


def verdict_line(summary: dict) -> str:
    """The demo's last line on timing, e.g. `demo: timing OK (master 999.8 Hz of 1000 Hz,
    lateness p99 0.12 ms, 0 overruns, worst second p99 0.003 ms, no watchdog event)`; the
    hypervisor's steal time in the worst second is named when there was some."""
    rate, late = summary.get("master_rate_hz"), summary.get("master_lateness_us_p99")
    if summary.get("verdict") == "OK":
        worst = summary.get("master_worst_second") or {}
        w99 = worst.get("lateness_us_p99")
        over = summary.get("master_overruns")
        extra = "" if over is None else f", {over} overrun{'s' if over != 1 else ''}"
        if w99 is not None:
            extra += f", worst second p99 {_g(w99 / 1e3)} ms"
            if worst.get("steal_ms"):  # a late second on a VM: whose CPU time it was
                extra += f" with {worst['steal_ms']:.0f} ms of steal"
        return (
            f"demo: timing OK (master {_g(rate)} Hz of {_g(summary.get('master_target_hz'))} "
            f"Hz, lateness p99 {_g(None if late is None else late / 1e3)} ms{extra}, "
            "no watchdog event)"
        )
    return "demo: timing WARN: " + "; ".join(summary.get("verdict_reasons", []))


def report_command(out: Path) -> str:
    """How to make the full report of a demo's run in `out`."""
    return f"ammt report {out / 'master.mcap'} -o {out / 'report'}"


def closing_lines(summary: dict) -> list[str]:
    """The demo's last lines: where its files are, how to open the report, then the timing
    verdict (`verdict_line`)."""
    out = Path(summary.get("output") or ".")
    files = "series.csv, summary.json" + (", figure.png" if (out / "figure.png").exists() else "")
    lines = [
        f"demo: {files} in {out}",
        f"demo: the full report: {summary.get('report_command') or report_command(out)}",
        verdict_line(summary),
    ]
    failures = summary.get("failures")
    if failures:
        lines.append("demo: FAILED: " + "; ".join(failures))
    return lines


def _g(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.4g}"


def _worst(loop: dict) -> dict | None:
    """A loop's worst second (`bridge.services.loop.LoopStats`: the 1-s window with the most
    overruns, then the highest lateness p99) in the demo's summary: when, p50/p99/max
    lateness, overruns."""
    w = loop.get("worst_second")
    if not w:
        return None
    keys = ("t_s", "lateness_us_p50", "lateness_us_p99", "lateness_us_max", "overruns")
    out = {k: w.get(k) for k in keys}
    if "steal_ms" in w:  # a virtual machine's host running other guests then
        out["steal_ms"] = w["steal_ms"]
    return out


def round_floats(obj: Any, digits: int = 6) -> Any:
    """Floats to `digits` significant digits (52.294949169999995 -> 52.2949), in dicts and
    lists too; NaN and infinities become None (JSON has neither)."""
    if isinstance(obj, bool) or obj is None:
        return obj
    if isinstance(obj, float):
        return float(f"{obj:.{digits}g}") if obj == obj and abs(obj) != float("inf") else None
    if isinstance(obj, dict):
        return {k: round_floats(v, digits) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [round_floats(v, digits) for v in obj]
    return obj


def _accounting(name: str, sender: dict, inbox: dict) -> dict[str, int | None]:
    """`name`'s messages that the receiver did not take, by where they went: sent before
    the first one it accepted (a sender numbers its messages from 1), never accepted
    between the first and the newest (`missing`: lost on the way, or `overtaken`: arrived
    after a newer one), sent after the newest one it accepted. With every message
    numbered, those three and the received add up to the sent. None where a summary lacks
    the figure (a service of an older version, or nothing received)."""
    first, newest = inbox.get("seq_first"), inbox.get("seq_newest")
    sent_seq = sender.get("sent_seq")
    return {
        f"{name}_before_first_received": None if first is None else first - 1,
        f"{name}_missing": inbox.get("missing"),
        f"{name}_overtaken": inbox.get("overtaken"),
        f"{name}_after_last_received": (
            sent_seq - newest if newest is not None and sent_seq is not None else None
        ),
        f"{name}_unsent_stale": sender.get("unsent_stale", 0),
    }


def _pair_record(ms: dict, ss: dict) -> dict[str, Any]:
    """Every pair loss (a side's arrival watchdog tripped after the pair had formed: the
    peer silent for longer than its timeout), re-pair and stall of either side, over the
    whole run. The slave's loss still open at its end is the master's stop, not a loss."""
    losses = []
    for side, s in (("master", ms), ("slave", ss)):
        pl = s.get("pair_losses") or {}
        losses += [(side, t, d) for t, d in pl.get("recent", [])]
        if side == "master" and pl.get("open_s"):
            losses.append((side, None, pl["open_s"]))
    count = sum((s.get("pair_losses") or {}).get("count", 0) for s in (ms, ss)) + sum(
        1 for side, t, _ in losses if t is None
    )

    def stalls(key: str) -> tuple[int, float]:
        got = [
            (s.get("servo") or {}).get("network_stalls", {})
            if key == "network"
            else s.get("servo_stalls") or {}
            for s in (ms, ss)
        ]
        return sum(g.get("count", 0) for g in got), max(g.get("longest_s", 0.0) for g in got)

    net, servo = stalls("network"), stalls("servo")
    return {
        "pair_losses": count,
        "pair_loss_longest_s": max((d for _, _, d in losses), default=0.0),
        "pair_loss_list": [
            {"side": side, "t_s": t, "s": d} for side, t, d in sorted(losses, key=str)
        ],
        "re_pairs": max(0, ms.get("pairings", 1) - 1) + max(0, ss.get("pairings", 1) - 1),
        "short_silences": sum((s.get("pair_losses") or {}).get("blips", 0) for s in (ms, ss)),
        "master_end": (ms.get("servo") or {}).get("end"),
        "network_stalls": net[0],
        "network_stall_longest_s": net[1],
        "servo_stalls": servo[0],
        "servo_stall_longest_s": servo[1],
    }


def _when(t_s: float | None) -> str:
    return "at the end" if t_s is None else f"at t={t_s:g} s"


def demo_failures(summary: dict) -> list[str]:
    """Why a demo whose services both ended cleanly still did not show a working pair: its
    task did not complete (unless its `--duration` ended it first), or its pair was lost
    (a silence of `PAIR_LOSS_NS` past the watchdog's timeout: `bridge.services.stall`)."""
    why = []
    # a run cut short by its --duration ended as asked: its task is not expected to be done
    if not summary.get("task_completed") and summary.get("master_end") != "duration reached":
        why.append("the task did not complete")
    n = summary.get("pair_losses") or 0
    if n:
        where = ", ".join(
            f"{x['side']} {_when(x['t_s'])} for {x['s']:g} s"
            for x in (summary.get("pair_loss_list") or [])[:5]
        )
        why.append(
            f"the pair was lost {n} time{'s' if n != 1 else ''} (longest "
            f"{summary.get('pair_loss_longest_s', 0):g} s: {where})"
        )
    return why


def merge_summaries(
    ms: dict,
    ss: dict,
    scheme: str,
    delay_ms: float,
    task: str,
    env: str | None = None,
    seed: int | None = None,
    out_dir: str | Path | None = None,
    master_rate_hz: float = 1000.0,
) -> dict:
    """The demo's summary from the master's and the slave's: the run's identity (scheme,
    task, env, seed, delay, output directory), the metrics, the link and the loops, rounded
    (`round_floats`), and the timing verdict (`timing_verdict`)."""
    from bridge.services.rtpath import brief as rtpath_brief

    m = ms.get("metrics", {})
    loop = ms.get("loop", {})
    out = {
        "scheme": scheme,
        "task": task,
        "env": env,
        "seed": seed,
        "delay_ms": delay_ms,
        "output": None if out_dir is None else str(out_dir),
        "stable": m.get("stable"),
        # what the verdict rests on (bridge.control.metrics.compute_metrics)
        "osc_rms_N": m.get("osc_rms_N"),
        "contact_losses": m.get("contact_losses"),
        "task_completed": m.get("task_completed"),
        "e_em": m.get("e_em"),
        "e_te": m.get("e_te"),
        "max_force_jump_N": m.get("max_force_jump_N"),
        "max_reset_jump_N": m.get("max_reset_jump_N"),
        "model_updates": m.get("model_updates"),
        "energy_J": m.get("energy_J"),
        "max_abs_force_N": m.get("max_abs_force_N"),
        "mean_force_window_N": m.get("mean_force_window_N"),
        "delay_m2s_ms_p50": ss["m2s"]["delay_ms_p50"],
        "delay_m2s_ms_p99": ss["m2s"]["delay_ms_p99"],
        "delay_s2m_ms_p50": ms["s2m"]["delay_ms_p50"],
        "delay_s2m_ms_p99": ms["s2m"]["delay_ms_p99"],
        "rtt_ms_p50": ms.get("clock", {}).get("rtt_ms_p50"),
        "clock_offset_ms": ms.get("clock", {}).get("offset_ms"),
        "master_rate_hz": loop.get("rate_hz"),
        "master_target_hz": master_rate_hz,
        "master_lateness_us_p99": loop.get("lateness_us_p99"),
        "master_lateness_us_p50": loop.get("lateness_us_p50"),
        "master_lateness_us_max": loop.get("lateness_us_max"),
        "master_overruns": loop.get("overruns"),
        "master_overrun_fraction": (loop.get("run") or {}).get("overrun_fraction"),
        "master_worst_second": _worst(loop),
        "steal_ms": (loop.get("run") or {}).get("steal_ms"),
        "master_isolation": ms.get("isolation", "process"),
        "master_servo": {
            k: v
            for k, v in (ms.get("servo") or {}).items()
            if k in ("sched", "affinity", "mlockall", "spin_us", "gc")
        }
        or None,
        # the network processes' message-path threads (`bridge.services.rtpath`)
        "master_net_rt": rtpath_brief(ms.get("net_rt")),
        "slave_net_rt": rtpath_brief(ss.get("net_rt")),
        "slave_rate_hz": ss.get("loop", {}).get("rate_hz"),
        "slave_lateness_us_p99": ss.get("loop", {}).get("lateness_us_p99"),
        "slave_worst_second": _worst(ss.get("loop", {})),
        # periods whose position or force repeated its device's last reading (the
        # estimators skipped them)
        "slave_repeated_samples": ss.get("repeated_samples"),
        "rejected": ms["s2m"]["rejected_total"] + ss["m2s"]["rejected_total"],
        # the slave holding after the master has finished is the end of the run, not a fault
        "watchdog_events": ms["watchdog"]["events"]
        + ss["watchdog"]["events"]
        - (1 if ss["watchdog"]["tripped"] and ms.get("state") == "stopped" else 0),
        "m2s_sent": ms["sent"],
        "m2s_received": ss["m2s"]["received"],
        "s2m_sent": ss["sent"],
        "s2m_received": ms["s2m"]["received"],
        # where the rest went: sent before the first one received (the slave sends from its
        # start, before the master listens and pairs), lost on the way (or overtaken), sent
        # after the newest one received (the demo stops the slave once the master exited)
        **_accounting("m2s", ms, ss["m2s"]),
        **_accounting("s2m", ss, ms["s2m"]),
        **_pair_record(ms, ss),
    }
    out = round_floats(out)
    out["verdict"], out["verdict_reasons"] = timing_verdict(out, master_rate_hz)
    return out
