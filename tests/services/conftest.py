"""The two-process tests' pair factory: every pair started is killed at the end."""

from __future__ import annotations

import pytest
from pairs import Pair


@pytest.fixture
def pair_factory(tmp_path):
    made: list[Pair] = []

    def make(tmp=None, **kw) -> Pair:
        """A pair in `tmp` (default the test's tmp_path; a second pair needs its own)."""
        if tmp is not None:
            tmp.mkdir(parents=True, exist_ok=True)
        p = Pair(tmp or tmp_path, **kw)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()
