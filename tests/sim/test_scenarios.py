"""Scripted TCP motions: the twist is the derivative of the pose; paths, periods and commands."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flexserve.model import BeamParameters, ToolMount
from flexserve.sim.scenarios import (
    MEMBRANE_CENTRE_M,
    SCENARIOS,
    CommandedTwist,
    HeldTipForce,
    SurfaceSlide,
    make_scenario,
    rigid_tip_offset_tcp_m,
)

pytestmark = pytest.mark.unit

SCRIPTED = ("plane", "membrane", "sinusoid", "free")


@pytest.fixture(scope="module")
def scenarios() -> dict[str, object]:
    return {name: make_scenario(name) for name in SCRIPTED}


def test_registry_names_and_unknown_name() -> None:
    assert set(SCENARIOS) == {"plane", "membrane", "sinusoid", "free", "twist"}
    with pytest.raises(ValueError, match="unknown.*membrane"):
        make_scenario("moon")


@pytest.mark.parametrize("name", SCRIPTED)
def test_twist_is_the_derivative_of_the_pose(scenarios, name: str) -> None:  # type: ignore[no-untyped-def]
    scenario = scenarios[name]
    t = np.random.default_rng(1).uniform(0.0, 25.0, 400)
    h = 1e-5
    p_plus, r_plus = scenario.pose(t + h)
    p_minus, r_minus = scenario.pose(t - h)
    v, omega = scenario.twist(t)
    velocity_fd = (p_plus - p_minus) / (2 * h)
    # spatial angular velocity: log(R(t+h) R(t-h)^T) / 2h, base frame like actual_TCP_speed
    omega_fd = (Rotation.from_rotvec(r_plus) * Rotation.from_rotvec(r_minus).inv()).as_rotvec() / (2 * h)
    # the slides' path is a monotone cubic through 0.25 mm samples: C1, so compare away from knots loosely
    np.testing.assert_allclose(v, velocity_fd, atol=2e-6)
    np.testing.assert_allclose(omega, omega_fd, atol=1e-6)
    motion = scenario.motion(t[:5])
    np.testing.assert_allclose(motion.position_m, scenario.pose(t[:5])[0])
    np.testing.assert_allclose(motion.angular_velocity_rad_s, omega[:5])


@pytest.mark.parametrize("name", ["plane", "membrane"])
def test_slides_are_periodic_and_continuous(scenarios, name: str) -> None:  # type: ignore[no-untyped-def]
    slide = scenarios[name]
    ends = slide.phase_ends_s
    period = ends[-1]
    before, _ = slide.pose(np.array([period - 1e-9]))
    after, _ = slide.pose(np.array([period + 1e-9]))
    np.testing.assert_allclose(before, after, atol=1e-9)
    for boundary in ends[:-1]:  # no jumps between phases
        left, _ = slide.pose(np.array([boundary - 1e-7]))
        right, _ = slide.pose(np.array([boundary + 1e-7]))
        np.testing.assert_allclose(left, right, atol=1e-7)


def test_membrane_slide_follows_the_paper_path(scenarios) -> None:  # type: ignore[no-untyped-def]
    slide = scenarios["membrane"]
    _, dwell, end, _, _ = slide.phase_ends_s
    t = np.linspace(dwell + 0.5, end - 0.5, 200)
    position, rotvec = slide.pose(t)
    # tool vertical (TCP z down), rigid tip on y = 25 mm from the square's edge, 12 mm/s along x
    np.testing.assert_allclose(
        Rotation.from_rotvec(rotvec).apply([0.0, 0.0, 1.0]), np.tile([0, 0, -1.0], (200, 1)), atol=1e-12
    )
    rigid_tip = position + Rotation.from_rotvec(rotvec).apply(
        rigid_tip_offset_tcp_m(ToolMount(), BeamParameters(n_elements=10))
    )
    assert np.all(np.abs(rigid_tip[:, 1] - (MEMBRANE_CENTRE_M[1] - 0.025)) < 1e-3)  # deflection shifts it < 1 mm
    speed = np.diff(rigid_tip[:, 0]) / np.diff(t)
    assert np.median(speed) == pytest.approx(0.012, rel=0.02)
    # the height follows the membrane: the rigid tip sits a fraction of a millimetre below it
    surface_height = slide.surface.height(rigid_tip[:, 0], rigid_tip[:, 1])
    assert np.all(np.abs(rigid_tip[:, 2] - surface_height) < 1e-3)
    assert surface_height.max() > 0.015  # crosses the high arm of the L (20 mm peak)


def test_slide_clears_the_surface_when_returning(scenarios) -> None:  # type: ignore[no-untyped-def]
    slide = scenarios["membrane"]
    _, _, _, lift, period = slide.phase_ends_s
    t = np.linspace(lift, period, 300)
    position, rotvec = slide.pose(t)
    tip = position + Rotation.from_rotvec(rotvec).apply(
        rigid_tip_offset_tcp_m(ToolMount(), BeamParameters(n_elements=10))
    )
    assert np.all(slide.surface.height_above(tip) > 2e-3)


def test_held_tip_force_is_the_papers_sinusoid() -> None:
    test = HeldTipForce(amplitude_N=1.0, frequency_hz=1.0, rest_s=0.5)
    t = np.array([0.1, 0.5, 0.75, 1.0, 1.25])
    force = test.tip_force_nozzle_N(t)
    np.testing.assert_allclose(force[:, 1], [0.0, 0.0, 1.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_array_equal(force[:, [0, 2]], 0.0)
    assert test.surface is None
    np.testing.assert_array_equal(test.twist(t)[0], 0.0)


def test_commanded_twist_integrates_exactly() -> None:
    start = (0.4, 0.1, 0.2)
    twist = CommandedTwist(None, position_m=start, rotvec=(np.pi, 0.0, 0.0))
    v, w = np.array([0.01, -0.02, 0.005]), np.array([0.0, 0.1, 0.2])
    twist.command(v, w)
    times = np.arange(1, 1001) / 1000.0
    motion = np.concatenate([twist.motion(times[:500]).position_m, twist.motion(times[500:]).position_m])
    np.testing.assert_allclose(motion, np.asarray(start) + np.outer(times, v), atol=1e-15)
    expected = Rotation.from_rotvec(w * 1.0) * Rotation.from_rotvec([np.pi, 0.0, 0.0])  # base-frame twist
    last = twist.motion(np.array([1.0]))
    assert (Rotation.from_rotvec(last.rotvec[0]) * expected.inv()).magnitude() < 1e-12
    np.testing.assert_allclose(last.velocity_m_s[0], v)


def test_commanded_twist_limits_and_refuses() -> None:
    twist = CommandedTwist(None, max_speed_m_s=0.1, max_angular_speed_rad_s=0.5)
    twist.command([3.0, 4.0, 0.0], [0.0, 0.0, 2.0])
    v, w = twist.twist(np.array([0.0]))
    np.testing.assert_allclose(v[0], [0.06, 0.08, 0.0])
    np.testing.assert_allclose(w[0], [0.0, 0.0, 0.5])
    with pytest.raises(ValueError, match="non-finite"):
        twist.command([np.nan, 0, 0], [0, 0, 0])
    twist.motion(np.array([1.0]))
    with pytest.raises(ValueError, match="increase"):
        twist.motion(np.array([0.5]))


def test_bad_slide_settings_name_the_field() -> None:
    surface = make_scenario("plane").surface
    with pytest.raises(ValueError, match="speed_m_s"):
        SurfaceSlide("x", surface, (0.0, 0.0), (0.1, 0.0), speed_m_s=0.0)
    with pytest.raises(ValueError, match="must differ"):
        SurfaceSlide("x", surface, (0.0, 0.0), (0.0, 0.0))
