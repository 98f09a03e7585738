"""Service configuration: TOML tables validated into dataclasses, CLI flags on top.

master.toml: [master] [watchdog] [transport] [link] [control] [device] [sim] [subject]
slave.toml:  [slave] [watchdog] [transport] [link] [control] [robot] [sensor] [sim]
Every key has a default, so an empty file (or none) is a valid one-machine config.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from bridge.control.params import ControlParams
from bridge.control.watchdog import ArrivalWatchdog
from bridge.net.transport import TransportConfig
from bridge.wire.config import ConfigError, build, load_toml
from bridge.wire.link import LinkSettings
from devices.interfaces import DriverConfig

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass
class WatchdogConfig:
    timeout_ms: float = 50.0
    """The peer is silent when no message has arrived for this long. Messages arrive every
    1-2 ms; 50 ms rides out a Python process descheduled on a loaded machine."""
    ramp_ms: float = 50.0
    """Master: the force ramps to zero over this long once the slave is silent."""
    resume_ms: float = 200.0
    """Master: the force ramps back up over this long when the slave returns."""

    def __post_init__(self) -> None:
        for k in ("timeout_ms", "ramp_ms", "resume_ms"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} must be > 0")

    def make(self) -> ArrivalWatchdog:
        return ArrivalWatchdog(
            int(self.timeout_ms * 1e6), int(self.ramp_ms * 1e6), int(self.resume_ms * 1e6)
        )


@dataclass
class MasterLoopConfig:
    rate_hz: float = 1000.0
    """Haptic loop rate, 1 kHz by default, up to 4 kHz."""
    m2s_rate_hz: float = 1000.0
    duration_s: float = 0.0
    """Stop after this long; 0: run until SIGINT/SIGTERM or the simulated operator is done."""
    wait_peer_s: float = 10.0
    """How long to wait for the slave at start-up."""
    record_rate_hz: float = 1000.0
    spin_us: float = 400.0
    """The loop sleeps until this long before each period, then spins to the deadline:
    Linux's sleep overshoots by 50-300 us, and the haptic loop's timing is worth the CPU
    (40 % of a core at 1 kHz). The spin is capped at half the period."""

    def __post_init__(self) -> None:
        if not 0 <= self.spin_us:
            raise ValueError(f"spin_us must be >= 0, got {self.spin_us}")
        if not 0 < self.rate_hz <= 4000:
            raise ValueError(f"rate_hz must be in (0, 4000], got {self.rate_hz}")
        if not 0 < self.m2s_rate_hz <= self.rate_hz:
            raise ValueError("m2s_rate_hz must be in (0, rate_hz]")
        if self.duration_s < 0 or self.wait_peer_s < 0:
            raise ValueError("duration_s and wait_peer_s must be >= 0")


@dataclass
class SlaveLoopConfig:
    rate_hz: float = 450.0
    """Control loop rate: the robot's (Sec. V: about 450 Hz)."""
    telemetry_hz: float = 10.0
    duration_s: float = 0.0
    """0: run until SIGINT/SIGTERM."""
    spin_us: float = 200.0
    """As the master's; the robot's controller interpolates, so less precision is needed."""

    def __post_init__(self) -> None:
        if not 0 <= self.spin_us:
            raise ValueError(f"spin_us must be >= 0, got {self.spin_us}")
        if not 0 < self.rate_hz <= 4000:
            raise ValueError(f"rate_hz must be in (0, 4000], got {self.rate_hz}")
        if not self.telemetry_hz > 0 or self.duration_s < 0:
            raise ValueError("telemetry_hz must be > 0 and duration_s >= 0")


@dataclass
class SimWorldConfig:
    """The simulated operator (master) or object (slave) behind `driver = "sim"`."""

    task: str = "press"
    env: str = "quadratic"
    seed: int = 0


@dataclass
class MasterServiceConfig:
    master: MasterLoopConfig = field(default_factory=MasterLoopConfig)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    transport: TransportConfig = field(
        default_factory=lambda: TransportConfig(connect=(DEFAULT_ENDPOINT,))
    )
    link: LinkSettings = field(default_factory=LinkSettings)
    control: ControlParams = field(default_factory=ControlParams)
    device: DriverConfig = field(default_factory=DriverConfig)
    sim: SimWorldConfig = field(default_factory=SimWorldConfig)
    subject: dict[str, Any] = field(default_factory=dict)


@dataclass
class SlaveServiceConfig:
    slave: SlaveLoopConfig = field(default_factory=SlaveLoopConfig)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    transport: TransportConfig = field(
        default_factory=lambda: TransportConfig(listen=(DEFAULT_ENDPOINT,))
    )
    link: LinkSettings = field(default_factory=LinkSettings)
    control: ControlParams = field(default_factory=ControlParams)
    robot: DriverConfig = field(default_factory=DriverConfig)
    sensor: DriverConfig = field(default_factory=DriverConfig)
    sim: SimWorldConfig = field(default_factory=SimWorldConfig)
    standins: dict[str, Any] = field(default_factory=dict)
    """Protocol stand-ins for real drivers (`ammt standins`, started by `ammt demo`)."""


STANDIN_KEYS = {"fri", "netft", "send_period_ms", "noise_std"}

TABLES = {
    "master": MasterLoopConfig,
    "slave": SlaveLoopConfig,
    "watchdog": WatchdogConfig,
    "transport": TransportConfig,
    "link": LinkSettings,
    "control": ControlParams,
    "sim": SimWorldConfig,
}


def structural_driver_config(kind: str, table: dict[str, Any]) -> DriverConfig:
    """A driver table as a `DriverConfig`, checking only its shape (the app checks the driver
    and its options against the registry: `bridge.app.registry.driver_config`)."""
    table = dict(table)
    name = table.pop("driver", "sim")
    if not isinstance(name, str):
        raise ValueError(f"[{kind}] driver must be a string, got {name!r}")
    return DriverConfig(name, {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()})


ServiceConfig = TypeVar("ServiceConfig", MasterServiceConfig, SlaveServiceConfig)


def load_service_config(
    kind: type[ServiceConfig],
    path: str | Path | None,
    overrides: dict[str, dict[str, Any]] | None = None,
    driver_config: Callable[[str, dict[str, Any]], DriverConfig] | None = None,
    check_subject: Callable[[dict[str, Any], str], object] | None = None,
) -> ServiceConfig:
    """Load a master or slave config: file tables, then `overrides` ({table: {key: v}}).

    `driver_config` validates a `[device]`/`[robot]`/`[sensor]` table (default: its shape
    only); `check_subject(table, where)` validates `[subject]` (default: not checked). The
    app passes the registry's checks (`bridge.app.registry.load_config`)."""
    driver_config = driver_config or structural_driver_config
    doc = load_toml(path) if path else {}
    where = str(path) if path else "defaults"
    allowed = [f for f in kind.__dataclass_fields__]
    unknown = set(doc) - set(allowed)
    if unknown:
        raise ConfigError(
            f"{where}: unknown table(s) {', '.join(sorted(unknown))}; allowed: {', '.join(allowed)}"
        )
    defaults = kind()
    values: dict[str, Any] = {}
    for name in allowed:
        table = dict(doc.get(name, {}))
        table.update((overrides or {}).get(name, {}))
        if name == "subject":
            if table and check_subject is not None:
                check_subject(table, f"{where} [subject]")
            values[name] = table
            continue
        if name == "standins":
            bad = set(table) - STANDIN_KEYS
            if bad:
                raise ConfigError(
                    f"{where} [standins]: unknown key(s) {', '.join(sorted(bad))}; "
                    f"allowed: {', '.join(sorted(STANDIN_KEYS))}"
                )
            values[name] = table
            continue
        if not table:
            values[name] = getattr(defaults, name)
            continue
        if name in ("device", "robot", "sensor"):
            try:
                values[name] = driver_config(name, table)
            except ValueError as e:
                raise ConfigError(f"{where}: {e}") from None
            continue
        if name == "transport":  # keep the role's default endpoints unless given
            base = getattr(defaults, name)
            table.setdefault("listen", list(base.listen))
            table.setdefault("connect", list(base.connect))
        values[name] = build(TABLES[name], table, f"{where} [{name}]")
    return kind(**values)
