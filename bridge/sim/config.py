"""The simulator's configuration and result records (`SimConfig`, `SimResult`, the series'
`COLUMNS`), apart from the loop in `bridge.sim.simulator`: a regular install compiles that
module (setup.py), and a compiled dataclass keeps no usable type hints, which the config
loader validates a TOML table against (`bridge.wire.config.build`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.control.metrics import Metrics
from bridge.control.params import ControlParams, Scheme
from bridge.control.tasks import TASKS
from bridge.wire.link import LinkSettings
from bridge.wire.units import MASTER_RATE_HZ, SLAVE_RATE_HZ
from sim_backends.drivers import SLAVES
from sim_backends.environments import Environment
from sim_backends.operators import OPERATORS

COLUMNS = (
    "t_s",
    "x_m",
    "x_s",
    "x_m_tan",
    "x_s_tan",
    "f_m",
    "f_md",
    "f_e",
    "f_e_true",
    "k_md",
    "x_ref",
    "E_m",
    "master_mode",
    "slave_mode",
    "phase",
    "window",
)
"""Recorded time series: normal coordinates (m), forces along the normal (N), the model
stiffness (N/m) and reference point (m), master energy (J), modes, operator phase, and
whether the sample is in the task window of the metrics."""


@dataclass
class SimConfig:
    scheme: Scheme = Scheme.ADAPTIVE
    task: str = "press"
    env: str = ""
    """The object by name (`sim_backends.environments.ENVIRONMENTS`); "" (the default):
    quadratic, or the `environment` object's when one is given."""
    delay_ms: float = 50.0
    """One-way delay, the same in each direction."""
    link: LinkSettings | None = None
    """Jitter, loss, duplication, reordering, rate of both directions (its delay_ms is
    replaced by `delay_ms`); None: a constant delay only."""
    duration_s: float | None = None
    """None: the task's default (press 14 s, slide 18 s)."""
    seed: int = 0
    master_rate_hz: float = MASTER_RATE_HZ
    slave_rate_hz: float = SLAVE_RATE_HZ
    m2s_rate_hz: float = 1000.0
    record_rate_hz: float = 1000.0
    params: ControlParams | None = None
    subject: Any = None
    """None: a subject drawn from the population of `operator` with the seed; else an
    instance of that model's subject type (`OPERATORS[operator].subject_type`)."""
    subject_overrides: dict | None = None
    """Subject fields to set on top of the drawn (or given) subject, e.g. {"hand_damping": 2}
    (fields of the operator model's subject type)."""
    environment: Environment | None = None
    """None: `make_environment(env)`; pass your own object instead of `env` (not both). The
    summary and the log name it by its `name` attribute, else "custom" (`env_name`)."""
    slave: str = "iiwa"
    """The simulated slave (`sim_backends.drivers.SLAVES`): "iiwa", the 30 ms-lag robot with
    a tared noisy sensor and the force controller of Sec. V; "ideal", the paper's Sec. VI
    virtual slave (x_s = x_sd, noise-free f_e, and in the adaptive scheme's force mode
    f_e = f_sd through an exact force servo on the object's static law)."""
    operator: str = "v1"
    """The virtual operator model (`sim_backends.operators.OPERATORS`): "v1", the visual
    force regulator of issue 2; "v2", felt-force regulation, motor noise, tremor, a coupled
    hand impedance (`SubjectV2`)."""
    operator_params: dict | None = None
    """Options of the operator model's `build` (its `params_allowed`; picklable values)."""

    def __post_init__(self) -> None:
        from bridge.wire.config import check_number
        from sim_backends.environments import ENVIRONMENTS

        try:
            self.scheme = Scheme(self.scheme)
        except ValueError:
            raise ValueError(
                f"unknown scheme {self.scheme!r}; choose one of "
                + ", ".join(m.value for m in Scheme)
            ) from None
        if self.environment is not None and self.env and self.env != self.env_name:
            raise ValueError(
                f"env={self.env!r} and environment={self.environment!r} both given: pass "
                "env= (a name) or environment= (an object), not both"
            )
        if self.environment is None and not self.env:
            self.env = "quadratic"
        if self.task not in TASKS:
            raise ValueError(f"unknown task {self.task!r}; choose one of {', '.join(TASKS)}")
        if self.environment is None and self.env not in ENVIRONMENTS:
            raise ValueError(f"unknown env {self.env!r}; choose one of {', '.join(ENVIRONMENTS)}")
        check_number("delay_ms", self.delay_ms, 0.0, 10_000.0, unit="ms")
        if self.duration_s is None:
            self.duration_s = 18.0 if self.task == "slide" else 14.0
        check_number("duration_s", self.duration_s, 0.0, 1e5, lo_open=True, unit="s")
        check_number("seed", self.seed, 0, 2**63, hi_open=True, integer=True)
        # the rates' ticks are whole nanoseconds; the master sends at most once per tick
        check_number("master_rate_hz", self.master_rate_hz, 1.0, 1e5, unit="Hz")
        check_number("slave_rate_hz", self.slave_rate_hz, 1.0, 1e5, unit="Hz")
        check_number(
            "m2s_rate_hz",
            self.m2s_rate_hz,
            1.0,
            self.master_rate_hz,
            unit="Hz",
            hi_name="master_rate_hz",
        )
        # a record rate above the master's records every master tick
        check_number("record_rate_hz", self.record_rate_hz, 1.0, 1e5, unit="Hz")
        if self.link is not None and not isinstance(self.link, LinkSettings):
            raise ValueError(f"link must be LinkSettings or None, got {self.link!r}")
        if self.slave not in SLAVES:
            raise ValueError(f"unknown slave {self.slave!r}; choose one of {', '.join(SLAVES)}")
        if self.slave == "ideal" and self.environment is not None:
            if not callable(getattr(self.environment, "depth_for_force", None)):
                raise ValueError(
                    f'slave = "ideal" needs an environment with depth_for_force(f) (the '
                    f"static inverse of its force law, for the exact force servo); "
                    f"{self.env_name!r} has none"
                )
        model = OPERATORS.get(self.operator) if isinstance(self.operator, str) else None
        if model is None:
            raise ValueError(
                f"unknown operator {self.operator!r}; choose one of {', '.join(OPERATORS)}"
            )
        model.check_params(self.operator_params)
        kind = model.subject_type
        if self.subject is not None and not isinstance(self.subject, kind):
            raise ValueError(
                f"subject {self.subject!r} is not a {kind.__name__} (operator {self.operator!r})"
            )
        if self.subject_overrides:
            names = {f.name for f in dataclasses.fields(kind)}
            bad = sorted(set(self.subject_overrides) - names)
            if bad:
                raise ValueError(
                    f"subject_overrides: unknown field(s) {', '.join(bad)} of "
                    f"{kind.__name__} (operator {self.operator!r}); allowed: "
                    + ", ".join(sorted(names))
                )

    @property
    def env_name(self) -> str:
        """The object's name: `env`, or the `environment` object's `name` attribute (the
        built-in ones have one), else "custom"."""
        if self.environment is None:
            return self.env
        name = getattr(self.environment, "name", None)
        return name if isinstance(name, str) and name else "custom"


@dataclass
class SimResult:
    config: SimConfig
    series: dict[str, np.ndarray]
    jumps: np.ndarray
    """(t_s, jump_N) for every stiffness update."""
    metrics: Metrics
    wall_s: float
    subject: Any
    """The drawn (or given) subject of the operator model (`Subject` for v1, ...)."""
    extra: dict = field(default_factory=dict)

    @property
    def realtime_factor(self) -> float:
        duration_s = self.config.duration_s
        assert duration_s is not None  # set by SimConfig.__post_init__
        return duration_s / self.wall_s if self.wall_s > 0 else float("inf")

    def summary(self) -> dict:
        c = self.config
        out = {
            "scheme": c.scheme.value,
            "task": c.task,
            "env": c.env_name,
            "delay_ms": c.delay_ms,
            "duration_s": c.duration_s,
            "seed": c.seed,
        }
        out.update(self.metrics.as_dict())
        out["realtime_factor"] = round(self.realtime_factor, 2)
        out["wall_time_s"] = round(self.wall_s, 4)
        return out
