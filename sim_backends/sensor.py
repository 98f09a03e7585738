"""A simulated 3-axis force sensor: bias, Gaussian noise, a sample rate."""

from __future__ import annotations

import numpy as np

from bridge.control.params import SENSOR_NOISE_STD_N
from devices.interfaces import ForceSensor, Vec3


class SimForceSensor(ForceSensor):
    """Samples the true contact force at `rate_hz` (sample and hold in between), adds a
    constant bias and white noise of std `noise_std` per axis; `bias()` tares it.

    Defaults: noise 0.01 N (see `SENSOR_NOISE_STD_N`), 1 kHz, bias (0.3, -0.2, 0.5) N
    (an untared F/T sensor reads a few tenths of a newton of offset).
    """

    def __init__(
        self,
        rng: np.random.Generator,
        noise_std: float = SENSOR_NOISE_STD_N,
        rate_hz: float = 1000.0,
        bias: Vec3 = (0.3, -0.2, 0.5),
    ) -> None:
        self.rng = rng
        self.noise_std = noise_std
        self.period_ns = int(round(1e9 / rate_hz))
        self.bias_true = bias
        self.tare: Vec3 = (0.0, 0.0, 0.0)
        self.true: Vec3 = (0.0, 0.0, 0.0)
        self.sample: Vec3 = bias
        self.next_ns = 0
        self.samples = 0
        """Samples taken so far: `read_sample`'s number of the one held."""
        self._noise: list[list[float]] = []
        self._i = 0
        self.is_open = False

    def open(self) -> None:
        self.is_open = True

    def close(self) -> None:
        self.is_open = False

    def _draw(self) -> list[float]:
        if self._i >= len(self._noise):
            # drawn in blocks, kept as Python floats (the same values, cheaper to read)
            self._noise = (self.rng.standard_normal((4096, 3)) * self.noise_std).tolist()
            self._i = 0
        n = self._noise[self._i]
        self._i += 1
        return n

    def measure(self, t_ns: int, f_true: Vec3) -> None:
        """Physics step: the true force at time t (the sensor samples if a sample is due)."""
        self.true = f_true
        if t_ns >= self.next_ns:
            self.next_ns = t_ns + self.period_ns
            self.samples += 1
            nx, ny, nz = self._draw()
            fx, fy, fz = f_true
            bx, by, bz = self.bias_true
            self.sample = (fx + bx + nx, fy + by + ny, fz + bz + nz)

    def read(self) -> Vec3:
        sx, sy, sz = self.sample
        zx, zy, zz = self.tare
        return (sx - zx, sy - zy, sz - zz)

    def read_sample(self) -> tuple[Vec3, int]:
        """`read()` and the number of the sample held (a reading between two samples
        repeats the last one, as a real sensor slower than the loop does)."""
        return self.read(), self.samples

    def bias(self) -> None:
        self.tare = self.sample


class IdealForceSensor(SimForceSensor):
    """The ideal slave's sensor: no bias, no noise, sampled at every measurement (f_e
    measured = f_e true, as in the paper's virtual environment of Sec. VI). Draws nothing
    from its rng."""

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng, noise_std=0.0, bias=(0.0, 0.0, 0.0))

    def measure(self, t_ns: int, f_true: Vec3) -> None:
        self.true = self.sample = f_true
        self.samples += 1
