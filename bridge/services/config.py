"""Service configuration: TOML tables validated into dataclasses, CLI flags on top.

master.toml: [master] [watchdog] [transport] [link] [control] [device] [sim] [subject]
slave.toml:  [slave] [watchdog] [transport] [link] [control] [robot] [sensor] [sim]
Every key has a default, so an empty file (or none) is a valid one-machine config.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from bridge.control.limits import SafetyLimits
from bridge.control.params import ControlParams
from bridge.control.tasks import TASKS
from bridge.control.watchdog import ArrivalWatchdog
from bridge.net.security import security_table
from bridge.net.transport import TransportConfig
from bridge.wire.config import ConfigError, build, check_number, load_toml, show
from bridge.wire.link import LinkSettings
from devices.interfaces import DriverConfig

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

MAX_LOOP_RATE_HZ = 4000.0
"""The fastest master or slave loop (and so the fastest rate of anything sent per tick)."""
MIN_RATE_HZ = 1.0
"""The slowest loop, message, record or telemetry rate."""
MAX_DURATION_S = 1e6
"""The longest `duration_s` (11.6 days); 0 is "until stopped"."""
MAX_WAIT_PEER_S = 3600.0
MAX_SPIN_US = 1e6
MAX_WATCHDOG_MS = 60_000.0
MIN_WATCHDOG_MS = 1e-3
"""Watchdog times are whole nanoseconds: below 1 us a time would round to nothing."""
MAX_SEED = 2**63
"""Seeds are in [0, 2**63): numpy's SeedSequence refuses negative ones."""


def _check_rate(
    name: str, value: float, hi: float = MAX_LOOP_RATE_HZ, hi_name: str | None = None
) -> None:
    check_number(name, value, MIN_RATE_HZ, hi, unit="Hz", hi_name=hi_name)


ISOLATIONS = ("process",)
"""Where the loop runs: its own servo process. "thread" (the loop in the service's process,
before issue 14) was removed: it had no user left but tests, and two copies of each loop
(docs/architecture.md)."""


def _check_servo(isolation: str, rt_priority: int, cpu: int) -> None:
    if isolation == "thread":
        raise ValueError(
            'isolation = "thread" was removed: the loop always runs in its own servo process '
            '(allowed: "process"; a device factory must be picklable, docs/architecture.md)'
        )
    if isolation not in ISOLATIONS:
        raise ValueError(f"isolation = {show(isolation)}; allowed: {', '.join(ISOLATIONS)}")
    check_number("servo_rt_priority", rt_priority, 0, 99, integer=True)
    check_number("servo_cpu", cpu, -2, 4095, integer=True, unit="(-1: the last CPU, -2: none)")


def _check_net_rt(net_rt_priority: int, servo_rt_priority: int) -> None:
    check_number("net_rt_priority", net_rt_priority, 0, 99, integer=True)
    if net_rt_priority > 0 and servo_rt_priority > 0 and net_rt_priority >= servo_rt_priority:
        raise ValueError(
            f"net_rt_priority = {net_rt_priority}: must be below servo_rt_priority "
            f"({servo_rt_priority}), or 0"
        )


def _check_loop(rate_hz: float, duration_s: float, spin_us: float) -> None:
    _check_rate("rate_hz", rate_hz)
    check_number("duration_s", duration_s, 0.0, MAX_DURATION_S, unit="s (0: until stopped)")
    check_number("spin_us", spin_us, 0.0, MAX_SPIN_US, unit="us")


@dataclass
class WatchdogConfig:
    timeout_ms: float = 50.0
    """The peer is silent when no message has arrived for this long. Messages arrive every
    1-2 ms; 50 ms rides out a Python process descheduled on a loaded machine."""
    ramp_ms: float = 50.0
    """Master: the force ramps to zero over this long once the slave is silent (and the
    local model has been rendered through `render_ms`)."""
    resume_ms: float = 200.0
    """Master: the force ramps back up over this long when the slave returns."""
    stall_limit_s: float = 60.0
    """A stalled sibling process of this service (the network process or the servo: a
    loaded machine, SIGSTOP) is silence: the loop fails safe and resumes when it is back.
    Past this long the run ends, exit 1, with a line naming the stall."""
    render_ms: float = 5000.0
    """Master: while the slave is silent, the local model keeps rendering for this long
    after `timeout_ms`, then the force ramps down (0: ramp at the timeout). Only the spring
    models render through (adaptive, mmt, mmt-fmu); direct reflection ramps at the timeout.

    Why 5 s. Rendering the model without the slave's messages is what model mediation is
    for, and it keeps every safety rule: the model is a passive spring of the handle's
    position (eq. (6)-(9); its energy eq. (30) stays bounded), capped at f_max and limited
    in rate, and the slave, when it hears the master, is commanded the very force the
    handle renders (never more). What the silence takes away is confirmation: new
    stiffnesses, and news that the slave left the contact. So the bound is how long an
    operator may feel a contact nobody confirms. A ramp-down while the operator presses is
    a fall of the hand (tens of mm for a 2 s s2m cut), so the bound
    must cover the outages a lab sees in ordinary use: a 2 s one-way cut (issue 24's test)
    and a 3 s stall of a network process (its SIGSTOP test), plus a loaded machine's late
    arrivals (heartbeats up to 600 ms late on 2 cores at load 14): 5 s. Past that the
    master ramps down; a longer stall (the issue's 10 s one) is one the handle tells the
    operator about."""

    def __post_init__(self) -> None:
        for k in ("timeout_ms", "ramp_ms", "resume_ms"):
            check_number(k, getattr(self, k), MIN_WATCHDOG_MS, MAX_WATCHDOG_MS, unit="ms")
        check_number("stall_limit_s", self.stall_limit_s, 1.0, 86_400.0, unit="s")
        check_number("render_ms", self.render_ms, 0.0, MAX_WATCHDOG_MS, unit="ms (0: none)")

    def make(self) -> ArrivalWatchdog:
        return ArrivalWatchdog(
            int(self.timeout_ms * 1e6),
            int(self.ramp_ms * 1e6),
            int(self.resume_ms * 1e6),
            int(self.render_ms * 1e6),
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
    stop_when_done: bool = True
    """Stop half a second after the simulated operator finished its task (false: keep
    running until duration_s or a signal, as a soak test does)."""
    isolation: str = "process"
    """Where the haptic loop runs: "process", its own process (`bridge.services.servo`)
    that shares nothing with Zenoh's threads, the link shim and the recorder but a block of
    shared memory (the only choice left: `ISOLATIONS`)."""
    servo_rt_priority: int = 80
    """The servo process asks for SCHED_FIFO at this priority (1-99;
    0: stay SCHED_OTHER). Refused without the privilege: the summary says so."""
    servo_cpu: int = -1
    """The CPU the servo process is pinned to; -1: the last CPU
    this process may use; -2: not pinned."""
    fifo_spin_us: float = 50.0
    """With SCHED_FIFO granted: the spin before each period (at most
    spin_us). A SCHED_FIFO task wakes within microseconds of its sleep's end, so a long
    spin only burns the CPU the network process needs (4 kHz, measured here: p99 lateness
    3-10 us with 20-400 us of spin, 63 % of a core at 400 us, 33 % at 50 us)."""
    net_rt_priority: int = 60
    """The network process's message-path threads (Zenoh's rx, tx,
    acc and net threads, the subscriber's callback, the servo's drain, the link shim) ask
    for SCHED_FIFO at this priority (1-99, below servo_rt_priority; 0: not asked), the
    rest of it (recorder, status, logging) stays at normal priority
    (`bridge.services.rtpath`). 60: below both servos (80, 70) and the slave's driver
    threads (69), so a pair on one machine never has a network thread above a servo."""

    def __post_init__(self) -> None:
        _check_loop(self.rate_hz, self.duration_s, self.spin_us)
        _check_servo(self.isolation, self.servo_rt_priority, self.servo_cpu)
        _check_net_rt(self.net_rt_priority, self.servo_rt_priority)
        check_number("fifo_spin_us", self.fifo_spin_us, 0.0, MAX_SPIN_US, unit="us")
        # the master sends at most once per tick: a faster m2s rate is a config mistake
        _check_rate("m2s_rate_hz", self.m2s_rate_hz, self.rate_hz, hi_name="rate_hz")
        # a record rate above the loop rate records every tick (no more rows than ticks)
        _check_rate("record_rate_hz", self.record_rate_hz)
        check_number("wait_peer_s", self.wait_peer_s, 0.0, MAX_WAIT_PEER_S, unit="s")


@dataclass
class SlaveLoopConfig:
    rate_hz: float = 450.0
    """Control loop rate: the robot's (Sec. V: about 450 Hz)."""
    telemetry_hz: float = 10.0
    duration_s: float = 0.0
    """0: run until SIGINT/SIGTERM."""
    spin_us: float = 200.0
    """As the master's; the robot's controller interpolates, so less precision is needed."""
    isolation: str = "process"
    """As the master's: the loop (robot, sensor, `SlaveStation`) in a servo process of its
    own."""
    servo_rt_priority: int = 70
    """As the master's; below the master's 80, so that on one machine the haptic loop
    preempts the robot's."""
    servo_cpu: int = -1
    """As the master's."""
    fifo_spin_us: float = 50.0
    """As the master's."""
    net_rt_priority: int = 50
    """As the master's; below the master's network (60), as the servos are ordered."""

    def __post_init__(self) -> None:
        _check_loop(self.rate_hz, self.duration_s, self.spin_us)
        _check_servo(self.isolation, self.servo_rt_priority, self.servo_cpu)
        _check_net_rt(self.net_rt_priority, self.servo_rt_priority)
        check_number("fifo_spin_us", self.fifo_spin_us, 0.0, MAX_SPIN_US, unit="us")
        # telemetry above the loop rate is sent every tick
        _check_rate("telemetry_hz", self.telemetry_hz)


@dataclass
class PairingConfig:
    """Who may command: the pair key and how old a message may be (`bridge.net.pairing`)."""

    key_file: str = ""
    """The pair key (64 hex digits; `ammt key -o FILE` makes one), the same file on both
    sides. Set: every message carries a MAC and one without a valid MAC is dropped. Empty:
    no MAC (the pairing and sequence rules still apply); real drivers then need
    --insecure."""
    max_age_ms: float = 250.0
    """A message that took this much longer than the pair's fastest is treated as silence
    (a queue seconds deep is an outage); 250 ms rides out the shim's jitter and a
    descheduled process."""

    def __post_init__(self) -> None:
        if not isinstance(self.key_file, str):
            raise ValueError("key_file must be a path (a string)")
        check_number("max_age_ms", self.max_age_ms, 1.0, 60_000.0, unit="ms")


@dataclass
class LimitsConfig:
    """Receive-side limits (`bridge.control.limits`; defaults and their reasons there): the
    slave bounds the force it acts on and where and how fast it moves, the master bounds the
    stiffness it renders and how fast the rendered force changes. Always on."""

    force_margin_N: float = 3.0
    """Slave: the force command limit is the task's target plus this."""
    force_rate_N_per_s: float = 30.0
    """Slave: the force command rises at most this fast (it releases at once)."""
    lateral_m: float = 0.3
    """Slave: the workspace box reaches this far across the normal from the start position."""
    below_m: float = 0.1
    """Slave: ... this far into the object (against the normal) from the start position."""
    above_m: float = 0.3
    """Slave: ... and this far above it."""
    v_max_m_per_s: float = 0.25
    """Slave: the position command moves at most this fast."""
    model_rate_N_per_s: float = 400.0
    """Master: the rendered force changes at most this fast."""
    v_contact_m_per_s: float = 0.02
    """Slave: in contact, force control presses at most this fast (it releases at full
    speed): a faster catch-up after an outage overshoots the commanded force."""

    def __post_init__(self) -> None:
        for k in (
            "force_margin_N",
            "force_rate_N_per_s",
            "lateral_m",
            "below_m",
            "above_m",
            "v_max_m_per_s",
            "model_rate_N_per_s",
            "v_contact_m_per_s",
        ):
            check_number(k, getattr(self, k), 0.0, 1e6, lo_open=True, hi_open=True)
        if self.v_contact_m_per_s > self.v_max_m_per_s:
            raise ValueError("v_contact_m_per_s must be <= v_max_m_per_s")
        if self.v_max_m_per_s > 10.0 or max(self.lateral_m, self.below_m, self.above_m) > 2.0:
            raise ValueError("v_max_m_per_s must be <= 10 and the box sides <= 2 m")

    def make(
        self,
        f_target: float,
        centre: tuple[float, float, float],
        normal: tuple[float, float, float],
    ) -> SafetyLimits:
        return SafetyLimits.from_task(
            f_target,
            centre,
            normal,
            margin_N=self.force_margin_N,
            lateral=self.lateral_m,
            below=self.below_m,
            above=self.above_m,
            force_rate_N_per_s=self.force_rate_N_per_s,
            v_max=self.v_max_m_per_s,
            model_rate_N_per_s=self.model_rate_N_per_s,
            v_contact=self.v_contact_m_per_s,
        )


@dataclass
class SimWorldConfig:
    """The simulated operator (master) or object (slave) behind `driver = "sim"`."""

    task: str = "press"
    env: str = "quadratic"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"task = {show(self.task)}; allowed: {', '.join(TASKS)}")
        if not isinstance(self.env, str):
            raise ValueError(f"env = {show(self.env)}: must be a string")
        check_number("seed", self.seed, 0, MAX_SEED, hi_open=True, integer=True)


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
    pairing: PairingConfig = field(default_factory=PairingConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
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
    pairing: PairingConfig = field(default_factory=PairingConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    sim: SimWorldConfig = field(default_factory=SimWorldConfig)
    standins: dict[str, Any] = field(default_factory=dict)
    """Protocol stand-ins for real drivers (`ammt standins`, started by `ammt demo`)."""


STANDIN_KEYS = {"fri", "netft", "send_period_ms", "noise_std", "rt_priority"}
STANDIN_RT_PRIORITY = 40
"""The stand-ins' threads ask for SCHED_FIFO at this priority by default (0: they do not):
they simulate a controller and a sensor that have processors of their own, so the load of
the machine they share with the slave must not starve them; below the servos' (70, 80),
their drivers' I/O threads (69, 79) and both network paths (50, 60), which preempt them:
real hardware takes none of the bridge's CPU time (at 60 they outranked the slave's
message path, whose heartbeat was 0.2-0.35 s late in the demos of a loaded test suite)."""
STANDIN_SEND_PERIODS_MS = (1, 2, 5, 10)
"""The send periods an FRI controller offers (the stand-in's too)."""


def _check_standins(table: dict[str, Any], where: str) -> None:
    """`[standins]` values: fri and netft true/false, send_period_ms one of the FRI periods,
    noise_std a force (N), rt_priority 0 (SCHED_OTHER) to 99."""
    for key in ("fri", "netft"):
        if key in table and not isinstance(table[key], bool):
            raise ConfigError(f"{where}: {key} = {show(table[key])}: must be true or false")
    if "send_period_ms" in table:
        v = table["send_period_ms"]
        if isinstance(v, bool) or v not in STANDIN_SEND_PERIODS_MS:
            raise ConfigError(
                f"{where}: send_period_ms = {show(v)}; allowed: "
                + ", ".join(map(str, STANDIN_SEND_PERIODS_MS))
            )
    for key, lo, hi, unit, integer in (
        ("noise_std", 0.0, 100.0, "N", False),
        ("rt_priority", 0, 99, "", True),
    ):
        if key in table:
            try:
                check_number(key, table[key], lo, hi, unit=unit, integer=integer)
            except ValueError as e:
                raise ConfigError(f"{where}: {e}", detail=str(e)) from None


TABLES = {
    "master": MasterLoopConfig,
    "slave": SlaveLoopConfig,
    "watchdog": WatchdogConfig,
    "transport": TransportConfig,
    "link": LinkSettings,
    "control": ControlParams,
    "sim": SimWorldConfig,
    "pairing": PairingConfig,
    "limits": LimitsConfig,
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
    unknown = set(doc) - set(allowed) - {"security"}
    if unknown:
        raise ConfigError(
            f"{where}: unknown table(s) {', '.join(sorted(unknown))}; allowed: "
            f"{', '.join(allowed + ['security'])}"
        )
    defaults = kind()
    values: dict[str, Any] = {}
    for name in allowed:
        raw = doc.get(name, {})
        if not isinstance(raw, dict):
            raise ConfigError(f"{where}: {name} = {show(raw)}: must be a table")
        table = dict(raw)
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
            _check_standins(table, f"{where} [standins]")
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
        skip = ("security",) if name == "transport" else ()  # its own table, [security]
        values[name] = build(TABLES[name], table, f"{where} [{name}]", skip=skip)
    sec = security_table(doc, (overrides or {}).get("security", {}), path, where)
    if sec is not None:
        tc = values.get("transport", defaults.transport)
        try:
            values["transport"] = dataclasses.replace(tc, security=sec)
        except ValueError as e:
            raise ConfigError(f"{where} [transport]: {e}", detail=str(e)) from None
    return kind(**values)
