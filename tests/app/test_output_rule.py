"""One rule for outputs: a default path never overwrites (it is made unique), an explicit
-o that exists is refused in one line, exit 2, unless --force; and an export or recovery
is written beside its final name and renamed at the end, so Ctrl-C leaves no cut-off file
under that name (measured before: `ammt log export -o existing` replaced it silently, and
an interrupted export left a cut-off MCAP that Foxglove does not open)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bridge.app.cli import main
from bridge.logs.reader import read_log
from bridge.sim.simulator import SimConfig, simulate

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("log") / "run.mcap"
    simulate(SimConfig(scheme="adaptive", delay_ms=50, seed=3, duration_s=20), log_path=path)
    return path


def one_line_refusal(capsys, argv: list[str], what: str) -> None:
    assert main(argv) == 2, argv
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert what in err and "--force" in err, err


FILE_COMMANDS = [
    ["log", "export", "{log}"],
    ["log", "recover", "{log}"],
    ["record", "--pair", "p", "--connect", "tcp/127.0.0.1:1", "--duration", "1"],
]
DIR_COMMANDS = [
    ["report", "{log}"],
    ["sim", "--duration", "1"],
    ["experiment", "contact", "--delays", "0"],
    ["experiment", "jnd", "--subjects", "1"],
    ["experiment", "force-task", "--subjects", "1"],
    ["demo", "--duration", "1"],
]


@pytest.mark.parametrize("argv", FILE_COMMANDS, ids=lambda a: " ".join(a[:2]))
def test_an_existing_output_file_is_refused_without_force(argv, sim_log, tmp_path, capsys):
    out = tmp_path / "there.mcap"
    out.write_bytes(b"keep me")
    argv = [a.format(log=sim_log) for a in argv]
    one_line_refusal(capsys, [*argv, "-o", str(out)], "the file exists")
    assert out.read_bytes() == b"keep me"


@pytest.mark.parametrize("argv", DIR_COMMANDS, ids=lambda a: " ".join(a[:2]))
def test_an_existing_output_directory_is_refused_without_force(argv, sim_log, tmp_path, capsys):
    out = tmp_path / "there"
    out.mkdir()
    (out / "keep.txt").write_text("keep me")
    argv = [a.format(log=sim_log) for a in argv]
    one_line_refusal(capsys, [*argv, "-o", str(out)], "the directory exists and is not empty")
    assert os.listdir(out) == ["keep.txt"]


def test_force_replaces_a_file_and_writes_into_a_directory(sim_log, tmp_path, capsys):
    out = tmp_path / "fox.mcap"
    out.write_bytes(b"old")
    assert main(["log", "export", str(sim_log), "-o", str(out), "--force"]) == 0
    msgs, _, complete = read_log(out)
    assert complete and msgs
    d = tmp_path / "sim"
    d.mkdir()
    (d / "notes.txt").write_text("mine")
    assert main(["sim", "--duration", "1", "--no-plot", "-o", str(d), "--force"]) == 0
    assert (d / "notes.txt").read_text() == "mine" and (d / "summary.json").exists()
    # an empty directory that exists is no overwrite: taken without --force
    e = tmp_path / "empty"
    e.mkdir()
    assert main(["sim", "--duration", "1", "--no-plot", "--no-log", "-o", str(e)]) == 0
    capsys.readouterr()


@pytest.mark.parametrize("command", ["export", "recover"])
def test_an_interrupted_export_leaves_no_file_under_its_name(command, sim_log, tmp_path):
    out = tmp_path / "out.mcap"
    p = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "log", command, str(sim_log), "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    seen = False
    t_end = time.monotonic() + 120
    while p.poll() is None and time.monotonic() < t_end:
        if any(f.name.startswith(".out.mcap.part-") for f in tmp_path.iterdir()):
            seen = True
            time.sleep(0.05)  # well into the writing
            p.send_signal(signal.SIGINT)
            break
        time.sleep(0.001)
    _, err = p.communicate(timeout=60)
    assert seen, f"the {command} ended before it could be interrupted: {err}"
    assert p.returncode == 130, err
    assert "interrupted" in err
    assert sorted(os.listdir(tmp_path)) == [], os.listdir(tmp_path)  # no file, no part


@pytest.mark.parametrize("value", ["nan", "inf", "-1", "1e300"])
@pytest.mark.parametrize(
    "argv",
    [["experiment", "jnd", "--subjects"], ["sim", "--duration"], ["replay", "x.mcap", "--rate"]],
    ids=lambda a: " ".join(a),
)
def test_a_bad_number_for_a_typed_flag_is_one_line(argv, value, capsys):
    """Measured before: argparse's usage and error, 7-9 lines."""
    try:
        rc = main([*argv, value])
    except SystemExit as e:  # refused by the flag's type, while parsing
        rc = e.code
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "argument " in err and argv[-1] in err, err


def test_a_file_system_error_is_one_line_in_words(sim_log, tmp_path, capsys, monkeypatch):
    """Root writes into read-only folders, so the error is made: what `open` raises in a
    folder the user may not write to."""
    from bridge.logs import tools

    def denied(src, dst, *a, **k):
        raise PermissionError(13, "Permission denied", str(dst))

    monkeypatch.setattr(tools, "export_foxglove", denied)
    out = tmp_path / "ro" / "fox.mcap"
    assert main(["log", "export", str(sim_log), "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("ammt: ") and "permission denied" in err, err
    assert "Errno" not in err and "choose a folder you may write to" in err, err
