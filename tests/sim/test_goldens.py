"""Golden results: the same seeds give the same results, bit for bit.

`tests/goldens/` holds the `ammt sim --json` summaries (wall-time fields aside, plus a digest
of the recorded series) for every scheme x task x env at 0, 50 and 250 ms with two seeds, and
a digest of the tick channels of one logged run. A change that alters results on purpose
regenerates them in the same commit (`python scripts/goldens.py --write`) and says why.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("goldens", ROOT / "scripts" / "goldens.py")
goldens = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(goldens)

SUMMARIES = json.loads((goldens.GOLDENS / "sim_summaries.json").read_text())
TICKS = json.loads((goldens.GOLDENS / "ticks.json").read_text())


def test_goldens_cover_every_case():
    assert sorted(SUMMARIES) == sorted(goldens.case_id(c) for c in goldens.cases())
    assert len(SUMMARIES) == 4 * 2 * 4 * 3 * 2


@pytest.mark.parametrize("case", goldens.cases(), ids=goldens.case_id)
def test_sim_summary_is_golden(case, tmp_path):
    assert goldens.sim_summary(case, tmp_path) == SUMMARIES[goldens.case_id(case)]


def test_tick_channels_are_golden(tmp_path):
    summary = goldens.sim_summary(goldens.TICK_RUN, tmp_path, log=True)
    assert summary == TICKS["summary"]
    # logging does not change the run
    assert summary == SUMMARIES[TICKS["case"]]
    digest = goldens.tick_digest(tmp_path / "run.mcap")
    for topic in goldens.TICK_TOPICS:
        assert digest[topic] == TICKS[topic], topic
