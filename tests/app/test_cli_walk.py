"""Walk every `ammt` subcommand with good and bad input (issue 13): `--help` works, a typo'd
option, a NaN, negative or huge number, a missing file and a file that is not what it should
be are each refused with exit 2 and a one-line error (after the subcommand's usage for an
argparse error), no traceback, and nothing written.

Everything runs at the input-check level: where a value passes the checks, the function that
would start the service (or the demo, or the simulator) is replaced by one raising `Started`,
so no test waits for a peer."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from bridge.app import cli
from bridge.app.cli import build_parser

REPO = Path(__file__).resolve().parents[2]


def walk(p: argparse.ArgumentParser, path: list[str]):
    subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
    if subs:
        for name, sp in subs[0].choices.items():
            yield from walk(sp, [*path, name])
    else:
        yield path, p


COMMANDS = {" ".join(path): p for path, p in walk(build_parser(), [])}

NOT_MCAP = "not-mcap.mcap"
"""A text file named like a log (made by the `tmp` fixture)."""

DEMO_FILES = {
    "demo.toml": '[link]\ndelay_ms = 20\n[master]\nrate_hz = 2000\n[sim]\nenv = "linear"\n'
    '[control]\nscheme = "mmt"\n[slave]\nrate_hz = 400\n',
    "demo-badkey.toml": "[link]\ndelay_mss = 20\n",
    "demo-badtable.toml": "[bogus]\nx = 1\n",
    "demo-badvalue.toml": "[sim]\nseed = -4\n",
    "demo-security.toml": '[security]\nca = "ca.pem"\n',
}
"""`ammt demo -c` files (made by the `tmp` fixture): one good, the others each wrong once."""

BASE = {
    "sim": ["--no-plot"],
    "experiment contact": ["--no-plot"],
    "experiment force-task": ["--no-plot"],
    "experiment jnd": ["--no-plot"],
    "master": ["--no-log"],
    "slave": ["--no-log"],
    "status": ["master"],
    "link": ["slave"],
    "key": ["-o", "pair.key"],
    "router": [],
    "log info": [NOT_MCAP],
    "log recover": [NOT_MCAP],
    "log export": [NOT_MCAP],
    "record": [],
    "replay": [NOT_MCAP],
    "report": [NOT_MCAP],
    "devices check": ["-c", "nope.toml"],
    "standins": ["-c", str(REPO / "configs" / "slave-sim-fri.toml")],
    "demo": [],
    "certs init": ["--out", "certs"],
    "load": ["--busy", "1"],
}
"""Each command's required arguments (enough for argparse)."""


class Started(Exception):
    """Raised where a command would start something: its input passed every check."""


def _started(*a, **k):
    raise Started


@pytest.fixture
def tmp(tmp_path, monkeypatch):
    """cwd = a fresh tmp dir with a text file named like an MCAP log; no service, demo or
    simulation can start (`Started`)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / NOT_MCAP).write_text("this is not an MCAP file\n")
    (tmp_path / "not.toml").write_text("this is = not [toml\n")
    for name, text in DEMO_FILES.items():
        (tmp_path / name).write_text(text)
    from bridge.app import demo
    from bridge.app.cli import services, sim

    monkeypatch.setattr(services, "refuse_real_drivers_without_key", _started)
    monkeypatch.setattr(demo, "run_demo", _started)
    monkeypatch.setattr(sim, "simulate", _started)
    from sim_backends.standins import runner

    monkeypatch.setattr(runner, "SlaveStandins", _started)
    from bridge.app import load

    monkeypatch.setattr(load, "start_load", _started)
    return tmp_path


def snapshot(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_size for p in root.rglob("*")}


def run(argv: list[str], capsys) -> tuple[int | str, str]:
    """`ammt argv` in-process: (exit code or "started", stderr)."""
    try:
        rc: int | str = cli.main(argv)
    except SystemExit as e:
        rc = e.code if isinstance(e.code, int) else 2
    except Started:
        rc = "started"
    return rc, capsys.readouterr().err


def assert_refused(argv: list[str], rc, err: str, before: dict, root: Path) -> None:
    assert rc == 2, (argv, rc, err)
    assert "Traceback" not in err, (argv, err)
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert lines and lines[-1].startswith("ammt"), (argv, err)
    if "usage:" in err:  # an argparse error: the subcommand's usage, then one line
        cmd = " ".join(a for a in argv if not a.startswith("-"))
        name = next(c for c in sorted(COMMANDS, key=len, reverse=True) if cmd.startswith(c))
        assert f"usage: ammt {name}" in err, (argv, err)
        assert lines[-1].startswith(f"ammt {name}: error:"), (argv, err)
    else:
        assert len(lines) == 1, (argv, err)
    assert snapshot(root) == before, (argv, "wrote something")


def test_top_level_help_lists_every_command():
    r = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "--help"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert r.returncode == 0
    for name in {c.split()[0] for c in COMMANDS}:
        assert name in r.stdout
    assert set(BASE) == set(COMMANDS), "a new command: add it to BASE"


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_help(cmd, tmp, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main([*cmd.split(), "--help"])
    assert e.value.code == 0
    assert f"usage: ammt {cmd}" in capsys.readouterr().out


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_typo_option_gives_the_subcommands_usage(cmd, tmp, capsys):
    before = snapshot(tmp)
    argv = [*cmd.split(), *BASE[cmd], "--no-such-option"]
    rc, err = run(argv, capsys)
    assert_refused(argv, rc, err, before, tmp)
    assert "--no-such-option" in err


NUMERIC = [
    (cmd, a.option_strings[0])
    for cmd, p in COMMANDS.items()
    for a in p._actions
    if a.option_strings and getattr(a.type, "__name__", "") in ("finite_float", "integer")
]

VALID = {
    ("master", "--duration", "1e300"): "--duration is checked by the master config",
}
"""Values a flag accepts (then the command starts)."""


@pytest.mark.parametrize("value", ["nan", "-1", "1e300", "inf", "abc"])
@pytest.mark.parametrize(("cmd", "flag"), NUMERIC)
def test_numeric_flags_refuse_bad_numbers(cmd, flag, value, tmp, capsys):
    before = snapshot(tmp)
    argv = [*cmd.split(), *BASE[cmd], f"{flag}={value}"]
    rc, err = run(argv, capsys)
    if rc == "started":
        pytest.fail(f"{argv}: accepted (the command started)")
    if cmd in ("log info", "log recover", "log export", "replay", "report") and "usage:" not in err:
        # past argparse: the file check of bridge/app/cli/logs.py decides
        assert rc == 2 and "Traceback" not in err, (argv, rc, err)
        return
    assert_refused(argv, rc, err, before, tmp)
    names = {flag, *COMMANDS[cmd]._option_string_actions[flag].option_strings}
    assert any(n in err for n in names), (argv, err)


GOOD = [
    ["sim", "--seed", "3", "--delay-ms", "0", "--duration", "1"],
    ["sim", "--env", "hunt-crossley", "--task", "slide"],
    ["experiment", "contact", "--schemes", "adaptive,mmt", "--delays", "0,50"],
    ["experiment", "contact", "--schemes", "adaptive", "mmt"],
    ["experiment", "contact", "--delays", "0", "50", "-o", "c"],
    ["master", "--no-log", "-o", "m"],
    ["slave", "--no-log", "--output", "s"],
    ["master", "--no-log", "--rate-hz", "2000", "--wait-peer", "1"],
    ["slave", "--no-log", "--env", "linear", "--rate-hz", "450"],
    ["demo", "--rate-hz", "2000", "--env", "linear", "--delay-ms", "0"],
    ["demo", "--master-rate", "2000", "-o", "out"],
    ["demo", "-c", "demo.toml"],
    ["demo", "--config", "demo.toml", "--delay-ms", "0", "-o", "out"],
]


@pytest.mark.parametrize("argv", GOOD, ids=[" ".join(a) for a in GOOD])
def test_good_input_reaches_the_start(argv, tmp, capsys, monkeypatch):
    from bridge.app import experiments

    monkeypatch.setattr(experiments, "run_contact", _started)
    before = snapshot(tmp)
    rc, err = run(argv, capsys)
    assert rc == "started", (argv, rc, err)
    assert snapshot(tmp) == before, "the run failed: nothing left behind"


BAD = [
    (["sim", "-c", "nope.toml"], "nope.toml"),
    (["sim", "-c", "not.toml"], "not.toml"),
    (["sim", "--env", "quadratc"], "--env"),
    (["sim", "--scheme", "adaptve"], "--scheme"),
    (["experiment", "contact", "--schemes", "adaptive,bogus"], "--schemes"),
    (["experiment", "contact", "--delays", "0,x"], "--delays"),
    (["experiment", "contact", "--delays", "0,-5"], "--delays"),
    (["experiment", "contact", "--delays", "0", "nan"], "--delays"),
    (["experiment", "contact", "--delays", ","], "--delays"),
    (["master", "-c", "nope.toml"], "nope.toml"),
    (["slave", "-c", "not.toml"], "not.toml"),
    (["master", "--rate-hz", "10000"], "--rate-hz"),
    (["demo", "--delay-ms", "-1"], "--delay-ms"),
    (["demo", "--master-rate", "10000"], "--master-rate"),
    (["demo", "--rate-hz", "10000"], "--rate-hz"),
    (["demo", "--master-rate", "500", "--json"], "--master-rate"),
    (["demo", "--master-config", "nope.toml"], "--master-config"),
    (["demo", "--slave-config", "not.toml"], "not.toml"),
    (["demo", "--env", "nope"], "--env"),
    (["demo", "-c", "nope.toml"], "-c/--config"),
    (["demo", "-c", "not.toml"], "not.toml"),
    (["demo", "-c", "demo-badkey.toml"], "delay_mss"),
    (["demo", "-c", "demo-badtable.toml"], "bogus"),
    (["demo", "-c", "demo-badvalue.toml"], "seed"),
    (["demo", "-c", "demo-security.toml"], "--secure"),
    (["demo", "-c", "demo.toml", "--master-config", "demo.toml"], "--master-config"),
    (["demo", "-c", "demo.toml", "--rate-hz", "9000"], "--rate-hz"),
    (["record", "--topics", "/s2m/bogus"], "/m2s/state /s2m/state /s2m/telemetry"),
    (["record", "--topics", "/m2s/state", "s2m/state"], "s2m/state"),
    (["link", "slave", "--pair", "X", "bogus=1"], "bogus"),
    (["link", "slave", "--pair", "X", "--timeout", "0.1", "delay_ms=-5"], "delay_ms"),
    (["devices", "check", "-c", "nope.toml"], "nope.toml"),
    (["standins", "-c", "nope.toml"], "nope.toml"),
    (["key"], "-o"),
]


@pytest.mark.parametrize(("argv", "named"), BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_is_refused_before_anything_starts(argv, named, tmp, capsys):
    before = snapshot(tmp)
    rc, err = run(argv, capsys)
    assert rc != "started", argv
    assert_refused(argv, rc, err, before, tmp)
    assert named in err, (argv, err)


def test_link_settings_after_options(tmp, capsys, monkeypatch):
    """`ammt link slave --pair X --connect Y delay_ms=100`: the setting reaches the query."""
    from bridge.app.cli import services

    seen = {}

    def fake_query(args):
        seen.update(vars(args))
        return 0

    monkeypatch.setattr(services, "cmd_query", fake_query)
    args = cli.parse_args(["link", "slave", "--pair", "X", "--connect", "tcp/h:1", "delay_ms=100"])
    assert args.settings == ["delay_ms=100"] and args.pair == "X" and args.role == "slave"
    assert args.command == "link"


FILE_COMMANDS = [
    ["log", "info"],
    ["log", "recover", "-o", "fixed.mcap"],
    ["log", "recover"],
    ["log", "export", "-o", "export.mcap"],
    ["log", "export"],
    ["report", "-o", "report"],
    ["report"],
    ["replay", "--resim"],
    ["replay"],
]


def _logs_run(argv: list[str], root: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", *argv],
        capture_output=True,
        text=True,
        cwd=root,
        timeout=60,
        env={**__import__("os").environ, "PYTHONPATH": str(REPO)},
    )


@pytest.mark.parametrize("cmd", FILE_COMMANDS, ids=[" ".join(c) for c in FILE_COMMANDS])
def test_missing_file(cmd, tmp):
    before = snapshot(tmp)
    r = _logs_run(
        [*cmd[:2], "missing.mcap", *cmd[2:]]
        if cmd[0] == "log"
        else [cmd[0], "missing.mcap", *cmd[1:]],
        tmp,
    )
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert snapshot(tmp) == before


@pytest.mark.parametrize("cmd", FILE_COMMANDS, ids=[" ".join(c) for c in FILE_COMMANDS])
def test_not_an_mcap_file(cmd, tmp):
    before = snapshot(tmp)
    argv = [*cmd[:2], NOT_MCAP, *cmd[2:]] if cmd[0] == "log" else [cmd[0], NOT_MCAP, *cmd[1:]]
    r = _logs_run(argv, tmp)
    assert r.returncode == 2, (argv, r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert snapshot(tmp) == before, argv


def test_demo_config_file_sets_both_services(tmp, capsys, monkeypatch):
    """`ammt demo -c FILE`: the shared tables reach both services, each role's own table
    its service; the file's values replace the demo's defaults and a flag replaces the
    file's (run_demo's parameters and the two configs it is given, checked as loaded)."""
    from bridge.app import demo, registry
    from bridge.services.config import MasterServiceConfig, SlaveServiceConfig

    seen: dict = {}

    def fake_run_demo(out, **kw):
        seen.update(kw, out=out)
        seen["master"] = registry.load_config(MasterServiceConfig, kw["master_config"])
        seen["slave"] = registry.load_config(SlaveServiceConfig, kw["slave_config"])
        return 0, {}

    monkeypatch.setattr(demo, "run_demo", fake_run_demo)
    rc, err = run(["demo", "-c", "demo.toml", "--seed", "3", "-o", "out", "--json"], capsys)
    assert rc == 0, err
    assert seen["delay_ms"] == 20 and seen["scheme"] == "mmt" and seen["master_rate_hz"] == 2000
    assert seen["seed"] == 3  # the flag
    assert "task" not in seen and "duration_s" not in seen  # run_demo's defaults
    m, s = seen["master"], seen["slave"]
    assert m.link.delay_ms == s.link.delay_ms == 20
    assert m.control.scheme.value == s.control.scheme.value == "mmt"
    assert s.sim.env == "linear" and m.master.rate_hz == 2000 and s.slave.rate_hz == 400
    assert Path(seen["master_config"]).resolve().parent == tmp / "out"


def test_record_default_output_is_unique_and_printed(tmp, capsys, monkeypatch):
    """`ammt record` without -o: a new runs/record-<pair>-<time>-<pid>.mcap, named on stderr;
    --topics (space-separated) reaches the recorder as a set."""
    from bridge.logs import bus_record

    seen: list = []

    def fake_record(pair, out, tc, stop, duration_s=0.0, quiet=False, topics=None, **kw):
        seen.append((out, topics))
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_bytes(b"x")
        return {}

    monkeypatch.setattr(bus_record, "record", fake_record)
    for _ in range(2):
        rc, err = run(["record", "--topics", "/m2s/state", "/s2m/state"], capsys)
        assert rc == 0, err
        assert f"ammt: output in {seen[-1][0]}" in err
    (a, topics), (b, _) = seen
    assert a != b and a.parent == b.parent == Path("runs")
    assert a.name.startswith("record-demo-") and a.suffix == ".mcap"
    assert topics == {"/m2s/state", "/s2m/state"}


def test_report_of_a_log_without_ticks_is_one_line(tmp, capsys):
    """A complete MCAP log with no tick channel (a bus recording's): `ammt report` refuses
    it in one line, exit 2, before naming or making an output directory."""
    from mcap.writer import Writer

    log = tmp / "bus.mcap"
    with open(log, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("state", "jsonschema", b"{}")
        cid = w.register_channel("/m2s/state", "json", sid, {"role": "recorder"})
        w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    before = snapshot(tmp)
    argv = ["report", str(log)]
    rc, err = run(argv, capsys)
    assert_refused(argv, rc, err, before, tmp)
    assert "/slave/tick" in err and "recorder log" in err, err
