"""Rigid-body helpers (pinocchio underneath) against independent computations."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sipnav.frames import inv_T, make_T, pose_distance, pose_error, rot_x, rot_y, rot_z


def random_T(rng):
    return make_T(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3))


def test_inverse_and_elementary_rotations():
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = random_T(rng)
        np.testing.assert_allclose(inv_T(T) @ T, np.eye(4), atol=1e-12)
    for f, axis in ((rot_x, [1, 0, 0]), (rot_y, [0, 1, 0]), (rot_z, [0, 0, 1])):
        np.testing.assert_allclose(f(0.3), Rotation.from_rotvec(0.3 * np.array(axis, float)).as_matrix(), atol=1e-15)


def test_pose_error_and_distance_match_scipy():
    rng = np.random.default_rng(1)
    for _ in range(20):
        A, B = random_T(rng), random_T(rng)
        dp, dr = pose_error(A, B)
        np.testing.assert_allclose(dp, B[:3, 3] - A[:3, 3])
        np.testing.assert_allclose(dr, Rotation.from_matrix(B[:3, :3] @ A[:3, :3].T).as_rotvec(), atol=1e-9)
        d, angle = pose_distance(A, B)
        assert d == pytest.approx(np.linalg.norm(dp)) and angle == pytest.approx(np.linalg.norm(dr), abs=1e-9)


def test_small_rotations_are_measured_accurately():
    """An arccos of the trace loses them (arccos(1 - 5e-19) is 0 in floating point); log3 does not."""
    T = make_T(rot_z(1e-9))
    assert pose_distance(np.eye(4), T)[1] == pytest.approx(1e-9, rel=1e-6)
    np.testing.assert_allclose(pose_error(np.eye(4), T)[1], [0, 0, 1e-9], rtol=1e-6)
