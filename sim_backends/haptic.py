"""A simulated haptic master: the mass-damper of eq. (13), f_h + f_m = m_m a + b_m v.

The Delta3 compensates gravity and most of its inertia and damping in its embedded
controller (Sec. V); what is left is a small residual mass and damping (defaults 0.05 kg,
0.5 N s/m, assumed). The operator's hand, which grips the handle, adds its own mass through
`advance(..., extra_mass=...)`.
"""

from __future__ import annotations

from devices.interfaces import HapticDevice, Vec3

_ZERO: Vec3 = (0.0, 0.0, 0.0)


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
        fx, fy, fz = self.f if self.enabled else _ZERO
        hx, hy, hz = f_h
        vx, vy, vz = self.v
        px, py, pz = self.p
        vx += (hx + fx - b * vx) / m * dt
        vy += (hy + fy - b * vy) / m * dt
        vz += (hz + fz - b * vz) / m * dt
        self.v = (vx, vy, vz)
        self.p = (px + vx * dt, py + vy * dt, pz + vz * dt)

    def advance_held(self, dt: float, p_hd: Vec3, k_h: float, b_h: float, m_h: float) -> None:
        """`advance` with the hand of `sim_backends.operator` holding the handle: the hand
        force f_h = k_h (p_hd - p) - b_h v (`SimOperator.hand_force`) at the state the step
        starts from, and the hand's mass m_h. The same floats as
        `advance(dt, operator.hand_force(p, v), m_h)` in one call, for the loop that runs
        it every sample (tests/sim_backends checks the two agree bit for bit)."""
        m = self.mass + m_h
        b = self.damping
        fx, fy, fz = self.f if self.enabled else _ZERO
        hx, hy, hz = p_hd
        vx, vy, vz = self.v
        px, py, pz = self.p
        vx += (k_h * (hx - px) - b_h * vx + fx - b * vx) / m * dt
        vy += (k_h * (hy - py) - b_h * vy + fy - b * vy) / m * dt
        vz += (k_h * (hz - pz) - b_h * vz + fz - b * vz) / m * dt
        self.v = (vx, vy, vz)
        self.p = (px + vx * dt, py + vy * dt, pz + vz * dt)
