"""Contact point, velocity and force in world (eq. 21-25): hand computations for rotated TCPs, and
the velocity against finite differences along a moving, rotating TCP with a deflecting beam."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flexserve.estimation.contact import (
    contact_force_world,
    contact_kinematics,
    contact_point,
    contact_velocity,
    nozzle_axis_world,
)
from flexserve.estimation.normal import NormalEstimator, NormalEstimatorConfig
from flexserve.estimation.result import DeflectionEstimate
from flexserve.estimation.surfaces import PlaneSurface, angle_between_deg
from flexserve.model import BeamModel, BeamParameters, ToolMount

pytestmark = pytest.mark.unit

# Tip of a deflected nozzle in its own frame: (L - u, w_y, w_z) with L = 15 mm, u = 20 um.
TIP_NOZZLE = np.array([[0.01498, 1e-3, -5e-4]])


def test_contact_point_tool_pointing_down_by_hand() -> None:
    """UR pose with rotation vector (pi, 0, 0): R_e = diag(1, -1, -1); default mount.

    Default mount: sensor 25.4 mm above the flange, nozzle root 50 mm further along sensor z,
    nozzle (x, y, z) = sensor (z, x, y). Tip in TCP = (0, 0, 0.0754) + (w_y, w_z, L - u).
    """
    pose = np.array([[0.4, -0.1, 0.3, np.pi, 0.0, 0.0]])
    mount = ToolMount()
    expected = np.array([[0.4 + 0.001, -0.1 + 0.0005, 0.3 - (0.0754 + 0.01498)]])
    np.testing.assert_allclose(contact_point(pose, TIP_NOZZLE, mount), expected, atol=1e-15)
    np.testing.assert_allclose(nozzle_axis_world(pose, mount), [[0.0, 0.0, -1.0]], atol=1e-15)
    # Contact force on the tip, nozzle frame (-p, f_y, f_z) = (-2, 0.3, -0.1) -> TCP (f_y, f_z, -p) -> world.
    force = contact_force_world(pose, np.array([[-2.0, 0.3, -0.1]]), mount)
    np.testing.assert_allclose(force, [[0.3, 0.1, 2.0]], atol=1e-15)  # pressing down: the surface pushes up


def test_contact_point_with_rotated_sensor_and_tcp_by_hand() -> None:
    """Sensor turned 90 deg about the TCP z axis and offset; TCP turned 90 deg about world z.

    R_tcp_nozzle = Rz(90) R_sensor_nozzle: nozzle x -> (0, 0, 1), y -> (0, 1, 0), z -> (-1, 0, 0);
    r_tcp_nozzle = (0.01, 0, 0.02) + Rz(90) (0, 0, 0.05) = (0.01, 0, 0.07).
    Tip in TCP = (0.01 - w_z, w_y, 0.07 + L - u) = (0.0105, 0.001, 0.08498); world = P + Rz(90) tip.
    """
    mount = ToolMount(tcp_to_sensor_rotvec=(0.0, 0.0, np.pi / 2), tcp_to_sensor_offset_m=(0.01, 0.0, 0.02))
    pose = np.array([[0.2, 0.3, 0.5, 0.0, 0.0, np.pi / 2], [0.2, 0.3, 0.5, 0.0, 0.0, 0.0]])
    tips = np.vstack([TIP_NOZZLE, TIP_NOZZLE])
    expected = np.array([[0.2 - 0.001, 0.3 + 0.0105, 0.5 + 0.08498], [0.2 + 0.0105, 0.3 + 0.001, 0.5 + 0.08498]])
    np.testing.assert_allclose(contact_point(pose, tips, mount), expected, atol=1e-15)


def _trajectory(t: float) -> tuple[np.ndarray, np.ndarray]:
    """TCP pose and twist at time t: translating, and rotating as exp(w1 t) exp(w2 t) R0.

    The world-frame angular velocity of that product is w1 + exp(w1 t) w2.
    """
    w1, w2 = np.array([0.3, -0.5, 0.8]), np.array([0.0, 0.7, 0.0])
    r0 = Rotation.from_rotvec([np.pi, 0.0, 0.0])
    first = Rotation.from_rotvec(w1 * t)
    rotation = first * Rotation.from_rotvec(w2 * t) * r0
    position = np.array([0.4 + 0.05 * np.sin(1.1 * t), -0.1 + 0.03 * np.cos(0.9 * t), 0.3 + 0.02 * t])
    velocity = np.array([0.055 * np.cos(1.1 * t), -0.027 * np.sin(0.9 * t), 0.02])
    omega = w1 + first.apply(w2)
    return np.concatenate([position, rotation.as_rotvec()]), np.concatenate([velocity, omega])


def _tip_forces(t: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Transverse tip forces (f_y, f_z) [N] and their rates [N/s]."""
    a, b = 2 * np.pi * 1.3, 2 * np.pi * 0.7
    return (0.2 + 0.8 * np.sin(a * t), 0.5 * np.cos(b * t)), (0.8 * a * np.cos(a * t), -0.5 * b * np.sin(b * t))


def _beam_state(model: BeamModel, t: float, p_N: float) -> tuple[np.ndarray, ...]:
    """Quasi-static q(t) = K(p)^-1 e F(t); at constant p it is linear in F, so qdot = K(p)^-1 e Fdot."""
    (f_y, f_z), (fd_y, fd_z) = _tip_forces(t)
    return tuple(model.static_deflection(f, p_N) for f in (f_y, f_z, fd_y, fd_z))


def test_contact_velocity_matches_finite_differences_with_deflecting_beam() -> None:
    model = BeamModel(BeamParameters(n_elements=3))
    mount = ToolMount()
    p_N = 2.0
    h = 1e-5

    def point(t: float) -> np.ndarray:
        pose, _ = _trajectory(t)
        q_y, q_z, _, _ = _beam_state(model, t, p_N)
        return contact_point(pose[None], model.tip_position(q_y, q_z)[None], mount)[0]

    times = np.linspace(0.0, 2.0, 41)
    poses, speeds = zip(*(_trajectory(t) for t in times))
    states = [_beam_state(model, t, p_N) for t in times]
    q_y, q_z, qd_y, qd_z = (np.array(s) for s in zip(*states))
    tip, tip_rate = model.tip_position(q_y, q_z), model.tip_velocity(q_y, q_z, qd_y, qd_z)
    velocity = contact_velocity(np.array(poses), np.array(speeds), tip, tip_rate, mount)
    finite_difference = np.array([(point(t + h) - point(t - h)) / (2 * h) for t in times])
    np.testing.assert_allclose(velocity, finite_difference, rtol=0, atol=1e-9)
    # The test resolves every term of eq. 23-25, down to the foreshortening rate -q^T U_L qdot.
    assert np.max(np.abs(tip_rate[:, 1:])) > 1e-3  # bending rate [m/s]
    assert np.max(np.abs(tip_rate[:, 0])) > 1e-6  # foreshortening rate [m/s]


def test_contact_kinematics_of_a_deflection_estimate() -> None:
    model = BeamModel(BeamParameters(n_elements=2))
    mount = ToolMount()
    times = np.array([0.1, 0.4, 0.9])
    poses, speeds = (np.array(a) for a in zip(*(_trajectory(t) for t in times)))
    p_N = np.array([1.0, 2.0, 3.0])
    forces, rates = zip(*(_tip_forces(t) for t in times))
    forces, rates = np.array(forces), np.array(rates)
    q = np.array([[model.static_deflection(f, p) for f in row] for row, p in zip(forces, p_N)])
    qdot = np.array([[model.static_deflection(f, p) for f in row] for row, p in zip(rates, p_N)])
    estimate = DeflectionEstimate(
        q=q, qdot=qdot, tip_deflection_m=q[:, :, -2], tip_force_N=forces, axial_force_N=p_N
    )
    result = contact_kinematics(model, mount, poses, speeds, estimate)
    tip = model.tip_position(q[:, 0], q[:, 1])
    assert np.all(0.015 - tip[:, 0] > 1e-7)  # foreshortening u(L) is in e_r
    np.testing.assert_allclose(result.point_m, contact_point(poses, tip, mount))
    tip_rate = model.tip_velocity(q[:, 0], q[:, 1], qdot[:, 0], qdot[:, 1])
    np.testing.assert_allclose(result.velocity_mps, contact_velocity(poses, speeds, tip, tip_rate, mount))
    force_nozzle = np.column_stack([-p_N, forces])
    np.testing.assert_allclose(result.force_N, contact_force_world(poses, force_nozzle, mount))
    np.testing.assert_allclose(np.linalg.norm(result.force_N, axis=1), np.linalg.norm(force_nozzle, axis=1))
    np.testing.assert_allclose(result.nozzle_axis, nozzle_axis_world(poses, mount))
    # The contact point lies |e_r| beyond the nozzle root along the deflected direction.
    root = poses[:, :3] + Rotation.from_rotvec(poses[:, 3:]).apply(np.tile(mount.r_tcp_nozzle_m, (3, 1)))
    np.testing.assert_allclose(np.linalg.norm(result.point_m - root, axis=1), np.linalg.norm(tip, axis=1))


def test_bad_shapes_name_the_argument() -> None:
    mount = ToolMount()
    pose = np.zeros((2, 6))
    with pytest.raises(ValueError, match="tcp_pose"):
        contact_point(np.zeros((2, 7)), np.zeros((2, 3)), mount)
    with pytest.raises(ValueError, match="tip_nozzle_m"):
        contact_point(pose, np.zeros((3, 3)), mount)
    with pytest.raises(ValueError, match="tcp_speed"):
        contact_velocity(pose, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)), mount)
    with pytest.raises(ValueError, match="sample counts"):
        contact_velocity(pose, np.zeros((2, 6)), np.zeros((2, 3)), np.zeros((1, 3)), mount)
    with pytest.raises(ValueError, match="contact_force_nozzle_N"):
        contact_force_world(pose, np.zeros((1, 3)), mount)


def test_pipeline_on_a_tilted_plane_recovers_the_normal() -> None:
    """Tool pointing down slides at 45 deg across a 20 deg plane; the nozzle bends under the contact
    force (static, p-dependent compliance). Contact kinematics -> normal estimator must recover the plane."""
    model, mount = BeamModel(BeamParameters()), ToolMount()
    plane = PlaneSurface.tilted(20.0, point_m=(0.4, -0.1, 0.2))
    level = np.array([1.0, 0.0, 0.0])
    direction = (level + np.cross(plane.unit_normal, level)) / np.sqrt(2.0)
    rate_hz, n = 500.0, 500
    t = np.arange(n) / rate_hz
    tip_world = plane.point_m + np.outer(t, 0.02 * direction)
    force_world = 2.0 * plane.unit_normal - 0.3 * 2.0 * direction  # 2 N normal, Coulomb mu = 0.3
    rotvec = np.array([np.pi, 0.0, 0.0])
    r_world_nozzle = Rotation.from_rotvec(rotvec).as_matrix() @ mount.R_tcp_nozzle
    force_nozzle = r_world_nozzle.T @ force_world  # (-p, f_y, f_z)
    p_N = -force_nozzle[0]
    assert p_N > 1.5  # pressing: compression
    q_y, q_z = model.static_deflection(force_nozzle[1], p_N), model.static_deflection(force_nozzle[2], p_N)
    tip_nozzle = model.tip_position(q_y, q_z)
    lever = Rotation.from_rotvec(rotvec).apply(mount.r_tcp_nozzle_m) + r_world_nozzle @ tip_nozzle
    poses = np.column_stack([tip_world - lever, np.tile(rotvec, (n, 1))])
    speeds = np.tile(np.concatenate([0.02 * direction, np.zeros(3)]), (n, 1))
    q = np.tile(np.stack([q_y, q_z]), (n, 1, 1))
    estimate = DeflectionEstimate(
        q=q,
        qdot=np.zeros_like(q),
        tip_deflection_m=q[:, :, -2],
        tip_force_N=np.tile(force_nozzle[1:], (n, 1)),
        axial_force_N=np.full(n, p_N),
    )
    kinematics = contact_kinematics(model, mount, poses, speeds, estimate)
    np.testing.assert_allclose(kinematics.point_m, tip_world, atol=1e-15)
    np.testing.assert_allclose(kinematics.force_N, np.tile(force_world, (n, 1)), atol=1e-14)
    np.testing.assert_allclose(plane.height_above(kinematics.point_m), 0.0, atol=1e-15)
    estimator = NormalEstimator(NormalEstimatorConfig(), initial_normal=-kinematics.nozzle_axis[0])
    normals = estimator.update(kinematics.velocity_mps, kinematics.force_N, np.ones(n, bool), 1.0 / rate_hz)
    assert angle_between_deg(normals[0], plane.unit_normal) > 19.0
    assert angle_between_deg(normals[-1], plane.unit_normal) < 2.0
