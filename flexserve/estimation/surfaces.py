"""Reference surfaces for evaluating the contact-point and surface-normal estimators.

Two surfaces share one interface (:class:`Surface`): a height field z(x, y) in the world frame with
its analytic upward unit normal, in metres.

* :class:`PlaneSurface` -- a plane through a point with a given normal (e.g. 20 deg tilted).
* :class:`MembraneSurface` -- the paper's 3D-printed test part, the first eigenmode of the
  L-shaped membrane (MATLAB's ``membrane(1, ...)``), re-derived from the maths with the method of
  particular solutions (Fox, Henrici & Moler 1967; Betcke & Trefethen 2005):
  u = sum_j c_j J_{alpha_j}(sqrt(lambda) r) sin(alpha_j theta) about the re-entrant corner.

Also the angular-error metric used in the paper's Fig. 9 (:func:`angle_between_deg`,
:func:`angular_error_stats`).

Membrane variant (documented choice): the coefficients come from ``n_terms`` = 15 particular
solutions collocated on 3 * 30 boundary points, and *all* of them are evaluated (MATLAB's np = n).
That is the true eigenfunction: its outer edges are 0 to ~1e-9, so the printed part meets its flat
base without a step, and the refined eigenvalue matches the published 9.6397238445 to ~2e-9. The
MATLAB default ``membrane(1)`` evaluates only the first np = 2 terms of a 9-term fit; it is not an
eigenfunction and its outer edges dip to -0.334 of the peak. It stays available with
``MembraneConfig(n_boundary=15, n_terms=9, n_eval_terms=2)`` in case the printed part turns out to
be that shape.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.optimize import brentq, minimize_scalar
from scipy.special import jv, jvp

__all__ = [
    "MEMBRANE_EIGENVALUE_TABLE",
    "AngularErrorStats",
    "MembraneConfig",
    "MembraneSurface",
    "PlaneSurface",
    "Surface",
    "angle_between_deg",
    "angular_error_stats",
]

#: Published first Dirichlet eigenvalue of the L-shaped membrane on [-1, 1]^2 minus a quadrant
#: (MATLAB's membrane table); the starting point of the numerical refinement.
MEMBRANE_EIGENVALUE_TABLE = 9.6397238445


class Surface(Protocol):
    """A height field z(x, y) in the world frame, SI units, with its upward unit normal."""

    def height(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """World z [m] of the surface above (x, y) [m]; broadcasts like numpy."""
        ...

    def normal(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """Upward unit normal at (x, y), shape broadcast(x, y).shape + (3,)."""
        ...

    def height_above(self, points_m: np.ndarray) -> np.ndarray:
        """Signed distance along world z of points (..., 3) above the surface [m] (< 0: inside)."""
        ...


def _unit(vector: np.ndarray, name: str) -> np.ndarray:
    vector = np.asarray(vector, dtype=float)
    norm = np.linalg.norm(vector)
    if vector.shape != (3,) or not np.isfinite(norm) or norm == 0.0:
        raise ValueError(f"{name} must be a finite non-zero 3-vector, got {vector!r}")
    return vector / norm


def _normal_from_gradient(dz_dx: np.ndarray, dz_dy: np.ndarray) -> np.ndarray:
    """Upward unit normal (-z_x, -z_y, 1) / |.| of a height field."""
    scale = 1.0 / np.sqrt(1.0 + dz_dx * dz_dx + dz_dy * dz_dy)
    normal = np.empty((*np.shape(dz_dx), 3))  # filled by column: np.stack and norm cost more on a few points
    np.multiply(dz_dx, -scale, out=normal[..., 0])
    np.multiply(dz_dy, -scale, out=normal[..., 1])
    normal[..., 2] = scale
    return normal


class PlaneSurface:
    """The plane through ``point_m`` with upward normal ``normal`` (world frame)."""

    def __init__(self, point_m: np.ndarray = (0.0, 0.0, 0.0), normal: np.ndarray = (0.0, 0.0, 1.0)):
        self.point_m = np.array(point_m, dtype=float)
        if self.point_m.shape != (3,) or not np.all(np.isfinite(self.point_m)):
            raise ValueError(f"point_m must be a finite 3-vector, got {point_m!r}")
        self.unit_normal = _unit(normal, "normal")
        if self.unit_normal[2] <= 1e-9:
            raise ValueError(f"normal must point upwards (n_z > 0) for a height field, got {normal!r}")
        self.point_m.flags.writeable = False
        self.unit_normal.flags.writeable = False

    @classmethod
    def tilted(
        cls, tilt_deg: float, level_direction: np.ndarray = (1.0, 0.0, 0.0), point_m: np.ndarray = (0.0, 0.0, 0.0)
    ) -> PlaneSurface:
        """Horizontal plane tilted by ``tilt_deg`` about the horizontal ``level_direction``.

        The level line (a horizontal line in the plane) keeps the direction ``level_direction``;
        the normal is +z rotated by the tilt about it (right hand).
        """
        axis = _unit(level_direction, "level_direction")
        if abs(axis[2]) > 1e-12:
            raise ValueError(f"level_direction must be horizontal, got {level_direction!r}")
        tilt = np.deg2rad(tilt_deg)
        normal = np.cos(tilt) * np.array([0.0, 0.0, 1.0]) + np.sin(tilt) * np.cross(axis, [0.0, 0.0, 1.0])
        return cls(point_m=point_m, normal=normal)

    def height(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        nx, ny, nz = self.unit_normal
        x0, y0, z0 = self.point_m
        return z0 - (nx * (np.asarray(x_m, dtype=float) - x0) + ny * (np.asarray(y_m, dtype=float) - y0)) / nz

    def normal(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        shape = np.broadcast_shapes(np.shape(x_m), np.shape(y_m))
        return np.broadcast_to(self.unit_normal, shape + (3,)).copy()

    def height_above(self, points_m: np.ndarray) -> np.ndarray:
        points_m = np.asarray(points_m, dtype=float)
        return points_m[..., 2] - self.height(points_m[..., 0], points_m[..., 1])


@dataclass(frozen=True)
class MembraneConfig:
    """Shape and placement of the L-shaped membrane (MATLAB ``membrane(1, m, n, np)``).

    n_boundary: m; 3 m collocation points on the outer edges of half the boundary.
    n_terms: n; particular solutions fitted (orders 2/3 * {1, 5, 7, 11, ...}, symmetry class 1).
    n_eval_terms: np; terms evaluated (None = all n_terms, the eigenfunction; 2 = MATLAB default).
    scale_xy_m: metres per unit coordinate, i.e. half the side of the square (0.05 -> 100 x 100 mm).
    scale_z_m: height of the peak [m] (the unit shape is normalised to max = 1).
    origin_m: world position of the unit-coordinate origin (the re-entrant corner, the centre of
        the square; the cut-out quadrant is x < 0, y > 0 relative to it).
    """

    n_boundary: int = 30
    n_terms: int = 15
    n_eval_terms: int | None = None
    scale_xy_m: float = 0.05
    scale_z_m: float = 0.02
    origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if not isinstance(self.n_boundary, int) or self.n_boundary < 2:
            raise ValueError(f"MembraneConfig.n_boundary must be an int >= 2, got {self.n_boundary!r}")
        if not isinstance(self.n_terms, int) or not 1 <= self.n_terms <= 3 * self.n_boundary:
            raise ValueError(f"MembraneConfig.n_terms must be an int in [1, 3 n_boundary], got {self.n_terms!r}")
        if self.n_eval_terms is not None and (
            not isinstance(self.n_eval_terms, int) or not 1 <= self.n_eval_terms <= self.n_terms
        ):
            raise ValueError(
                f"MembraneConfig.n_eval_terms must be None or an int in [1, n_terms], got {self.n_eval_terms!r}"
            )
        for name in ("scale_xy_m", "scale_z_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0.0:
                raise ValueError(f"MembraneConfig.{name} must be finite and > 0, got {value!r}")
        if len(self.origin_m) != 3 or not np.all(np.isfinite(self.origin_m)):
            raise ValueError(f"MembraneConfig.origin_m must be a finite 3-tuple, got {self.origin_m!r}")


def _class1_orders(n_terms: int) -> np.ndarray:
    """Fractional Bessel orders alpha_j = 2/3 * (odd integers not divisible by 3)."""
    odd = [k for k in range(1, 6 * n_terms + 1, 2) if k % 3 != 0]
    return 2.0 * np.asarray(odd[:n_terms], dtype=float) / 3.0


class MembraneSurface:
    """First eigenmode of the L-shaped membrane as a world-frame height field (see module docstring).

    Unit coordinates (u, v) = ((x, y) - origin_xy) / scale_xy_m cover [-1, 1]^2; the membrane lives
    on the square minus the quadrant u < 0, v > 0, with the re-entrant corner at (0, 0) and its peak
    on the anti-diagonal near (0.33, -0.33). Outside the L (the cut-out quadrant and beyond the
    square) the surface is the flat base z = origin_z with normal +z. At the re-entrant corner the
    gradient is infinite (u ~ r^(2/3)); the normal there is NaN -- mask a radius around it in error
    metrics (:meth:`away_from_corner`).
    """

    def __init__(self, config: MembraneConfig = MembraneConfig()):
        self.config = config
        self.orders = _class1_orders(config.n_terms)
        self._bessel_orders = self.orders[None, :] + np.array([-1.0, 0.0, 1.0])[:, None]  # (3, n_terms): a - 1, a, a + 1
        self.eigenvalue = self._refine_eigenvalue(MEMBRANE_EIGENVALUE_TABLE)
        self._wavenumber = np.sqrt(self.eigenvalue)
        coefficients = self._null_vector(self.eigenvalue)
        n_eval = config.n_terms if config.n_eval_terms is None else config.n_eval_terms
        coefficients[n_eval:] = 0.0
        self._coefficients = coefficients
        self._peak_radius = self._find_peak_radius()
        self._coefficients = coefficients / self._series(np.array([self._peak_radius]), np.array([0.75 * np.pi]))[0]

    @property
    def coefficients(self) -> np.ndarray:
        """c_j of the evaluated sum, scaled so that the peak is 1 (copy)."""
        return self._coefficients.copy()

    @property
    def peak_unit(self) -> tuple[float, float]:
        """Unit coordinates of the peak (it lies on the symmetry axis, the anti-diagonal)."""
        t = self._peak_radius / np.sqrt(2.0)
        return float(t), float(-t)

    # -- the particular-solution fit ------------------------------------------------------------

    def _collocation(self, eigenvalue: float) -> tuple[np.ndarray, np.ndarray]:
        """Basis on the outer edges of half the boundary, theta in (0, 3 pi/4], and its d/d lambda."""
        m = self.config.n_boundary
        theta = 0.75 * np.pi * np.arange(1, 3 * m + 1) / (3 * m)
        radius = np.where(theta <= 0.25 * np.pi, 1.0 / np.cos(theta), 1.0 / np.sin(theta))[:, None]
        wavenumber = np.sqrt(eigenvalue)
        angular = np.sin(self.orders[None, :] * theta[:, None])
        basis = jv(self.orders, wavenumber * radius) * angular
        d_basis = jvp(self.orders, wavenumber * radius) * radius / (2.0 * wavenumber) * angular
        return basis, d_basis

    def _refine_eigenvalue(self, guess: float) -> float:
        """lambda where the (column-scaled) collocation matrix is closest to rank deficient.

        The smallest singular value sigma(lambda) has a sharp minimum at the eigenvalue; we find the
        root of d sigma / d lambda = u^T (dA/d lambda) v (singular vectors u, v) by Brent's method,
        which locates it to machine precision, unlike minimising sigma itself (sqrt(eps) limit).
        """
        column_scale = np.linalg.norm(self._collocation(guess)[0], axis=0)

        def d_sigma_min(eigenvalue: float) -> float:
            basis, d_basis = self._collocation(eigenvalue)
            left, _, right_t = np.linalg.svd(basis / column_scale)
            return float(left[:, -1] @ (d_basis / column_scale) @ right_t[-1])

        low, high = guess * (1.0 - 1e-5), guess * (1.0 + 1e-5)
        if d_sigma_min(low) * d_sigma_min(high) > 0.0:
            raise ValueError(
                "MembraneConfig: no eigenvalue near the table value for this (n_boundary, n_terms); "
                "the collocation is ill-conditioned, use more boundary points per term"
            )
        return float(brentq(d_sigma_min, low, high, xtol=1e-15, rtol=1e-15))

    def _null_vector(self, eigenvalue: float) -> np.ndarray:
        """Coefficients c: right singular vector of the smallest singular value, c_1 > 0."""
        basis, _ = self._collocation(eigenvalue)
        column_scale = np.linalg.norm(basis, axis=0)
        coefficients = np.linalg.svd(basis / column_scale)[2][-1] / column_scale
        return coefficients / coefficients[0]

    def _find_peak_radius(self) -> float:
        diagonal = 0.75 * np.pi
        result = minimize_scalar(
            lambda r: -self._series(np.array([r]), np.array([diagonal]))[0],
            bounds=(1e-3, np.sqrt(2.0)),
            method="bounded",
            options={"xatol": 1e-12},
        )
        return float(result.x)

    # -- evaluation -------------------------------------------------------------------------------

    def _series(self, radius: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """u(r, theta) = sum_j c_j J_alpha_j(k r) sin(alpha_j theta), r and theta 1-D."""
        return (jv(self.orders, self._wavenumber * radius[:, None]) * np.sin(self.orders * theta[:, None])) @ (
            self._coefficients
        )

    def _unit_coordinates(self, x_m: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x_m, y_m = np.broadcast_arrays(np.asarray(x_m, dtype=float), np.asarray(y_m, dtype=float))
        origin_x, origin_y, _ = self.config.origin_m
        scale = self.config.scale_xy_m
        return (x_m - origin_x) / scale, (y_m - origin_y) / scale

    @staticmethod
    def _inside_unit(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return (np.abs(u) <= 1.0) & (np.abs(v) <= 1.0) & ~((u < 0.0) & (v > 0.0))

    def _polar(self, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Polar coordinates about the corner; theta = 0 and 3 pi/2 are the two cut edges.

        The solution frame is the unit frame turned by pi: (x', y') = (-u, -v), so the cut-out
        quadrant x' > 0, y' < 0 is theta in (3 pi/2, 2 pi).
        """
        radius = np.hypot(u, v)
        theta = np.mod(np.arctan2(-v, -u), 2.0 * np.pi)
        return radius, theta

    def contains(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        """True where (x, y) lies on the L-shaped membrane (closed set)."""
        return self._inside_unit(*self._unit_coordinates(x_m, y_m))

    def away_from_corner(self, x_m: np.ndarray, y_m: np.ndarray, radius_m: float) -> np.ndarray:
        """True farther than ``radius_m`` from the re-entrant corner (|grad u| ~ r^(-1/3) there)."""
        u, v = self._unit_coordinates(x_m, y_m)
        return np.hypot(u, v) * self.config.scale_xy_m > radius_m

    def unit_height(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The normalised shape L(u, v) (peak 1) in unit coordinates; 0 outside the L."""
        u, v = np.broadcast_arrays(np.asarray(u, dtype=float), np.asarray(v, dtype=float))
        inside = self._inside_unit(u, v)
        shape = np.zeros(u.shape)
        radius, theta = self._polar(u[inside], v[inside])
        shape[inside] = self._series(radius, theta)
        return shape

    def height(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        return self.config.origin_m[2] + self.config.scale_z_m * self.unit_height(*self._unit_coordinates(x_m, y_m))

    def gradient(self, x_m: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) from the analytic derivative of the Bessel sum; 0 outside, NaN at the corner.

        d/dr J_a(k r) = k J_a'(k r); the polar gradient (u_r, u_theta / r) is turned into the
        solution frame by theta and into unit coordinates by the pi turn (a sign flip).
        """
        u, v = self._unit_coordinates(x_m, y_m)
        inside = self._inside_unit(u, v)
        radius, theta = self._polar(u[inside], v[inside])
        kr = self._wavenumber * radius[:, None]
        alpha_theta = self.orders * theta[:, None]
        # J_a' = (J_(a-1) - J_(a+1)) / 2 and J_a itself: one Bessel evaluation for all three orders
        bessel = jv(self._bessel_orders, kr[:, None, :])
        du_dr = (self._wavenumber * 0.5 * (bessel[:, 0] - bessel[:, 2]) * np.sin(alpha_theta)) @ self._coefficients
        with np.errstate(divide="ignore", invalid="ignore"):
            du_dtheta_over_r = (bessel[:, 1] * self.orders * np.cos(alpha_theta)) @ self._coefficients / radius
        cos_t, sin_t = np.cos(theta), np.sin(theta)
        d_dx_solution = cos_t * du_dr - sin_t * du_dtheta_over_r
        d_dy_solution = sin_t * du_dr + cos_t * du_dtheta_over_r
        slope = self.config.scale_z_m / self.config.scale_xy_m
        dz_dx, dz_dy = np.zeros(u.shape), np.zeros(u.shape)
        dz_dx[inside] = -slope * d_dx_solution
        dz_dy[inside] = -slope * d_dy_solution
        return dz_dx, dz_dy

    def normal(self, x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
        return _normal_from_gradient(*self.gradient(x_m, y_m))

    def height_above(self, points_m: np.ndarray) -> np.ndarray:
        points_m = np.asarray(points_m, dtype=float)
        return points_m[..., 2] - self.height(points_m[..., 0], points_m[..., 1])


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between vectors along the last axis [deg], atan2(|a x b|, a . b).

    Accurate near 0 and 180 deg (where arccos of a dot product loses half the digits); the inputs
    need not be unit vectors. Broadcasts over leading axes.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    return np.rad2deg(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


@dataclass(frozen=True)
class AngularErrorStats:
    """Summary of an angular error series [deg], as the paper reports it (Sec. VI-B)."""

    mean_deg: float
    std_deg: float
    max_deg: float
    n_samples: int


def angular_error_stats(
    estimated: np.ndarray, reference: np.ndarray, mask: np.ndarray | None = None
) -> AngularErrorStats:
    """Mean, (population) standard deviation and maximum of the angle between normals (n, 3).

    ``mask`` (n,) keeps only the True samples, e.g. :meth:`MembraneSurface.away_from_corner`.
    """
    errors = angle_between_deg(estimated, reference)
    if mask is not None:
        errors = errors[np.asarray(mask, dtype=bool)]
    if errors.size == 0:
        raise ValueError("angular_error_stats: no samples left after the mask")
    return AngularErrorStats(
        mean_deg=float(np.mean(errors)),
        std_deg=float(np.std(errors)),
        max_deg=float(np.max(errors)),
        n_samples=int(errors.size),
    )
