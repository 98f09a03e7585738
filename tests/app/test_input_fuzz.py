"""Bad numbers from config files and flags: one line naming the key or flag, exit 2, no
traceback, no hang, nothing started or written.

Config fuzz (in-process, fast): every numeric key of every table of configs/master.toml,
configs/slave.toml and configs/sim.toml, found by parsing the files and from the tables'
dataclass fields (so a new key is covered without touching this file), set to NaN, +-inf,
-1, 0 and 1e300 in a temporary copy of the file; the loader must raise `ConfigError` with one
line naming the key. `LEGIT` lists the few (key, value) pairs that are valid settings.

Flag fuzz (subprocesses, `slow`): every numeric flag of every subcommand with nan, inf, -1
and 1e300: exit 2, one error line (after argparse's usage, if any), no traceback, nothing
in the working directory, within a timeout. The master, slave and demo cases fail in the
config check, before any Zenoh session or socket is opened.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import subprocess
import sys
import types
import typing
from pathlib import Path
from typing import Any

import pytest

from bridge.app.cli.router import load_router_config
from bridge.app.cli.sim import sim_config
from bridge.app.registry import load_config
from bridge.control.params import ControlParams
from bridge.services.config import TABLES, MasterServiceConfig, SlaveServiceConfig
from bridge.sim import SimConfig
from bridge.wire.config import ConfigError, load_toml
from bridge.wire.link import ALLOWED as LINK_ALLOWED
from sim_backends.operator import Subject

REPO = Path(__file__).resolve().parents[2]
CONFIGS = REPO / "configs"
TIMEOUT_S = 20.0

BAD = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf, "-1": -1, "0": 0, "1e300": 1e300}
"""What each numeric key is set to (the TOML spelling: the value)."""

LEGIT: set[tuple[str, str, str]] = {
    # (table, key, value): valid settings, not errors
    *(("master", k, "0") for k in ("duration_s", "wait_peer_s", "spin_us")),
    *(("slave", k, "0") for k in ("duration_s", "spin_us")),
    ("transport", "lease_ms", "0"),  # Zenoh's default lease
    # the link shim's settings where their documented range starts at 0 (no delay, no
    # loss, unlimited rate, ...): bridge.wire.link.ALLOWED says so for each key
    *(("link", k, "0") for k, text in LINK_ALLOWED.items() if "[0," in text or text[:2] == "0 "),
    ("sim", "seed", "0"),
    # the contact normal's first component (the others 0, 1): still a direction
    *(("control", "normal", v) for v in ("-1", "0", "1e300")),
    ("sim", "delay_ms", "0"),  # ammt sim: no delay
    ("watchdog", "render_ms", "0"),  # the master ramps at the timeout (issue 24)
    # the servo process (issue 14): priority 0 is "no SCHED_FIFO", CPU -1 the last one,
    # CPU 0 the first, no spin under SCHED_FIFO
    *(
        (t, k, v)
        for t in ("master", "slave")
        for k, v in (
            ("servo_rt_priority", "0"),
            ("net_rt_priority", "0"),  # the network's message path: not asked (issue 24)
            ("servo_cpu", "-1"),
            ("servo_cpu", "0"),
            ("fifo_spin_us", "0"),
        )
    ),
}

SIM_TABLES: dict[str, type] = {"sim": SimConfig, "control": ControlParams}
SIM_SKIP = ("params", "subject", "subject_overrides", "environment")
"""SimConfig fields no file sets (`_sim_config`'s skip)."""


def _tables(kind: type) -> dict[str, type]:
    """The dataclass tables of a master or slave config (`[device]` and the like are driver
    options, checked by the registry and the drivers)."""
    return {t: cls for t, cls in TABLES.items() if t in kind.__dataclass_fields__}


FILES: dict[str, tuple[type | None, dict[str, type]]] = {
    "master.toml": (MasterServiceConfig, _tables(MasterServiceConfig)),
    "slave.toml": (SlaveServiceConfig, _tables(SlaveServiceConfig)),
    "sim.toml": (None, SIM_TABLES),
}


def _numeric_hint(hint: Any) -> str | None:
    """'float', 'int', 'vector' (a tuple of floats) or None for a field's type."""
    if hint is float or hint is int:
        return hint.__name__
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        kinds = {_numeric_hint(a) for a in args if a is not type(None)}
        return kinds.pop() if len(kinds) == 1 else None
    if origin is tuple and args and all(a in (float, int) for a in args if a is not Ellipsis):
        return "vector"
    return None


def numeric_keys(cls: type, table: dict[str, Any]) -> dict[str, str]:
    """The numeric keys of a table: those the file gives a number and the dataclass's
    number-typed fields."""
    hints = typing.get_type_hints(cls)
    skip = SIM_SKIP if cls is SimConfig else ()
    keys = {}
    for f in dataclasses.fields(cls):
        kind = _numeric_hint(hints[f.name])
        if kind and f.name not in skip:
            keys[f.name] = kind
    for k, v in table.items():
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            keys.setdefault(k, "float")
    return keys


def _cases() -> list[tuple[str, str, str, str, str]]:
    out = []
    for fname, (_, tables) in FILES.items():
        doc = load_toml(CONFIGS / fname)
        for tname, cls in tables.items():
            if tname not in doc:  # a table the file leaves at its defaults: its fields too
                doc[tname] = {}
            for key, kind in numeric_keys(cls, doc[tname]).items():
                for spelling in BAD:
                    if (tname, key, spelling) not in LEGIT:
                        out.append((fname, tname, key, kind, spelling))
    return out


CASES = _cases()


def toml_value(kind: str, spelling: str, current: Any) -> str:
    if kind == "vector":  # one component bad, the others as they were
        vec = list(current) if current else [0.0, 0.0, 1.0]
        return "[" + ", ".join([spelling, *(repr(float(c)) for c in vec[1:])]) + "]"
    return spelling


def write_variant(tmp_path: Path, fname: str, table: str, key: str, value: str) -> Path:
    """configs/<fname> with `key = value` in [table] (replaced or added), under tmp_path."""
    lines = (CONFIGS / fname).read_text().splitlines()
    out, in_table, done = [], False, False
    for line in lines:
        stripped = line.strip()
        if stripped.startswith("["):
            if in_table and not done:
                out.append(f"{key} = {value}")
                done = True
            in_table = stripped.split("]")[0] == f"[{table}"
        elif in_table and stripped.split("=")[0].strip() == key:
            out.append(f"{key} = {value}")
            done = True
            continue
        out.append(line)
    if not done:
        if not in_table:
            out.append(f"[{table}]")
        out.append(f"{key} = {value}")
    p = tmp_path / fname
    p.write_text("\n".join(out) + "\n")
    return p


def load(fname: str, path: Path) -> object:
    kind = FILES[fname][0]
    if kind is None:
        return sim_config(argparse.Namespace(config=str(path)), {})
    return load_config(kind, str(path))


def test_the_cases_cover_the_known_keys():
    keys = {(f, t, k) for f, t, k, _, _ in CASES}
    for expected in [
        ("master.toml", "watchdog", "timeout_ms"),
        ("master.toml", "master", "record_rate_hz"),
        ("master.toml", "master", "wait_peer_s"),
        ("master.toml", "transport", "lease_ms"),
        ("slave.toml", "slave", "telemetry_hz"),
        ("slave.toml", "control", "k_max"),  # a dataclass field the file does not set
        ("slave.toml", "sim", "seed"),
        ("sim.toml", "sim", "duration_s"),
        ("sim.toml", "control", "normal"),
    ]:
        assert expected in keys
    assert len(CASES) > 300


def test_the_variant_writer_replaces_and_adds_keys(tmp_path):
    cfg = load("master.toml", write_variant(tmp_path, "master.toml", "master", "rate_hz", "2000.0"))
    assert cfg.master.rate_hz == 2000.0  # replaced in its table
    cfg = load("slave.toml", write_variant(tmp_path, "slave.toml", "control", "k_max", "5e4"))
    assert cfg.control.k_max == 5e4  # added to its table
    cfg = load("sim.toml", write_variant(tmp_path, "sim.toml", "sim", "duration_s", "3.0"))
    assert cfg.duration_s == 3.0


@pytest.mark.parametrize("path", sorted(CONFIGS.rglob("*.toml")), ids=lambda p: p.name)
def test_every_config_under_configs_loads(path):
    doc = load_toml(path)
    if set(doc) <= {"sim", "control", "subject"}:
        sim_config(argparse.Namespace(config=str(path)), {})
    elif path.name == "router.toml":
        load_router_config(path)
    elif "master" in path.name:
        load_config(MasterServiceConfig, str(path))
    else:
        load_config(SlaveServiceConfig, str(path))


@pytest.mark.parametrize(
    "fname, table, key, kind, spelling", CASES, ids=["-".join(c[:3] + c[4:]) for c in CASES]
)
def test_a_bad_number_is_one_line_naming_the_key(tmp_path, fname, table, key, kind, spelling):
    current = load_toml(CONFIGS / fname).get(table, {}).get(key)
    p = write_variant(tmp_path, fname, table, key, toml_value(kind, spelling, current))
    with pytest.raises(ConfigError) as e:
        load(fname, p)
    msg = str(e.value)
    assert "\n" not in msg
    assert key in msg, msg
    assert f"[{table}]" in msg or table in msg, msg


@pytest.mark.parametrize("field", [f.name for f in dataclasses.fields(Subject)])
@pytest.mark.parametrize("spelling", ["nan", "inf", "-inf"])
def test_subject_fields_refuse_non_finite_numbers(tmp_path, field, spelling):
    p = tmp_path / "sim.toml"
    p.write_text(f"[subject]\n{field} = {spelling}\n")
    with pytest.raises(ConfigError, match=field):
        sim_config(argparse.Namespace(config=str(p)), {})


@pytest.mark.parametrize(
    "text, needle",
    [
        ("[master]\nrate_hz = true\n", "rate_hz = True: must be a number"),
        ("[sim]\nseed = true\n", "seed = True: must be an integer"),
        ("[master]\nrate_hz = 500.0\n", "m2s_rate_hz"),  # above the loop rate
        ("[control]\nk_min = 1000.0\nk_max = 100.0\n", "k_max"),
        ("[control]\nk0 = 5.0\n", "k0"),  # below k_min
        ("[control]\nmmt_rls_lambda = 1.5\n", "mmt_rls_lambda"),  # forgetting above 1
        ("[control]\nnormal = [0.0, 0.0, 0.0]\n", "normal"),
        ("master = 5\n", "master = 5: must be a table"),
        ("[sim]\ntask = 'bogus'\n", "task"),
        ("[master]\nrate_hz = 1e-300\n", "rate_hz"),
        ("[master]\nrate_hz = " + "9" * 400 + "\n", "rate_hz"),  # an int beyond a float
    ],
)
def test_types_and_consistency(tmp_path, text, needle):
    p = tmp_path / "m.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match="^[^\n]*$") as e:
        load_config(MasterServiceConfig, str(p))
    assert needle in str(e.value)


@pytest.mark.parametrize(
    "standins, needle",
    [
        ("send_period_ms = 3", "send_period_ms"),
        ("send_period_ms = nan", "send_period_ms"),
        ("noise_std = -1.0", "noise_std"),
        ("noise_std = inf", "noise_std"),
        ("fri = 1", "fri"),
        ("rt_priority = 100", "rt_priority = 100: must be an integer in \\[0, 99\\]"),
        ("rt_priority = -1", "rt_priority = -1: must be an integer"),
        ("rt_priority = 60.5", "rt_priority = 60.5: must be an integer"),
        ("rt_priority = true", "rt_priority = True: must be an integer"),
    ],
)
def test_standins_values(tmp_path, standins, needle):
    p = tmp_path / "s.toml"
    p.write_text(f"[standins]\n{standins}\n")
    with pytest.raises(ConfigError, match=needle):
        load_config(SlaveServiceConfig, str(p))


@pytest.mark.parametrize("value", [0, 60, 99])
def test_standins_rt_priority_is_taken(tmp_path, value):
    p = tmp_path / "s.toml"
    p.write_text(f"[standins]\nrt_priority = {value}\n")
    assert load_config(SlaveServiceConfig, str(p)).standins["rt_priority"] == value


def test_unreadable_config_files_are_one_line(tmp_path):
    cases = {
        "missing": (tmp_path / "missing.toml", "not found"),
        "directory": (tmp_path, "directory"),
        "not utf-8": (tmp_path / "latin1.toml", "UTF-8"),
        "not toml": (tmp_path / "bad.toml", "not valid TOML"),
        "device": (Path(os.devnull), "not a regular file"),
    }
    cases["not utf-8"][0].write_bytes(b"[master]\n# caf\xe9\nrate_hz = 1000.0\n")
    cases["not toml"][0].write_text("[master\nrate_hz = = 1\n")
    for name, (path, needle) in cases.items():
        with pytest.raises(ConfigError) as e:
            load_toml(path)
        msg = str(e.value)
        assert needle in msg and str(path) in msg and "\n" not in msg, (name, msg)


# --- flags, in subprocesses ---------------------------------------------------------------

SLAVE_FRI = str(CONFIGS / "slave-sim-fri.toml")
FLAGS: dict[str, tuple[list[str], list[str]]] = {
    # subcommand: (numeric flags, the other arguments it needs)
    "sim": (["--delay-ms", "--duration", "--seed"], ["--no-log", "--no-plot"]),
    "experiment": (["--seed", "--subjects", "--delays"], ["contact", "--no-plot"]),
    "master": (["--delay-ms", "--rate-hz", "--duration", "--seed", "--wait-peer"], ["--no-log"]),
    "slave": (["--delay-ms", "--rate-hz", "--duration", "--seed"], ["--no-log"]),
    "status": (["--timeout"], ["master"]),
    "link": (["--timeout"], ["master"]),
    "record": (["--duration"], ["-o", "out.mcap"]),
    "replay": (["--rate", "--start", "--end", "--warmup"], ["log.mcap"]),
    "standins": (["--seed"], ["-c", SLAVE_FRI]),
    "demo": (["--delay-ms", "--duration", "--seed", "--master-rate"], []),
}
FLAG_VALUES = ("nan", "inf", "-1", "1e300")
FLAG_CASES = [
    (cmd, flag, v) for cmd, (flags, _) in FLAGS.items() for flag in flags for v in FLAG_VALUES
]


def run_cli(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        stdin=subprocess.DEVNULL,
    )


def error_lines(stderr: str) -> list[str]:
    """stderr without argparse's usage block (its first line and the indented ones after)."""
    lines = stderr.splitlines()
    if lines and lines[0].startswith("usage:"):
        lines = lines[1:]
        while lines and lines[0].startswith(" "):
            lines = lines[1:]
    return [ln for ln in lines if ln.strip()]


@pytest.mark.slow
@pytest.mark.parametrize("cmd, flag, value", FLAG_CASES, ids=["".join(c) for c in FLAG_CASES])
def test_a_bad_flag_exits_2_with_one_line(tmp_path, cmd, flag, value):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    flags, extra = FLAGS[cmd]
    if cmd == "experiment":  # `contact` comes first
        argv = [cmd, extra[0], f"{flag}={value}", *extra[1:]]
    else:
        argv = [cmd, *extra, f"{flag}={value}"]
    p = run_cli(cwd, *argv)
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr
    lines = error_lines(p.stderr)
    assert len(lines) == 1, p.stderr
    assert flag in lines[0], lines[0]
    assert p.stdout == ""
    assert list(cwd.iterdir()) == []


@pytest.mark.slow
@pytest.mark.parametrize(
    "table, text, needle, demo",
    [
        # demo: whether `ammt demo --master-config` keeps the key (its flags set the master's
        # rate_hz, duration_s and [sim] seed)
        ("watchdog", "timeout_ms = inf", "timeout_ms", True),
        ("master", "rate_hz = 1e-300", "rate_hz", False),
        ("master", "duration_s = inf", "duration_s", False),
        ("master", "wait_peer_s = nan", "wait_peer_s", True),
        ("sim", "seed = -1", "seed", False),
    ],
)
def test_a_bad_config_exits_2_before_anything_starts(tmp_path, table, text, needle, demo):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    cfg = tmp_path / "bad.toml"
    cfg.write_text(f"[{table}]\n{text}\n")
    runs = [["master", "-c", str(cfg), "--no-log"]]
    if demo:
        runs.append(["demo", "--master-config", str(cfg)])
    for argv in runs:
        p = run_cli(cwd, *argv)
        assert p.returncode == 2, (argv, p.stderr)
        lines = error_lines(p.stderr)
        assert len(lines) == 1 and needle in lines[0] and "Traceback" not in p.stderr, p.stderr
        assert list(cwd.iterdir()) == []
    latin1 = tmp_path / "latin1.toml"
    latin1.write_bytes(b"# caf\xe9\n")
    p = run_cli(cwd, "slave", "-c", str(latin1), "--no-log")
    assert p.returncode == 2 and "UTF-8" in p.stderr and len(error_lines(p.stderr)) == 1


@pytest.mark.slow
def test_replay_end_before_start_and_demo_delay_name_the_flag(tmp_path):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    p = run_cli(cwd, "replay", "log.mcap", "--start", "5", "--end", "2")
    assert p.returncode == 2 and error_lines(p.stderr) == [
        "ammt: argument --end: must be after --start (5 s), got 2"
    ]
    p = run_cli(cwd, "demo", "--delay-ms", "70000")
    assert p.returncode == 2 and len(error_lines(p.stderr)) == 1
    assert error_lines(p.stderr)[0].startswith("ammt: argument --delay-ms:")
    p = run_cli(cwd, "demo", "--master-rate", "500")  # below the master's m2s_rate_hz
    assert p.returncode == 2 and "argument --master-rate" in p.stderr
    assert "m2s_rate_hz" in p.stderr
    assert list(cwd.iterdir()) == []
