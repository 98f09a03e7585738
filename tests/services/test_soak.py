"""`benchmarks/soak.py` runs end to end on a short pair and prints its figures (the
benchmark itself, minutes long, is not a test)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_a_short_soak_prints_every_process_growth_and_a_verdict(tmp_path):
    keep = tmp_path / "soak"
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "soak.py"),
            "--minutes",
            "0.3",
            "--warmup",
            "5",
            "--every",
            "1",
            "--watchdog-ms",
            "2000",  # a loaded machine's stall of the network process must not end it
            "--keep",
            str(keep),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    out = r.stdout
    for name in ("master", "master-servo", "slave", "slave-servo"):
        assert re.search(
            rf"^  {name} +RSS +[\d.]+ -> +[\d.]+ MB, growth +[+-][\d.]+ MB/min$", out, re.M
        ), out + r.stderr
    m = re.search(r"^verdict: (PASS|FAIL) \(largest growth [+-][\d.]+ MB/min", out, re.M)
    assert m, out
    assert r.returncode == (0 if m.group(1) == "PASS" else 1)
    assert "exit codes master 0 slave 0" in out, out + r.stderr
    assert (keep / "master.mcap").stat().st_size > 0 and (keep / "slave.mcap").stat().st_size > 0
    assert not list(tmp_path.glob("runs"))  # the services wrote nothing but what it asked
