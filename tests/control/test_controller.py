"""The parallel force/position controller alone: configuration, path geometry, the force loop against a
linear spring (compared with the continuous-time closed loop), the tangent-plane lift, approach,
orientation hold, every stop, and (hypothesis) the limits for any gains, references and estimates."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import signal
from scipy.spatial.transform import Rotation

from flexserve.control.controller import (
    ControlInput,
    ControllerConfig,
    ParallelForcePositionController,
)
from flexserve.control.reference import PathReference
from flexserve.model import BeamModel, BeamParameters

pytestmark = pytest.mark.unit

BUCKLING_N = BeamModel(BeamParameters()).buckling_load_N()
DOWN = (np.pi, 0.0, 0.0)  # tool pointing down
DT = 0.002


def estimate(t: float, point=(0.0, 0.0, 0.0), force=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0), axial=None,
             in_contact=True, valid=True, reason="", rotvec=DOWN) -> ControlInput:
    force = np.asarray(force, float)
    return ControlInput(
        time_s=t, tcp_pose=np.array([*point, *rotvec], float) + np.array([0, 0, 0.1, 0, 0, 0]),
        contact_point_m=np.asarray(point, float), contact_force_N=force, normal=np.asarray(normal, float),
        axial_force_N=float(force[2]) if axial is None else axial, in_contact=in_contact, valid=valid, invalid_reason=reason,
    )


def controller(config: ControllerConfig | None = None, **reference) -> ParallelForcePositionController:
    ref = PathReference.line((0.0, 0.0, 0.0), (0.05, 0.0, 0.0), **reference)
    return ParallelForcePositionController(config if config is not None else ControllerConfig(), ref, BUCKLING_N)


# --- configuration ---------------------------------------------------------------------------------


@pytest.mark.parametrize("field, value", [
    ("force_kp_m_per_N_s", -1e-3), ("max_speed_m_s", float("nan")), ("force_limit_N", 0.0),
    ("axial_limit_fraction", 1.2), ("max_tilt_deg", 95.0), ("rate_hz", True),
    ("approach_speed_m_s", 0.02), ("max_normal_speed_m_s", 0.08),
])
def test_config_errors_name_the_field(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=f"ControllerConfig.{field}"):
        ControllerConfig(**{field: value})


def test_reference_must_fit_the_limits() -> None:
    with pytest.raises(ValueError, match="speed_m_s"):
        controller(speed_m_s=0.2)
    with pytest.raises(ValueError, match="normal_force_N"):
        controller(normal_force_N=7.0)  # above the 6 N force limit
    with pytest.raises(ValueError, match="normal_force_N"):  # above half the buckling load (11.5 N)
        controller(replace(ControllerConfig(), force_limit_N=50.0), normal_force_N=12.0)
    with pytest.raises(ValueError, match="buckling_load_N"):
        ParallelForcePositionController(ControllerConfig(), PathReference.line((0, 0, 0), (1, 0, 0)), float("nan"))
    with pytest.raises(ValueError, match="waypoints_m"):
        PathReference(waypoints_m=((0.0, 0.0, 0.0), (0.0, 0.0, 0.1)))  # same shadow along z


# --- path geometry -----------------------------------------------------------------------------------


def test_path_locate_and_cross_track_against_dense_sampling() -> None:
    ref = PathReference(waypoints_m=((0.0, 0.0, 0.3), (0.02, 0.0, -0.1), (0.02, 0.03, 0.0)), speed_m_s=0.01)
    assert ref.length_m == pytest.approx(0.05)
    rng = np.random.default_rng(1)
    points = rng.uniform([-0.01, -0.01, -1.0], [0.03, 0.04, 1.0], size=(200, 3))
    dense = np.concatenate([np.linspace([0, 0], [0.02, 0], 2001), np.linspace([0.02, 0], [0.02, 0.03], 3001)])
    expected = np.min(np.linalg.norm(points[:, None, :2] - dense[None], axis=2), axis=1)  # heights do not count
    np.testing.assert_allclose(ref.cross_track_m(points), expected, atol=2e-5)
    # monotone progress: a point near the start does not pull the progress back
    located = ref.locate(np.array([0.021, 0.01, 5.0]), progress_m=0.0)
    assert located.arc_m == pytest.approx(0.03) and located.tangent == pytest.approx([0, 1, 0])
    assert ref.locate(np.array([0.001, 0.0, 0.0]), progress_m=located.arc_m).arc_m == pytest.approx(0.03)


# --- force loop ------------------------------------------------------------------------------------


def test_force_loop_on_a_spring_matches_the_pi_law_and_the_continuous_closed_loop() -> None:
    """Pressing a 2e4 N/m spring along its normal. Exactly, per step: f+ = f + k dt u, u = kp e + ki I,
    I+ = I + dt e (e = f_d - f); and close to the continuous loop f' = k u, whose step response is
    (k kp s + k ki) / (s^2 + k kp s + k ki). Acceleration limit raised so the loop stays linear."""
    config = replace(ControllerConfig(), max_acceleration_m_s2=100.0)
    steps = 300  # 0.6 s: 12 time constants of the 20 rad/s loop
    c = controller(config, speed_m_s=1e-6)
    k, kp, ki, f_d = 2.0e4, config.force_kp_m_per_N_s, config.force_ki_m_per_N_s2, 2.0
    penetration, forces = 0.0, []
    for i in range(steps):
        force = k * max(penetration, 0.0)
        command = c.step(estimate(i * DT, force=(0.0, 0.0, force)))
        forces.append(force)
        penetration -= command.twist[2] * DT  # moving down (-z) presses
    # the PI law as a discrete linear system, state (f, I), input f_d
    a = np.array([[1.0 - k * DT * kp, k * DT * ki], [-DT, 1.0]])
    b = np.array([[k * DT * kp], [DT]])
    _, law, _ = signal.dlsim((a, b, np.array([[1.0, 0.0]]), np.zeros((1, 1)), DT), np.full(steps, f_d))
    np.testing.assert_allclose(forces, law[:, 0], atol=1e-9)
    t = np.arange(steps) * DT
    _, continuous, _ = signal.lsim(([k * kp, k * ki], [1.0, k * kp, k * ki]), np.full(steps, f_d), t)
    assert np.max(np.abs(np.array(forces) - continuous)) < 0.1  # O(omega dt) = 4 % of the transient
    assert forces[-1] == pytest.approx(f_d, abs=0.01)


def test_anti_windup_keeps_the_integral_bounded_while_saturated() -> None:
    c = controller(speed_m_s=1e-6)
    for i in range(2000):  # pressing into nothing that pushes back: error 2 N for 4 s
        command = c.step(estimate(i * DT, force=(0.0, 0.0, 0.0)))
    assert -command.twist[2] == pytest.approx(c.config.max_normal_speed_m_s)
    assert c.config.force_ki_m_per_N_s2 * c.state.integral_N_s <= c.config.max_normal_speed_m_s + 1e-12
    # twice the set point now: the tool backs off within 60 ms (acceleration-limited), not after
    # unwinding 4 s of integral (which would take as long again)
    for i in range(2000, 2030):
        command = c.step(estimate(i * DT, force=(0.0, 0.0, 4.0)))
    assert command.twist[2] > 0


# --- tangent plane and approach ----------------------------------------------------------------------


def test_feed_lies_in_the_tangent_plane_with_the_planar_shadow() -> None:
    """On a 30 deg plane with the exact normal and the force at its set point: n . v = 0 and the
    shadow of v on the path plane is the path speed along the path."""
    normal = np.array([np.sin(np.pi / 6), 0.0, np.cos(np.pi / 6)])
    config = replace(ControllerConfig(), max_acceleration_m_s2=100.0)
    c = controller(config, speed_m_s=0.012)
    for i in range(5):
        command = c.step(estimate(i * DT, point=(0.001, 0.0, -0.0006), force=2.0 * normal, normal=normal))
    v = command.twist[:3]
    assert v @ normal == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(v[:2], [0.012, 0.0], atol=1e-9)
    assert command.mode == "contact" and command.force_error_N == pytest.approx(0.0)


def test_approach_along_the_normal_then_bumpless_contact() -> None:
    c = controller()
    for i in range(20):
        command = c.step(estimate(i * DT, in_contact=False))
    assert command.mode == "approach"
    np.testing.assert_allclose(command.twist[:3], [0, 0, -c.config.approach_speed_m_s], atol=1e-12)
    first = c.step(estimate(20 * DT, force=(0.0, 0.0, 0.0)))  # first contact at zero force
    assert first.mode == "contact"
    assert -first.twist[2] == pytest.approx(c.config.approach_speed_m_s, rel=0.02)


def test_contact_flicker_keeps_the_force_loop() -> None:
    c = controller()
    for i in range(10):
        c.step(estimate(i * DT, force=(0.0, 0.0, 2.0)))
    flicker = c.step(estimate(10 * DT, force=(0.0, 0.0, 0.2), in_contact=False))
    assert flicker.mode == "contact"
    for i in range(11, 50):
        lost = c.step(estimate(i * DT, in_contact=False))
    assert lost.mode == "approach"


def test_orientation_hold_turns_back() -> None:
    hold = Rotation.from_rotvec(DOWN)
    tilted = (Rotation.from_rotvec([0.0, 0.02, 0.0]) * hold).as_rotvec()
    c = ParallelForcePositionController(
        replace(ControllerConfig(), max_angular_acceleration_rad_s2=100.0),
        PathReference.line((0, 0, 0), (0.05, 0, 0), tool_rotvec=DOWN), BUCKLING_N,
    )
    command = c.step(estimate(0.0, force=(0.0, 0.0, 2.0), rotvec=tilted))
    np.testing.assert_allclose(command.twist[3:], [0.0, -0.02 * c.config.orientation_gain_per_s, 0.0], atol=1e-9)


# --- stops -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("make, now, words", [
    (lambda t: estimate(t, valid=False, reason="sensor saturated"), None, "invalid estimate: sensor saturated"),
    (lambda t: estimate(t, force=(0.0, 0.0, 2.0)), 0.5, "stale estimate"),
    (lambda t: estimate(t + 0.1, force=(0.0, 0.0, 2.0)), None, "estimate gap"),
    (lambda t: estimate(t, force=(0.0, 0.0, np.nan)), None, "non-finite"),
    (lambda t: estimate(t, force=(0.0, 0.0, 6.5)), None, "contact force 6.50 N above the limit"),
    (lambda t: estimate(t, normal=(1.0, 0.0, 0.2)), None, "tilted more than 70"),
])
def test_stops_are_latched_until_reset(make, now, words: str) -> None:
    c = controller()
    for i in range(10):
        assert c.step(estimate(i * DT, force=(0.0, 0.0, 2.0))).active
    command = c.step(make(10 * DT), now_s=now)
    assert not command.active and command.mode == "stopped" and words in command.stop_reason
    assert np.all(command.twist == 0.0)
    later = c.step(estimate(11 * DT, force=(0.0, 0.0, 2.0)))
    assert not later.active and later.stop_reason == command.stop_reason
    c.reset()
    assert c.step(estimate(12 * DT, force=(0.0, 0.0, 2.0))).active


def test_stop_from_outside_is_latched() -> None:
    c = controller()
    assert c.step(estimate(0.0, force=(0.0, 0.0, 2.0))).active
    c.stop("operator")
    command = c.step(estimate(DT, force=(0.0, 0.0, 2.0)))
    assert not command.active and command.stop_reason == "operator" and np.all(command.twist == 0.0)
    with pytest.raises(ValueError, match="reason"):
        c.stop("")


def test_axial_force_limit_below_buckling() -> None:
    c = controller(replace(ControllerConfig(), force_limit_N=30.0))
    assert c.axial_limit_N == pytest.approx(0.5 * BUCKLING_N)
    below = c.step(estimate(0.0, force=(0.0, 0.0, 0.95 * c.axial_limit_N)))
    above = c.step(estimate(DT, force=(0.0, 0.0, 1.05 * c.axial_limit_N)))
    assert below.active and not above.active and "axial force" in above.stop_reason


# --- limits, for any gains, references and estimates ---------------------------------------------------

unit = st.floats(-1.0, 1.0)


@st.composite
def configs(draw) -> ControllerConfig:
    max_speed = draw(st.floats(0.005, 0.25))
    return ControllerConfig(
        force_kp_m_per_N_s=draw(st.floats(1e-5, 0.1)), force_ki_m_per_N_s2=draw(st.floats(1e-5, 1.0)),
        max_normal_speed_m_s=max_speed * draw(st.floats(0.1, 1.0)), approach_speed_m_s=max_speed * 0.05,
        path_gain_per_s=draw(st.floats(0.1, 100.0)), orientation_gain_per_s=draw(st.floats(0.1, 50.0)),
        max_speed_m_s=max_speed, max_angular_speed_rad_s=draw(st.floats(0.01, 3.0)),
        max_acceleration_m_s2=draw(st.floats(0.01, 5.0)), max_angular_acceleration_rad_s2=draw(st.floats(0.01, 10.0)),
        force_limit_N=draw(st.floats(3.0, 10.0)),
    )


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(config=configs(), speed=st.floats(0.1, 1.0), force_setpoint=st.floats(0.5, 2.5), seed=st.integers(0, 2**16),
       waypoints=st.lists(st.tuples(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05)), min_size=2, max_size=5, unique=True))
def test_command_never_leaves_the_limits(config, speed, force_setpoint, seed, waypoints) -> None:
    points = tuple((x, y, 0.0) for x, y in waypoints)
    if any(np.hypot(a[0] - b[0], a[1] - b[1]) < 1e-6 for a, b in itertools.pairwise(points)):
        return
    reference = PathReference(waypoints_m=points, speed_m_s=speed * config.max_speed_m_s, normal_force_N=force_setpoint)
    c = ParallelForcePositionController(config, reference, BUCKLING_N)
    rng = np.random.default_rng(seed)
    previous = np.zeros(6)
    dt = 1.0 / config.rate_hz
    for i in range(60):
        normal = np.array([*rng.uniform(-0.6, 0.6, 2), 1.0])
        force = normal / np.linalg.norm(normal) * rng.uniform(0.0, 4.0) + rng.normal(0.0, 0.3, 3)
        rotvec = (Rotation.from_rotvec(DOWN) * Rotation.from_rotvec(rng.normal(0.0, 0.3, 3))).as_rotvec()
        e = estimate(i * dt, point=rng.uniform(-0.06, 0.06, 3), force=force, normal=normal, rotvec=rotvec,
                     in_contact=bool(rng.random() < 0.8))
        command = c.step(e)
        v, w = command.twist[:3], command.twist[3:]
        assert np.linalg.norm(v) <= config.max_speed_m_s * (1 + 1e-9)
        assert np.linalg.norm(w) <= config.max_angular_speed_rad_s * (1 + 1e-9)
        if command.active:
            assert np.linalg.norm(v - previous[:3]) <= config.max_acceleration_m_s2 * dt * (1 + 1e-9)
            assert np.linalg.norm(w - previous[3:]) <= config.max_angular_acceleration_rad_s2 * dt * (1 + 1e-9)
        else:
            assert np.all(command.twist == 0.0) and command.stop_reason
            c.reset()
        previous = command.twist
