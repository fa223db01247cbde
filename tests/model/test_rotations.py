"""The numpy quaternion forms against scipy's Rotation (the reference implementation)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flexserve.model.rotations import (
    continuous_quaternions,
    quat_from_rotvec,
    quat_multiply,
    quat_slerp,
    quat_to_matrix,
    rotvec_from_quat,
)

pytestmark = pytest.mark.unit
RNG = np.random.default_rng(3)
ROTVECS = np.vstack([RNG.normal(size=(200, 3)), np.zeros((1, 3)), [[1e-12, 0, 0], [np.pi, 0, 0], [0, 0, -np.pi + 1e-9]]])


def test_exp_log_match_scipy():
    np.testing.assert_allclose(quat_from_rotvec(ROTVECS) * np.sign(quat_from_rotvec(ROTVECS)[:, 3:] + 1e-300),
                               Rotation.from_rotvec(ROTVECS).as_quat() * np.sign(Rotation.from_rotvec(ROTVECS).as_quat()[:, 3:] + 1e-300),
                               atol=1e-12)
    quats = Rotation.from_rotvec(ROTVECS).as_quat()
    expected = Rotation.from_quat(quats).as_rotvec()
    got = rotvec_from_quat(quats)
    same = np.isclose(np.linalg.norm(expected, axis=1), np.pi)  # at pi, r and -r are one rotation
    np.testing.assert_allclose(got[~same], expected[~same], atol=1e-10)
    np.testing.assert_allclose(Rotation.from_rotvec(got).as_matrix(), Rotation.from_quat(quats).as_matrix(), atol=1e-10)


def test_product_matches_scipy():
    a, b = Rotation.random(100, random_state=1), Rotation.random(100, random_state=2)
    np.testing.assert_allclose(Rotation.from_quat(quat_multiply(a.as_quat(), b.as_quat())).as_matrix(), (a * b).as_matrix(), atol=1e-12)


def test_product_with_one_quaternion_for_all_rows_matches_scipy():
    a, b = Rotation.random(100, random_state=7), Rotation.random(random_state=8)
    np.testing.assert_allclose(Rotation.from_quat(quat_multiply(a.as_quat(), b.as_quat())).as_matrix(), (a * b).as_matrix(), atol=1e-12)


def test_matrix_matches_scipy_also_for_unnormalised_quaternions():
    """The chordal mean of a window's quaternions goes in unnormalised: normalised as scipy does."""
    quats = Rotation.random(100, random_state=9).as_quat() * RNG.uniform(0.2, 3.0, (100, 1))
    np.testing.assert_allclose(quat_to_matrix(quats), Rotation.from_quat(quats).as_matrix(), atol=1e-14)
    assert quat_to_matrix(np.zeros((0, 4))).shape == (0, 3, 3)


def test_continuous_quaternions_keep_one_hemisphere_and_the_rotations():
    quats = Rotation.random(50, random_state=4).as_quat()
    previous = Rotation.random(random_state=5).as_quat()
    continuous = continuous_quaternions(quats, previous)
    assert (np.vecdot(continuous, np.vstack([previous, continuous[:-1]])) >= 0).all()
    np.testing.assert_allclose(Rotation.from_quat(continuous).as_matrix(), Rotation.from_quat(quats).as_matrix(), atol=1e-12)


def test_slerp_matches_scipy_including_nearly_equal_rotations():
    start = Rotation.random(200, random_state=6)
    steps = np.vstack([RNG.normal(size=(100, 3)) * 0.5, RNG.normal(size=(100, 3)) * 1e-9])  # large and tiny arcs
    end = Rotation.from_rotvec(steps) * start
    fraction = RNG.uniform(0, 1, 200)
    a, b = start.as_quat(), end.as_quat()
    b = np.where(np.vecdot(a, b)[:, None] < 0, -b, b)  # each pair in one hemisphere
    got = Rotation.from_quat(quat_slerp(a, b, fraction))
    expected = Rotation.from_rotvec(steps * fraction[:, None]) * start  # along the great arc
    assert (got.inv() * expected).magnitude().max() < 1e-12
    np.testing.assert_allclose(np.linalg.norm(quat_slerp(a, b, fraction), axis=1), 1.0, atol=1e-15)
