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
    slip_speed_m_s: regularisation speed v_s of tanh(|v_t| / v_s): 3 mm/s, a quarter of the
    slides' 12 mm/s, where the friction is 99.9 % of mu f_n. Slower regularisation only makes the
    stick-slip transitions stiffer for the plant's implicit solve (at 1 mm/s they took it up to
    ~50 Newton evaluations per block), not the sliding more Coulomb-like.
    """

    stiffness_N_m: float = 2.0e4
    damping_Ns_m: float = 5.0
    friction_coefficient: float = 0.3
    slip_speed_m_s: float = 3.0e-3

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
    """Contact at tip states of leading shape S (world frame).

    force_world_N (S, 3): force of the surface on the tip. penetration_m (S): delta (< 0 above the
    surface). in_contact (S): the normal force is positive. normal_world (S, 3): true upward unit
    normal under the tip. point_world_m (S, 3): contact point on the surface, tip + delta n (first
    order). jacobian (S, 3, 6): [dF/dr | dF/dv] [N/m, N s/m], one array so that the plant turns
    both into its own frame with one product; :attr:`d_force_d_position` and
    :attr:`d_force_d_velocity` are its halves.
    """

    force_world_N: np.ndarray
    penetration_m: np.ndarray
    in_contact: np.ndarray
    normal_world: np.ndarray
    point_world_m: np.ndarray
    jacobian: np.ndarray

    @property
    def d_force_d_position(self) -> np.ndarray:
        """dF/dr (S, 3, 3) [N/m]."""
        return self.jacobian[..., :3]

    @property
    def d_force_d_velocity(self) -> np.ndarray:
        """dF/dv (S, 3, 3) [N s/m]."""
        return self.jacobian[..., 3:]


_EYE3 = np.eye(3)


def contact_force(
    tip_position_m: np.ndarray,
    tip_velocity_m_s: np.ndarray,
    surface: HeightField,
    params: ContactParameters = ContactParameters(),
) -> ContactState:
    """Force of ``surface`` on tips at ``tip_position_m`` moving at ``tip_velocity_m_s`` ((..., 3), world).

    The tips are evaluated as one flat batch (the plant's hot path: one call per Newton step of a
    block), the surface's height and normal in one pass where it can (:class:`TabulatedSurface`).
    """
    r_in = np.asarray(tip_position_m, dtype=float)
    shape = r_in.shape[:-1]
    r = r_in.reshape(-1, 3)
    v = np.asarray(tip_velocity_m_s, dtype=float).reshape(-1, 3)
    height, n = height_and_normal(surface, r[:, :2])
    delta = (height - r[:, 2]) * n[:, 2]
    normal_speed = np.einsum("ij,ij->i", n, v)
    f_normal = params.stiffness_N_m * delta - params.damping_Ns_m * normal_speed
    active = (delta > 0.0) & (f_normal > 0.0)  # otherwise lift-off: no force, no stiffness
    f_normal = np.where(active, f_normal, 0.0)

    v_t = v - normal_speed[:, None] * n
    slip = np.sqrt(np.einsum("ij,ij->i", v_t, v_t))
    v_s = params.slip_speed_m_s
    ratio = slip / v_s
    small = ratio < 1e-4
    any_small = bool(small.any())  # at rest: the series below; while sliding, the closed forms alone
    safe = np.where(small, 1.0, ratio) if any_small else ratio
    tanh = np.tanh(safe)
    # phi(s) = tanh(s / v_s) / s and phi'(s) / s, by their series near s = 0; sech^2 = 1 - tanh^2
    phi = tanh / safe
    dphi_over_s = (safe * (1.0 - tanh * tanh) - tanh) / safe**3
    if any_small:
        phi = np.where(small, 1.0 - ratio**2 / 3.0, phi)
        dphi_over_s = np.where(small, -2.0 / 3.0, dphi_over_s)
    phi /= v_s
    dphi_over_s /= v_s**3
    mu = params.friction_coefficient
    lever = n - (mu * phi)[:, None] * v_t  # dF / d f_n
    force = f_normal[:, None] * lever

    # [dF/dr | dF/dv], surface curvature dn/dr neglected: d f_n/dr = -k n and d f_n/dv = -c n while
    # active; the friction's own rate mu f_n (phi (I - n n^T) + phi'/s v_t v_t^T) is zero off contact
    off = np.where(active, -1.0, 0.0)
    gains = np.concatenate([params.stiffness_N_m * n, params.damping_Ns_m * n], axis=1)
    jacobian = (off[:, None] * lever)[:, :, None] * gains[:, None, :]
    friction = mu * f_normal
    jacobian[:, :, 3:] -= (friction * phi)[:, None, None] * (_EYE3 - n[:, :, None] * n[:, None, :]) + (
        friction * dphi_over_s
    )[:, None, None] * (v_t[:, :, None] * v_t[:, None, :])
    return ContactState(
        force.reshape(shape + (3,)),
        delta.reshape(shape),
        active.reshape(shape),
        n.reshape(shape + (3,)),
        (r + delta[:, None] * n).reshape(shape + (3,)),
        jacobian.reshape(shape + (3, 6)),
    )


def height_and_normal(surface: HeightField, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Height (n,) [m] and upward unit normal (n, 3) of ``surface`` at the points xy_m (n, 2):
    in one pass for a :class:`TabulatedSurface`, else from ``height`` and ``normal``."""
    if isinstance(surface, TabulatedSurface):
        return surface.height_and_normal(xy_m)
    x, y = xy_m[:, 0], xy_m[:, 1]
    height = np.asarray(surface.height(x, y), dtype=float).reshape(x.shape)
    return height, np.asarray(surface.normal(x, y), dtype=float).reshape(x.shape + (3,))


class _UniformBicubic:
    """Height and gradient of an interpolating bicubic spline where its knots are uniform, in numpy.

    FITPACK's per-call overhead is larger than the arithmetic for a block of points, and it needs
    one call for the height and one for each slope. Inside the knots' uniform part (all but three
    grid cells at each edge), each of the spline's B-splines is the uniform cubic one, so on the
    cell with local coordinate u in [0, 1) the four that are non-zero are
    [1, u, u^2, u^3] @ ``BASIS`` (and their derivatives [0, 1, 2u, 3u^2] @ ``BASIS`` / h):
    the height is sum_ab c[i + a, j + b] Bx_a(u) By_b(v) over the cell's 4 x 4 coefficients, the
    slopes the same with one factor differentiated. :meth:`evaluate` returns None when a point lies
    outside that part (the caller then asks FITPACK).
    """

    #: Uniform cubic B-spline pieces, rows: powers u^0..u^3, columns: the four B-splines on a cell.
    BASIS = np.array([[1.0, 4.0, 1.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]]) / 6.0
    _POWERS = np.arange(4.0)

    def __init__(self, spline: RectBivariateSpline) -> None:
        knots = spline.get_knots()
        if spline.degrees != (3, 3):
            raise ValueError("_UniformBicubic: needs a bicubic spline")
        self._origin = np.empty(2)
        self._spacing = np.empty(2)
        self._last_cell = np.empty(2)
        for axis, t in enumerate(knots):
            # not-a-knot: t[4:-4] are the grid points but the second and the second-last; cells whose
            # four B-splines all lie on them are k = 3 .. len(t) - 13 counted from t[4]
            uniform = t[4:-4]
            spacing = (uniform[-1] - uniform[0]) / (len(uniform) - 1)
            if len(uniform) < 17 or not np.allclose(np.diff(uniform), spacing, rtol=1e-6, atol=0.0):
                raise ValueError("_UniformBicubic: the spline's interior knots are not uniform")
            self._origin[axis], self._spacing[axis], self._last_cell[axis] = uniform[0], spacing, len(t) - 13
        columns = len(knots[1]) - 4
        self._coefficients = spline.get_coeffs()  # row-major (x, y)
        self._columns = columns
        self._cell_offsets = (np.arange(4)[:, None] * columns + np.arange(4)[None, :]).ravel()
        derivative = np.zeros((4, 4))
        derivative[:3] = self.BASIS[1:] * np.arange(1.0, 4.0)[:, None]  # d/du of the power basis
        self._basis = np.concatenate([self.BASIS, derivative], axis=1)  # (4, 8): values | d/du

    def evaluate(self, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(height (n,) [m], gradient (n, 2) (dz/dx, dz/dy)) at points xy_m (n, 2), or None if one
        lies outside the uniform part."""
        n = xy_m.shape[0]
        scaled = (xy_m - self._origin) / self._spacing  # (n, 2) in cells from t[4]
        cell = np.floor(scaled)
        if cell.min() < 3.0 or (cell - self._last_cell).max() > 0.0:
            return None
        basis = ((scaled - cell)[:, :, None] ** self._POWERS) @ self._basis  # (n, 2, 8): B(u) | dB/du per axis
        index = cell.astype(np.intp) + 1  # the cell's first B-spline: cell k (from t[4]) is knot interval 4 + k
        first = index[:, 0] * self._columns + index[:, 1]
        coefficients = self._coefficients[first[:, None] + self._cell_offsets].reshape(n, 4, 4)
        bx, by = basis[:, 0].reshape(n, 2, 4), basis[:, 1].reshape(n, 2, 4)
        product = bx @ coefficients @ by.transpose(0, 2, 1)  # (n, 2, 2): [[z, z_v], [z_u, z_uv]]
        return product[:, 0, 0], product[:, (1, 0), (0, 1)] / self._spacing


class TabulatedSurface:
    """Bicubic spline of another surface's height on a regular grid (fast per-point evaluation).

    The normal comes from the spline's own gradient, so force and normal stay consistent. Outside
    the grid the spline is not extrapolated: the surface's own values are used there (rarely hit).
    :meth:`height_and_normal` evaluates both for a batch of points at once (the contact's path).
    """

    def __init__(
        self,
        surface: HeightField,
        x_range_m: tuple[float, float],
        y_range_m: tuple[float, float],
        spacing_m: float = 5e-4,
    ):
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
        self._uniform = _UniformBicubic(self._spline) if min(nx, ny) >= 17 else None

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
        inside = self._inside(x, y)
        height = self._spline(x, y, grid=False)
        if not np.all(inside):
            height[~inside] = self.source.height(x[~inside], y[~inside])
        return height

    def normal(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        if self._scalar_inside(x_m, y_m):
            gx, gy = float(self._slope_x(x_m, y_m, grid=False)), float(self._slope_y(x_m, y_m, grid=False))
            return np.array([-gx, -gy, 1.0]) / math.sqrt(gx * gx + gy * gy + 1.0)
        x, y = np.broadcast_arrays(np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float))
        dz_dx, dz_dy = self._slope_x(x, y, grid=False), self._slope_y(x, y, grid=False)
        normal = np.stack([-dz_dx, -dz_dy, np.ones_like(dz_dx)], axis=-1)
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        inside = self._inside(x, y)
        if not np.all(inside):
            normal[~inside] = self.source.normal(x[~inside], y[~inside])
        return normal

    def height_and_normal(self, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Height (n,) [m] and upward unit normal (n, 3) at points xy_m (n, 2), in one pass where it can."""
        fast = None if self._uniform is None else self._uniform.evaluate(xy_m)
        if fast is None:  # near or beyond the grid's edges
            x, y = xy_m[:, 0], xy_m[:, 1]
            return self.height(x, y), self.normal(x, y)
        height, gradient = fast
        normal = np.empty((len(height), 3))
        np.negative(gradient, out=normal[:, :2])
        normal[:, 2] = 1.0
        normal /= np.sqrt(np.einsum("ij,ij->i", normal, normal))[:, None]
        return height, normal

    def height_above(self, points_m: np.ndarray) -> np.ndarray:
        points_m = np.asarray(points_m, dtype=float)
        return points_m[..., 2] - self.height(points_m[..., 0], points_m[..., 1])

