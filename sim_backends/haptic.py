"""A simulated haptic master: the mass-damper of eq. (13), f_h + f_m = m_m a + b_m v.

The Delta3 compensates gravity and most of its inertia and damping in its embedded
controller (Sec. V); what is left is a small residual mass and damping (defaults 0.05 kg,
0.5 N s/m, assumed). The operator's hand, which grips the handle, adds its own mass through
`advance(..., extra_mass=...)`.
"""

from __future__ import annotations

from devices.interfaces import HapticDevice, Vec3


class SimHapticDevice(HapticDevice):
    def __init__(
        self, p0: Vec3 = (0.0, 0.0, 0.02), mass: float = 0.05, damping: float = 0.5
    ) -> None:
        self.p: Vec3 = p0
        self.v: Vec3 = (0.0, 0.0, 0.0)
        self.f: Vec3 = (0.0, 0.0, 0.0)
        self.mass = mass
        self.damping = damping
        self.enabled = False
        self.is_open = False

    def open(self) -> None:
        self.is_open = True

    def close(self) -> None:
        self.enable_force(False)
        self.is_open = False

    def position(self) -> Vec3:
        return self.p

    def velocity(self) -> Vec3:
        return self.v

    def set_force(self, f: Vec3) -> None:
        self.f = f

    def enable_force(self, on: bool) -> None:
        self.enabled = on
        if not on:
            self.f = (0.0, 0.0, 0.0)

    def advance(self, dt: float, f_h: Vec3, extra_mass: float = 0.0) -> None:
        """Physics step (semi-implicit Euler) under the hand force f_h and the set force."""
        m = self.mass + extra_mass
        b = self.damping
        f = self.f if self.enabled else (0.0, 0.0, 0.0)
        v, p = self.v, self.p
        vx = v[0] + (f_h[0] + f[0] - b * v[0]) / m * dt
        vy = v[1] + (f_h[1] + f[1] - b * v[1]) / m * dt
        vz = v[2] + (f_h[2] + f[2] - b * v[2]) / m * dt
        self.v = (vx, vy, vz)
        self.p = (p[0] + vx * dt, p[1] + vy * dt, p[2] + vz * dt)
