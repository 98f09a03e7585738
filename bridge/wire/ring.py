"""A fixed-size ring of integers in one preallocated numpy array: the recent history of a
per-message or per-tick measurement at constant memory (a `deque` of Python ints grows by
about 40 bytes per entry until it is full)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import numpy.typing as npt


class IntRing:
    """The last `size` integers appended (int64), oldest first."""

    __slots__ = ("_a", "_n", "size")

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size}")
        self.size = size
        self._a = np.zeros(size, dtype=np.int64)
        self._a.fill(0)  # touch every page now: the memory is taken at start, not over the run
        self._n = 0

    def append(self, v: int) -> None:
        self._a[self._n % self.size] = v
        self._n += 1

    def extend(self, values: npt.ArrayLike) -> None:
        """`append` of each of `values` in order, in one numpy assignment."""
        v = np.asarray(values, dtype=np.int64)[-self.size :]
        if len(v) == 0:
            return
        idx = (self._n + np.arange(len(v))) % self.size
        self._a[idx] = v
        self._n += len(v)

    def clear(self) -> None:
        self._n = 0

    def __len__(self) -> int:
        return min(self._n, self.size)

    def last(self, n: int | None = None) -> npt.NDArray[np.int64]:
        """The last `n` values (all kept when None), oldest first, as a new array."""
        k = len(self)
        if n is not None:
            k = max(0, min(k, n))
        if k == 0:
            return np.zeros(0, dtype=np.int64)
        end = self._n % self.size
        idx = (np.arange(end - k, end)) % self.size
        out: npt.NDArray[np.int64] = self._a[idx].copy()
        return out

    def __iter__(self) -> Iterator[int]:
        values: list[int] = self.last().tolist()
        return iter(values)

    def __getitem__(self, i: int) -> int:
        k = len(self)
        if not -k <= i < k:
            raise IndexError("ring index out of range")
        j = i if i >= 0 else k + i
        return int(self._a[(self._n - k + j) % self.size])
