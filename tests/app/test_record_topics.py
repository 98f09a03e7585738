"""`ammt record --topics` on a running pair (ros2 bag record's flag): only the topics asked
for are in the file, each with what the pair sent; without -o the file is a new
runs/record-<pair>-<time>-<pid>.mcap under the working directory, named on stderr."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from pairs import Pair

from bridge.logs.reader import read_log

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]


def test_record_a_subset_of_topics_to_the_default_output(tmp_path):
    pair = Pair(tmp_path, delay_ms=10.0, duration_s=8.0)
    work = tmp_path / "work"
    work.mkdir()
    try:
        pair.start_slave()
        pair.start_master()
        r = subprocess.run(
            [sys.executable, "-m", "bridge.cli", "record", "--pair", pair.pair,
             "--connect", pair.endpoint, "--duration", "2.5",
             "--topics", "/s2m/state", "/s2m/telemetry"],
            capture_output=True, text=True, cwd=work, timeout=60,
            env={**os.environ, "PYTHONPATH": str(REPO)},
        )  # fmt: skip
    finally:
        pair.close()
    assert r.returncode == 0, r.stderr
    made = list((work / "runs").glob("record-*.mcap"))
    assert len(made) == 1, made
    assert made[0].name.startswith(f"record-{pair.pair}-")
    assert f"ammt: output in {made[0].relative_to(work)}" in r.stderr
    msgs, _, complete = read_log(made[0])
    assert complete
    topics = {m.topic for m in msgs}
    assert topics == {"/s2m/state", "/s2m/telemetry"}, topics
    assert sum(m.topic == "/s2m/state" for m in msgs) > 500
