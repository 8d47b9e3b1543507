import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from core.errors import InputError
from geometry import Trajectory, TrajectoryRangeError, compose, exp_so3, inverse, make_pose


def random_trajectory(rng, n, start_us=1_000_000):
    t_us = start_us + np.cumsum(rng.integers(1, 50_000, size=n))
    T = make_pose(Rotation.random(n, random_state=rng).as_matrix(), rng.normal(size=(n, 3)))
    return Trajectory(t_us, T)


def two_knot_trajectory():
    """Identity at t = 0 and a 90° turn about z with translation (2, 4, -6) at t = 1 s."""
    T1 = make_pose(exp_so3([0.0, 0.0, np.pi / 2]), [2.0, 4.0, -6.0])
    return Trajectory(np.array([0, 1_000_000]), np.stack([np.eye(4), T1]))


@pytest.fixture
def rng():
    return np.random.default_rng(3)


def test_interpolation_is_exact_at_knots(rng):
    traj = random_trajectory(rng, 20)
    np.testing.assert_array_equal(traj.interpolate(traj.t_us), traj.T_world_body)
    np.testing.assert_array_equal(traj.interpolate(traj.end_us), traj.T_world_body[-1])


def test_midpoint_is_hand_computed_lerp_and_slerp():
    T = two_knot_trajectory().interpolate(500_000)
    c = np.sqrt(0.5)
    np.testing.assert_allclose(T[:3, :3], [[c, -c, 0.0], [c, c, 0.0], [0.0, 0.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0, -3.0], atol=1e-15)
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])


def test_quarter_point_rotates_a_quarter_of_the_angle():
    T = two_knot_trajectory().interpolate(250_000)
    np.testing.assert_allclose(Rotation.from_matrix(T[:3, :3]).as_rotvec(), [0, 0, np.pi / 8], atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [0.5, 1.0, -1.5], atol=1e-15)


def test_interpolation_agrees_with_scipy_slerp_and_linear_interp(rng):
    traj = random_trajectory(rng, 30)
    query = rng.integers(traj.start_us, traj.end_us + 1, size=500)
    T = traj.interpolate(query)
    slerp = Slerp(traj.t_us.astype(float), Rotation.from_matrix(traj.T_world_body[:, :3, :3]))
    np.testing.assert_allclose(T[:, :3, :3], slerp(query.astype(float)).as_matrix(), atol=1e-12)
    for axis in range(3):
        expected = np.interp(query, traj.t_us, traj.positions[:, axis])
        np.testing.assert_allclose(T[:, axis, 3], expected, atol=1e-12)


def test_scalar_and_vector_queries_agree(rng):
    traj = random_trajectory(rng, 5)
    query = np.array([traj.start_us + 17, traj.end_us - 3])
    vector = traj.interpolate(query)
    assert vector.shape == (2, 4, 4)
    assert traj.interpolate(int(query[1])).shape == (4, 4)
    np.testing.assert_array_equal(traj.interpolate(query[1]), vector[1])
    np.testing.assert_array_equal(traj.interpolate(np.int64(query[0])), vector[0])


def test_single_knot_trajectory_only_answers_its_own_time():
    traj = Trajectory(np.array([42]), np.eye(4)[None])
    np.testing.assert_array_equal(traj.interpolate([42, 42]), np.stack([np.eye(4)] * 2))
    with pytest.raises(TrajectoryRangeError):
        traj.interpolate(43)


def test_out_of_range_message_states_both_ranges():
    traj = Trajectory(np.array([1_000_000, 2_500_000]), np.stack([np.eye(4)] * 2))
    with pytest.raises(TrajectoryRangeError) as info:
        traj.interpolate(np.array([1_200_000, 2_500_001]))
    message = str(info.value)
    assert "[1.200000 s, 2.500001 s]" in message
    assert "[1.000000 s, 2.500000 s]" in message
    assert isinstance(info.value, InputError)
    with pytest.raises(TrajectoryRangeError, match=r"\[0.999999 s, 0.999999 s\]"):
        traj.interpolate(999_999)


@pytest.mark.parametrize(("t_us", "index"), [([0, 10, 5, 20], 2), ([0, 10, 10, 20], 2), ([3, 3], 1)])
def test_unsorted_or_duplicate_timestamps_name_the_index(t_us, index):
    with pytest.raises(InputError, match=rf"t_us\[{index}\] = .* is not greater than t_us\[{index - 1}\]"):
        Trajectory(np.array(t_us), np.stack([np.eye(4)] * len(t_us)))


def test_timestamps_must_be_integral_microseconds():
    with pytest.raises(InputError, match=r"t_us must hold integral microseconds; t_us\[1\] = 10.5"):
        Trajectory(np.array([0.0, 10.5]), np.stack([np.eye(4)] * 2))
    traj = Trajectory(np.array([0.0, 10.0]), np.stack([np.eye(4)] * 2))
    assert traj.t_us.dtype == np.int64
    with pytest.raises(InputError, match=r"t_us must hold integral microseconds; t_us = 5\.5"):
        traj.interpolate(5.5)


def test_constructor_rejects_bad_shapes_and_poses():
    with pytest.raises(InputError, match="non-empty 1-D"):
        Trajectory(np.array([], dtype=np.int64), np.zeros((0, 4, 4)))
    with pytest.raises(InputError, match=r"T_world_body must have shape \(2, 4, 4\)"):
        Trajectory(np.array([0, 1]), np.stack([np.eye(4)] * 3))
    bad = np.stack([np.eye(4), 2.0 * np.eye(4)])
    with pytest.raises(InputError, match="T_world_body"):
        Trajectory(np.array([0, 1]), bad)


def test_right_multiply_at_knots_equals_products(rng):
    traj = random_trajectory(rng, 8)
    T_body_cam = make_pose(exp_so3([0.1, -0.2, 0.3]), [0.05, 0.0, -0.02])
    cam = traj.right_multiply(T_body_cam)
    np.testing.assert_array_equal(cam.t_us, traj.t_us)
    np.testing.assert_allclose(cam.T_world_body, traj.T_world_body @ T_body_cam, atol=1e-15)
    with pytest.raises(InputError, match="T_body_cam"):
        traj.right_multiply(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_left_multiply_and_relative_to_first(rng):
    traj = random_trajectory(rng, 6)
    T_new_world = make_pose(exp_so3([0.0, 0.4, 0.0]), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(
        traj.left_multiply(T_new_world).T_world_body, T_new_world @ traj.T_world_body, atol=1e-14
    )
    rel = traj.relative_to_first()
    np.testing.assert_allclose(rel.T_world_body[0], np.eye(4), atol=1e-14)
    np.testing.assert_allclose(
        rel.T_world_body[3], compose(inverse(traj.T_world_body[0]), traj.T_world_body[3]), atol=1e-14
    )


def test_arrays_are_read_only_copies(rng):
    t_us = np.array([0, 10, 20])
    poses = np.stack([np.eye(4)] * 3)
    traj = Trajectory(t_us, poses)
    t_us[0] = -5
    poses[0, 0, 3] = 9.0
    assert traj.start_us == 0
    assert traj.T_world_body[0, 0, 3] == 0.0
    for arr in (traj.t_us, traj.T_world_body, traj.positions):
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 1


def test_covers_and_slice_time(rng):
    t = np.arange(10) * 1_000
    traj = Trajectory(t, random_trajectory(rng, 10).T_world_body)
    assert traj.covers(0, 9_000)
    assert not traj.covers(-1, 9_000)
    assert not traj.covers(0, 9_001)
    part = traj.slice_time(2_000, 5_000)
    np.testing.assert_array_equal(part.t_us, t[2:6])
    np.testing.assert_array_equal(part.T_world_body, traj.T_world_body[2:6])
    np.testing.assert_array_equal(traj.slice_time(2_001, 4_999).t_us, t[3:5])
    with pytest.raises(TrajectoryRangeError, match=r"No pose .*\[0.002001 s, 0.002999 s\]"):
        traj.slice_time(2_001, 2_999)
    with pytest.raises(InputError, match=r"t0_us .* must not exceed t1_us"):
        traj.covers(10, 5)


def test_len_and_time_range(rng):
    traj = Trajectory(np.array([-1_500_000, 2_000_001]), np.stack([np.eye(4)] * 2))
    assert len(traj) == 2
    assert traj.time_range_s == "[-1.500000 s, 2.000001 s]"
    assert "2 poses" in repr(traj)
