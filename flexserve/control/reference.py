"""The task reference of the parallel force/position controller: a path for the contact point and a normal force.

The path is a polyline of waypoints in the robot base ("world") frame, followed at a constant speed
by the *shadow* of the contact point on the path plane, the plane through the origin perpendicular
to the projection axis d (world z by default, i.e. the path as seen from above). On a curved surface
the tip then moves in the tangent plane of the current normal estimate n with the velocity whose
shadow is the planar one,

    v_t = u - d (n . u) / (n . d)        so that  n . v_t = 0  and  P_d v_t = u,

which is why the height of the waypoints along d does not matter: the force loop decides the
height. Progress along the path is monotone: the reference point is the closest point of the path
at or beyond the progress so far (no short cuts back across a loop).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["PathPoint", "PathReference"]


@dataclass(frozen=True)
class PathPoint:
    """Where the contact point's shadow is relative to the path (all in the path plane).

    arc_m: progress along the path [m]. point_m (3,): the reference point on the path.
    tangent (3,): unit direction of the path there.
    """

    arc_m: float
    point_m: np.ndarray
    tangent: np.ndarray


def _unit3(name: str, value: tuple[float, float, float]) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    norm = float(np.linalg.norm(array)) if array.shape == (3,) else float("nan")
    if not np.isfinite(norm) or norm == 0.0:
        raise ValueError(f"PathReference.{name} = {value!r}: must be a finite non-zero 3-vector")
    return array / norm


#: Feed speed of the shadow along the path [m/s]. At 8 mm/s the creases where the membrane meets its
#: flat base (slope steps of 20-40 deg) push the force at most ~2.5 N over the 2 N set point with the
#: live loop's ~14 ms delay (closed_loop.LIVE_DELAY_CYCLES); at 12 mm/s (the paper's Fig. 9 pace)
#: ~4 N over, near the 6 N stop.
DEFAULT_PATH_SPEED_M_S = 0.008


@dataclass(frozen=True)
class PathReference:
    """Path and force set point for the contact point (see the module docstring).

    waypoints_m: two or more points (x, y, z) in world [m]; consecutive shadows must differ.
    speed_m_s: speed of the contact point's shadow along the path [m/s].
    normal_force_N: set point of the contact force along the estimated normal (pressing > 0) [N].
    projection_axis: d, the direction the path is projected along onto the surface (world, any length).
    tool_rotvec: TCP orientation to hold (UR rotation vector, world) [rad]; None holds the
        orientation the TCP has at the controller's first step.
    """

    waypoints_m: tuple[tuple[float, float, float], ...]
    speed_m_s: float = DEFAULT_PATH_SPEED_M_S
    normal_force_N: float = 2.0
    projection_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    tool_rotvec: tuple[float, float, float] | None = None
    axis: np.ndarray = field(init=False, repr=False, compare=False)
    _shadows: np.ndarray = field(init=False, repr=False, compare=False)
    _tangents: np.ndarray = field(init=False, repr=False, compare=False)
    _starts_m: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        points = np.asarray(self.waypoints_m, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 2 or not np.all(np.isfinite(points)):
            raise ValueError(f"PathReference.waypoints_m: two or more finite (x, y, z) points, got shape {points.shape}")
        for name in ("speed_m_s", "normal_force_N"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"PathReference.{name} = {value!r}: must be a finite number > 0")
        if self.tool_rotvec is not None:
            rotvec = np.asarray(self.tool_rotvec, dtype=float)
            if rotvec.shape != (3,) or not np.all(np.isfinite(rotvec)):
                raise ValueError(f"PathReference.tool_rotvec = {self.tool_rotvec!r}: three finite numbers or None")
        axis = _unit3("projection_axis", self.projection_axis)
        shadows = points - np.outer(points @ axis, axis)
        steps = np.diff(shadows, axis=0)
        lengths = np.linalg.norm(steps, axis=1)
        if np.any(lengths < 1e-9):
            raise ValueError("PathReference.waypoints_m: consecutive waypoints coincide along projection_axis")
        for name, value in (("axis", axis), ("_shadows", shadows), ("_tangents", steps / lengths[:, None]),
                            ("_starts_m", np.concatenate([[0.0], np.cumsum(lengths)]))):
            value.flags.writeable = False
            object.__setattr__(self, name, value)

    @classmethod
    def line(cls, start_m, end_m, **kwargs) -> PathReference:
        """A straight path from ``start_m`` to ``end_m``."""
        return cls(waypoints_m=(tuple(map(float, start_m)), tuple(map(float, end_m))), **kwargs)

    @property
    def length_m(self) -> float:
        """Length of the path's shadow [m]."""
        return float(self._starts_m[-1])

    def shadow(self, point_m: np.ndarray) -> np.ndarray:
        """P_d p: the point's projection on the path plane."""
        point = np.asarray(point_m, dtype=float)
        return point - np.multiply.outer(point @ self.axis, self.axis)

    def _closest_on_segment(self, shadow: np.ndarray, i: int) -> tuple[float, float]:
        """(arc length of the closest point on segment i, squared distance to it)."""
        start, tangent = self._shadows[i], self._tangents[i]
        length = self._starts_m[i + 1] - self._starts_m[i]
        along = min(max(float((shadow - start) @ tangent), 0.0), length)
        offset = shadow - start - along * tangent
        return self._starts_m[i] + along, float(offset @ offset)

    def locate(self, point_m: np.ndarray, progress_m: float = 0.0) -> PathPoint:
        """The reference for a contact point: closest point of the path at or beyond ``progress_m``.

        Looks at the segment of ``progress_m`` and the next one (enough at 500 Hz steps).
        """
        shadow = self.shadow(point_m)
        first = int(np.clip(np.searchsorted(self._starts_m, progress_m, side="right") - 1, 0, len(self._tangents) - 1))
        candidates = [self._closest_on_segment(shadow, i) for i in range(first, min(first + 2, len(self._tangents)))]
        arc = max(progress_m, min(candidates, key=lambda c: c[1])[0])
        return self.at(arc)

    def at(self, arc_m: float) -> PathPoint:
        """The path point at arc length ``arc_m`` (clipped to the path)."""
        arc = float(np.clip(arc_m, 0.0, self.length_m))
        i = int(np.clip(np.searchsorted(self._starts_m, arc, side="right") - 1, 0, len(self._tangents) - 1))
        point = self._shadows[i] + (arc - self._starts_m[i]) * self._tangents[i]
        return PathPoint(arc_m=arc, point_m=point, tangent=self._tangents[i].copy())

    def cross_track_m(self, points_m: np.ndarray) -> np.ndarray:
        """Distance of each point's shadow to the whole path's shadow [m], (n,) for points (n, 3)."""
        shadows = self.shadow(np.atleast_2d(points_m))
        start = self._shadows[:-1]
        lengths = np.diff(self._starts_m)
        rel = shadows[:, None, :] - start[None, :, :]
        along = np.clip(np.einsum("nsk,sk->ns", rel, self._tangents), 0.0, lengths)
        offsets = rel - along[:, :, None] * self._tangents[None, :, :]
        return np.sqrt(np.min(np.einsum("nsk,nsk->ns", offsets, offsets), axis=1))
