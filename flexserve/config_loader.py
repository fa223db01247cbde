"""Build frozen configuration dataclasses from TOML tables, with errors that name the key.

One generic loader for every section: the dataclass's fields and type hints are the schema. Unknown
keys are refused (a typo must not be silently ignored), values are checked against the field's type,
and the dataclass's own validation runs last; every message starts with the dotted key.
"""

from __future__ import annotations

import dataclasses
import enum
import importlib.resources
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is wrong; the message names the key, the value and what is allowed."""


def shipped_file(name: str) -> Path:
    """One of the shipped default files (``flexserve.toml``, ``viewer.toml``, ``zenoh-*.json5``).

    They live in the repository's ``web_config/`` and are installed as the package
    ``flexserve.web_config``, so this works from a checkout, an editable and a regular install.
    """
    return Path(str(importlib.resources.files("flexserve.web_config").joinpath(name)))


def _describe(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in get_args(tp))
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0])}"
        return f"a list of {len(args)} values ({', '.join(_describe(a) for a in args)})"
    if tp is type(None):
        return "absent"
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(tp, getattr(tp, "__name__", str(tp)))


def _convert(key: str, value: Any, tp: Any) -> Any:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        for option in get_args(tp):
            if option is type(None) and value is None:
                return None
            try:
                return _convert(key, value, option)
            except ConfigError:
                continue
        raise ConfigError(f"{key} = {value!r}: expected {_describe(tp)}")
    if origin is Literal:
        if value in get_args(tp):
            return value
        raise ConfigError(f"{key} = {value!r}: expected {_describe(tp)}")
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} = {value!r}: expected {_describe(tp)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{key}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key} = {value!r}: expected {_describe(tp)}")
        return tuple(_convert(f"{key}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args)))
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        for member in tp:
            if value == member.name or (not isinstance(value, bool) and value == member.value):
                return member
        raise ConfigError(f"{key} = {value!r}: expected one of {', '.join(m.name for m in tp)}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key} = {value!r}: expected a table of {tp.__name__} settings")
        return from_mapping(tp, value, key)
    if tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    elif tp is Any:
        return value
    raise ConfigError(f"{key} = {value!r}: expected {_describe(tp)}")


def _default(field: dataclasses.Field) -> Any:
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return None if field.default is dataclasses.MISSING else field.default


def from_mapping(cls: type[T], data: Mapping[str, Any], section: str, base: T | None = None) -> T:
    """Instantiate dataclass ``cls`` from ``data`` (a TOML table); defaults fill what is absent.

    base: the instance whose values fill what is absent instead of the class defaults. A nested
    table overrides its field's default *instance* key by key (a section's own defaults for a
    nested dataclass, e.g. [control.controller], survive setting one of its keys).
    """
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{section}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(fields))}")
    kwargs = {}
    for name, value in data.items():
        key, tp = f"{section}.{name}", hints[name]
        if dataclasses.is_dataclass(tp) and isinstance(value, Mapping):
            default = getattr(base, name) if base is not None else _default(fields[name])
            if isinstance(default, tp):
                kwargs[name] = from_mapping(tp, value, key, default)
                continue
        kwargs[name] = _convert(key, value, tp)
    try:
        return cls(**kwargs) if base is None else dataclasses.replace(base, **kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as error:
        raise ConfigError(f"{section}: {error}") from error


def require_positive_fields(config: Any) -> None:
    """Every field of the dataclass ``config`` must be a finite number > 0 (not a bool); else a
    ValueError naming ``Class.field`` and the value. For configurations made only of rates, gains,
    times and limits (call it from their ``__post_init__``)."""
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            raise ValueError(f"{type(config).__name__}.{f.name} = {value!r}: must be a finite number > 0")

