"""The slave's force controller on a position-controlled robot (Sec. V, Fig. 7, ref. [42]).

The robot's built-in position controller is treated as an accurate velocity servo, so force
is controlled by integrating a velocity command into the position command x_sd:

    v_sd = -( k_f (f_sd - f_e) + (d f_sd/dt) / k_hat_fc )

The first term is the feedback (gain k_f = 8 mm/(N s)); the second is the feed-forward that
moves the robot as fast as the commanded force changes, scaled by an RLS estimate k_hat_fc of
the environment's stiffness that is separate from the stiffness rendered to the master. The
minus sign: pressing harder means moving against the normal (the `bridge.control` sign
convention).
"""

from __future__ import annotations

from bridge.control.estimators import ForgettingRLS


class AdaptiveForceController:
    __slots__ = ("k_f", "rls", "tau_ff", "x_sd", "f_sd_prev", "df_sd", "v_max", "v_press")

    def __init__(
        self, k_f: float, rls: ForgettingRLS, tau_ff: float = 0.02, v_max: float = 0.1
    ) -> None:
        self.k_f = k_f
        self.rls = rls
        self.tau_ff = tau_ff
        self.v_max = v_max
        self.v_press = v_max
        """Speed limit towards the object (pressing harder); `v_max` bounds the release."""
        self.x_sd = 0.0
        self.f_sd_prev = 0.0
        self.df_sd = 0.0

    def start(self, x_s: float, f_sd: float) -> None:
        """Force control begins where the robot is (zero position error, Sec. III)."""
        self.x_sd = x_s
        self.f_sd_prev = f_sd
        self.df_sd = 0.0

    def step(
        self,
        dt: float,
        f_sd: float,
        f_e: float,
        x_s: float,
        x_contact: float,
        fresh: bool = True,
        feedforward: bool = True,
    ) -> float:
        """One control period: returns the new position command x_sd along the normal.
        A repeated reading (`fresh` False) is controlled on but not estimated on: the
        gain's RLS keeps its k. `feedforward` False: the feedback term only, and the
        feed-forward's filter starts again from zero (the slave while the master's force is
        scaled: a command falling at the watchdog's ramp rate, fed forward, moves the robot
        off the object before the force has followed)."""
        k_fc = self.rls.step(x_contact - x_s, f_e) if fresh else self.rls.k
        if feedforward:
            # d f_sd/dt through a first-order filter: f_sd arrives as a staircase of messages.
            raw = (f_sd - self.f_sd_prev) / dt
            a = dt / (self.tau_ff + dt)
            self.df_sd += a * (raw - self.df_sd)
        else:
            self.df_sd = 0.0
        self.f_sd_prev = f_sd
        v = -(self.k_f * (f_sd - f_e) + self.df_sd / k_fc)
        if v > self.v_max:
            v = self.v_max
        elif v < -self.v_press:
            v = -self.v_press
        self.x_sd += v * dt
        return self.x_sd
