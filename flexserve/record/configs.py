"""The daemon configuration as stored in a recording (the ``config`` queryable's JSON) and back."""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

from flexserve.config_loader import from_mapping
from flexserve.daemon.config import DaemonConfig, config_snapshot

__all__ = ["config_from_snapshot", "config_snapshot"]


def _settings_only(cls: type, data: dict[str, Any]) -> dict[str, Any]:
    """Keep the init fields of dataclass ``cls`` (derived fields such as ToolMount's matrices are
    in the snapshot but are not settings), recursing into nested dataclass tables."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if not f.init or f.name not in data or f.name == "source":
            continue
        value, tp = data[f.name], hints[f.name]
        out[f.name] = _settings_only(tp, value) if dataclasses.is_dataclass(tp) and isinstance(value, dict) else value
    return out


def config_from_snapshot(snapshot: dict[str, Any], origin: str) -> DaemonConfig:
    """The DaemonConfig a recording was made with (ConfigError naming ``origin`` and the key)."""
    return from_mapping(DaemonConfig, _settings_only(DaemonConfig, snapshot), origin)
