import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from core.errors import InputError
from geometry import (
    check_rigid,
    compose,
    exp_se3,
    exp_so3,
    hat,
    inverse,
    log_se3,
    log_so3,
    make_pose,
    project_to_so3,
    transform_points,
    vee,
)


def random_rotvecs(rng, n, angles):
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axes * np.asarray(angles, dtype=float).reshape(-1, 1)


def random_poses(rng, n):
    return make_pose(Rotation.random(n, random_state=rng).as_matrix(), rng.normal(size=(n, 3)))


def twist_matrix(xi):
    X = np.zeros((4, 4))
    X[:3, :3] = hat(xi[3:])
    X[:3, 3] = xi[:3]
    return X


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_hat_is_cross_product_and_vee_inverts_it(rng):
    w, v = rng.normal(size=(2, 5, 3))
    np.testing.assert_allclose((hat(w) @ v[..., None])[..., 0], np.cross(w, v), atol=1e-15)
    np.testing.assert_array_equal(vee(hat(w)), w)


@pytest.mark.parametrize(
    "angle", [0.0, 1e-9, 1e-5, 1e-3, 0.3, 2.0, np.pi - 1e-2, np.pi - 1e-6, np.pi - 1e-12]
)
def test_log_so3_inverts_exp_so3(rng, angle):
    phi = random_rotvecs(rng, 50, np.full(50, angle))
    recovered = log_so3(exp_so3(phi))
    np.testing.assert_allclose(recovered, phi, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(recovered, axis=1), angle, rtol=1e-9, atol=1e-15)


def test_log_so3_at_exactly_pi_gives_angle_pi_and_same_rotation():
    R = np.stack([np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), exp_so3([0.0, 0.0, np.pi])])
    phi = log_so3(R)
    np.testing.assert_allclose(np.linalg.norm(phi, axis=1), np.pi, atol=1e-15)
    np.testing.assert_allclose(exp_so3(phi), R, atol=1e-15)
    # The axis is unique up to sign
    np.testing.assert_allclose(np.abs(phi), np.pi * np.abs(np.eye(3)), atol=1e-15)


def test_log_so3_angle_range_and_random_round_trip(rng):
    R = Rotation.random(1000, random_state=rng).as_matrix()
    phi = log_so3(R)
    assert np.all(np.linalg.norm(phi, axis=1) <= np.pi)
    np.testing.assert_allclose(exp_so3(phi), R, atol=1e-13)


def test_exp_so3_matches_scipy(rng):
    angles = np.concatenate([[0.0, 1e-9, 1e-4], rng.uniform(0, np.pi, 97)])
    phi = random_rotvecs(rng, 100, angles)
    np.testing.assert_allclose(exp_so3(phi), Rotation.from_rotvec(phi).as_matrix(), atol=1e-14)


def test_exp_so3_broadcasts_leading_dimensions(rng):
    phi = rng.normal(size=(2, 3, 3))
    R = exp_so3(phi)
    assert R.shape == (2, 3, 3, 3)
    np.testing.assert_allclose(R[1, 2], exp_so3(phi[1, 2]), atol=0)


def test_project_to_so3_returns_nearest_rotation(rng):
    R = Rotation.random(20, random_state=rng).as_matrix()
    noisy = R + 1e-3 * rng.normal(size=R.shape)
    projected = project_to_so3(noisy)
    np.testing.assert_allclose(
        projected @ np.swapaxes(projected, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-14
    )
    np.testing.assert_allclose(np.linalg.det(projected), 1.0, atol=1e-14)
    np.testing.assert_allclose(projected, R, atol=5e-3)
    # A reflection's nearest rotation has det +1, not -1
    assert np.linalg.det(project_to_so3(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-4, 0.5, 2.5, np.pi - 1e-6])
def test_exp_se3_matches_matrix_exponential_and_log_inverts_it(rng, angle):
    for _ in range(20):
        xi = np.concatenate([rng.normal(size=3), random_rotvecs(rng, 1, [angle])[0]])
        T = exp_se3(xi)
        np.testing.assert_allclose(T, scipy.linalg.expm(twist_matrix(xi)), atol=1e-12)
        np.testing.assert_allclose(log_se3(T), xi, rtol=1e-9, atol=1e-12)


def test_se3_maps_broadcast(rng):
    xi = rng.normal(size=(4, 2, 6))
    np.testing.assert_allclose(log_se3(exp_se3(xi)), xi, atol=1e-12)


def test_inverse_and_compose_identities(rng):
    T_a_b, T_b_c = random_poses(rng, 10), random_poses(rng, 10)
    T_b_a = inverse(T_a_b)
    np.testing.assert_allclose(compose(T_a_b, T_b_a), np.broadcast_to(np.eye(4), T_a_b.shape), atol=1e-14)
    np.testing.assert_allclose(inverse(T_b_a), T_a_b, atol=1e-15)
    np.testing.assert_allclose(inverse(compose(T_a_b, T_b_c)), compose(inverse(T_b_c), T_b_a), atol=1e-13)
    np.testing.assert_allclose(T_b_a, np.linalg.inv(T_a_b), atol=1e-13)


def test_transform_points_composes_like_sequential_application(rng):
    T_a_b, T_b_c = random_poses(rng, 2)
    p_c = rng.normal(size=(30, 3))
    sequential = transform_points(T_a_b, transform_points(T_b_c, p_c))
    np.testing.assert_allclose(transform_points(compose(T_a_b, T_b_c), p_c), sequential, atol=1e-13)
    homogeneous = (T_a_b @ np.c_[p_c, np.ones(30)].T).T[:, :3]
    np.testing.assert_allclose(transform_points(T_a_b, p_c), homogeneous, atol=1e-14)


def test_make_pose_broadcasts_a_single_rotation():
    T = make_pose(np.eye(3), np.arange(6.0).reshape(2, 3))
    assert T.shape == (2, 4, 4)
    np.testing.assert_array_equal(T[1, :3, 3], [3.0, 4.0, 5.0])
    np.testing.assert_array_equal(T[:, 3], [[0, 0, 0, 1]] * 2)


def test_check_rigid_accepts_valid_poses_as_float64(rng):
    T = random_poses(rng, 3).astype(np.float32).astype(np.float64)
    out = check_rigid(T.tolist(), name="T_world_cam", atol=1e-6)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, T)


def _bad_poses():
    nan = np.eye(4)
    nan[1, 3] = np.nan
    scaled = np.eye(4)
    scaled[:3, :3] *= 1.01
    bottom = np.eye(4)
    bottom[3, 0] = 0.5
    reflection = np.diag([1.0, 1.0, -1.0, 1.0])
    return {"NaN": nan, "orthonormal": scaled, "bottom row": bottom, "determinant -1": reflection}


@pytest.mark.parametrize("problem", list(_bad_poses()))
def test_check_rigid_rejects_invalid_poses_naming_the_parameter(problem):
    T = np.stack([np.eye(4), _bad_poses()[problem]])
    with pytest.raises(InputError, match=problem) as info:
        check_rigid(T, name="T_body_cam")
    assert "T_body_cam" in str(info.value)
    assert "index (1,)" in str(info.value)


def test_check_rigid_rejects_wrong_shape():
    with pytest.raises(InputError, match=r"T_x must have shape \(\.\.\., 4, 4\)"):
        check_rigid(np.eye(3), name="T_x")
