"""TOML configuration: load, validate, and report errors that name the key.

A config file has tables that map onto dataclasses (`[control]` -> `ControlParams`,
`[sim]` -> `SimConfig`, `[subject]` -> `Subject`). Unknown keys, wrong types and bad values
raise `ConfigError` with the file, the key, the value and what is allowed.

Every float a table gives must be finite (NaN and +-inf are refused for every field but one
whose metadata sets `ALLOW_NONFINITE`; none does today), a bool is never a number, and the
dataclasses' `__post_init__` check ranges with `check_number`, whose `ValueError` names the
key, the value and the allowed range.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import numbers
import os
import stat
import sys
import types
import typing
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ALLOW_NONFINITE = "allow_nonfinite"
"""Field metadata key: `field(metadata={ALLOW_NONFINITE: True})` lets a float field take
NaN or +-inf from a config file (no field does today)."""


class ConfigError(ValueError):
    """A user error in a config file or option: one clear line.

    `detail` is the message without the file and table it came from (what a command line
    flag's error repeats after the flag's name)."""

    def __init__(self, message: str, detail: str | None = None) -> None:
        super().__init__(message)
        self.detail = message if detail is None else detail


def show(value: object, limit: int = 40) -> str:
    """`repr(value)`, cut short: a user's value quoted in a one-line message."""
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 3] + "..."


def _num(x: float | int) -> str:
    if isinstance(x, int):
        k = x.bit_length() - 1
        return f"2**{k}" if x > 2**32 and x == 1 << k else str(x)
    return f"{x:g}"


def describe_range(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    unit: str = "",
    integer: bool = False,
    lo_name: str | None = None,
    hi_name: str | None = None,
    of: str | None = None,
) -> str:
    """'a finite number in (0, 4000] Hz', 'an integer >= 0', 'a finite number of seconds
    >= 0' (with `of`), ...: what `check_number` allows."""
    kind = "an integer" if integer else "a finite number"
    if of:
        kind += f" of {of}"
    u = f" {unit}" if unit else ""
    lo_s = None if lo is None else (f"{lo_name} = {_num(lo)}" if lo_name else _num(lo))
    hi_s = None if hi is None else (f"{hi_name} = {_num(hi)}" if hi_name else _num(hi))
    if lo_s is not None and hi_s is not None:
        return f"{kind} in {'(' if lo_open else '['}{lo_s}, {hi_s}{')' if hi_open else ']'}{u}"
    if lo_s is not None:
        return f"{kind} {'>' if lo_open else '>='} {lo_s}{u}"
    if hi_s is not None:
        return f"{kind} {'<' if hi_open else '<='} {hi_s}{u}"
    return kind + u


def check_number(
    name: str,
    value: object,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    unit: str = "",
    integer: bool = False,
    lo_name: str | None = None,
    hi_name: str | None = None,
) -> None:
    """Raise `ValueError` ("name = value: must be a finite number in [lo, hi] unit") unless
    `value` is a finite number (an integer with `integer`; never a bool) in the range; `lo` or
    `hi` None: no bound on that side; `lo_open`/`hi_open`: that bound itself is excluded;
    `lo_name`/`hi_name`: the bound is another field's value, named in the message."""
    x: float | int | None = None
    if isinstance(value, bool):
        pass
    elif integer:
        if isinstance(value, numbers.Integral):
            x = int(value)
    elif isinstance(value, numbers.Real):
        try:
            x = float(value)
        except OverflowError:  # an integer beyond the float range
            x = math.inf
    ok = x is not None and (isinstance(x, int) or math.isfinite(x))
    if ok and lo is not None and x is not None:
        ok = x > lo if lo_open else x >= lo
    if ok and hi is not None and x is not None:
        ok = x < hi if hi_open else x <= hi
    if not ok:
        allowed = describe_range(
            lo,
            hi,
            lo_open=lo_open,
            hi_open=hi_open,
            unit=unit,
            integer=integer,
            lo_name=lo_name,
            hi_name=hi_name,
        )
        raise ValueError(f"{name} = {show(value)}: must be {allowed}")


def load_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file as a dict; `ConfigError` (one line naming the file) when it is missing, a
    directory or a device, unreadable, not UTF-8, or not TOML."""
    p = Path(path)
    try:
        st = os.stat(p)
        if stat.S_ISDIR(st.st_mode):
            raise ConfigError(f"{p}: is a directory, not a config file")
        if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) or stat.S_ISSOCK(st.st_mode):
            raise ConfigError(f"{p}: not a regular file")
        with open(p, "rb") as fh:
            raw = fh.read()
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except OSError as e:
        raise ConfigError(f"cannot read config file {p}: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(
            f"{p}: not a text file in UTF-8 (byte {raw[e.start]:#04x} at offset {e.start})"
        ) from None
    try:
        data: dict[str, Any] = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        msg = " ".join(str(e).split())
        raise ConfigError(f"{p}: not valid TOML: {msg}") from None
    return data


def _fail(where: str, detail: str) -> ConfigError:
    return ConfigError(f"{where}: {detail}", detail=detail)


def _sub_where(where: str, key: str) -> str:
    """'x.toml [sim]' -> 'x.toml [sim.link]': where a nested table's errors are."""
    return f"{where[:-1]}.{key}]" if where.endswith("]") else f"{where} [{key}]"


def _check_type(where: str, key: str, value: Any, hint: Any, finite: bool = True) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_type(where, key, value, a, finite)
            except ConfigError as e:
                errors.append(e)
        if len(errors) == 1:  # `float | None` and the like: the one type's message
            raise errors[0]
        raise _fail(where, f"{key} = {show(value)}: is not one of {hint}")
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _fail(where, f"{key} = {show(value)}: must be a number")
        try:
            v = float(value)
        except OverflowError:  # an integer beyond the float range
            v = math.inf
        if finite and not math.isfinite(v):
            raise _fail(where, f"{key} = {show(value)}: must be a finite number")
        return v
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _fail(where, f"{key} = {show(value)}: must be an integer")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise _fail(where, f"{key} = {show(value)}: must be true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise _fail(where, f"{key} = {show(value)}: must be a string")
        return value
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        if not isinstance(value, list):
            raise _fail(where, f"{key} = {show(value)}: must be a list")
        return tuple(_check_type(where, key, v, args[0], finite) for v in value)
    if origin is tuple:
        if not isinstance(value, list) or len(value) != len(args):
            raise _fail(where, f"{key} = {show(value)}: must be a list of {len(args)}")
        return tuple(
            _check_type(where, key, v, a, finite) for v, a in zip(value, args, strict=True)
        )
    if origin is dict or hint is dict:
        if not isinstance(value, dict):
            raise _fail(where, f"{key} = {show(value)}: must be a table")
        return value
    # str enums
    if isinstance(hint, type) and issubclass(hint, str) and issubclass(hint, enum.Enum):
        allowed = [m.value for m in hint]
        if value not in allowed:
            raise _fail(where, f"{key} = {show(value)}; allowed: {', '.join(allowed)}")
        return hint(value)
    # a nested dataclass (`[sim] link = {jitter_ms = 2}`): built and checked like a table
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise _fail(where, f"{key} = {show(value)}: must be a table")
        return build(hint, value, _sub_where(where, key))
    return value


def build(cls: type, table: dict[str, Any], where: str, skip: tuple[str, ...] = ()) -> Any:
    """Instantiate dataclass `cls` from a TOML table, validating keys, types and values."""
    if not isinstance(table, dict):
        raise _fail(where, f"must be a table of keys, got {show(table)}")
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)
    names = {f.name for f in fields} - set(skip)
    nonfinite = {f.name for f in fields if f.metadata.get(ALLOW_NONFINITE)}
    kwargs = {}
    for key, value in table.items():
        if key not in names:
            raise _fail(where, f"unknown key {key!r}; allowed: {', '.join(sorted(names))}")
        kwargs[key] = _check_type(where, key, value, hints[key], finite=key not in nonfinite)
    try:
        return cls(**kwargs)
    except ValueError as e:
        raise _fail(where, str(e)) from None
