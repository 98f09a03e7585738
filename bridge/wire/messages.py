"""The wire schema: every message master and slave exchange, and its msgpack encoding.

Vectors are 3-tuples of floats in SI units (world frame); scalar forces and stiffnesses act
along the contact normal (see `bridge.control` for the sign convention). The control objects
only ever see these dataclasses; `to_wire()` / `from_wire()` are the only encoding.

On the wire a message is a msgpack array [SCHEMA_VERSION, tag, field, ...] in field order.
`from_wire` checks the size, the version, the tag, every field's type, finiteness and range,
and raises `WireError` (one type for every kind of reject, with `.kind` naming it) so a
receiver can count rejects and carry on.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, TypeAlias, TypeVar

import msgpack

Vec3 = tuple[float, float, float]

SCHEMA_VERSION = 3
"""2: m2s and s2m carry the clock echo (`t_echo_ns`, `t_echo_rx_ns`). 3: m2s carries the
master watchdog's `scale`."""
OLDEST_LOG_VERSION = 2
"""The oldest schema version whose recorded messages `from_log` reads (the fields a later
version added are listed in each message's `SINCE`)."""
MAX_MESSAGE_BYTES = 512

# Field ranges: physical bounds that no real session of this system exceeds but that exclude
# nonsense. A value outside is rejected ("range") with the whole message, so each bound is set
# well above the largest legitimate value. Largest values in the 192 goldens simulations (every
# scheme x task x environment x delay x seed, the stiffest environment and its transients
# included): |x_m|, |x_s| 0.096 m; |v_m| 1.25 m/s; f_md 20 N (the master's cap f_max); f_e
# 24.5 N (direct reflection, 50 ms, Hunt-Crossley); k 2.4e3 N/m; segment 1385; episode 38.
# These bounds are sanity checks, not the safety limits: those are tighter and applied by the
# receiving side (`bridge.control.limits`).
POS_MAX = 2.0
"""m, per component. Positions are relative to the bridge's world origin at the task (the
FRI driver's `origin`); the master sends its device position, which a desktop haptic device
keeps within a few decimetres (delta.3: of the order of 0.4 m across), and the iiwa 14's tool
point stays within 1.31 m (0.36 + 0.42 + 0.40 + 0.126 m, arm stretched) plus the tool of its
base. 2 m holds both with the origin anywhere near the robot's desk workspace."""
VEL_MAX = 10.0
"""m/s, per component of the master velocity. The simulated operator moves at 10-25 mm/s and
its transients reach 1.25 m/s; fast human arm movements peak at a few m/s, and a handle let
go under the device's 20 N stays of that order in a desktop workspace. The slave does not act
on v_m (it commands positions), so the bound is generous: 10 m/s."""
FORCE_MAX = 200.0
"""N. The master sends f_md within [0, f_max] (20 N by default; desktop haptic masters are
rated 9-20 N continuous, `devices.forcedimension.RATED_FORCE_N`); the slave measures f_e with
an ATI Gamma-class sensor whose Fz range is 200 N (SI-65-5), beyond which the reading is
saturated anyway, and the task presses with 4 N (24.5 N at most in the simulations)."""
STIFFNESS_MAX = 1e6
"""N/m. The slave's estimators send only values within [k_min, k_max] (1e5 N/m by default,
`ControlParams`), the estimates in the simulations reach 2.4e3 N/m, and a desktop haptic
device renders up to about 1e4 N/m; 1e6 N/m leaves a decade for a configured k_max and excludes
the absurd (a forged 1e7 N/m). 0 remains valid: the slave sends it before its first estimate."""
COUNT_MAX = 2**32 - 1
"""Per-contact counts (segment, episode). A segment is closed at most k_rate_hz = 100 times a
second of contact (the previous MMT; the adaptive scheme's are far rarer), so 2^32 - 1 is
over a year of continuous contact; a session has tens of episodes."""
INT_MAX = 2**63 - 1
"""Sequence numbers, send times (int64 nanoseconds), incarnations (`boot`, 62 random bits)
and the telemetry's `rejected` total (a flood of forged messages can push it far beyond any
rate of ours): the full int64 range, as before (their plausibility is checked elsewhere)."""


class Sequenced(Protocol):
    """What `newer` reads of a message: its sender's incarnation and sequence number."""

    @property
    def boot(self) -> int: ...

    @property
    def seq(self) -> int: ...


M = TypeVar("M", bound=Sequenced)


def newer(kept: M | None, arrived: M) -> M:
    """The message a receiver keeps for its controller when `arrived` comes in while `kept`
    waits: the higher sequence number of the same sender incarnation, or the new
    incarnation's. One rule for the simulator's links and the services' inboxes, so jitter
    or reordering feed both the same message."""
    if kept is None or arrived.boot != kept.boot or arrived.seq > kept.seq:
        return arrived
    return kept


def newest(msgs: Iterable[M]) -> M | None:
    """`newer` folded over messages in arrival order (None for none)."""
    kept: M | None = None
    for m in msgs:
        kept = newer(kept, m)
    return kept


class WireError(ValueError):
    """A message that fails decoding or validation. `kind` is a short reason
    ("size", "undecodable", "shape", "version", "type", "range", "nonfinite")."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind


def _float(name: str, lo: float, hi: float, v: object) -> float:
    if type(v) is float:
        f = v
    elif type(v) is int:
        f = float(v)
    else:
        raise WireError("type", f"{name} must be a number, got {type(v).__name__}")
    if not lo <= f <= hi:  # NaN fails every comparison
        if f != f or f in (math.inf, -math.inf):
            raise WireError("nonfinite", f"{name} = {f}")
        raise WireError("range", f"{name} = {f} outside [{lo}, {hi}]")
    return f


def _check(name: str, kind: str, lo: float, hi: float, v: object) -> object:
    """One field's value checked and normalised (vec3: a tuple; int as float where a float
    is due), else `WireError`."""
    if kind == "float":
        return _float(name, lo, hi, v)
    if kind == "int":
        if type(v) is not int:
            raise WireError("type", f"{name} must be an integer, got {type(v).__name__}")
        if not lo <= v <= hi:
            raise WireError("range", f"{name} = {v} outside [{lo}, {hi}]")
        return v
    if kind == "bool":
        if type(v) is not bool:
            raise WireError("type", f"{name} must be a bool, got {type(v).__name__}")
        return v
    # vec3
    if type(v) is not list or len(v) != 3:
        raise WireError("type", f"{name} must be 3 numbers")
    return (_float(name, lo, hi, v[0]), _float(name, lo, hi, v[1]), _float(name, lo, hi, v[2]))


def _fast_validator(
    spec: tuple[tuple[str, str, float, float], ...],
) -> Callable[..., tuple[object, ...] | None]:
    """A function of a message's field values (positionally, in `spec` order) that returns
    them checked and normalised when every one is well-formed (floats already floats, each
    within its range, vectors of three), else None, and the caller takes the field-by-field
    path (`_check`), which names what is wrong. It is generated from `spec` as one
    expression: this runs for every message received, and a call per field costs more than
    the checks themselves. `tests/wire` holds it equal to `_check` on arbitrary values."""
    conds: list[str] = []
    outs: list[str] = []
    for i, (_, kind, lo, hi) in enumerate(spec):
        v = f"v{i}"
        rng = f"{lo!r} <= {{x}} <= {hi!r}"
        if kind == "float":
            conds.append(f"type({v}) is float and {rng.format(x=v)}")
            outs.append(v)
        elif kind == "int":
            conds.append(f"type({v}) is int and {rng.format(x=v)}")
            outs.append(v)
        elif kind == "bool":
            conds.append(f"type({v}) is bool")
            outs.append(v)
        else:  # vec3
            parts = [f"{v}[{j}]" for j in range(3)]
            conds.append(
                f"type({v}) is list and len({v}) == 3 and "
                + " and ".join(f"type({p}) is float and {rng.format(x=p)}" for p in parts)
            )
            outs.append(f"({', '.join(parts)})")
    args = ", ".join(f"v{i}" for i in range(len(spec)))
    src = (
        f"def validate({args}):\n"
        f"    if {' and '.join(f'({c})' for c in conds)}:\n"
        f"        return ({', '.join(outs)},)\n"
        "    return None\n"
    )
    scope: dict[str, object] = {}
    exec(src, scope)  # noqa: S102 - source built above from our own SPEC, no input in it
    return scope["validate"]  # type: ignore[return-value]


W = TypeVar("W", bound="_Wire")


_PACKERS = threading.local()
"""Each thread's msgpack packer. `msgpack.packb` makes a packer per call, a third of the
encode's time; a packer holds a buffer, so one is never shared between threads."""


def thread_packer() -> Callable[[object], bytes]:
    """This thread's packer, made now (a real-time loop makes it before its first tick)."""
    try:
        pack: Callable[[object], bytes] = _PACKERS.pack
    except AttributeError:
        pack = _new_packer()
    return pack


def _new_packer() -> Callable[[object], bytes]:
    pack: Callable[[object], bytes] = msgpack.Packer(use_bin_type=True, autoreset=True).pack
    _PACKERS.pack = pack
    return pack


def _encoder(spec: tuple[tuple[str, str, float, float], ...], tag: int) -> Callable[..., bytes]:
    """A message class's `to_wire`: [SCHEMA_VERSION, tag, field, ...] in `spec` order,
    packed by this thread's packer (`thread_packer`, inlined). Generated with every field
    read spelled out: this is every message's encode, and a generic one (an attrgetter of
    the fields, unpacked into the array) takes half as long again. `tests/wire` holds it
    equal to `msgpack.packb` of the fields."""
    reads = "".join(f"self.{name}, " for name, _, _, _ in spec)
    src = (
        "def to_wire(self):\n"
        "    try:\n"
        "        pack = _PACKERS.pack\n"
        "    except AttributeError:\n"
        "        pack = _new_packer()\n"
        f"    return pack(({SCHEMA_VERSION!r}, {tag!r}, {reads}))\n"
    )
    scope: dict[str, object] = {"_PACKERS": _PACKERS, "_new_packer": _new_packer}
    exec(src, scope)  # noqa: S102 - source built above from our own SPEC, no input in it
    fn: Callable[..., bytes] = scope["to_wire"]  # type: ignore[assignment]
    fn.__module__ = __name__
    fn.__doc__ = _Wire.to_wire.__doc__
    return fn


class _Wire:
    TAG: ClassVar[int]
    SPEC: ClassVar[tuple[tuple[str, str, float, float], ...]]
    # Made by @dataclass(slots=True) on each message class; annotated only, so _Wire itself
    # still has no __slots__.
    __slots__: ClassVar[tuple[str, ...]]
    _VALIDATE: ClassVar[Callable[..., tuple[object, ...] | None]]
    """`_fast_validator(SPEC)`, made with the class."""
    SINCE: ClassVar[dict[str, int]] = {}
    """Fields added after `OLDEST_LOG_VERSION`, by the schema version that added them; an
    older message lacks them, and they need a default."""

    def __init_subclass__(cls, **kwargs: object) -> None:
        super().__init_subclass__(**kwargs)
        own = cls.__dict__
        spec = own.get("SPEC")
        if spec is not None:
            cls._VALIDATE = _fast_validator(spec)
        # a class of its own SPEC or TAG encodes with both, unless it writes its own encoder
        if ("SPEC" in own or "TAG" in own) and "to_wire" not in own:
            fn = _encoder(cls.SPEC, cls.TAG)
            fn.__qualname__ = f"{cls.__qualname__}.to_wire"
            setattr(cls, "to_wire", fn)  # noqa: B010 (mypy: a method)

    def to_wire(self) -> bytes:
        """[SCHEMA_VERSION, TAG, field, ...] in SPEC order, msgpack, packed with this
        thread's packer (each message class has its own, generated: `_encoder`)."""
        raise NotImplementedError

    def to_wire_as(self, version: int) -> bytes:
        """This message as schema `version` (`OLDEST_LOG_VERSION` to `SCHEMA_VERSION`)
        encoded it, without the fields added since: re-simulation compares an older log's
        recorded bytes with its own in the log's version."""
        if version == SCHEMA_VERSION:
            return self.to_wire()
        if not OLDEST_LOG_VERSION <= version < SCHEMA_VERSION:
            raise ValueError(f"schema version {version!r} is not one ammt writes or reads")
        values = (getattr(self, f[0]) for f in type(self).spec_of(version))
        packed: bytes = msgpack.packb((version, self.TAG, *values), use_bin_type=True)
        return packed

    @classmethod
    def spec_of(cls, version: int) -> tuple[tuple[str, str, float, float], ...]:
        """The fields a message of schema `version` carries, in order."""
        return tuple(f for f in cls.SPEC if cls.SINCE.get(f[0], 0) <= version)

    @classmethod
    def from_log(cls: type[W], data: bytes) -> W:
        """A recorded message of this schema version or an older one down to
        `OLDEST_LOG_VERSION`, so that logs stay readable (report, resim, replay, export):
        a field the message's version lacks takes its default. Live receivers use
        `from_wire`, which accepts this version only. WireError as `from_wire`."""
        obj = _unpack(data)
        if type(obj) is not list or not obj:
            raise WireError("shape", f"expected an array for {cls.__name__}")
        v = recorded_version(obj)
        if v is None:
            raise WireError(
                "version",
                f"schema version {obj[0]!r}; logs of {OLDEST_LOG_VERSION} to {SCHEMA_VERSION}"
                " are read",
            )
        return cls._from_array(obj, v)

    @classmethod
    def from_wire(cls: type[W], data: bytes) -> W:
        obj = _unpack(data)
        if type(obj) is not list or not obj:
            raise WireError("shape", f"expected an array of {2 + len(cls.SPEC)} for {cls.__name__}")
        if obj[0] != SCHEMA_VERSION or type(obj[0]) is not int:
            # before the length: another version's message says so, not just "shape"
            raise WireError("version", f"schema version {obj[0]!r}, expected {SCHEMA_VERSION}")
        return cls._from_array(obj, SCHEMA_VERSION)

    @classmethod
    def _from_array(cls: type[W], obj: list[Any], version: int) -> W:
        """The message from its decoded array (version already checked): length and tag,
        then every field checked; this version's through the generated validator."""
        spec = cls.SPEC if version == SCHEMA_VERSION else cls.spec_of(version)
        if len(obj) != 2 + len(spec):
            old = "" if version == SCHEMA_VERSION else f" v{version}"
            raise WireError(
                "shape", f"expected an array of {2 + len(spec)} for {cls.__name__}{old}"
            )
        if obj[1] != cls.TAG or type(obj[1]) is not int:
            raise WireError("shape", f"tag {obj[1]!r} is not {cls.__name__}")
        if version == SCHEMA_VERSION:
            values = cls._VALIDATE(*obj[2:])
            if values is not None:
                return cls(*values)
        fields = zip(spec, obj[2:], strict=True)
        return cls(**{n: _check(n, k, lo, hi, v) for (n, k, lo, hi), v in fields})


def recorded_version(values: object) -> int | None:
    """The schema version of a decoded recorded message (its first element) if ammt reads
    logs of it (`OLDEST_LOG_VERSION` to `SCHEMA_VERSION`), else None."""
    if not isinstance(values, list) or not values:
        return None
    v = values[0]
    return v if type(v) is int and OLDEST_LOG_VERSION <= v <= SCHEMA_VERSION else None


def _unpack(data: bytes) -> Any:
    """msgpack-decoded `data` within the wire's size limits, else WireError."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError("size", f"{len(data)} bytes > {MAX_MESSAGE_BYTES}")
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            use_list=True,
            max_bin_len=0,
            max_str_len=256,
            max_array_len=32,
            max_map_len=32,
            max_ext_len=0,
        )
    except Exception as e:  # msgpack raises several unrelated types
        raise WireError("undecodable", f"{type(e).__name__}") from None


@dataclass(slots=True)
class MasterToSlave(_Wire):
    """m2s: what the slave needs from the master.

    x_m, v_m: master position and velocity (m, m/s), the slave's position command x_sd.
    f_md: the force the master's model computes (N, along the normal, >= 0 pushes the
    operator back); in force-control mode it is the slave's force command f_sd.
    rendering: whether the master is rendering a model (it has received a stiffness).
    boot: the sender's incarnation; a restarted master has a new one, so the slave's
    sequence filter starts over instead of rejecting the new, lower numbers.
    t_send_ns: the sender's monotonic clock. t_echo_ns, t_echo_rx_ns: the clock echo, the
    send time of the newest message the sender has taken from its peer (the peer's clock)
    and when it arrived (the sender's clock); 0 before there is one
    (`bridge.wire.timesync`).
    scale: the share of the model's force that the master renders and sends as f_md, below
    1 while its watchdog ramps the force down for a silent slave and back up when the slave
    returns. A force command falling with scale < 1 is the network, not the operator
    letting go: the slave does not take it for a release (`bridge.control.slave`).
    """

    seq: int
    t_send_ns: int
    x_m: Vec3
    v_m: Vec3
    f_md: float
    rendering: bool
    boot: int = 0
    t_echo_ns: int = 0
    t_echo_rx_ns: int = 0
    scale: float = 1.0

    TAG: ClassVar[int] = 1
    SPEC: ClassVar = (
        ("seq", "int", 0, INT_MAX),
        ("t_send_ns", "int", 0, INT_MAX),
        ("x_m", "vec3", -POS_MAX, POS_MAX),
        ("v_m", "vec3", -VEL_MAX, VEL_MAX),
        ("f_md", "float", 0.0, FORCE_MAX),  # the master sends max(f_md, 0): a contact pushes
        ("rendering", "bool", 0, 1),
        ("boot", "int", 0, INT_MAX),
        ("t_echo_ns", "int", 0, INT_MAX),
        ("t_echo_rx_ns", "int", 0, INT_MAX),
        ("scale", "float", 0.0, 1.0),
    )
    SINCE: ClassVar[dict[str, int]] = {"scale": 3}


@dataclass(slots=True)
class SlaveToMaster(_Wire):
    """s2m: what the master needs from the slave.

    k: the latest stiffness estimate (N/m) for the master's model; `segment` counts the
    estimates within one contact `episode` (the master applies each (episode, segment) once).
    contact: the slave is in contact and the model is valid. x_contact: the normal
    coordinate where this contact began (the previous MMT's fixed reference point).
    f_e: measured environment force along the normal (N). x_s: slave position (m).
    slave_mode: `bridge.control.slave.SlaveMode` value. boot, t_send_ns, t_echo_ns,
    t_echo_rx_ns: as in `MasterToSlave`.
    """

    seq: int
    t_send_ns: int
    k: float
    segment: int
    episode: int
    contact: bool
    x_contact: float
    f_e: float
    x_s: Vec3
    slave_mode: int
    boot: int = 0
    t_echo_ns: int = 0
    t_echo_rx_ns: int = 0

    TAG: ClassVar[int] = 2
    SPEC: ClassVar = (
        ("seq", "int", 0, INT_MAX),
        ("t_send_ns", "int", 0, INT_MAX),
        ("k", "float", 0.0, STIFFNESS_MAX),
        ("segment", "int", 0, COUNT_MAX),
        ("episode", "int", 0, COUNT_MAX),
        ("contact", "bool", 0, 1),
        ("x_contact", "float", -POS_MAX, POS_MAX),
        ("f_e", "float", -FORCE_MAX, FORCE_MAX),
        ("x_s", "vec3", -POS_MAX, POS_MAX),
        ("slave_mode", "int", 0, 4),
        ("boot", "int", 0, INT_MAX),
        ("t_echo_ns", "int", 0, INT_MAX),
        ("t_echo_rx_ns", "int", 0, INT_MAX),
    )


@dataclass(slots=True)
class SlaveTelemetry(_Wire):
    """s2m telemetry (a few times a second): the slave loop's health for displays and logs.

    rate_hz: measured loop rate; lateness_us_p99: 99th percentile of how late the loop
    woke; rejected: messages rejected so far; watchdog: whether the master is silent;
    delay_ms_p50: measured m2s one-way delay (median of the last second)."""

    seq: int
    t_send_ns: int
    rate_hz: float
    lateness_us_p99: float
    rejected: int
    watchdog: bool
    delay_ms_p50: float
    boot: int = 0

    TAG: ClassVar[int] = 3
    SPEC: ClassVar = (
        ("seq", "int", 0, INT_MAX),
        ("t_send_ns", "int", 0, INT_MAX),
        ("rate_hz", "float", 0.0, 1e6),
        ("lateness_us_p99", "float", 0.0, 1e9),
        ("rejected", "int", 0, INT_MAX),
        ("watchdog", "bool", 0, 1),
        ("delay_ms_p50", "float", -1e6, 1e6),
        ("boot", "int", 0, INT_MAX),
    )


WireMessage: TypeAlias = MasterToSlave | SlaveToMaster | SlaveTelemetry
"""Every message type on the wire."""
