"""Penalty contact, regularised Coulomb friction and lift-off against hand-computed physics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from flexserve.estimation.surfaces import MembraneConfig, MembraneSurface, PlaneSurface
from flexserve.sim.contact import ContactParameters, TabulatedSurface, contact_force

pytestmark = pytest.mark.unit

PARAMS = ContactParameters(stiffness_N_m=2e4, damping_Ns_m=5.0, friction_coefficient=0.3, slip_speed_m_s=1e-3)
TILTED = PlaneSurface.tilted(20.0, level_direction=(0.0, 1.0, 0.0), point_m=(0.1, 0.0, 0.05))


def test_static_press_on_a_flat_plane_is_the_penalty_force() -> None:
    plane = PlaneSurface(point_m=(0.0, 0.0, 0.02))
    state = contact_force([0.01, 0.02, 0.02 - 1e-4], [0.0, 0.0, 0.0], plane, PARAMS)
    assert state.in_contact
    assert state.penetration_m == pytest.approx(1e-4)
    np.testing.assert_allclose(state.force_world_N, [0.0, 0.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(state.point_world_m, [0.01, 0.02, 0.02], atol=1e-15)


def test_penetration_is_measured_along_the_tilted_normal() -> None:
    depth = 2e-4  # vertically below the plane
    x, y = 0.12, 0.01
    z = float(TILTED.height(x, y)) - depth
    state = contact_force([x, y, z], [0.0, 0.0, 0.0], TILTED, PARAMS)
    normal = np.array([math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))])
    assert state.penetration_m == pytest.approx(depth * math.cos(math.radians(20)), rel=1e-12)
    np.testing.assert_allclose(state.normal_world, normal, atol=1e-12)
    np.testing.assert_allclose(state.force_world_N, PARAMS.stiffness_N_m * state.penetration_m * normal, atol=1e-12)
    assert TILTED.height_above(state.point_world_m[None])[0] == pytest.approx(0.0, abs=1e-15)


def test_normal_damping_adds_to_the_penalty_while_pressing_in() -> None:
    plane = PlaneSurface()
    state = contact_force([0.0, 0.0, -1e-4], [0.0, 0.0, -0.02], plane, PARAMS)
    assert state.force_world_N[2] == pytest.approx(2.0 + 5.0 * 0.02)


@pytest.mark.parametrize(
    ("position", "velocity"),
    [
        ([0.0, 0.0, 1e-5], [0.0, 0.0, 0.0]),  # above the surface
        ([0.0, 0.0, -1e-5], [0.003, 0.0, 0.1]),  # inside, leaving fast: k delta - c v_n < 0, no pull
    ],
)
def test_lift_off_gives_no_force_and_no_stiffness(position: list[float], velocity: list[float]) -> None:
    state = contact_force(position, velocity, PlaneSurface(), PARAMS)
    assert not state.in_contact
    np.testing.assert_array_equal(state.force_world_N, 0.0)
    np.testing.assert_array_equal(state.d_force_d_position, 0.0)
    np.testing.assert_array_equal(state.d_force_d_velocity, 0.0)


@pytest.mark.parametrize("slip_m_s", [1e-7, 2e-4, 1e-3, 5e-3, 0.012, 0.3])
def test_friction_opposes_slip_and_is_bounded_by_mu_fn(slip_m_s: float) -> None:
    x, y = 0.1, 0.0
    z = float(TILTED.height(x, y)) - 1e-4
    normal = TILTED.normal(x, y)
    tangent = np.cross(normal, [0.3, 1.0, 0.2])
    tangent /= np.linalg.norm(tangent)
    state = contact_force([x, y, z], slip_m_s * tangent, TILTED, PARAMS)
    f_n = state.force_world_N @ normal
    f_t = state.force_world_N - f_n * normal
    assert f_n == pytest.approx(PARAMS.stiffness_N_m * state.penetration_m)
    # along -v_t, with the tanh law's magnitude
    np.testing.assert_allclose(
        f_t, -PARAMS.friction_coefficient * f_n * math.tanh(slip_m_s / 1e-3) * tangent, rtol=1e-9, atol=1e-15
    )
    assert np.linalg.norm(f_t) <= PARAMS.friction_coefficient * f_n * (1 + 1e-12)


def test_jacobians_match_central_differences() -> None:
    x, y = 0.11, 0.005
    r = np.array([x, y, float(TILTED.height(x, y)) - 1.5e-4])
    v = np.array([0.4e-3, -0.7e-3, 0.2e-3])  # slip near v_s: the tanh law is most curved here
    state = contact_force(r, v, TILTED, PARAMS)
    for jacobian, argument, step in ((state.d_force_d_position, 0, 1e-8), (state.d_force_d_velocity, 1, 1e-7)):
        numeric = np.empty((3, 3))
        for j in range(3):
            delta = np.zeros(3)
            delta[j] = step
            args_plus, args_minus = [r, v], [r, v]
            args_plus[argument] = [r, v][argument] + delta
            args_minus[argument] = [r, v][argument] - delta
            plus = contact_force(*args_plus, TILTED, PARAMS).force_world_N
            minus = contact_force(*args_minus, TILTED, PARAMS).force_world_N
            numeric[:, j] = (plus - minus) / (2 * step)
        np.testing.assert_allclose(jacobian, numeric, rtol=1e-5, atol=1e-6 * np.abs(numeric).max())


def test_bad_parameters_name_the_field() -> None:
    with pytest.raises(ValueError, match="stiffness_N_m"):
        ContactParameters(stiffness_N_m=0.0)
    with pytest.raises(ValueError, match="friction_coefficient"):
        ContactParameters(friction_coefficient=-0.1)


@pytest.fixture(scope="module")
def membrane_pair() -> tuple[MembraneSurface, TabulatedSurface]:
    membrane = MembraneSurface(MembraneConfig(origin_m=(0.45, 0.0, 0.0)))
    return membrane, TabulatedSurface(membrane, (0.39, 0.51), (-0.06, 0.06))


def test_tabulated_membrane_matches_the_analytic_surface_away_from_edges(membrane_pair) -> None:  # type: ignore[no-untyped-def]
    membrane, table = membrane_pair
    rng = np.random.default_rng(3)
    x, y = rng.uniform(0.402, 0.498, 3000), rng.uniform(-0.048, 0.048, 3000)
    keep = ~((x < 0.452) & (y > -0.002)) & membrane.away_from_corner(x, y, 0.003)  # off the cut-out's edges
    x, y = x[keep], y[keep]
    np.testing.assert_allclose(table.height(x, y), membrane.height(x, y), atol=1e-6)
    cos_angle = np.sum(table.normal(x, y) * membrane.normal(x, y), axis=-1)
    assert np.degrees(np.arccos(np.clip(cos_angle.min(), -1, 1))) < 0.2
    # scalar fast path = array path
    assert float(table.height(float(x[0]), float(y[0]))) == pytest.approx(
        float(table.height(x[:1], y[:1])[0]), abs=1e-15
    )
    np.testing.assert_allclose(table.normal(float(x[0]), float(y[0])), table.normal(x[:1], y[:1])[0], atol=1e-15)


def test_tabulated_normal_is_the_gradient_of_its_height(membrane_pair) -> None:  # type: ignore[no-untyped-def]
    _, table = membrane_pair
    x, y, h = 0.47, -0.02, 1e-6
    gx = (float(table.height(x + h, y)) - float(table.height(x - h, y))) / (2 * h)
    gy = (float(table.height(x, y + h)) - float(table.height(x, y - h))) / (2 * h)
    expected = np.array([-gx, -gy, 1.0]) / math.sqrt(gx**2 + gy**2 + 1)
    np.testing.assert_allclose(table.normal(x, y), expected, atol=1e-7)
    # outside the grid it falls back on the source surface (the flat base)
    assert float(table.height(np.array(0.7), np.array(0.0))) == 0.0
