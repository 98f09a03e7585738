"""Per-tick series kept on disk, not in memory, so a service's memory stays flat however
long it runs."""

from __future__ import annotations

import tempfile
import threading
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt


class RowSpool:
    """Fixed-width rows of floats: `append` keeps at most `block` rows in memory, then
    writes them to an anonymous temporary file in one go (about 0.1 ms per 100 rows); `array`
    reads everything back at the end of the run. Thread-safe (the master's s2m record is
    appended from Zenoh's thread)."""

    def __init__(self, width: int, block: int = 100) -> None:
        if width < 1 or block < 1:
            raise ValueError("width and block must be >= 1")
        self.width = width
        self.block = block
        self._buf: list[Sequence[float]] = []
        self._fh = tempfile.TemporaryFile()
        self._n = 0
        self._lock = threading.Lock()

    def append(self, row: Sequence[float]) -> None:
        with self._lock:
            self._buf.append(row)
            if len(self._buf) >= self.block:
                self._flush()

    def _flush(self) -> None:
        if self._buf:
            a = np.asarray(self._buf, dtype=np.float64).reshape(-1, self.width)
            a.tofile(self._fh)
            self._n += len(self._buf)
            self._buf.clear()

    def __len__(self) -> int:
        with self._lock:
            return self._n + len(self._buf)

    def array(self) -> npt.NDArray[np.float64]:
        """Every row so far, as an (n, width) array."""
        with self._lock:
            self._flush()
            self._fh.flush()
            self._fh.seek(0)
            a = np.fromfile(self._fh, dtype=np.float64)
            self._fh.seek(0, 2)
        return a.reshape(-1, self.width)

    def close(self) -> None:
        self._fh.close()
