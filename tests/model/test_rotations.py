"""The numpy quaternion forms against scipy's Rotation (the reference implementation)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flexserve.model.rotations import (
    quat_conjugate,
    quat_from_rotvec,
    quat_multiply,
    quat_rotate,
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


def test_products_rotations_and_matrices_match_scipy():
    a, b = Rotation.random(100, random_state=1), Rotation.random(100, random_state=2)
    np.testing.assert_allclose(quat_to_matrix(quat_multiply(a.as_quat(), b.as_quat())), (a * b).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(quat_to_matrix(quat_conjugate(a.as_quat())), a.inv().as_matrix(), atol=1e-12)
    v = RNG.normal(size=(100, 3))
    np.testing.assert_allclose(quat_rotate(a.as_quat(), v), a.apply(v), atol=1e-12)
