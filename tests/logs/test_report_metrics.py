"""`ammt report` computes a run's metrics as the run's own summary did: the same function
on the same series, so the figures agree to the last digit; a slave's log has a report of
its own; the run's identity line fits above every figure."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytest.importorskip("matplotlib")

from mcap.reader import make_reader  # noqa: E402
from mcap.writer import Writer  # noqa: E402

from bridge.logs.report import LogRun, SlaveRun, fit_headline, make_report, read_run  # noqa: E402
from bridge.sim import SimConfig, simulate  # noqa: E402


@pytest.fixture(scope="module")
def press(tmp_path_factory):
    """The run the issue measured (`ammt sim --duration 12`): a press with a model reset
    at the release."""
    d = tmp_path_factory.mktemp("press")
    r = simulate(SimConfig(duration_s=12.0), log_path=d / "run.mcap")
    return d / "run.mcap", r.metrics.as_dict()


def test_the_report_gives_the_simulators_metrics_exactly(press):
    log, summary = press
    run = read_run(log)
    assert isinstance(run, LogRun)
    assert run.metrics().as_dict() == summary
    assert summary["max_reset_jump_N"] > 0 and summary["model_updates"] > 10  # not empty


def test_ammt_sim_then_ammt_report_agree(tmp_path):
    out = tmp_path / "sim"
    r = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "sim", "--duration", "12", "-o", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    (log,) = out.glob("*.mcap")
    summary = json.loads(next(out.glob("*summary*.json")).read_text())
    summary = summary.get("metrics", summary)
    r = subprocess.run(
        [sys.executable, "-m", "bridge.cli", "report", str(log), "-o", str(tmp_path / "rep")],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    got = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert got["e_em"] == float(f"{summary['e_em']:.6g}"), (got["e_em"], summary["e_em"])
    assert got["max_reset_jump_N"] == float(f"{summary['max_reset_jump_N']:.6g}")


def slave_only(src, dst) -> None:
    """A copy of a simulator log with only the slave's side: its ticks, the m2s messages it
    received and the log's metadata (what a slave service's log holds)."""
    with open(src, "rb") as fh, open(dst, "wb") as out:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        w = Writer(out)
        w.start()
        for md in reader.iter_metadata():
            w.add_metadata(md.name, md.metadata)
        schemas: dict[int, int] = {}
        chans: dict[int, int] = {}
        for sch, ch, m in reader.iter_messages():
            if ch.metadata.get("role") != "slave":
                continue
            if ch.id not in chans:
                if sch is not None and sch.id not in schemas:
                    schemas[sch.id] = w.register_schema(sch.name, sch.encoding, sch.data)
                chans[ch.id] = w.register_channel(
                    ch.topic, ch.message_encoding, schemas.get(sch.id, 0) if sch else 0, ch.metadata
                )
            w.add_message(chans[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()


def test_a_slave_log_gets_the_slaves_report(press, tmp_path):
    log, _ = press
    slave = tmp_path / "slave.mcap"
    slave_only(log, slave)
    run = read_run(slave)
    assert isinstance(run, SlaveRun)
    m = run.metrics()
    assert m.stable and m.max_abs_force_N > 3.0 and m.stiffness_estimates > 10, m
    assert 5.0 < m.contact_s < 12.0, m  # the press held for several seconds
    assert len(run.received["t_s"]) > 1000  # the master's messages as they arrived
    page = make_report(slave, tmp_path / "rep", progress=False).read_text()
    assert "(slave log)" in page
    saved = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert {"stiffness_estimates", "holding_s", "slave_period_us_p50", "delay_m2s_ms_p50"} <= set(
        saved
    ), saved
    assert sorted(p.name for p in (tmp_path / "rep").glob("*.png")) == [
        "a_force_position.png",
        "b_force_vs_position.png",
        "c_mode.png",
        "d_stiffness.png",
        "e_delays.png",
    ]


def test_a_long_identity_line_fits_the_figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ident = (
        "adaptive, press, env quadratic, 250 ms one way, link queue_limit=100000, "
        "max_queue_ms=50, loss=0.05, jitter_ms=20, reorder=0.01, seed 123456, 2026-12-25 13:08"
    )
    for width in (6.0, 9.0):
        fig, a = plt.subplots(figsize=(width, 4), constrained_layout=True)
        a.plot([0, 1], [0, 1])
        t = fig.suptitle(fit_headline(ident, width), fontsize=8)
        fig.canvas.draw()
        box, frame = t.get_window_extent(), fig.bbox
        plt.close(fig)
        assert frame.x0 <= box.x0 and box.x1 <= frame.x1, (width, box, frame)
    # and unwrapped it would not have fitted the narrow one: the check can fail
    fig, a = plt.subplots(figsize=(6.0, 4), constrained_layout=True)
    t = fig.suptitle(ident, fontsize=8)
    fig.canvas.draw()
    assert t.get_window_extent().x1 > fig.bbox.x1 or t.get_window_extent().x0 < 0
    plt.close(fig)
