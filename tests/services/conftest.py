"""The two-process tests' pair factory: every pair started is killed at the end."""

from __future__ import annotations

import pytest
from pairs import Pair


@pytest.fixture
def pair_factory(tmp_path):
    made: list[Pair] = []

    def make(**kw) -> Pair:
        p = Pair(tmp_path, **kw)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()
