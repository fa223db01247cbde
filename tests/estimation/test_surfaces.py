"""Reference surfaces: the L-shaped membrane against its defining PDE, boundary and published facts;
the plane; the angular-error metric."""

from __future__ import annotations

import numpy as np
import pytest

from flexserve.estimation.surfaces import (
    MEMBRANE_EIGENVALUE_TABLE,
    MembraneConfig,
    MembraneSurface,
    PlaneSurface,
    angle_between_deg,
    angular_error_stats,
)

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def unit_membrane() -> MembraneSurface:
    """Unit shape: scale 1 in x, y and z, corner at the world origin."""
    return MembraneSurface(MembraneConfig(scale_xy_m=1.0, scale_z_m=1.0))


@pytest.fixture(scope="module")
def printed_membrane() -> MembraneSurface:
    """100 x 100 mm, 20 mm peak, square placed on [0, 100] mm^2 (corner at (50, 50) mm), base at z = 0.1 m."""
    return MembraneSurface(MembraneConfig(scale_xy_m=0.05, scale_z_m=0.02, origin_m=(0.05, 0.05, 0.1)))


def _outer_and_cut_edges(samples: int = 801) -> list[tuple[np.ndarray, np.ndarray]]:
    s = np.linspace(-1.0, 1.0, samples)
    neg, pos = s[s <= 0.0], s[s >= 0.0]
    return [
        (s, np.full_like(s, -1.0)),  # v = -1
        (np.full_like(s, 1.0), s),  # u = +1
        (np.full_like(neg, -1.0), neg),  # u = -1, v <= 0
        (pos, np.full_like(pos, 1.0)),  # v = +1, u >= 0
        (np.zeros_like(pos), pos),  # cut edge u = 0, v >= 0
        (neg, np.zeros_like(neg)),  # cut edge v = 0, u <= 0
    ]


def test_refined_eigenvalue_matches_the_table(unit_membrane: MembraneSurface) -> None:
    assert unit_membrane.eigenvalue == pytest.approx(MEMBRANE_EIGENVALUE_TABLE, abs=1e-8)
    # Fox-Henrici-Moler / Betcke-Trefethen value 9.6397238440219..., i.e. the table's last digit is off by 5e-10.
    assert unit_membrane.eigenvalue == pytest.approx(9.63972384402, abs=5e-9)


def test_boundary_is_tied_down_on_all_six_edges(unit_membrane: MembraneSurface) -> None:
    for u, v in _outer_and_cut_edges():
        assert np.max(np.abs(unit_membrane.unit_height(u, v))) < 1e-8


def test_helmholtz_equation_holds_in_world_units(printed_membrane: MembraneSurface) -> None:
    """Laplacian(z - z0) + (lambda / s^2) (z - z0) = 0 by a 5-point stencil at interior points."""
    rng = np.random.default_rng(3)
    s = printed_membrane.config.scale_xy_m
    u, v = rng.uniform(-0.9, 0.9, (2, 400))
    keep = ~((u < 0.1) & (v > -0.1)) & (np.hypot(u, v) > 0.2)  # inside, away from cut edges and corner
    x, y = 0.05 + s * u[keep], 0.05 + s * v[keep]
    h = 1e-5  # truncation ~ (h^2 / 6) |d4 z| ~ 2e-5 of the scale below, rounding ~ 1e-8
    z = printed_membrane.height
    z0 = 0.1
    laplacian = (z(x + h, y) + z(x - h, y) + z(x, y + h) + z(x, y - h) - 4.0 * z(x, y)) / h**2
    residual = laplacian + printed_membrane.eigenvalue / s**2 * (z(x, y) - z0)
    scale = printed_membrane.eigenvalue / s**2 * printed_membrane.config.scale_z_m
    assert np.max(np.abs(residual)) < 2e-6 * scale


def test_shape_peak_symmetry_and_cut_out_quadrant(unit_membrane: MembraneSurface) -> None:
    peak_u, peak_v = unit_membrane.peak_unit
    assert peak_u == pytest.approx(-peak_v)
    assert abs(peak_u - 0.32) < 0.02 and abs(peak_v + 0.33) < 0.02
    assert unit_membrane.unit_height(peak_u, peak_v) == pytest.approx(1.0, abs=1e-12)
    g = np.linspace(-1.0, 1.0, 81)
    uu, vv = np.meshgrid(g, g)
    shape = unit_membrane.unit_height(uu, vv)
    assert shape.max() <= 1.0 + 1e-12
    cut_out = (uu < 0) & (vv > 0)
    assert np.all(shape[cut_out] == 0.0)
    interior = unit_membrane.contains(uu, vv) & (np.abs(uu) < 1) & (np.abs(vv) < 1) & ~(
        (uu <= 0) & (vv >= 0)
    )
    assert np.all(shape[interior] > 0.0)  # first eigenmode: no nodal line
    # Mirror symmetry about the anti-diagonal (symmetry class 1): L(u, v) = L(-v, -u).
    rng = np.random.default_rng(0)
    u, v = rng.uniform(-1, 1, (2, 500))
    np.testing.assert_allclose(unit_membrane.unit_height(u, v), unit_membrane.unit_height(-v, -u), atol=1e-14)


def test_matlab_default_variant_reproduces_the_published_edge_dip() -> None:
    """membrane(1) evaluates np = 2 terms of a 9-term fit: outer edges reach -0.3338 of the peak."""
    matlab_default = MembraneSurface(MembraneConfig(n_boundary=15, n_terms=9, n_eval_terms=2, scale_xy_m=1.0))
    s = np.linspace(-1.0, 1.0, 4001)
    edge_min = min(matlab_default.unit_height(s, -np.ones_like(s)).min(), matlab_default.unit_height(np.ones_like(s), s).min())
    assert edge_min == pytest.approx(-0.3338, abs=2e-4)
    peak_u, peak_v = matlab_default.peak_unit
    assert abs(peak_u - 0.32) < 0.02 and abs(peak_v + 0.33) < 0.02


def test_analytic_gradient_matches_finite_differences(printed_membrane: MembraneSurface) -> None:
    rng = np.random.default_rng(1)
    x, y = rng.uniform(0.0, 0.1, (2, 3000))
    h = 1e-7
    keep = printed_membrane.away_from_corner(x, y, 0.005)
    for dx, dy in ((h, 0.0), (-h, 0.0), (0.0, h), (0.0, -h)):
        keep &= printed_membrane.contains(x + dx, y + dy)
    x, y = x[keep], y[keep]
    assert x.size > 1500
    dz_dx, dz_dy = printed_membrane.gradient(x, y)
    fd_x = (printed_membrane.height(x + h, y) - printed_membrane.height(x - h, y)) / (2 * h)
    fd_y = (printed_membrane.height(x, y + h) - printed_membrane.height(x, y - h)) / (2 * h)
    np.testing.assert_allclose(dz_dx, fd_x, atol=1e-7)
    np.testing.assert_allclose(dz_dy, fd_y, atol=1e-7)
    normal = printed_membrane.normal(x, y)
    np.testing.assert_allclose(np.linalg.norm(normal, axis=-1), 1.0, atol=1e-14)
    expected = np.stack([-fd_x, -fd_y, np.ones_like(fd_x)], axis=-1)
    assert np.max(angle_between_deg(normal, expected)) < 1e-5


def test_outside_the_l_is_the_flat_base(printed_membrane: MembraneSurface) -> None:
    x = np.array([0.02, 0.2, -0.01])  # cut-out quadrant, beyond the square on both sides
    y = np.array([0.08, 0.05, 0.02])
    assert not np.any(printed_membrane.contains(x, y))
    np.testing.assert_array_equal(printed_membrane.height(x, y), 0.1)
    np.testing.assert_array_equal(printed_membrane.normal(x, y), np.tile([0.0, 0.0, 1.0], (3, 1)))


def test_placement_and_scales(printed_membrane: MembraneSurface) -> None:
    peak_u, peak_v = printed_membrane.peak_unit
    x, y = 0.05 + 0.05 * peak_u, 0.05 + 0.05 * peak_v
    assert printed_membrane.height(x, y) == pytest.approx(0.12, abs=1e-15)
    np.testing.assert_allclose(printed_membrane.gradient(x, y), 0.0, atol=1e-6)  # slopes reach ~1
    points = np.array([[x, y, 0.125], [x, y, 0.11]])
    np.testing.assert_allclose(printed_membrane.height_above(points), [0.005, -0.01], atol=1e-15)


def test_re_entrant_corner_singularity(unit_membrane: MembraneSurface) -> None:
    """u ~ r^(2/3) near the corner: height x 2^(2/3) and |grad| x 2^(-1/3) per doubling of r."""
    r = np.array([1e-5, 2e-5])
    u, v = r / np.sqrt(2), -r / np.sqrt(2)  # along the symmetry axis into the domain
    height = unit_membrane.unit_height(u, v)
    assert height[1] / height[0] == pytest.approx(2 ** (2 / 3), rel=1e-4)
    slope = np.hypot(*unit_membrane.gradient(u, v))
    assert slope[1] / slope[0] == pytest.approx(2 ** (-1 / 3), rel=1e-4)
    assert np.all(np.isnan(unit_membrane.normal(0.0, 0.0)))
    mask = unit_membrane.away_from_corner(np.array([0.0, 0.05, 0.5]), np.array([0.0, 0.0, -0.5]), 0.1)
    np.testing.assert_array_equal(mask, [False, False, True])


def test_tilted_plane() -> None:
    plane = PlaneSurface.tilted(20.0, level_direction=(1.0, 0.0, 0.0), point_m=(0.3, -0.2, 0.1))
    assert angle_between_deg(plane.unit_normal, [0.0, 0.0, 1.0]) == pytest.approx(20.0, abs=1e-12)
    x = np.array([0.3, 0.5, 0.3, 0.1])
    y = np.array([-0.2, -0.2, 0.0, 0.4])
    points = np.column_stack([x, y, plane.height(x, y)])
    np.testing.assert_allclose((points - plane.point_m) @ plane.unit_normal, 0.0, atol=1e-15)
    np.testing.assert_allclose(points[:2, 2], 0.1)  # the level line keeps its height
    assert plane.height(0.3, 0.0) == pytest.approx(0.1 + 0.2 * np.tan(np.deg2rad(20.0)))
    np.testing.assert_allclose(plane.normal(x, y), np.tile(plane.unit_normal, (4, 1)))
    np.testing.assert_allclose(plane.height_above(points + [0.0, 0.0, 0.01]), 0.01, atol=1e-15)
    with pytest.raises(ValueError, match="normal must point upwards"):
        PlaneSurface(normal=(1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="level_direction must be horizontal"):
        PlaneSurface.tilted(20.0, level_direction=(0.0, 1.0, 1.0))


def test_angle_between_is_accurate_near_0_and_180_degrees() -> None:
    tiny = 1e-9  # rad; arccos of the dot product would return exactly 0
    a = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 3.0]])
    b = np.array([[np.cos(tiny), np.sin(tiny), 0.0], [-np.cos(tiny), np.sin(tiny), 0.0], [0.0, 5.0, 0.0], [1.0, 0.0, 1.0]])
    np.testing.assert_allclose(
        angle_between_deg(a, b), [np.rad2deg(tiny), 180.0 - np.rad2deg(tiny), 90.0, 45.0], rtol=1e-12
    )
    assert angle_between_deg([0.0, 0.0, 1.0], np.eye(3)).shape == (3,)


def test_angular_error_stats_with_mask() -> None:
    reference = np.tile([0.0, 0.0, 1.0], (4, 1))
    angles = np.deg2rad([1.0, 2.0, 3.0, 90.0])
    estimated = np.column_stack([np.sin(angles), np.zeros(4), np.cos(angles)])
    stats = angular_error_stats(estimated, reference, mask=[True, True, True, False])
    assert (stats.mean_deg, stats.max_deg, stats.n_samples) == (pytest.approx(2.0), pytest.approx(3.0), 3)
    assert stats.std_deg == pytest.approx(np.sqrt(2.0 / 3.0))
    with pytest.raises(ValueError, match="no samples"):
        angular_error_stats(estimated, reference, mask=np.zeros(4, bool))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"n_boundary": 1}, "n_boundary"),
        ({"n_terms": 0}, "n_terms"),
        ({"n_eval_terms": 16}, "n_eval_terms"),
        ({"scale_xy_m": 0.0}, "scale_xy_m"),
        ({"scale_z_m": float("nan")}, "scale_z_m"),
        ({"origin_m": (0.0, 0.0)}, "origin_m"),
    ],
)
def test_membrane_config_errors_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=f"MembraneConfig.{field}"):
        MembraneConfig(**kwargs)
