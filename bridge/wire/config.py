"""TOML configuration: load, validate, and report errors that name the key.

A config file has tables that map onto dataclasses (`[control]` -> `ControlParams`,
`[sim]` -> `SimConfig`, `[subject]` -> `Subject`). Unknown keys, wrong types and bad values
raise `ConfigError` with the file, the key, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import enum
import sys
import types
import typing
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class ConfigError(ValueError):
    """A user error in a config file or option: one clear line."""


def load_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            data: dict[str, Any] = tomllib.load(fh)
            return data
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None


def _check_type(where: str, key: str, value: Any, hint: Any) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_type(where, key, value, a)
            except ConfigError:
                continue
        raise ConfigError(f"{where}: {key} = {value!r} is not one of {hint}")
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: {key} = {value!r} must be a number")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: {key} = {value!r} must be an integer")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {key} = {value!r} must be true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {key} = {value!r} must be a string")
        return value
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: {key} = {value!r} must be a list")
        return tuple(_check_type(where, key, v, args[0]) for v in value)
    if origin is tuple:
        if not isinstance(value, list) or len(value) != len(args):
            raise ConfigError(f"{where}: {key} = {value!r} must be a list of {len(args)}")
        return tuple(_check_type(where, key, v, a) for v, a in zip(value, args, strict=True))
    # str enums
    if isinstance(hint, type) and issubclass(hint, str) and issubclass(hint, enum.Enum):
        allowed = [m.value for m in hint]
        if value not in allowed:
            raise ConfigError(f"{where}: {key} = {value!r}; allowed: {', '.join(allowed)}")
        return hint(value)
    return value


def build(cls: type, table: dict[str, Any], where: str, skip: tuple[str, ...] = ()) -> Any:
    """Instantiate dataclass `cls` from a TOML table, validating keys, types and values."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)} - set(skip)
    kwargs = {}
    for key, value in table.items():
        if key not in names:
            raise ConfigError(f"{where}: unknown key {key!r}; allowed: {', '.join(sorted(names))}")
        kwargs[key] = _check_type(where, key, value, hints[key])
    try:
        return cls(**kwargs)
    except ValueError as e:
        raise ConfigError(f"{where}: {e}") from None
