"""The import direction of the architecture: model -> estimation -> core -> devices/bus ->
daemon/sim/record/viewer/ros2 -> experiments -> commands. A module may import its own layer or a
lower one, never a higher one, and the packages of one layer import each other without cycles."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit
PACKAGE = Path(__file__).resolve().parents[1] / "flexserve"
LAYERS = {
    "config_loader": 0, "priority": 0, "model": 0, "web_config": 0,
    "estimation": 1,
    "core": 2, "control": 2,
    "devices": 3, "bus": 3,
    "daemon": 4, "sim": 4, "record": 4, "viewer": 4, "ros2": 4,
    "experiments": 5,
    "cli": 6, "demo": 6, "reproduce": 6, "plots": 6, "echo": 6, "testing": 6, "__main__": 6, "__init__": 0,
}


def _imports() -> dict[str, set[str]]:
    """Top-level flexserve package/module of each module -> the ones it imports (at any depth)."""
    found: dict[str, set[str]] = defaultdict(set)
    for path in PACKAGE.rglob("*.py"):
        unit = path.relative_to(PACKAGE).parts[0].removesuffix(".py")
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            for name in names:
                parts = name.split(".")
                if parts[0] == "flexserve" and len(parts) > 1:
                    found[unit].add(parts[1])
    return found


def test_every_unit_has_a_layer():
    units = {p.relative_to(PACKAGE).parts[0].removesuffix(".py") for p in PACKAGE.rglob("*.py")}
    assert units <= set(LAYERS), f"give these a layer: {sorted(units - set(LAYERS))}"


def test_imports_never_go_up():
    upward = sorted(f"{a} (layer {LAYERS[a]}) imports {b} (layer {LAYERS[b]})"
                    for a, targets in _imports().items() for b in targets if b != a and LAYERS[b] > LAYERS[a])
    assert not upward, "\n".join(upward)


def test_no_cycles_between_packages():
    graph = {a: {b for b in targets if b != a} for a, targets in _imports().items()}

    def reaches(start: str, goal: str, seen: set[str]) -> bool:
        return any(n == goal or (n not in seen and reaches(n, goal, seen | {n})) for n in graph.get(start, ()))

    cycles = sorted(f"{a} <-> {b}" for a in graph for b in graph[a] if a < b and reaches(b, a, {b}))
    assert not cycles, cycles
