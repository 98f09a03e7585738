"""The lockstep simulator: a whole teleoperation session in virtual time."""

from bridge.sim.simulator import SimConfig, SimResult, simulate

__all__ = ["SimConfig", "SimResult", "simulate"]
