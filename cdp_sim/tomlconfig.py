"""Building frozen dataclass configs from TOML tables, with errors that name the file and the field."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from cdp_sim.errors import ConfigError

T = TypeVar("T")


def read_toml(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(str(path), "file not found") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(str(path), f"not valid TOML ({err})") from None


def dataclass_from_dict(cls: type[T], data: dict[str, Any], source: str, prefix: str = "") -> T:
    """Build ``cls`` from ``data``; unknown keys, missing fields, wrong types and NaN raise ConfigError.

    Nested dataclass fields take sub-tables, ``tuple[X, ...]`` fields take arrays (of tables when X
    is a dataclass). Fields with defaults may be omitted.
    """
    if not isinstance(data, dict):
        raise ConfigError(source, f"'{prefix.rstrip('.') or cls.__name__}' must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(source, f"unknown key '{prefix}{unknown[0]}'")
    kwargs = {}
    for name, field in fields.items():
        key = f"{prefix}{name}"
        if name not in data:
            if field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
                raise ConfigError(source, f"missing field '{key}'")
            continue
        kwargs[name] = _coerce(hints[name], data[name], source, key)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as err:
        raise ConfigError(source, str(err)) from None


def _coerce(hint: Any, value: Any, source: str, key: str) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return dataclass_from_dict(hint, value, source, prefix=f"{key}.")
    if origin is tuple:
        if not isinstance(value, list):
            raise ConfigError(source, f"field '{key}' must be an array")
        args = typing.get_args(hint)
        item_hints = [args[0]] * len(value) if args[-1] is Ellipsis else list(args)
        if len(item_hints) != len(value):
            raise ConfigError(source, f"field '{key}' must have {len(item_hints)} entries, got {len(value)}")
        pairs = enumerate(zip(item_hints, value, strict=True))
        return tuple(_coerce(h, v, source, f"{key}[{i}]") for i, (h, v) in pairs)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        return _coerce(args[0], value, source, key)
    if hint is float:
        # NaN passes every range check a config makes (NaN <= 0 is false), so no config may hold it; infinity is
        # left to each config, where it can mean "never" (a grasp that never slips).
        if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value):
            raise ConfigError(source, f"field '{key}' must be a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(source, f"field '{key}' must be an integer, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(source, f"field '{key}' must be a string, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(source, f"field '{key}' must be true or false, got {value!r}")
        return value
    return value


def dataclass_to_dict(obj: Any) -> dict[str, Any]:
    """The TOML-ready table of a config (tuples become arrays)."""
    return _plain(dataclasses.asdict(obj))


def table_digest(table: dict[str, Any]) -> str:
    """16 hex digits of SHA-256 over a config table's sorted JSON: equal settings, equal digests."""
    return hashlib.sha256(json.dumps(table, sort_keys=True).encode()).hexdigest()[:16]


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items() if v is not None}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value
