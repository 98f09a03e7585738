"""Helpers for tests of the drivers' measurement numbers (`read_sample`, `read_position`)."""

from __future__ import annotations

import time
from collections.abc import Callable


def settled_number(read: Callable[[], int | None], timeout_s: float = 10.0) -> int | None:
    """`read()`'s number once it stood still over three reads 20 ms apart: what was in
    flight when a stream stopped has arrived, however loaded the machine."""
    t_end = time.monotonic() + timeout_s
    last, same = read(), 0
    while same < 3:
        assert time.monotonic() < t_end, "the number never stood still"
        time.sleep(0.02)
        n = read()
        same = same + 1 if n == last else 0
        last = n
    return last
