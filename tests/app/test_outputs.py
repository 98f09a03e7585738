"""Where runs write (issue 13 items 1, 3, 11, 12): a unique default output directory per run,
printed on stderr (also with --json) and in the JSON; nothing left behind by a failed run;
matplotlib a base dependency; the Python API's env naming and errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bridge.app import cli
from bridge.sim import SimConfig

REPO = Path(__file__).resolve().parents[2]


def tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def test_four_sims_in_the_same_second_get_four_directories(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    # the same second for all four: the clock stands still
    import time

    frozen = time.localtime()
    monkeypatch.setattr(time, "localtime", lambda *a: frozen)
    outs = []
    for env in ("linear", "quadratic", "hunt-crossley", "silicone"):
        rc = cli.main(["sim", "--env", env, "--duration", "0.2", "--no-plot", "--json"])
        assert rc == 0
        cap = capsys.readouterr()
        summary = json.loads(cap.out)
        assert summary["env"] == env
        assert f"ammt: output in {summary['output']}" in cap.err  # on stderr with --json too
        outs.append(Path(summary["output"]))
    assert len(set(outs)) == 4
    dirs = sorted((tmp_path / "runs").iterdir())
    assert len(dirs) == 4
    for d in dirs:
        assert json.loads((d / "summary.json").read_text())["env"] in {
            "linear",
            "quadratic",
            "hunt-crossley",
            "silicone",
        }
        assert (d / "run.mcap").stat().st_size > 0


@pytest.mark.slow
def test_four_sim_processes_at_once_get_four_directories(tmp_path):
    env = {**__import__("os").environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "bridge.cli", "sim", "--duration", "0.2", "--no-plot", "--json"]
    procs = [
        subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE, text=True)
        for _ in range(4)
    ]
    outs = {json.loads(p.communicate(timeout=120)[0])["output"] for p in procs}
    assert all(p.returncode == 0 for p in procs)
    assert len(outs) == 4 and len(list((tmp_path / "runs").iterdir())) == 4


def test_output_flag_and_its_alias(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    for flag, d in (("-o", "a"), ("--output", "b"), ("--out", "c")):
        assert cli.main(["sim", "--duration", "0.2", "--no-plot", "--no-log", flag, d]) == 0
        assert (tmp_path / d / "summary.json").is_file()
    err = capsys.readouterr().err
    assert "no figure written" not in err


def test_sim_writes_its_figure_and_says_so_once(tmp_path, monkeypatch, capsys):
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(tmp_path)
    assert cli.main(["sim", "--duration", "0.3", "-o", "r"]) == 0
    err = capsys.readouterr().err
    assert "no figure written" not in err
    assert "figure.png" in err and (tmp_path / "r" / "figure.png").stat().st_size > 0


def test_failed_sim_leaves_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["sim", "--seed", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--seed" in err[0]
    assert tree(tmp_path) == set()

    from bridge.app.cli import sim

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(sim, "simulate", boom)
    assert cli.main(["sim", "--duration", "0.2"]) == 1
    assert tree(tmp_path) == set()


def test_matplotlib_is_a_base_dependency():
    if sys.version_info >= (3, 11):
        import tomllib
    else:
        import tomli as tomllib
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert any(d.startswith("matplotlib") for d in deps)


def test_gitignore_covers_what_the_readme_writes():
    lines = (REPO / ".gitignore").read_text().splitlines()
    for pattern in ("*.mcap", "report/", "runs/"):
        assert pattern in lines


def test_custom_environment_is_named_in_the_summary():
    from bridge.sim import simulate
    from sim_backends.environments import HuntCrossley

    class Wall:
        def force(self, p, v):
            return (0.0, 0.0, 0.0)

    assert SimConfig(environment=HuntCrossley(k=2e4, n=1.5)).env_name == "hunt-crossley"
    r = simulate(SimConfig(environment=Wall(), duration_s=0.05))
    assert r.summary()["env"] == "custom"
    assert SimConfig().env == "quadratic"


def test_env_and_environment_together_is_an_error():
    from sim_backends.environments import LinearSpring

    with pytest.raises(ValueError, match="not both"):
        SimConfig(env="quadratic", environment=LinearSpring())


def test_bad_scheme_lists_the_choices():
    with pytest.raises(ValueError, match="adaptive, mmt, mmt-fmu, direct"):
        SimConfig(scheme="adaptve")


def test_output_helpers_take_str_paths(tmp_path):
    from bridge.sim import simulate
    from bridge.sim.output import write_csv, write_summary

    r = simulate(SimConfig(duration_s=0.05), log_path=str(tmp_path / "run.mcap"))
    write_csv(r, str(tmp_path / "s.csv"))
    write_summary(r, str(tmp_path / "s.json"))
    assert (tmp_path / "run.mcap").stat().st_size > 0
    assert json.loads((tmp_path / "s.json").read_text())["env"] == "quadratic"


def test_log_commands_default_outputs(tmp_path, monkeypatch, capsys):
    """report, log recover and log export without -o: report a new runs/report-... each
    time, recover and export a new file beside the input each time (the input untouched);
    each path on stderr."""
    from bridge.sim import simulate

    monkeypatch.chdir(tmp_path)
    log = tmp_path / "run.mcap"
    simulate(SimConfig(duration_s=1.0), log_path=log)
    size = log.stat().st_size
    for argv, pattern in (
        (["report", str(log)], "runs/report-*"),
        (["log", "recover", str(log)], "run.recovered-*.mcap"),
        (["log", "export", str(log)], "run.foxglove-*.mcap"),
    ):
        made = []
        for _ in range(2):  # twice, likely within the same second: two outputs
            assert cli.main(argv) == 0, argv
            err = capsys.readouterr().err
            line = next(ln for ln in err.splitlines() if ln.startswith("ammt: output in "))
            made.append(Path(line.removeprefix("ammt: output in ")))
        assert made[0] != made[1], argv
        assert sorted(tmp_path.glob(pattern)) == sorted(tmp_path / p for p in made), argv
        for p in made:
            assert (tmp_path / p).exists() and (
                (tmp_path / p / "index.html").is_file() or (tmp_path / p).stat().st_size > 0
            ), p
    assert log.stat().st_size == size
