"""Foxglove's well-known schemas beside the JSON channels, so its 3D and plot panels draw a recording as is.

From the recorded flexserve messages the recorder derives, at most ``rate_hz`` each:

* ``<prefix>/foxglove/tf`` — ``foxglove.FrameTransforms``: ``base → tcp`` from the newest package of each RobotState
  (the TCP pose), the fixed mount ``tcp → ft_sensor → nozzle_root`` (:class:`flexserve.model.ToolMount`
  of the daemon's configuration) and ``nozzle_root → nozzle_tip`` from the primary Estimate;
* ``<prefix>/foxglove/scene`` — ``foxglove.SceneUpdate`` from the primary Estimate: entity
  ``nozzle`` (the deflected centre line in ``nozzle_root``, as the ROS 2 marker draws it) and
  entity ``contact`` in ``base``: the contact point (sphere), the estimated normal (blue arrow),
  the reference normal of the known surface (green arrow) and the contact force on the tip (red
  arrow, :data:`FORCE_SCALE_M_PER_N`).

Frame names are those of the ROS 2 node (``[ros2] base_frame``, ``frame_prefix``), so a
recording made with ``--ros2`` shows one tree. The raw F/T batches already have a readable twin:
the per-sample JSON view ``<wrench/raw>/sample`` (:mod:`flexserve.record.mcap_io`).

Encoding: JSON as Foxglove's JSON schemas define it (times ``{"sec", "nsec"}``, enums as
integers); :data:`SCHEMAS` holds the JSON Schema of the subset written here (validated in the
tests against Foxglove's published message definitions).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np

from flexserve.bus.schema import Estimate, Message, ReferenceNormal, RobotState
from flexserve.daemon.config import DaemonConfig
from flexserve.model import BeamModel
from flexserve.ros2.encode import ARROW_LENGTH_M, ESTIMATED_NORMAL_RGBA, NOZZLE_LINE_WIDTH_M, NOZZLE_RGBA, REFERENCE_NORMAL_RGBA
from flexserve.ros2.frames import mount_transforms, nozzle_points, quaternion_xyzw

FORCE_SCALE_M_PER_N = 0.02  # drawn length of the contact force arrow per newton
FORCE_RGBA = (0.9, 0.1, 0.1, 1.0)
CONTACT_SPHERE_M = 0.006
_NS_PER_S = 1_000_000_000
_LINE_STRIP = 0  # foxglove.LinePrimitive.Type


def _time(ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(ns), _NS_PER_S)
    return {"sec": sec, "nsec": nsec}


def _xyz(v) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _rgba(c: tuple[float, float, float, float]) -> dict[str, float]:
    return {"r": c[0], "g": c[1], "b": c[2], "a": c[3]}


def _transform(stamp_ns: int, parent: str, child: str, translation, rotation_xyzw) -> dict[str, Any]:
    x, y, z, w = (float(v) for v in rotation_xyzw)
    return {"timestamp": _time(stamp_ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": _xyz(translation), "rotation": {"x": x, "y": y, "z": z, "w": w}}


def _arrow(start, direction, length_m: float, rgba) -> dict[str, Any]:
    """A foxglove.ArrowPrimitive from ``start`` along the unit ``direction`` (its pose's x axis)."""
    d = np.asarray(direction, float)
    # the rotation taking x onto d: axis x × d, angle acos(x·d) (eq. of a rotation vector)
    axis = np.cross([1.0, 0.0, 0.0], d)
    s, c = np.linalg.norm(axis), float(np.clip(d[0], -1.0, 1.0))
    rotvec = axis / s * np.arctan2(s, c) if s > 1e-12 else np.array([0.0, 0.0, np.pi if c < 0 else 0.0])
    x, y, z, w = quaternion_xyzw(rotvec.tolist())
    return {"pose": {"position": _xyz(start), "orientation": {"x": x, "y": y, "z": z, "w": w}}, "shaft_length": 0.8 * length_m,
            "shaft_diameter": 0.004, "head_length": 0.2 * length_m, "head_diameter": 0.008, "color": _rgba(rgba)}


class FoxgloveView:
    """Foxglove messages (topic, schema name, JSON bytes, stamp ns) from recorded flexserve messages."""

    def __init__(self, config: DaemonConfig, topic_prefix: str, rate_hz: float = 30.0) -> None:
        self.config = config
        ros2 = config.ros2
        self.base = ros2.base_frame
        self.frames = {name: ros2.frame(name) for name in ("tcp", "ft_sensor", "nozzle_root", "nozzle_tip")}
        self.primary = config.estimation.estimators[0]
        self.topics = {"foxglove.FrameTransforms": f"{topic_prefix}/foxglove/tf", "foxglove.SceneUpdate": f"{topic_prefix}/foxglove/scene"}
        self._period_ns = int(_NS_PER_S / rate_hz)
        self._next = {RobotState: -1, Estimate: -1}
        self._models: dict[int, BeamModel] = {}
        self._reference: np.ndarray | None = None

    def _model(self, n_elements: int) -> BeamModel:
        if n_elements not in self._models:
            self._models[n_elements] = BeamModel(dataclasses.replace(self.config.beam, n_elements=n_elements))
        return self._models[n_elements]

    def due(self, cls: type[Message], stamp_ns: int) -> bool:
        """Whether a ``cls`` message stamped ``stamp_ns`` would give anything (decode only those)."""
        return cls is ReferenceNormal or (cls in self._next and stamp_ns >= self._next[cls])

    def add(self, msg: Message) -> list[tuple[str, str, bytes, int]]:
        """What ``msg`` gives (nothing for most: each stream is thinned to ``rate_hz``)."""
        if isinstance(msg, ReferenceNormal):
            self._reference = msg.normal_world
            return []
        if isinstance(msg, RobotState) and msg.n_samples:
            stamp = int(msg.sample_stamp_ns[-1])  # the newest package of the batch
            if stamp < self._next[RobotState]:
                return []
            self._next[RobotState] = stamp + self._period_ns
            return [self._document("foxglove.FrameTransforms", stamp, {"transforms": self._robot_transforms(stamp, msg.tcp_pose_base[-1])})]
        if isinstance(msg, Estimate) and msg.estimator == self.primary and msg.n_samples:
            stamp = int(msg.sample_stamp_ns[-1])
            if stamp < self._next[Estimate]:
                return []
            self._next[Estimate] = stamp + self._period_ns
            tip = _transform(stamp, self.frames["nozzle_root"], self.frames["nozzle_tip"], msg.tip_position_nozzle[-1], (0, 0, 0, 1))
            return [self._document("foxglove.FrameTransforms", stamp, {"transforms": [tip]}),
                    self._document("foxglove.SceneUpdate", stamp, self._scene(msg, stamp))]
        return []

    def _document(self, schema: str, stamp: int, body: dict[str, Any]) -> tuple[str, str, bytes, int]:
        return self.topics[schema], schema, json.dumps(body, separators=(",", ":")).encode(), stamp

    def _robot_transforms(self, stamp: int, pose: np.ndarray) -> list[dict[str, Any]]:
        f = self.frames
        out = [_transform(stamp, self.base, f["tcp"], pose[:3], quaternion_xyzw(pose[3:].tolist()))]
        for (parent, child), (translation, rotation) in zip(((f["tcp"], f["ft_sensor"]), (f["ft_sensor"], f["nozzle_root"])),
                                                            mount_transforms(self.config.mount)):
            out.append(_transform(stamp, parent, child, translation, rotation))
        return out

    def _scene(self, msg: Estimate, stamp: int) -> dict[str, Any]:
        line = nozzle_points(self._model(msg.n_elements), msg.q[-1:], msg.tip_position_nozzle[-1:], self.config.ros2.nozzle_points)[0]
        empty = {"cubes": [], "cylinders": [], "triangles": [], "texts": [], "models": [], "metadata": []}
        nozzle = {"timestamp": _time(stamp), "frame_id": self.frames["nozzle_root"], "id": "nozzle",
                  "lifetime": {"sec": 1, "nsec": 0}, "frame_locked": False, "arrows": [], "spheres": [],
                  "lines": [{"type": _LINE_STRIP, "pose": {"position": _xyz((0, 0, 0)), "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
                             "thickness": NOZZLE_LINE_WIDTH_M, "scale_invariant": False, "points": [_xyz(p) for p in line],
                             "color": _rgba(NOZZLE_RGBA), "colors": [], "indices": []}], **empty}
        entities = [nozzle]
        point = msg.contact_point_world[-1]
        if msg.in_contact[-1] and np.isfinite(point).all():
            arrows = [_arrow(point, msg.normal_world[-1], ARROW_LENGTH_M, ESTIMATED_NORMAL_RGBA)]
            if self._reference is not None:
                arrows.append(_arrow(point, self._reference, ARROW_LENGTH_M, REFERENCE_NORMAL_RGBA))
            force = msg.tip_force_world[-1]
            magnitude = float(np.linalg.norm(force))
            if magnitude > 0:
                arrows.append(_arrow(point, force / magnitude, FORCE_SCALE_M_PER_N * magnitude, FORCE_RGBA))
            sphere = {"pose": {"position": _xyz(point), "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
                      "size": _xyz((CONTACT_SPHERE_M,) * 3), "color": _rgba((1.0, 0.0, 1.0, 1.0))}
            entities.append({"timestamp": _time(stamp), "frame_id": self.base, "id": "contact", "lifetime": {"sec": 1, "nsec": 0},
                             "frame_locked": False, "arrows": arrows, "spheres": [sphere], "lines": [], **empty})
        return {"deletions": [], "entities": entities}


# --- JSON Schemas of what is written (the subset of Foxglove's definitions used here) -----------------------
_NUMBER = {"type": "number"}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0,
                                                                                             "maximum": 999_999_999}}}
_VECTOR = {"type": "object", "properties": {k: _NUMBER for k in "xyz"}}
_QUATERNION = {"type": "object", "properties": {k: _NUMBER for k in "xyzw"}}
_COLOR = {"type": "object", "properties": {k: _NUMBER for k in "rgba"}}
_POSE = {"type": "object", "properties": {"position": _VECTOR, "orientation": _QUATERNION}}
_TRANSFORM = {"type": "object", "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                                               "child_frame_id": {"type": "string"}, "translation": _VECTOR, "rotation": _QUATERNION}}
_ARROW = {"type": "object", "properties": {"pose": _POSE, "shaft_length": _NUMBER, "shaft_diameter": _NUMBER,
                                           "head_length": _NUMBER, "head_diameter": _NUMBER, "color": _COLOR}}
_SPHERE = {"type": "object", "properties": {"pose": _POSE, "size": _VECTOR, "color": _COLOR}}
_LINE = {"type": "object", "properties": {"type": {"type": "integer", "enum": [0, 1, 2]}, "pose": _POSE, "thickness": _NUMBER,
                                          "scale_invariant": {"type": "boolean"}, "points": {"type": "array", "items": _VECTOR},
                                          "color": _COLOR, "colors": {"type": "array", "items": _COLOR},
                                          "indices": {"type": "array", "items": {"type": "integer"}}}}
_ENTITY = {"type": "object", "properties": {
    "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _TIME, "frame_locked": {"type": "boolean"},
    "metadata": {"type": "array"}, "arrows": {"type": "array", "items": _ARROW}, "spheres": {"type": "array", "items": _SPHERE},
    "lines": {"type": "array", "items": _LINE}, **{k: {"type": "array"} for k in ("cubes", "cylinders", "triangles", "texts", "models")}}}
SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.FrameTransforms": {"title": "foxglove.FrameTransforms", "type": "object",
                                 "properties": {"transforms": {"type": "array", "items": _TRANSFORM}}},
    "foxglove.SceneUpdate": {"title": "foxglove.SceneUpdate", "type": "object",
                             "properties": {"deletions": {"type": "array"}, "entities": {"type": "array", "items": _ENTITY}}},
}
