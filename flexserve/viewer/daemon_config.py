"""What the viewer takes from a daemon's ``config`` reply (:class:`flexserve.bus.schema.ConfigSnapshot`).

The snapshot is the daemon's effective configuration as a JSON object whose layout belongs to the
daemon; the viewer looks for the few settings it needs by their field names wherever they sit, so
that it follows the daemon without depending on its config module: the normal-estimator gains (the
starting values of the GUI inputs), the tool mount (where the nozzle hangs on the TCP) and the
reference surface (the mesh; the daemon computes the reference normal on it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

from flexserve.config_loader import ConfigError
from flexserve.estimation.surfaces import MembraneConfig
from flexserve.model import ToolMount
from flexserve.viewer.config import SurfaceConfig

#: Starting values of the gain inputs when the daemon's config does not tell (estimation.normal defaults).
FALLBACK_GAINS = {"gamma1": 25.0, "gamma2": 25.0, "beta": 5.0}
_GAIN_ALIASES = {"beta_per_s": "beta"}
_MOUNT_FIELDS = tuple(f.name for f in dataclasses.fields(ToolMount) if f.init)


def _tables(node: Any) -> Iterator[dict]:
    """Every JSON object in the snapshot, depth first."""
    if isinstance(node, dict):
        yield node
        for value in node.values():
            yield from _tables(value)
    elif isinstance(node, list):
        for value in node:
            yield from _tables(value)


def find_gains(config: dict) -> dict[str, float]:
    """gamma1 / gamma2 / beta (or beta_per_s) from the first table holding them; fallbacks otherwise."""
    found: dict[str, float] = {}
    for table in _tables(config):
        for key, value in table.items():
            name = _GAIN_ALIASES.get(key, key)
            if name in FALLBACK_GAINS and isinstance(value, (int, float)) and not isinstance(value, bool):
                found.setdefault(name, float(value))
    return {name: found.get(name, default) for name, default in FALLBACK_GAINS.items()}


def find_mount(config: dict) -> ToolMount | None:
    """The ToolMount of the first table holding all of its fields, or None (then the viewer keeps its
    own ``[viewer.mount]``); a table that does not make a valid mount is skipped."""
    for table in _tables(config):
        if all(name in table for name in _MOUNT_FIELDS):
            try:
                return ToolMount(**{name: tuple(float(v) for v in table[name]) for name in _MOUNT_FIELDS})
            except (TypeError, ValueError):
                continue
    return None


def find_surface(config: dict, base: SurfaceConfig) -> SurfaceConfig | None:
    """The daemon's reference surface as the viewer's SurfaceConfig (drawing settings from ``base``).

    Looks for the first table with ``surface`` = "none" / "plane" / "membrane" and the matching
    parameters (``plane_point_m``, ``plane_normal``, a ``membrane`` table of MembraneConfig fields);
    None if there is none or it is not valid (then the viewer keeps its own ``[viewer.surface]``).
    """
    membrane_fields = {f.name for f in dataclasses.fields(MembraneConfig)}
    for table in _tables(config):
        kind = table.get("surface")
        if kind not in ("none", "plane", "membrane"):
            continue
        try:
            changes: dict[str, Any] = {"kind": kind}
            if kind == "plane":
                changes["plane_point_m"] = tuple(float(v) for v in table["plane_point_m"])
                changes["plane_normal"] = tuple(float(v) for v in table["plane_normal"])
            if kind == "membrane":
                given = {k: v for k, v in table["membrane"].items() if k in membrane_fields}
                if "origin_m" in given:
                    given["origin_m"] = tuple(float(v) for v in given["origin_m"])
                changes["membrane"] = MembraneConfig(**given)
            return dataclasses.replace(base, **changes)
        except (KeyError, TypeError, ValueError, ConfigError, AttributeError):
            continue
    return None
