"""The lockstep simulator and the `ammt sim` command."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from bridge.sim import SimConfig, simulate
from sim_backends.environments import ENVIRONMENTS, QuadraticObject

WALL_CLOCK_FIELDS = {"realtime_factor", "wall_time_s", "output", "log"}  # and where it wrote


def _deterministic(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in WALL_CLOCK_FIELDS}


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_same_seed_same_result_bit_for_bit():
    a = simulate(SimConfig(scheme="adaptive", delay_ms=50, seed=7, duration_s=8))
    b = simulate(SimConfig(scheme="adaptive", delay_ms=50, seed=7, duration_s=8))
    assert _deterministic(a.summary()) == _deterministic(b.summary())
    for col in a.series:
        assert np.array_equal(a.series[col], b.series[col]), col
    assert np.array_equal(a.jumps, b.jumps)


def test_different_seeds_give_different_subjects_and_runs():
    a = simulate(SimConfig(seed=1, duration_s=6))
    b = simulate(SimConfig(seed=2, duration_s=6))
    assert a.subject != b.subject
    assert not np.array_equal(a.series["f_e"], b.series["f_e"])


@pytest.mark.slow
def test_cli_json_is_deterministic(tmp_path):
    outs = []
    for i in range(2):
        p = run_cli(
            "sim",
            "--scheme",
            "mmt",
            "--delay-ms",
            "50",
            "--duration",
            "6",
            "--seed",
            "3",
            "--json",
            "--no-plot",
            "--out",
            str(tmp_path / f"r{i}"),
        )
        assert p.returncode == 0, p.stderr
        outs.append(_deterministic(json.loads(p.stdout)))
    assert outs[0] == outs[1]


@pytest.mark.slow
def test_adaptive_250ms_cli_is_stable_without_jumps(tmp_path):
    p = run_cli(
        "sim",
        "--scheme",
        "adaptive",
        "--task",
        "press",
        "--env",
        "quadratic",
        "--delay-ms",
        "250",
        "--json",
        "--out",
        str(tmp_path),
    )
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)  # stdout holds exactly one JSON object
    for key in (
        "scheme",
        "delay_ms",
        "stable",
        "max_force_jump_N",
        "e_em",
        "e_te",
        "energy_J",
        "max_abs_force_N",
        "model_updates",
        "realtime_factor",
    ):
        assert key in s
    assert s["scheme"] == "adaptive" and s["delay_ms"] == 250
    assert s["stable"] is True
    assert s["model_updates"] > 10
    assert s["max_force_jump_N"] < 1e-6
    assert s["task_completed"] is True
    assert (tmp_path / "series.csv").stat().st_size > 0
    assert (tmp_path / "figure.png").read_bytes()[:4] == b"\x89PNG"
    header = (tmp_path / "series.csv").read_text().splitlines()[0].split(",")
    assert header[:3] == ["t_s", "x_m", "x_s"]


@pytest.mark.parametrize("env", list(ENVIRONMENTS))
@pytest.mark.parametrize("task", ["press", "slide"])
@pytest.mark.parametrize("scheme", ["adaptive", "mmt", "mmt-fmu", "direct"])
def test_every_scheme_task_env_runs(scheme, task, env):
    r = simulate(SimConfig(scheme=scheme, task=task, env=env, delay_ms=50, seed=0))
    m = r.metrics
    assert np.isfinite(r.series["f_m"]).all() and np.isfinite(r.series["x_s"]).all()
    assert r.series["f_e_true"].max() > 1.0  # the slave did touch the object
    if scheme == "adaptive":
        assert m.max_force_jump_N < 1e-9
        assert m.stable, m
    if scheme == "mmt-fmu":
        # FMU moves the rendered force at most step = fmu_rate * master period per sample,
        # so an update changes this sample's force, against what it would have been without
        # the update, by at most 2 steps (one step up instead of one down).
        step = 10.0 / 4000.0
        assert m.max_force_jump_N <= 2 * step + 1e-12
        assert np.max(np.abs(np.diff(r.series["f_m"]))) <= 4 * step + 1e-9  # 4 samples/row


def test_adaptive_keeps_master_slave_offset_and_stays_stable_at_250ms():
    """Sec. V, Fig. 14: the master starts rendering deeper than the slave's contact."""
    r = simulate(SimConfig(scheme="adaptive", delay_ms=250, seed=0))
    s = r.series
    first_render = np.argmax(s["master_mode"] > 0)
    contact = np.argmax(s["f_e_true"] > 0)
    assert s["x_m"][first_render] < s["x_s"][contact] - 1e-3  # Delta x of Fig. 14(b)
    assert r.metrics.stable


def test_user_environment_replaces_builtin():
    stiff = QuadraticObject(k_e=5e4)
    soft = simulate(SimConfig(seed=0, duration_s=8))
    hard = simulate(SimConfig(seed=0, duration_s=8, environment=stiff))
    # same force target, a stiffer object is penetrated less
    assert hard.series["x_s"].min() > soft.series["x_s"].min()


@pytest.mark.slow
def test_bad_options_give_one_line_and_exit_2(tmp_path):
    p = run_cli("sim", "--delay-ms", "-5", "--out", str(tmp_path / "o"))
    assert p.returncode == 2
    assert "delay_ms" in p.stderr and "Traceback" not in p.stderr
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[control]\nf_sn = -1.0\n")
    p = run_cli("sim", "-c", str(cfg), "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "f_sn" in p.stderr and "Traceback" not in p.stderr
    cfg.write_text('[sim]\nschem = "adaptive"\n')
    p = run_cli("sim", "-c", str(cfg), "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "'schem'" in p.stderr and "allowed" in p.stderr
    p = run_cli("sim", "-c", str(tmp_path / "missing.toml"))
    assert p.returncode == 2 and "not found" in p.stderr


@pytest.mark.slow
def test_config_file_sets_subject_fields(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text("[sim]\nseed = 4\nduration_s = 3.0\n[subject]\nhand_damping = 2.5\n")
    p = run_cli("sim", "-c", str(cfg), "--json", "--no-plot", "--out", str(tmp_path / "o"))
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["seed"] == 4 and s["duration_s"] == 3.0


def test_simulate_pauses_the_garbage_collector_and_restores_it(monkeypatch):
    import gc

    import bridge.sim.simulator as simulator

    seen: list[bool] = []
    metrics = simulator.compute_metrics

    def spy(*args, **kwargs):
        seen.append(gc.isenabled())
        return metrics(*args, **kwargs)

    monkeypatch.setattr(simulator, "compute_metrics", spy)
    assert gc.isenabled()
    simulate(SimConfig(duration_s=0.05))
    assert seen == [False] and gc.isenabled()  # paused during the run, on again after
    gc.disable()
    try:
        simulate(SimConfig(duration_s=0.05))
        assert not gc.isenabled()  # a caller's own pause is left as it was
    finally:
        gc.enable()

    def boom(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(simulator, "compute_metrics", boom)
    with pytest.raises(RuntimeError):
        simulate(SimConfig(duration_s=0.05))
    assert gc.isenabled()  # restored on an error too


def test_progress_hook_sees_each_simulated_second_and_changes_nothing():
    cfg = SimConfig(scheme="adaptive", task="press", delay_ms=50.0, duration_s=3.5, seed=2)
    seen: list[float] = []
    with_hook = simulate(cfg, progress=seen.append)
    without = simulate(cfg)
    assert seen == [1.0, 2.0, 3.0, 3.5]
    for name, col in without.series.items():
        np.testing.assert_array_equal(with_hook.series[name], col, err_msg=name)
    assert with_hook.metrics.as_dict() == without.metrics.as_dict()
