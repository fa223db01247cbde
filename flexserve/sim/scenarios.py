"""Scripted TCP motions for the plant, in the robot base frame, with analytic derivatives.

Every scenario gives the TCP pose (position [m], UR rotation vector [rad]) and twist (linear velocity
[m/s], angular velocity [rad/s], both in the base frame, as ``actual_TCP_speed``) for arrays of
times, the surface the tip can touch (or None), and an optionally prescribed external tip force.

* ``plane``: slide over a 20° tilted plane, tool vertical, pressed ~2 N.
* ``membrane``: straight line across the L-shaped membrane (100 × 100 mm, 20 mm peak) at y = 25 mm
  from the square's edge, 12 mm/s, the TCP height following the surface, tool vertical (paper Fig. 8).
* ``sinusoid``: the paper's Fig. 6 test: TCP held, 1 N 1 Hz transverse force on the tip, no surface.
* ``free``: a slow circle with a wobbling orientation, out of contact.
* ``twist``: the TCP integrates a commanded twist (for the controller), above the membrane.

The slides are periodic: approach (descend onto the surface), dwell, slide, lift, return. The TCP
height along the path comes from the quasi-static balance of penalty contact, friction and the
nozzle's bending (:func:`quasi_static_rigid_tip_m`), so the normal force stays near its target on
slopes. The beam's response to TCP *acceleration* is not modelled (the paper's model has
a clamped root too); scenarios keep accelerations small.
"""

from __future__ import annotations

import bisect
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.spatial.transform import Rotation

from flexserve.estimation.surfaces import MembraneConfig, MembraneSurface, PlaneSurface
from flexserve.model import BeamModel, BeamParameters, ToolMount
from flexserve.sim.contact import ContactParameters, HeightField, TabulatedSurface

#: Tool axis straight down (TCP z = -world z), as in the paper's experiments.
TOOL_DOWN_ROTVEC = (np.pi, 0.0, 0.0)


@dataclass(frozen=True)
class TcpMotion:
    """TCP states at n times: position (n, 3) [m], rotvec (n, 3) [rad], velocity (n, 3) [m/s],
    angular_velocity (n, 3) [rad/s]; all in the robot base frame."""

    position_m: np.ndarray
    rotvec: np.ndarray
    velocity_m_s: np.ndarray
    angular_velocity_rad_s: np.ndarray


class Scenario(Protocol):
    """What the plant needs of a scenario."""

    name: str

    @property
    def surface(self) -> HeightField | None: ...

    def motion(self, time_s: np.ndarray) -> TcpMotion: ...

    def tip_force_nozzle_N(self, time_s: np.ndarray) -> np.ndarray | None:
        """Prescribed external force on the tip (n, 3) in the nozzle frame, (-p, f_y, f_z), or None."""
        ...


def _smoothstep(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sigma(tau) = (1 - cos(pi tau)) / 2 on [0, 1] and d sigma / d tau (zero slope at both ends)."""
    tau = np.minimum(np.maximum(tau, 0.0), 1.0)  # np.clip costs ~10x more on small arrays
    return 0.5 * (1.0 - np.cos(np.pi * tau)), 0.5 * np.pi * np.sin(np.pi * tau)


class _Scripted(ABC):
    """Shared vectorised ``motion`` for scenarios that define ``pose(t)`` and ``twist(t)``."""

    @abstractmethod
    def pose(self, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (n, 3) [m] and rotation vector (n, 3) [rad], base frame."""

    @abstractmethod
    def twist(self, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP velocity (n, 3) [m/s] and spatial angular velocity (n, 3) [rad/s]: d/dt of ``pose``."""

    def motion(self, time_s: np.ndarray) -> TcpMotion:
        t = np.atleast_1d(np.asarray(time_s, dtype=float))
        position, rotvec = self.pose(t)
        velocity, omega = self.twist(t)
        return TcpMotion(position, rotvec, velocity, omega)

    def tip_force_nozzle_N(self, time_s: np.ndarray) -> np.ndarray | None:
        return None


def rigid_tip_offset_tcp_m(mount: ToolMount, beam: BeamParameters) -> np.ndarray:
    """Undeflected tip in the TCP frame: r_tcp_nozzle + R_tcp_nozzle (L, 0, 0) [m]."""
    return mount.r_tcp_nozzle_m + mount.R_tcp_nozzle[:, 0] * beam.length_m


def quasi_static_rigid_tip_m(
    tip_m: np.ndarray,
    normal: np.ndarray,
    motion_direction: np.ndarray,
    rotation_world_nozzle: np.ndarray,
    force_N: float,
    contact: ContactParameters,
    model: BeamModel,
) -> np.ndarray:
    """Where the *undeflected* tip must be so that the real tip sits at ``tip_m`` (n, 3) on a surface
    with normal ``normal`` (n, 3), sliding along ``motion_direction`` (n, 3) with normal force ``force_N``.

    Quasi-static balance: the tip penetrates F/k along the normal; the contact force F (n - mu t)
    (t = motion direction in the tangent plane) bends the nozzle (static deflection with its axial
    force p, eq. 14) and shortens it (eq. 26); the rigid tip is the real tip minus that deflection.
    """
    n = np.atleast_2d(normal)
    m = np.atleast_2d(motion_direction)
    tangent = m - np.sum(m * n, axis=-1, keepdims=True) * n
    norm = np.linalg.norm(tangent, axis=-1, keepdims=True)
    tangent = np.divide(tangent, norm, out=np.zeros_like(tangent), where=norm > 1e-12)
    force_world = force_N * (n - contact.friction_coefficient * tangent)
    force_nozzle = force_world @ rotation_world_nozzle  # (-p, f_y, f_z)
    rigid = np.empty_like(force_world)
    for i, (axial, f_y, f_z) in enumerate(force_nozzle):
        e_r = model.tip_position(model.static_deflection(f_y, -axial), model.static_deflection(f_z, -axial))
        rigid[i] = (
            tip_m[i]
            - force_N / contact.stiffness_N_m * n[i]
            - rotation_world_nozzle @ (e_r - (model.length_m, 0.0, 0.0))
        )
    return rigid


@dataclass(frozen=True)
class SurfaceSlide(_Scripted):
    """Periodic slide of the tip along a straight horizontal line over ``surface``, tool orientation fixed.

    Phases: approach (the tip descends along the tool axis from a safe height ``lift_m`` above the
    path's highest point), dwell, slide at ``speed_m_s`` from ``start_xy_m`` to ``end_xy_m`` with the
    TCP placed by :func:`quasi_static_rigid_tip_m` for a normal force ``contact_force_N``, lift to the
    safe height, return to the start. The rigid-tip curve is tabulated every ``profile_step_m`` of
    the tip's path and interpolated by a monotone cubic (C1, exact derivative), so surface kinks do
    not ring; the speed is the tip's, the TCP's differs by the change of the deflection.
    """

    name: str
    surface: HeightField = field(repr=False)
    start_xy_m: tuple[float, float]
    end_xy_m: tuple[float, float]
    speed_m_s: float = 0.012
    contact_force_N: float = 2.0
    rotvec: tuple[float, float, float] = TOOL_DOWN_ROTVEC
    approach_s: float = 1.0
    dwell_s: float = 0.3
    lift_s: float = 1.0
    return_s: float = 2.0
    lift_m: float = 0.003
    profile_step_m: float = 2.5e-4
    via_xy_m: tuple[tuple[float, float], ...] = ()  # corners between start and end (a polyline); () = straight
    mount: ToolMount = field(default_factory=ToolMount, repr=False)
    beam: BeamParameters = field(default_factory=lambda: BeamParameters(n_elements=10), repr=False)
    contact: ContactParameters = field(default_factory=ContactParameters, repr=False)
    _offset_world: np.ndarray = field(init=False, repr=False, compare=False)
    _curve_pieces: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False, compare=False)
    _curve_ends: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False, compare=False)
    _up_start: np.ndarray = field(init=False, repr=False, compare=False)
    _up_end: np.ndarray = field(init=False, repr=False, compare=False)
    _phase_ends: tuple[float, float, float, float, float] = field(init=False, repr=False, compare=False)
    _rotvec_row: np.ndarray = field(init=False, repr=False, compare=False)
    _slide_length: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for key in ("speed_m_s", "approach_s", "lift_s", "return_s", "lift_m", "profile_step_m", "contact_force_N"):
            if not getattr(self, key) > 0:
                raise ValueError(f"SurfaceSlide.{key} = {getattr(self, key)!r}: must be > 0")
        if not self.dwell_s >= 0:
            raise ValueError(f"SurfaceSlide.dwell_s = {self.dwell_s!r}: must be >= 0")
        corners = np.array([self.start_xy_m, *self.via_xy_m, self.end_xy_m], float)
        at = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(corners, axis=0), axis=1))])
        length = float(at[-1])
        if not length > 0:
            raise ValueError("SurfaceSlide: start_xy_m and end_xy_m must differ")
        rotation = Rotation.from_rotvec(self.rotvec).as_matrix()
        rotation_world_nozzle = rotation @ self.mount.R_tcp_nozzle
        axis = rotation_world_nozzle[:, 0]
        s = np.linspace(0.0, length, max(2, int(np.ceil(length / self.profile_step_m)) + 1))
        xy = np.column_stack([np.interp(s, at, corners[:, 0]), np.interp(s, at, corners[:, 1])])
        tip = np.column_stack([xy, np.asarray(self.surface.height(xy[:, 0], xy[:, 1]), float)])
        normal = np.asarray(self.surface.normal(xy[:, 0], xy[:, 1]), float)
        heading = np.gradient(xy, s, axis=0)
        direction = np.column_stack([heading / np.linalg.norm(heading, axis=1, keepdims=True), np.zeros(len(s))])
        curve = quasi_static_rigid_tip_m(
            tip, normal, direction, rotation_world_nozzle, self.contact_force_N, self.contact, BeamModel(self.beam)
        )
        # safe height: lift_m above the highest point of the path, measured against the tool axis
        clearance = float(np.max(-(curve @ axis))) + self.lift_m
        interpolator = PchipInterpolator(s, curve, axis=0)
        object.__setattr__(self, "_curve_pieces", (interpolator.x, interpolator.c))
        object.__setattr__(self, "_curve_ends", (curve[0], curve[-1]))
        object.__setattr__(self, "_offset_world", rotation @ rigid_tip_offset_tcp_m(self.mount, self.beam))
        object.__setattr__(self, "_up_start", -axis * (clearance + curve[0] @ axis))
        object.__setattr__(self, "_up_end", -axis * (clearance + curve[-1] @ axis))
        ends = np.cumsum([self.approach_s, self.dwell_s, length / self.speed_m_s, self.lift_s, self.return_s])
        object.__setattr__(self, "_phase_ends", tuple(float(e) for e in ends))
        object.__setattr__(self, "_rotvec_row", np.asarray(self.rotvec, dtype=float))
        object.__setattr__(self, "_slide_length", length)

    @property
    def slide_length_m(self) -> float:
        return self._slide_length

    @property
    def phase_ends_s(self) -> tuple[float, float, float, float, float]:
        """End times of approach, dwell, slide, lift and return (the last is the period) [s]."""
        return self._phase_ends

    def _tip_target(self, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rigid-tip target position (n, 3) and its velocity (n, 3) [m, m/s].

        Each phase's formula is evaluated only on its own samples (a block of a few ms lies in
        one phase, or two at a boundary).
        """
        t_approach, t_dwell, t_slide, t_lift, period = self._phase_ends
        t = np.mod(np.atleast_1d(np.asarray(time_s, dtype=float)), period)
        first, last = self._curve_ends
        position, velocity = np.empty(t.shape + (3,)), np.empty(t.shape + (3,))
        starts = (t_approach, t_dwell, t_slide, t_lift)
        phase_first = bisect.bisect_right(starts, t[0])
        if phase_first == bisect.bisect_right(starts, t[-1]) and t[-1] >= t[0]:  # all in one phase
            phases: list[tuple[int, slice | np.ndarray]] = [(phase_first, slice(None))]
        else:
            phase = np.searchsorted(starts, t, side="right")
            phases = [(int(index), phase == index) for index in np.unique(phase)]
        for index, rows in phases:
            tau = t[rows]
            if index == 0:  # approach: down along the tool axis onto the path's start
                sigma, dsigma = _smoothstep(tau / self.approach_s)
                position[rows] = first + (1.0 - sigma)[:, None] * self._up_start
                velocity[rows] = -(dsigma / self.approach_s)[:, None] * self._up_start
            elif index == 1:  # dwell at the start
                position[rows], velocity[rows] = first, 0.0
            elif index == 2:  # slide along the tabulated rigid-tip curve
                s = np.minimum(np.maximum((tau - t_dwell) * self.speed_m_s, 0.0), self._slide_length)
                position[rows], rate = self._curve_at(s)
                velocity[rows] = rate * self.speed_m_s
            elif index == 3:  # lift off the end of the path
                sigma, dsigma = _smoothstep((tau - t_slide) / self.lift_s)
                position[rows] = last + sigma[:, None] * self._up_end
                velocity[rows] = (dsigma / self.lift_s)[:, None] * self._up_end
            else:  # return above the path to above its start
                span = first + self._up_start - last - self._up_end
                sigma, dsigma = _smoothstep((tau - t_lift) / self.return_s)
                position[rows] = last + self._up_end + sigma[:, None] * span
                velocity[rows] = (dsigma / self.return_s)[:, None] * span
        return position, velocity

    def _curve_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rigid-tip curve (n, 3) [m] and its derivative d/ds (n, 3) at path positions s (n,)
        [m], from the monotone cubic's pieces by Horner's rule (two interpolator calls cost more
        than the arithmetic for a block)."""
        breaks, pieces = self._curve_pieces  # pieces (4, m, 3): cubic to constant term
        index = np.minimum(np.searchsorted(breaks, s, side="right") - 1, len(breaks) - 2)
        d = (s - breaks[index])[:, None]
        c3, c2, c1, c0 = pieces[:, index]
        return ((c3 * d + c2) * d + c1) * d + c0, (3.0 * c3 * d + 2.0 * c2) * d + c1

    def pose(self, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tip, _ = self._tip_target(time_s)
        return tip - self._offset_world, np.broadcast_to(np.asarray(self.rotvec, float), tip.shape).copy()

    def twist(self, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _, velocity = self._tip_target(time_s)
        return velocity, np.zeros_like(velocity)

    def motion(self, time_s: np.ndarray) -> TcpMotion:
        tip, velocity = self._tip_target(time_s)  # once for pose and twist
        rotvec = np.empty_like(tip)
        rotvec[:] = self._rotvec_row
        return TcpMotion(tip - self._offset_world, rotvec, velocity, np.zeros_like(velocity))


@dataclass(frozen=True)
class HeldTipForce(_Scripted):
    """The paper's Fig. 6 test: TCP still, a prescribed transverse tip force A sin(2 pi f (t - rest)).

    The force acts along the nozzle's y axis (``plane`` 0) or z axis (1); zero for the first
    ``rest_s`` (a force-free window to tare in). No surface.
    """

    name: str = "sinusoid"
    position_m: tuple[float, float, float] = (0.45, 0.0, 0.15)
    rotvec: tuple[float, float, float] = TOOL_DOWN_ROTVEC
    amplitude_N: float = 1.0
    frequency_hz: float = 1.0
    plane: int = 0
    rest_s: float = 0.5

    def __post_init__(self) -> None:
        if self.plane not in (0, 1):
            raise ValueError(f"HeldTipForce.plane = {self.plane!r}: must be 0 (plane y) or 1 (plane z)")

    @property
    def surface(self) -> None:
        return None

    def pose(self, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shape = np.shape(time_s) + (3,)
        return np.broadcast_to(np.asarray(self.position_m, float), shape).copy(), np.broadcast_to(
            np.asarray(self.rotvec, float), shape
        ).copy()

    def twist(self, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        zero = np.zeros(np.shape(time_s) + (3,))
        return zero, zero.copy()

    def tip_force_nozzle_N(self, time_s: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(time_s, dtype=float))
        force = np.zeros(t.shape + (3,))
        force[:, 1 + self.plane] = np.where(
            t >= self.rest_s, self.amplitude_N * np.sin(2 * np.pi * self.frequency_hz * (t - self.rest_s)), 0.0
        )
        return force


@dataclass(frozen=True)
class FreeMotion(_Scripted):
    """Out of contact: a horizontal circle of ``radius_m`` while the tool tilts by ``tilt_rad`` sin(w t)
    about the TCP x axis (so the holder's weight turns in the sensor frame)."""

    name: str = "free"
    centre_m: tuple[float, float, float] = (0.45, 0.0, 0.2)
    rotvec: tuple[float, float, float] = TOOL_DOWN_ROTVEC
    radius_m: float = 0.03
    period_s: float = 8.0
    tilt_rad: float = 0.3
    tilt_axis_tcp: tuple[float, float, float] = (1.0, 0.0, 0.0)

    @property
    def surface(self) -> None:
        return None

    def _angles(self, time_s: np.ndarray) -> tuple[np.ndarray, float]:
        return 2 * np.pi * np.asarray(time_s, dtype=float) / self.period_s, 2 * np.pi / self.period_s

    def pose(self, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        angle, _ = self._angles(time_s)
        position = np.asarray(self.centre_m) + self.radius_m * np.stack(
            [np.cos(angle) - 1.0, np.sin(angle), np.zeros_like(angle)], axis=-1
        )
        axis = np.asarray(self.tilt_axis_tcp, float) / np.linalg.norm(self.tilt_axis_tcp)
        tilt = Rotation.from_rotvec(np.multiply.outer(self.tilt_rad * np.sin(angle), axis))
        return position, (Rotation.from_rotvec(self.rotvec) * tilt).as_rotvec()

    def twist(self, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        angle, rate = self._angles(time_s)
        velocity = self.radius_m * rate * np.stack([-np.sin(angle), np.cos(angle), np.zeros_like(angle)], axis=-1)
        axis = np.asarray(self.tilt_axis_tcp, float) / np.linalg.norm(self.tilt_axis_tcp)
        # R = R0 Exp(theta a): spatial angular velocity = R0 a theta'
        omega = np.multiply.outer(self.tilt_rad * rate * np.cos(angle), Rotation.from_rotvec(self.rotvec).apply(axis))
        return velocity, omega


class CommandedTwist:
    """The TCP integrates a commanded base-frame twist, held constant between commands (exact for that).

    Mutable and single-threaded: the owner (the rig's plant process) calls :meth:`command` between
    blocks and :meth:`motion` with increasing times. Commands are limited to ``max_speed_m_s`` and
    ``max_angular_speed_rad_s`` (norm), non-finite commands are refused with a ValueError.
    """

    def __init__(
        self,
        surface: HeightField | None,
        position_m: tuple[float, float, float] = (0.45, 0.0, 0.15),
        rotvec: tuple[float, float, float] = TOOL_DOWN_ROTVEC,
        max_speed_m_s: float = 0.25,
        max_angular_speed_rad_s: float = 1.0,
        name: str = "twist",
    ) -> None:
        self.name = name
        self._surface = surface
        self.max_speed_m_s = float(max_speed_m_s)
        self.max_angular_speed_rad_s = float(max_angular_speed_rad_s)
        self._time_s = 0.0
        self._position = np.asarray(position_m, dtype=float).copy()
        self._rotation = Rotation.from_rotvec(rotvec)
        self._velocity = np.zeros(3)
        self._omega = np.zeros(3)

    @property
    def surface(self) -> HeightField | None:
        return self._surface

    def command(self, velocity_m_s: np.ndarray, angular_velocity_rad_s: np.ndarray) -> None:
        v = np.asarray(velocity_m_s, dtype=float).reshape(3)
        w = np.asarray(angular_velocity_rad_s, dtype=float).reshape(3)
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(w))):
            raise ValueError(f"CommandedTwist.command: non-finite twist {v!r}, {w!r}")

        def limited(vector: np.ndarray, limit: float) -> np.ndarray:
            norm = float(np.linalg.norm(vector))
            return vector * (limit / norm) if norm > limit else vector

        self._velocity = limited(v, self.max_speed_m_s)
        self._omega = limited(w, self.max_angular_speed_rad_s)

    def twist(self, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        shape = np.shape(time_s) + (3,)
        return np.broadcast_to(self._velocity, shape).copy(), np.broadcast_to(self._omega, shape).copy()

    def motion(self, time_s: np.ndarray) -> TcpMotion:
        """Advance to each of ``time_s`` (increasing, not before the last call) and return the states."""
        t = np.atleast_1d(np.asarray(time_s, dtype=float))
        if t[0] < self._time_s - 1e-12 or np.any(np.diff(t) < 0):
            raise ValueError("CommandedTwist.motion: times must increase from the last call")
        elapsed = t - self._time_s
        position = self._position + np.outer(elapsed, self._velocity)
        rotation = Rotation.from_rotvec(np.outer(elapsed, self._omega)) * self._rotation  # world-frame twist
        self._time_s, self._position, self._rotation = float(t[-1]), position[-1].copy(), rotation[-1]
        velocity, omega = self.twist(t)
        return TcpMotion(position, rotation.as_rotvec(), velocity, omega)

    def tip_force_nozzle_N(self, time_s: np.ndarray) -> None:
        return None


# --- registry --------------------------------------------------------------------------------------

#: The named slides descend this slowly, so that a daemon started with the simulator (``flexserve demo``)
#: connects and tares while the tool still touches nothing [s].
STARTUP_APPROACH_S = 3.0

#: The membrane as placed for the scenarios: square corner at (0.40, -0.05), centre (0.45, 0.00).
MEMBRANE_CENTRE_M = (0.45, 0.0, 0.0)
PLANE_POINT_M = (0.45, 0.0, 0.0)


def tabulated_membrane(config: MembraneConfig | None = None) -> TabulatedSurface:
    """The paper's membrane at :data:`MEMBRANE_CENTRE_M`, tabulated for per-sample contact."""
    config = config if config is not None else MembraneConfig(origin_m=MEMBRANE_CENTRE_M)
    half = 1.2 * config.scale_xy_m
    x0, y0, _ = config.origin_m
    return TabulatedSurface(MembraneSurface(config), (x0 - half, x0 + half), (y0 - half, y0 + half))


def tilted_plane(tilt_deg: float = 20.0) -> PlaneSurface:
    """Plane through :data:`PLANE_POINT_M` rising towards -x (normal (sin t, 0, cos t))."""
    return PlaneSurface.tilted(tilt_deg, level_direction=(0.0, 1.0, 0.0), point_m=PLANE_POINT_M)


def _plane(**tool: object) -> SurfaceSlide:
    x0, y0, _ = PLANE_POINT_M
    return SurfaceSlide("plane", tilted_plane(), (x0 - 0.03, y0), (x0 + 0.03, y0), approach_s=STARTUP_APPROACH_S, **tool)  # type: ignore[arg-type]


def _membrane(**tool: object) -> SurfaceSlide:
    x0, y0, _ = MEMBRANE_CENTRE_M
    line_y = y0 - 0.025  # 25 mm from the square's edge at y0 - 50 mm: crosses the high arm of the L
    return SurfaceSlide("membrane", tabulated_membrane(), (x0 - 0.055, line_y), (x0 + 0.055, line_y), approach_s=STARTUP_APPROACH_S, **tool)  # type: ignore[arg-type]


def _twist(**tool: object) -> CommandedTwist:
    mount = tool.get("mount", ToolMount())
    beam = tool.get("beam", BeamParameters(n_elements=10))
    x0, y0, _ = MEMBRANE_CENTRE_M
    start_tip = np.array([x0 - 0.055, y0 - 0.025, 0.002])  # 2 mm above the flat base at the path start
    offset = Rotation.from_rotvec(TOOL_DOWN_ROTVEC).apply(rigid_tip_offset_tcp_m(mount, beam))  # type: ignore[arg-type]
    return CommandedTwist(tabulated_membrane(), position_m=tuple(start_tip - offset))


SCENARIOS: dict[str, Callable[..., Scenario]] = {
    "plane": _plane,
    "membrane": _membrane,
    "sinusoid": lambda **tool: HeldTipForce(),
    "free": lambda **tool: FreeMotion(),
    "twist": _twist,
}


def make_scenario(
    name: str,
    mount: ToolMount | None = None,
    beam: BeamParameters | None = None,
    contact: ContactParameters | None = None,
) -> Scenario:
    """Scenario by registry name; the slides size their pressing depth for this tool and contact."""
    if name not in SCENARIOS:
        raise ValueError(f"scenario {name!r}: unknown, choose one of {sorted(SCENARIOS)}")
    tool = {key: value for key, value in (("mount", mount), ("beam", beam), ("contact", contact)) if value is not None}
    return SCENARIOS[name](**tool)
