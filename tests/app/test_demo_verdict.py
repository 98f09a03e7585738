"""`ammt demo`'s summary: the timing verdict, rounding, the JSON's keys, the CSV's columns."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from bridge.app.demo import (
    closing_lines,
    demo_failures,
    merge_summaries,
    round_floats,
    timing_verdict,
    verdict_line,
    write_series_csv,
)
from bridge.sim.simulator import COLUMNS as SIM_COLUMNS


def summaries(
    rate_hz: float = 999.7,
    lateness_us: float = 120.0,
    master_events: int = 0,
    slave_events: int = 0,
    slave_tripped: bool = False,
) -> tuple[dict, dict]:
    """A master's and a slave's summary.json, as the services write them."""
    ms = {
        "state": "stopped",
        "metrics": {
            "stable": True,
            "task_completed": True,
            "e_em": 0.0043225312345678,
            "e_te": 0.037384211111,
            "max_force_jump_N": 0.0,
            "max_reset_jump_N": 0.0,
            "model_updates": 36,
            "energy_J": 0.022760000000000002,
            "max_abs_force_N": 3.984091234,
            "mean_force_window_N": 3.876123456,
        },
        "loop": {"rate_hz": rate_hz, "lateness_us_p99": lateness_us},
        "s2m": {
            "delay_ms_p50": 52.294949169999995,
            "delay_ms_p99": 53.1,
            "rejected_total": 0,
            "received": 3900,
        },
        "clock": {"rtt_ms_p50": 100.6571234, "offset_ms": -0.0119},
        "watchdog": {"events": master_events, "tripped": False},
        "sent": 8000,
    }
    ss = {
        "m2s": {
            "delay_ms_p50": 50.29100001,
            "delay_ms_p99": 51.6,
            "rejected_total": 0,
            "received": 7990,
        },
        "loop": {"rate_hz": 999.9},
        "watchdog": {"events": slave_events, "tripped": slave_tripped},
        "sent": 4000,
    }
    return ms, ss


def merged(**kw) -> dict:
    ms, ss = summaries(**kw)
    return merge_summaries(
        ms,
        ss,
        "adaptive",
        50.0,
        "press",
        env="quadratic",
        seed=3,
        out_dir="runs/demo-x",
        master_rate_hz=1000.0,
    )


def test_ok_when_the_loop_keeps_its_target():
    s = merged()
    assert s["verdict"] == "OK" and s["verdict_reasons"] == []
    line = verdict_line(s)
    assert line.startswith("demo: timing OK") and "\n" not in line


def test_the_slave_holding_after_the_master_stopped_is_not_a_watchdog_event():
    s = merged(slave_events=1, slave_tripped=True)
    assert s["watchdog_events"] == 0 and s["verdict"] == "OK"


def test_warn_names_each_reason():
    s = merged(rate_hz=789.0, lateness_us=7400.0, master_events=2, slave_events=3)
    assert s["verdict"] == "WARN"
    reasons = " | ".join(s["verdict_reasons"])
    assert "789 Hz" in reasons and "95%" in reasons
    assert "lateness p99 7.4 ms > 1 ms" in reasons
    assert "5 watchdog events" in reasons
    line = verdict_line(s)
    assert line.startswith("demo: timing WARN") and "\n" not in line


def test_each_threshold_alone():
    assert timing_verdict({"master_rate_hz": 951.0}, 1000.0)[0] == "OK"
    assert timing_verdict({"master_rate_hz": 949.0}, 1000.0)[0] == "WARN"
    assert timing_verdict({"master_rate_hz": 480.0}, 500.0)[0] == "OK"  # of its own target
    assert timing_verdict({"master_lateness_us_p99": 1000.0}, 1000.0)[0] == "OK"
    assert timing_verdict({"master_lateness_us_p99": 1000.5}, 1000.0)[0] == "WARN"
    assert timing_verdict({"watchdog_events": 1}, 1000.0) == ("WARN", ["1 watchdog event"])


def test_floats_are_rounded():
    s = merged()
    assert s["delay_s2m_ms_p50"] == 52.2949
    assert s["e_em"] == 0.00432253
    assert s["energy_J"] == 0.02276
    text = json.dumps(s)
    assert "52.294949169999995" not in text and "0.022760000000000002" not in text
    assert round_floats({"a": [float("nan"), 1.23456789], "b": True, "c": 7}) == {
        "a": [None, 1.23457],
        "b": True,
        "c": 7,
    }


def test_json_has_the_runs_identity_and_output():
    s = merged()
    for k in ("scheme", "task", "env", "seed", "delay_ms", "output", "verdict"):
        assert k in s
    assert (s["env"], s["seed"], s["output"]) == ("quadratic", 3, "runs/demo-x")
    json.dumps(s, allow_nan=False)  # plain JSON


def test_csv_columns_are_the_simulators_where_they_mean_the_same(tmp_path):
    master_cols = (
        "t_s x_m f_m f_md k_md x_ref E_m master_mode phase window watchdog_scale f_e x_s slave_mode"
    ).split()
    series = {c: np.arange(3, dtype=float) for c in master_cols}
    path = write_series_csv(series, tmp_path / "series.csv")
    with open(path, newline="") as fh:
        head = next(csv.reader(fh))
    shared = [c for c in head if c in SIM_COLUMNS]
    assert shared == [c for c in SIM_COLUMNS if c in master_cols]  # the sim's order
    assert head[: len(shared)] == shared and head[len(shared) :] == ["watchdog_scale"]


def test_the_closing_lines_point_at_the_report_and_end_with_the_verdict(tmp_path):
    s = merged(rate_hz=700.0)
    s["output"] = str(tmp_path)
    lines = closing_lines(s)
    assert f"ammt report {tmp_path / 'master.mcap'} -o {tmp_path / 'report'}" in lines[-2]
    assert lines[-1].startswith("demo: timing WARN: master rate 700 Hz")


def test_overruns_over_a_tenth_of_a_percent_warn_and_the_worst_second_is_reported():
    ms, ss = summaries()
    ms["loop"].update(
        overruns=60,
        run={"overrun_fraction": 60 / 40_000},
        worst_second={
            "t_s": 7.0,
            "ticks": 3990,
            "overruns": 40,
            "lateness_us_p50": 2.0,
            "lateness_us_p99": 310.0,
            "lateness_us_max": 9000.0,
        },
    )
    ms["isolation"] = "process"
    ms["servo"] = {"sched": "SCHED_FIFO 80", "affinity": "CPU 1 of 2", "pid": 5, "end": "x"}
    s = merge_summaries(ms, ss, "adaptive", 50.0, "press", master_rate_hz=1000.0)
    assert s["verdict"] == "WARN"
    assert any("overruns 0.15% of periods > 0.1%" in r for r in s["verdict_reasons"])
    assert s["master_worst_second"] == {
        "t_s": 7.0,
        "lateness_us_p50": 2.0,
        "lateness_us_p99": 310.0,
        "lateness_us_max": 9000.0,
        "overruns": 40,
    }
    assert s["master_isolation"] == "process"
    assert s["master_servo"] == {"sched": "SCHED_FIFO 80", "affinity": "CPU 1 of 2"}
    ms["loop"]["run"] = {"overrun_fraction": 0.0005}
    ms["loop"]["overruns"] = 20
    s = merge_summaries(ms, ss, "adaptive", 50.0, "press", master_rate_hz=1000.0)
    assert s["verdict"] == "OK"
    line = verdict_line(s)
    assert "20 overruns" in line and "worst second p99 0.31 ms" in line


def test_a_late_second_on_a_virtual_machine_names_the_hosts_steal_time():
    ms, ss = summaries()
    worst = {
        "t_s": 9.0,
        "ticks": 995,
        "overruns": 18,
        "lateness_us_p50": 2.0,
        "lateness_us_p99": 900.0,
        "lateness_us_max": 5500.0,
        "steal_ms": 40.0,
    }
    ms["loop"].update(
        overruns=18, run={"overrun_fraction": 18 / 14_000, "steal_ms": 60.0}, worst_second=worst
    )
    s = merge_summaries(ms, ss, "adaptive", 50.0, "press", master_rate_hz=1000.0)
    assert s["verdict"] == "WARN"
    assert s["master_worst_second"]["steal_ms"] == 40.0 and s["steal_ms"] == 60.0
    assert any("t=9 s" in r and "40 ms" in r and "steal" in r for r in s["verdict_reasons"])
    # no steal in that second (or none measured): the late second is this machine's own
    worst["steal_ms"] = 0.0
    s = merge_summaries(ms, ss, "adaptive", 50.0, "press", master_rate_hz=1000.0)
    assert s["verdict"] == "WARN" and not any("steal" in r for r in s["verdict_reasons"])
    del worst["steal_ms"]
    s = merge_summaries(ms, ss, "adaptive", 50.0, "press", master_rate_hz=1000.0)
    assert "steal_ms" not in s["master_worst_second"]
    # under the WARN thresholds the OK line still says whose CPU time the late second was
    ms["loop"].update(overruns=7, run={"overrun_fraction": 7 / 14_000})
    worst.update(overruns=7, steal_ms=110.0)
    s = merge_summaries(ms, ss, "adaptive", 50.0, "press", master_rate_hz=1000.0)
    assert s["verdict"] == "OK"
    assert "worst second p99 0.9 ms with 110 ms of steal" in verdict_line(s)
    worst["steal_ms"] = 0.0
    s = merge_summaries(ms, ss, "adaptive", 50.0, "press", master_rate_hz=1000.0)
    assert "steal" not in verdict_line(s)


def test_the_summary_says_where_the_messages_not_received_went():
    """Sent = before the first received + received + missing + after the newest received,
    from the receiver's sequence numbers and the sender's last one; a summary without
    them (an older service) gives None, not a wrong count."""
    ms, ss = summaries()
    ms.update(sent=8000, sent_seq=8000)
    ss["m2s"].update(received=7990, seq_first=1, seq_newest=7995, missing=5)
    ss.update(sent=4000, sent_seq=4000)
    ms["s2m"].update(received=3500, seq_first=301, seq_newest=3850, missing=50, overtaken=20)
    s = merge_summaries(ms, ss, "adaptive", 50.0, "press", master_rate_hz=1000.0)
    assert (s["m2s_before_first_received"], s["m2s_missing"], s["m2s_after_last_received"]) == (
        0,
        5,
        5,
    )
    assert (s["s2m_before_first_received"], s["s2m_missing"], s["s2m_after_last_received"]) == (
        300,
        50,
        150,
    )
    assert s["s2m_overtaken"] == 20 and s["m2s_overtaken"] is None  # (missing includes it)
    for d in ("m2s", "s2m"):
        parts = ("before_first_received", "received", "missing", "after_last_received")
        assert sum(s[f"{d}_{p}"] for p in parts) == s[f"{d}_sent"]
    old_ms, old_ss = summaries()
    s = merge_summaries(old_ms, old_ss, "adaptive", 50.0, "press", master_rate_hz=1000.0)
    assert s["s2m_missing"] is None and s["m2s_after_last_received"] is None


def test_pair_losses_re_pairs_and_stalls_of_both_sides_are_counted_over_the_whole_run():
    ms, ss = summaries()
    ms["pair_losses"] = {"count": 2, "longest_s": 1.5, "recent": [[3.0, 0.2], [7.5, 1.5]]}
    ms["pairings"] = 3
    # the slave's loss still open at its end is the master's stop, not a loss
    ss["pair_losses"] = {"count": 1, "longest_s": 0.4, "recent": [[5.0, 0.4]], "open_s": 1.0}
    ss["pairings"] = 2
    ms["servo"] = {"network_stalls": {"count": 1, "longest_s": 3.2}}
    ss["servo_stalls"] = {"count": 2, "longest_s": 0.3}
    s = merge_summaries(ms, ss, "adaptive", 50.0, "press")
    assert s["pair_losses"] == 3 and s["pair_loss_longest_s"] == 1.5
    assert {(x["side"], x["t_s"]) for x in s["pair_loss_list"]} == {
        ("master", 3.0),
        ("master", 7.5),
        ("slave", 5.0),
    }
    assert s["re_pairs"] == 3
    assert (s["network_stalls"], s["network_stall_longest_s"]) == (1, 3.2)
    assert (s["servo_stalls"], s["servo_stall_longest_s"]) == (2, 0.3)
    why = demo_failures(s)
    assert len(why) == 1 and "the pair was lost 3 times (longest 1.5 s" in why[0]
    assert "master at t=7.5 s for 1.5 s" in why[0]
    s["failures"] = why
    assert closing_lines(s)[-1].startswith("demo: FAILED: the pair was lost 3 times")


def test_a_master_whose_slave_went_silent_at_the_end_lost_the_pair():
    ms, ss = summaries()
    ms["pair_losses"] = {"count": 0, "longest_s": 0.0, "recent": [], "open_s": 2.0}
    s = merge_summaries(ms, ss, "adaptive", 50.0, "press")
    assert s["pair_losses"] == 1
    assert "master at the end for 2 s" in demo_failures(s)[0]


def test_a_run_without_losses_that_completed_its_task_has_no_failure():
    ms, ss = summaries()
    s = merge_summaries(ms, ss, "adaptive", 50.0, "press")
    assert s["pair_losses"] == 0 and demo_failures(s) == []
    ms["metrics"]["task_completed"] = False
    assert demo_failures(merge_summaries(ms, ss, "adaptive", 50.0, "press")) == [
        "the task did not complete"
    ]
    ms["servo"] = {"end": "duration reached"}  # cut short by --duration, as asked
    assert demo_failures(merge_summaries(ms, ss, "adaptive", 50.0, "press")) == []


@pytest.mark.slow
def test_a_pair_loss_in_a_demo_is_named_and_the_demo_exits_1(tmp_path):
    """The demo's slave network process is stopped for 1 s in the middle of the press: the
    master's watchdog trips (the pair is lost), the run goes on and completes, and the
    demo's verdict names the loss and exits 1. Before issue 24 such a run printed
    `stable True` and exited 0."""
    out = tmp_path / "demo"
    p = subprocess.Popen(
        [sys.executable, "-m", "bridge", "demo", "--json", "-o", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    slave_log = out / "slave.log"
    master_log = out / "master.log"
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end and not (
        master_log.exists() and "running" in master_log.read_text()
    ):
        time.sleep(0.1)
    time.sleep(3.0)  # into the press
    slave = [c for c in _children(p.pid) if "slave" in _cmdline(c) and "bridge" in _cmdline(c)]
    assert len(slave) == 1, [(c, _cmdline(c)) for c in _children(p.pid)]
    os.kill(slave[0], signal.SIGSTOP)
    time.sleep(1.0)
    os.kill(slave[0], signal.SIGCONT)
    stdout, stderr = p.communicate(timeout=180)
    assert p.returncode == 1, (stdout[-2000:], stderr[-2000:])
    s = json.loads(stdout.strip().splitlines()[-1])
    assert s["pair_losses"] >= 1 and s["pair_loss_longest_s"] > 0.5, s
    assert any("the pair was lost" in f for f in s["failures"]), s["failures"]
    assert "slave" in slave_log.read_text()


def _children(pid: int) -> list[int]:
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as fh:
            out += [int(c) for c in fh.read().split()]
    return out


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            return fh.read().replace(b"\0", b" ").decode()
    except OSError:
        return ""
