"""Settings the viewer reads from a daemon's config reply, wherever the daemon put them."""

from __future__ import annotations

import dataclasses
import json

import pytest

from flexserve.daemon.config import DaemonConfig, ReferenceSection
from flexserve.model import ToolMount
from flexserve.viewer.config import SurfaceConfig
from flexserve.viewer.daemon_config import FALLBACK_GAINS, find_gains, find_mount, find_surface

pytestmark = pytest.mark.unit


def _snapshot(config: DaemonConfig) -> dict:
    """What the daemon's config queryable sends (flexserve.daemon.service: asdict through JSON)."""
    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def test_the_real_daemon_config_reply_gives_gains_mount_and_surface() -> None:
    daemon = DaemonConfig()
    snapshot = _snapshot(daemon)
    assert find_gains(snapshot) == {"gamma1": daemon.normal.gamma1, "gamma2": daemon.normal.gamma2,
                                    "beta": daemon.normal.beta_per_s}
    assert find_mount(snapshot) == daemon.mount
    base = SurfaceConfig(resolution=11)
    surface = find_surface(snapshot, base)
    assert surface == dataclasses.replace(base, kind=daemon.reference.surface, membrane=daemon.reference.membrane)
    plane = _snapshot(dataclasses.replace(daemon, reference=ReferenceSection(surface="plane")))
    assert find_surface(plane, base) == dataclasses.replace(
        base, kind="plane", plane_point_m=daemon.reference.plane_point_m, plane_normal=daemon.reference.plane_normal)


def test_an_invalid_surface_is_ignored() -> None:
    base = SurfaceConfig()
    assert find_surface({"reference": {"surface": "plane", "plane_point_m": [0, 0, 0], "plane_normal": [0, 0, -1]}}, base) is None
    assert find_surface({"reference": {"surface": "membrane", "membrane": {"scale_xy_m": -1}}}, base) is None
    assert find_surface({"reference": {"surface": "sphere"}}, base) is None


def test_gains_are_found_in_nested_tables_with_the_estimator_names() -> None:
    snapshot = {"estimation": {"normal": {"gamma1": 3.0, "gamma2": 0, "beta_per_s": 0.5, "enabled": True}}}
    assert find_gains(snapshot) == {"gamma1": 3.0, "gamma2": 0.0, "beta": 0.5}


def test_missing_or_non_numeric_gains_fall_back() -> None:
    assert find_gains({"normal": {"gamma1": "fast", "gamma2": True}}) == FALLBACK_GAINS
    assert find_gains({}) == FALLBACK_GAINS


def test_mount_is_taken_from_the_first_complete_valid_table() -> None:
    mount = ToolMount(tcp_to_sensor_offset_m=(0.0, 0.01, 0.03))
    fields = {name: list(getattr(mount, name)) for name in (
        "tcp_to_sensor_rotvec", "tcp_to_sensor_offset_m", "sensor_to_nozzle_rotvec", "sensor_to_nozzle_offset_m")}
    broken = dict(fields, sensor_to_nozzle_offset_m=[0.0, 0.0])  # not three numbers: skipped
    assert find_mount({"a": [broken], "b": {"mount": fields}}) == mount
    assert find_mount({"mount": {"tcp_to_sensor_offset_m": [0.0, 0.0, 0.1]}}) is None  # incomplete
