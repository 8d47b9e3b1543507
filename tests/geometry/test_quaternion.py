import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.errors import InputError
from geometry import (
    make_pose,
    pose_to_tum,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_rotation,
    quat_xyzw_to_wxyz,
    rotation_to_quat_xyzw,
    tum_to_pose,
)


def random_quats_with_small_w(rng, n):
    """Random unit quaternions (x, y, z, w), a third of them with w exactly 0 or within 1e-9 of it."""
    q = Rotation.random(n, random_state=rng).as_quat()
    third = n // 3
    q[:third, 3] = rng.choice([0.0, 1e-9, -1e-9], size=third)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def same_rotation(q1, q2):
    """Whether unit quaternions agree up to the q/-q ambiguity."""
    return np.all(np.abs(np.abs(np.sum(q1 * q2, axis=-1)) - 1.0) < 1e-12)


@pytest.fixture
def rng():
    return np.random.default_rng(11)


def test_quat_to_rotation_matches_scipy_scalar_last(rng):
    q = random_quats_with_small_w(rng, 1000)
    np.testing.assert_allclose(quat_xyzw_to_rotation(q), Rotation.from_quat(q).as_matrix(), atol=1e-14)


def test_quat_to_rotation_normalises(rng):
    q = random_quats_with_small_w(rng, 10)
    np.testing.assert_allclose(quat_xyzw_to_rotation(3.5 * q), quat_xyzw_to_rotation(q), atol=1e-15)


def test_rotation_to_quat_round_trips_against_scipy(rng):
    q = random_quats_with_small_w(rng, 1000)
    R = Rotation.from_quat(q).as_matrix()
    recovered = rotation_to_quat_xyzw(R)
    assert same_rotation(recovered, q)
    np.testing.assert_allclose(Rotation.from_quat(recovered).as_matrix(), R, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(recovered, axis=1), 1.0, atol=1e-15)


def test_rotation_to_quat_has_canonical_sign(rng):
    q = random_quats_with_small_w(rng, 1000)
    q[500:] *= -1.0
    recovered = rotation_to_quat_xyzw(quat_xyzw_to_rotation(q))
    assert np.all(recovered[:, 3] >= 0.0)
    expected = np.where(q[:, 3:] < 0.0, -q, q)
    nonzero_w = np.abs(q[:, 3]) > 1e-12
    np.testing.assert_allclose(recovered[nonzero_w], expected[nonzero_w], atol=1e-14)


def test_rotation_to_quat_known_values():
    half = np.sqrt(0.5)
    R = np.stack(
        [np.eye(3), np.diag([-1.0, -1.0, 1.0]), Rotation.from_euler("x", 90, degrees=True).as_matrix()]
    )
    expected = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, 0.0], [half, 0.0, 0.0, half]])
    np.testing.assert_allclose(rotation_to_quat_xyzw(R), expected, atol=1e-15)
    assert rotation_to_quat_xyzw(np.eye(3)).shape == (4,)


def test_tum_rows_round_trip(rng):
    q = random_quats_with_small_w(rng, 50)
    rows = np.c_[rng.normal(size=(50, 3)), np.where(q[:, 3:] < 0, -q, q)]
    T = tum_to_pose(rows)
    np.testing.assert_array_equal(T[:, :3, 3], rows[:, :3])
    np.testing.assert_allclose(T[:, :3, :3], Rotation.from_quat(rows[:, 3:]).as_matrix(), atol=1e-14)
    back = pose_to_tum(T)
    np.testing.assert_array_equal(back[:, :3], rows[:, :3])
    assert same_rotation(back[:, 3:], rows[:, 3:])
    np.testing.assert_allclose(tum_to_pose(back), T, atol=1e-14)


def test_pose_to_tum_column_order():
    T = make_pose(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(
        pose_to_tum(T[None]), [[1, 2, 3, 0, 0, np.sqrt(0.5), np.sqrt(0.5)]], atol=1e-15
    )


def test_zero_and_nonfinite_quaternions_are_rejected():
    with pytest.raises(InputError, match=r"q_xyzw.*zero-norm"):
        quat_xyzw_to_rotation(np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0]]))
    with pytest.raises(InputError, match=r"q_xyzw.*NaN"):
        quat_xyzw_to_rotation([np.nan, 0.0, 0.0, 1.0])
    with pytest.raises(InputError, match="zero-norm"):
        tum_to_pose(np.zeros((1, 7)))


def test_tum_rows_with_timestamp_column_are_rejected():
    with pytest.raises(InputError, match=r"rows must have shape \(\.\.\., 7\)"):
        tum_to_pose(np.zeros((3, 8)))


def test_wxyz_helpers_reorder_and_invert_each_other(rng):
    q_xyzw = rng.normal(size=(5, 4))
    q_wxyz = quat_xyzw_to_wxyz(q_xyzw)
    np.testing.assert_array_equal(q_wxyz[:, 0], q_xyzw[:, 3])
    np.testing.assert_array_equal(q_wxyz[:, 1:], q_xyzw[:, :3])
    np.testing.assert_array_equal(quat_wxyz_to_xyzw(q_wxyz), q_xyzw)
