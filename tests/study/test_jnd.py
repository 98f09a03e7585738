"""`ammt experiment jnd` (Sec. VI-B): determinism, the controls, the CLI's errors.

Kept small (short staircases on the ideal rendering; one run through the teleoperation
loop): the full experiment is `benchmarks/jnd.py`."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bridge.study.jnd import (
    Item,
    JndConfig,
    control_ideal,
    control_zero,
    explore_sim,
    jnd_table,
    run_experiment,
    run_item,
    subject_of,
)
from bridge.study.psychophysics import Observer, perceive
from bridge.study.staircase import StaircaseSettings
from bridge.wire.units import N_PER_MM2

# short staircases: start near the JND, 4 reversals
SHORT = StaircaseSettings(first_difference=0.01 * N_PER_MM2, n_reversals=3, up_step_log10=0.3)


def test_same_seed_same_staircase() -> None:
    a = run_item(Item("ideal", 1.0, 0, seed=3, presses=1, staircase=SHORT))
    b = run_item(Item("ideal", 1.0, 0, seed=3, presses=1, staircase=SHORT))
    assert a.jnd == b.jnd and a.trials == b.trials and a.stop == "reversals"
    c = run_item(Item("ideal", 1.0, 0, seed=4, presses=1, staircase=SHORT))
    assert c.trials != a.trials


def test_ideal_rendering_does_not_depend_on_delay() -> None:
    """The control of deliverable 6, small: the ideal rendering's JNDs at 1 and 100 ms
    (different random streams, the same physics) are not significantly different."""
    items = [Item("ideal", d, i, seed=0, staircase=SHORT) for d in (1.0, 100.0) for i in range(6)]
    table = jnd_table([run_item(it) for it in items])
    assert set(table) == {("ideal", 1.0), ("ideal", 100.0)}
    c = control_ideal(table, (1.0, 100.0))
    assert c["pass"] and c["p"] > 0.05
    assert all(np.isfinite(v).all() for v in table.values())


def test_zero_difference_control_at_chance() -> None:
    res = [run_item(Item("ideal", 1.0, i, seed=0, zero_trials=20, presses=1)) for i in range(2)]
    z = control_zero(res)
    assert z["trials"] == 40
    assert abs(z["p_hat"] - 0.5) <= 2.6 * math.sqrt(0.25 / 40)  # 99 % band
    assert z["pass"]


def test_teleoperated_exploration_is_sensed() -> None:
    """One object through the adaptive scheme at 1 ms (ideal slave): the explorer finishes
    its press and the observer finds it, with a slope near the ideal rendering's."""
    subject, _ = subject_of(0, 0)
    f, x, done = explore_sim(Item("adaptive", 1.0, 0), subject, 0.1 * N_PER_MM2, [(3.0, 0.03)], 1)
    assert done
    p = perceive(f, x, Observer(), None)
    assert len(p.presses) == 1
    assert 2.5 < p.presses[0].f_peak < 5.0
    assert 300 < p.presses[0].slope < 2000  # the chord of a 0.1 N/mm^2 object at ~3 N


def test_the_fmu_rate_is_how_fast_mmt_fmu_renders_an_update() -> None:
    """`--fmu-rate` reaches the master: at 2 N/s the rendered force never rises faster
    (per recorded sample), at 200 N/s it does; the adaptive scheme does not use it."""
    subject, _ = subject_of(0, 0)
    k = 0.1 * N_PER_MM2
    press = [(3.0, 0.03)]
    slow = explore_sim(Item("mmt-fmu", 1.0, 0, fmu_rate_N_per_s=2.0), subject, k, press, 1)
    fast = explore_sim(Item("mmt-fmu", 1.0, 0, fmu_rate_N_per_s=200.0), subject, k, press, 1)
    dt = 1.0 / Item("mmt-fmu", 1.0, 0).record_rate_hz
    rise = [float(np.max(np.diff(f)) / dt) for f, _, _ in (slow, fast)]
    assert rise[0] <= 2.0 * 1.001 < rise[1]
    a = explore_sim(Item("adaptive", 1.0, 0, fmu_rate_N_per_s=2.0), subject, k, press, 1)
    b = explore_sim(Item("adaptive", 1.0, 0), subject, k, press, 1)
    assert np.array_equal(a[0], b[0])
    with pytest.raises(ValueError, match="fmu_rate_N_per_s"):
        JndConfig(fmu_rate_N_per_s=0.0)


def test_run_experiment_writes_compact_results(tmp_path: Path) -> None:
    cfg = JndConfig(
        subjects=2,
        presses=1,
        schemes=("ideal",),
        controls=False,
        plots=True,
        jobs=1,
        show_bar=False,
        staircase=SHORT,
    )
    s = run_experiment(cfg, tmp_path)
    assert {p.name for p in tmp_path.iterdir()} == {
        "results.json",
        "results.md",
        "fig18_staircase.png",
        "fig19_jnd.png",
    }
    j = json.loads((tmp_path / "results.json").read_text())
    assert len(j["jnd_n_per_mm2"]["ideal@1"]) == 2
    assert "Table 6" in (tmp_path / "results.md").read_text()
    assert s["table6"]["ideal"]["n"] == 4
    assert j["config"]["fmu_rate_N_per_s"] == 10.0  # the control parameters' default


def test_one_delay_runs_to_its_tables(tmp_path: Path) -> None:
    """With one delay there is no delay control to compare: the results say so (the
    tables were written after every staircase had run, and a crash there lost them)."""
    cfg = JndConfig(
        subjects=2,
        presses=1,
        delays_ms=(1.0,),
        schemes=("ideal",),
        plots=False,
        jobs=1,
        show_bar=False,
        staircase=SHORT,
    )
    run_experiment(cfg, tmp_path)
    md = (tmp_path / "results.md").read_text()
    assert "not compared across delays (one delay run" in md
    assert "zero difference: comparison chosen" in md


@pytest.mark.parametrize(
    "argv",
    [
        ["--delays", "1,abc"],
        ["--delays", "-5"],
        ["--schemes", "foo"],
        ["--schemes", ","],
        ["--subjects", "0"],
        ["--slave", "robot"],
        ["--presses", "0"],
        ["--first-difference", "0"],
        ["--first-difference", "200"],
        ["--fmu-rate", "0"],
        ["--fmu-rate", "-3"],
        ["--fmu-rate", "nan"],
    ],
)
def test_cli_bad_input_exits_2(argv: list[str], tmp_path: Path, capsys) -> None:
    from bridge.app.cli import main

    try:
        rc = main(["experiment", "jnd", "-o", str(tmp_path / "out"), *argv])
    except SystemExit as e:  # argparse's own errors
        rc = e.code
    assert rc == 2
    assert "ammt" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def _explore_ideal_reference(subject, k_e, presses, rate_hz=1000.0, every=2):
    """explore_ideal written with the simulator's objects (slow): the inlined loop must
    give the same floats."""
    from bridge.control.tasks import PressTask
    from sim_backends.environments import QuadraticObject
    from sim_backends.explorer import Explorer
    from sim_backends.haptic import SimHapticDevice

    task = PressTask()
    task.start = (0.0, 0.0, 0.010)
    dev = SimHapticDevice(p0=task.start)
    dev.enable_force(True)
    op = Explorer(subject, task, 1.0 / rate_hz, {"presses": list(presses)})
    env = QuadraticObject(k_e=k_e)
    fs, xs, f, i = [], [], 0.0, 0
    while i < 30_000 and not op.done:
        op.plan(i * 1_000_000, dev.p, 0.0, f)
        f = env.force(dev.p, dev.v)[2]
        dev.set_force((0.0, 0.0, f))
        if i % every == 0:
            fs.append(f)
            xs.append(dev.p[2])
        for _ in range(4):
            dev.advance(0.00025, op.hand_force(dev.p, dev.v), op.hand_mass)
        i += 1
    return np.array(fs), np.array(xs)


def test_inlined_ideal_loop_matches_the_device_model() -> None:
    from bridge.study.jnd import explore_ideal

    subject, _ = subject_of(0, 1)
    plan = [(3.0, 0.03), (2.7, 0.025)]
    f, x, done = explore_ideal(subject, 0.5 * N_PER_MM2, plan)
    f_ref, x_ref = _explore_ideal_reference(subject, 0.5 * N_PER_MM2, plan)
    assert done
    np.testing.assert_allclose(f, f_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(x, x_ref, rtol=1e-9, atol=1e-12)
