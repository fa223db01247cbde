"""Viewer settings from ``web_config/viewer.toml``: frozen dataclasses validated at load.

Every error names the dotted key (``viewer.port = -1: ...``); unknown keys are refused by the
generic loader, so a typo never passes silently.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from flexserve.bus.keys import DEFAULT_ROBOT_ID, validate_robot_id
from flexserve.config_loader import ConfigError, from_mapping, shipped_file
from flexserve.estimation.surfaces import MembraneConfig, MembraneSurface, PlaneSurface, Surface
from flexserve.model import ToolMount

#: The shipped defaults, next to the package in the source tree.
DEFAULT_CONFIG_PATH = shipped_file("viewer.toml")
#: the items of the 3D view's display list (legend and toggles; labels and colours in
#: flexserve.viewer.scene), in legend order
DISPLAY_ITEM_NAMES = ("nozzle", "ghost", "holder", "contact", "estimated_normal", "reference_normal", "contact_force",
                      "surface", "frames")


def _positive(owner: str, name: str, value: float) -> None:
    if not math.isfinite(value) or value <= 0.0:
        raise ConfigError(f"{owner}.{name} = {value!r}: must be a finite number > 0")


@dataclass(frozen=True)
class SceneConfig:
    """How the tool is drawn.

    exaggeration: factor on the drawn transverse deflection (1 = true scale; the contact point and
        the arrows are always drawn where they are).
    nozzle_length_m / nozzle_radius_m: the drawn nozzle (the shape functions need the length).
    n_stations: points along the nozzle at which w(x) is evaluated.
    trail_length: contact points kept in the fading trail.
    normal_arrow_m: drawn length of the unit normals; force_arrow_m_per_N: force-arrow scale.
    follow_camera: start in the follow-the-tool camera mode; camera_distance_m: its distance.
    environment_map: image-based lighting; off by default: the page's first frame then needs no
        environment image, and a browser without a GPU (software WebGL) renders about twice as fast,
        with plainer shading.
    hidden_items: display items (DISPLAY_ITEM_NAMES) off when the page opens; the legend says so and
        one click shows them. By default the two items a browser without a GPU pays most for per
        frame and the issue's display list does not require: the reference surface (in the follow
        view it fills most of the canvas) and the world and TCP frames.
    """

    exaggeration: float = 1.0
    max_exaggeration: float = 50.0
    nozzle_length_m: float = 0.015
    nozzle_radius_m: float = 0.0008
    n_stations: int = 24
    trail_length: int = 300
    normal_arrow_m: float = 0.02
    force_arrow_m_per_N: float = 0.005
    follow_camera: bool = True
    camera_distance_m: float = 0.06
    environment_map: bool = False
    hidden_items: tuple[str, ...] = ("surface", "frames")

    def __post_init__(self) -> None:
        unknown = sorted(set(self.hidden_items) - set(DISPLAY_ITEM_NAMES))
        if unknown:
            raise ConfigError(f"scene.hidden_items = {list(self.hidden_items)!r}: unknown item(s) "
                              f"{', '.join(unknown)}; allowed: {', '.join(DISPLAY_ITEM_NAMES)}")
        for name in ("max_exaggeration", "nozzle_length_m", "nozzle_radius_m", "normal_arrow_m",
                     "force_arrow_m_per_N", "camera_distance_m"):
            _positive("scene", name, getattr(self, name))
        if not math.isfinite(self.exaggeration) or not 0.0 <= self.exaggeration <= self.max_exaggeration:
            raise ConfigError(f"scene.exaggeration = {self.exaggeration!r}: must be in [0, scene.max_exaggeration]")
        if self.n_stations < 2:
            raise ConfigError(f"scene.n_stations = {self.n_stations!r}: must be >= 2")
        if self.trail_length < 2:
            raise ConfigError(f"scene.trail_length = {self.trail_length!r}: must be >= 2")


@dataclass(frozen=True)
class SurfaceConfig:
    """The known surface drawn as a mesh: none, a plane, or the L-shaped membrane (world frame).

    plane_point_m / plane_normal: the plane; half_size_m: half the side of the drawn square around
    plane_point_m (plane) or the membrane's own extent (membrane); resolution: grid points per side
    of the membrane mesh (a plane is exact with its four corners).
    """

    kind: Literal["none", "plane", "membrane"] = "none"
    plane_point_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    plane_normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    half_size_m: float = 0.06
    resolution: int = 61
    membrane: MembraneConfig = field(default_factory=MembraneConfig)

    def __post_init__(self) -> None:
        _positive("surface", "half_size_m", self.half_size_m)
        if self.resolution < 2:
            raise ConfigError(f"surface.resolution = {self.resolution!r}: must be >= 2")
        if self.kind == "plane":
            self.build()  # validates the plane (finite, upward normal) now, naming the table

    def build(self) -> Surface | None:
        """The surface object, or None when no surface is configured."""
        if self.kind == "plane":
            try:
                return PlaneSurface(point_m=self.plane_point_m, normal=self.plane_normal)
            except ValueError as error:
                raise ConfigError(f"surface.plane_normal / surface.plane_point_m: {error}") from error
        if self.kind == "membrane":
            return MembraneSurface(self.membrane)
        return None

    def extent_m(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """(x range, y range) of the drawn mesh in the world frame [m]."""
        if self.kind == "membrane":
            x0, y0, _ = self.membrane.origin_m
            h = self.membrane.scale_xy_m
        else:
            x0, y0, _ = self.plane_point_m
            h = self.half_size_m
        return (x0 - h, x0 + h), (y0 - h, y0 + h)


@dataclass(frozen=True)
class ViewerConfig:
    """Where the page is served, which daemon it watches and how often it redraws.

    host/port: the Viser server (loopback by default; port 0 picks a free one).
    robot_id: the daemon to watch first (others found by liveliness can be picked in the GUI).
    update_rate_hz: scene/GUI redraws per second, each from the newest sample.
    plot_window_s: initial plot window; plot_history_s: samples kept for the plots.
    zenoh_connect: endpoints the viewer's Zenoh peer connects to (the daemon's listen endpoint).
    zenoh_config_file: a Zenoh JSON5 config used instead of zenoh_connect when set.
    """

    host: str = "127.0.0.1"
    port: int = 8080
    robot_id: str = DEFAULT_ROBOT_ID
    update_rate_hz: float = 30.0
    plot_window_s: float = 10.0
    plot_history_s: float = 60.0
    zenoh_connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    zenoh_config_file: str | None = None
    scene: SceneConfig = field(default_factory=SceneConfig)
    surface: SurfaceConfig = field(default_factory=SurfaceConfig)
    mount: ToolMount = field(default_factory=ToolMount)

    def __post_init__(self) -> None:
        if not self.host:
            raise ConfigError("viewer.host: must not be empty")
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"viewer.port = {self.port!r}: must be in [0, 65535] (0 = any free port)")
        try:
            validate_robot_id(self.robot_id)
        except ValueError as error:
            raise ConfigError(f"viewer.{error}") from error
        if not math.isfinite(self.update_rate_hz) or not 1.0 <= self.update_rate_hz <= 120.0:
            raise ConfigError(f"viewer.update_rate_hz = {self.update_rate_hz!r}: must be in [1, 120]")
        _positive("viewer", "plot_window_s", self.plot_window_s)
        if not math.isfinite(self.plot_history_s) or self.plot_history_s < self.plot_window_s:
            raise ConfigError(f"viewer.plot_history_s = {self.plot_history_s!r}: must be >= viewer.plot_window_s")
        if not self.zenoh_connect and self.zenoh_config_file is None:
            raise ConfigError("viewer.zenoh_connect: give at least one endpoint (or viewer.zenoh_config_file)")


def load_viewer_config(path: str | Path | None = None) -> ViewerConfig:
    """Read the ``[viewer]`` table (with ``[viewer.scene]``, ``[viewer.surface]``, ``[viewer.mount]``)."""
    path = DEFAULT_CONFIG_PATH if path is None else Path(path)
    try:
        with open(path, "rb") as handle:
            document = tomllib.load(handle)
    except FileNotFoundError as error:
        raise ConfigError(f"viewer config {str(path)!r}: file not found") from error
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"viewer config {str(path)!r}: {error}") from error
    unknown = sorted(set(document) - {"viewer"})
    if unknown:
        raise ConfigError(f"viewer config {str(path)!r}: unknown table(s) {', '.join(unknown)}; allowed: viewer")
    return from_mapping(ViewerConfig, document.get("viewer", {}), "viewer")
