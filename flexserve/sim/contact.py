"""Tip–surface contact for the plant: stiff penalty normal force, regularised Coulomb friction, lift-off.

A pure function of the tip's position and velocity in the world frame and a height-field surface
(:class:`flexserve.estimation.surfaces.Surface`, or anything with ``height(x, y)`` and ``normal(x, y)``):

    delta = (h(x, y) - z) n_z                         penetration along the normal (first order)
    f_n   = max(0, k delta + c d(delta)/dt),  d(delta)/dt = -n . v     (zero when delta <= 0: lift-off)
    v_t   = v - (n . v) n
    f_t   = -mu f_n tanh(|v_t| / v_s) v_t / |v_t|     (regularised Coulomb, |f_t| <= mu f_n)
    F     = f_n n + f_t                               force of the surface on the tip [N]

The Jacobians dF/dr and dF/dv (surface curvature neglected) are returned too, so that the plant can
treat the stiff contact implicitly (friction below the slip speed is a damper of mu f_n / v_s,
hundreds of N s/m, far too stiff for an explicit step at the sensor rate).

:class:`TabulatedSurface` is a bicubic-spline stand-in for a surface that is expensive to evaluate
per sample (the membrane's Bessel sum costs ~60 µs a point); the plant's truth then refers to it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.interpolate import RectBivariateSpline


class HeightField(Protocol):
    """What the contact needs of a surface: world height z(x, y) [m] and its upward unit normal."""

    def height(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray: ...

    def normal(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class ContactParameters:
    """Penalty contact settings.

    stiffness_N_m: normal penalty stiffness k (2e4 N/m: 0.1 mm penetration at 2 N).
    damping_Ns_m: normal damping c (a little: damping ratio ~0.2 against the tip's modal mass).
    friction_coefficient: Coulomb mu.
    slip_speed_m_s: regularisation speed v_s of tanh(|v_t| / v_s).
    """

    stiffness_N_m: float = 2.0e4
    damping_Ns_m: float = 5.0
    friction_coefficient: float = 0.3
    slip_speed_m_s: float = 1.0e-3

    def __post_init__(self) -> None:
        for name in ("stiffness_N_m", "slip_speed_m_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"ContactParameters.{name} = {value!r}: must be finite and > 0")
        for name in ("damping_Ns_m", "friction_coefficient"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"ContactParameters.{name} = {value!r}: must be finite and >= 0")


@dataclass(frozen=True)
class ContactState:
    """Contact at one tip state (world frame).

    force_world_N (3,): force of the surface on the tip. penetration_m: delta (< 0 above the surface).
    in_contact: the normal force is positive. normal_world (3,): true upward unit normal under the tip.
    point_world_m (3,): contact point on the surface, tip + delta n (first order).
    d_force_d_position / d_force_d_velocity (3, 3): dF/dr [N/m] and dF/dv [N s/m].
    """

    force_world_N: np.ndarray
    penetration_m: float
    in_contact: bool
    normal_world: np.ndarray
    point_world_m: np.ndarray
    d_force_d_position: np.ndarray
    d_force_d_velocity: np.ndarray


_NO_JACOBIAN = np.zeros((3, 3))
_NO_JACOBIAN.flags.writeable = False
_EYE3 = np.eye(3)


def contact_force(
    tip_position_m: np.ndarray,
    tip_velocity_m_s: np.ndarray,
    surface: HeightField,
    params: ContactParameters = ContactParameters(),
) -> ContactState:
    """Force of ``surface`` on a tip at ``tip_position_m`` (3,) moving at ``tip_velocity_m_s`` (3,), world.

    Scalar arithmetic on purpose: the plant calls this once or twice per sensor sample, where numpy's
    per-call overhead on 3-vectors would dominate.
    """
    x, y, z = np.asarray(tip_position_m, dtype=float).tolist()
    vx, vy, vz = np.asarray(tip_velocity_m_s, dtype=float).tolist()
    n = np.asarray(surface.normal(x, y), dtype=float).reshape(3)
    nx, ny, nz = n.tolist()
    delta = (float(surface.height(x, y)) - z) * nz
    point = np.array([x + delta * nx, y + delta * ny, z + delta * nz])
    normal_speed = nx * vx + ny * vy + nz * vz
    f_normal = params.stiffness_N_m * delta - params.damping_Ns_m * normal_speed
    if not (delta > 0.0 and f_normal > 0.0):  # lift-off: no force, no stiffness
        return ContactState(np.zeros(3), delta, False, n, point, _NO_JACOBIAN, _NO_JACOBIAN)

    v_t = np.array([vx - normal_speed * nx, vy - normal_speed * ny, vz - normal_speed * nz])
    slip = math.sqrt(float(v_t @ v_t))  # |v_t|
    v_s = params.slip_speed_m_s
    ratio = slip / v_s
    if ratio < 1e-4:  # series of phi = tanh(s/v_s)/s and phi'(s)/s at s = 0
        phi, dphi_over_s = (1.0 - ratio**2 / 3.0) / v_s, -2.0 / (3.0 * v_s**3)
    else:
        tanh = math.tanh(ratio)
        phi = tanh / slip
        dphi_over_s = (ratio * (1.0 - tanh * tanh) - tanh) / (ratio**3 * v_s**3)  # sech^2 = 1 - tanh^2
    mu = params.friction_coefficient
    force = f_normal * n - mu * f_normal * phi * v_t

    # Jacobians, curvature dn/dr neglected: d f_n/dr = -k n, d f_n/dv = -c n; dF/d f_n = n - mu phi v_t
    lever = n - mu * phi * v_t
    lever_n = lever[:, None] * n
    friction_rate = phi * (_EYE3 - n[:, None] * n) + dphi_over_s * (v_t[:, None] * v_t)
    d_force_d_velocity = -params.damping_Ns_m * lever_n - mu * f_normal * friction_rate
    d_force_d_position = -params.stiffness_N_m * lever_n
    return ContactState(force, delta, True, n, point, d_force_d_position, d_force_d_velocity)


class TabulatedSurface:
    """Bicubic spline of another surface's height on a regular grid (fast per-point evaluation).

    The normal comes from the spline's own gradient, so force and normal stay consistent. Outside
    the grid the spline is not extrapolated: the surface's own values are used there (rarely hit).
    """

    def __init__(self, surface: HeightField, x_range_m: tuple[float, float], y_range_m: tuple[float, float], spacing_m: float = 5e-4):
        if not (spacing_m > 0 and x_range_m[1] > x_range_m[0] and y_range_m[1] > y_range_m[0]):
            raise ValueError("TabulatedSurface: need spacing_m > 0 and increasing x_range_m, y_range_m")
        self.source = surface
        nx = int(np.ceil((x_range_m[1] - x_range_m[0]) / spacing_m)) + 1
        ny = int(np.ceil((y_range_m[1] - y_range_m[0]) / spacing_m)) + 1
        self._x = np.linspace(*x_range_m, nx)
        self._y = np.linspace(*y_range_m, ny)
        grid_x, grid_y = np.meshgrid(self._x, self._y, indexing="ij")
        heights = np.asarray(surface.height(grid_x, grid_y), dtype=float)
        self._bounds = (float(self._x[0]), float(self._x[-1]), float(self._y[0]), float(self._y[-1]))
        self._spline = RectBivariateSpline(self._x, self._y, heights, kx=3, ky=3)
        # derivative splines built once: evaluating with dx/dy re-derives the spline on every call
        self._slope_x = self._spline.partial_derivative(1, 0)
        self._slope_y = self._spline.partial_derivative(0, 1)

    def _inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (x >= self._bounds[0]) & (x <= self._bounds[1]) & (y >= self._bounds[2]) & (y <= self._bounds[3])

    def _scalar_inside(self, x_m: object, y_m: object) -> bool:
        """A single point (Python floats) on the grid: the per-sample fast path."""
        x0, x1, y0, y1 = self._bounds
        return isinstance(x_m, float) and isinstance(y_m, float) and x0 <= x_m <= x1 and y0 <= y_m <= y1

    def height(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        if self._scalar_inside(x_m, y_m):
            return self._spline(x_m, y_m, grid=False)
        x, y = np.broadcast_arrays(np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float))
        return np.where(self._inside(x, y), self._spline(x, y, grid=False), self.source.height(x, y))

    def normal(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        if self._scalar_inside(x_m, y_m):
            gx, gy = float(self._slope_x(x_m, y_m, grid=False)), float(self._slope_y(x_m, y_m, grid=False))
            return np.array([-gx, -gy, 1.0]) / math.sqrt(gx * gx + gy * gy + 1.0)
        x, y = np.broadcast_arrays(np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float))
        dz_dx, dz_dy = self._slope_x(x, y, grid=False), self._slope_y(x, y, grid=False)
        normal = np.stack([-dz_dx, -dz_dy, np.ones_like(dz_dx)], axis=-1)
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        return np.where(self._inside(x, y)[..., None], normal, self.source.normal(x, y))

    def height_above(self, points_m: np.ndarray) -> np.ndarray:
        points_m = np.asarray(points_m, dtype=float)
        return points_m[..., 2] - self.height(points_m[..., 0], points_m[..., 1])
