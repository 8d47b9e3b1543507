"""DSI construction (EMVS / MC-EMVS back-projection) against geometry computed from scratch.

The reference rules are those of EMVS / MC-EMVS: packets of 1024 events posed
at the middle event, one homography to the far plane Z0, a homothety about the epipole per plane,
and EMVS' bilinear vote with its bounds rule.
"""

import numba
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from events import EventArray
from geometry.camera import CameraModel, PinholeCamera
from geometry.trajectory import Trajectory
from mapping.depth_planes import DepthPlanes
from mapping.dsi import DsiGrid, PosedCamera, _packet_geometry, accumulate_dsi, reference_view_pose

W, H = 40, 30
ZMIN, ZMAX, D = 1.0, 5.0, 8


def pose(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def plane_depths(zmin, zmax, d):
    """Inverse-depth planes, far first, written out by hand: 1 / (1/zmax + k (1/zmin - 1/zmax) / d)."""
    step = (1.0 / zmin - 1.0 / zmax) / d
    return np.array([1.0 / (1.0 / zmax + k * step) for k in range(d)])


def virtual_camera():
    return PinholeCamera(30.0, 30.0, 19.5, 14.5, (W, H))


def distorted_sensor():
    K = np.array([[33.0, 0.0, 20.4], [0.0, 32.5, 14.7], [0.0, 0.0, 1.0]])
    return CameraModel(K, np.array([-0.08, 0.02, 0.001, -0.002]), "radtan", (W, H))


K_EV = np.array([[31.0, 0.0, 20.1], [0.0, 30.5, 14.6], [0.0, 0.0, 1.0]])


def moving_trajectory():
    t = np.array([0, 250_000, 500_000, 750_000, 1_000_000])
    s = t / 1e6
    T = np.stack(
        [
            pose([0.03 * si, -0.05 * si + 0.02, 0.02 * si], [0.5 * si - 0.25, 0.1 * np.sin(3 * si), 0.1 * si])
            for si in s
        ]
    )
    return Trajectory(t, T)


def random_events(rng, n, x_range=(0, W), y_range=(0, H), t_range=(0, 1_000_000)):
    t = np.sort(rng.integers(t_range[0], t_range[1] + 1, size=n))
    x = rng.integers(*x_range, size=n)
    y = rng.integers(*y_range, size=n)
    p = rng.choice([-1, 1], size=n)
    return EventArray(t, x, y, p, (W, H))


def naive_dsi(events, table, K_ev, trajectory, camera, T_world_rv, depths, voting, packet_size=1024):
    """Plain NumPy EMVS back-projection, written from the reference description (float64 votes)."""
    num_planes = len(depths)
    votes = np.zeros((num_planes, camera.height, camera.width))
    Kv = camera.K
    Kv_inv = np.linalg.inv(Kv)
    z0 = depths[0]
    n = len(events)
    for start in range(0, n, packet_size):
        stop = min(start + packet_size, n)
        mid = start + (stop - start) // 2
        T_world_ev = trajectory.interpolate(int(events.t_us[mid]))
        T_ev_rv = np.linalg.inv(T_world_ev) @ T_world_rv
        R, t = T_ev_rv[:3, :3], T_ev_rv[:3, 3]
        # Homography virtual px on plane Z0 -> event px, inverted: event px -> virtual px on Z0.
        G = K_ev @ (z0 * R + np.outer(t, [0.0, 0.0, 1.0])) @ Kv_inv
        Hm = np.linalg.inv(G)
        xs = events.x[start:stop].astype(np.int64)
        ys = events.y[start:stop].astype(np.int64)
        u = table[ys, xs, 0].astype(np.float64)
        v = table[ys, xs, 1].astype(np.float64)
        w = Hm[2, 0] * u + Hm[2, 1] * v + Hm[2, 2]
        x0 = ((Hm[0, 0] * u + Hm[0, 1] * v + Hm[0, 2]) / w).astype(np.float32)
        y0 = ((Hm[1, 0] * u + Hm[1, 1] * v + Hm[1, 2]) / w).astype(np.float32)
        # Homothety about the epipole e (the event camera centre C seen from the RV).
        C = -R.T @ t
        ex = Kv[0, 0] * C[0] / C[2] + Kv[0, 2]
        ey = Kv[1, 1] * C[1] / C[2] + Kv[1, 2]
        for k, Z in enumerate(depths):
            s = z0 * (Z - C[2]) / (Z * (z0 - C[2]))
            a = np.float32(s)
            X = a * x0 + np.float32((1.0 - s) * ex)  # float32 arithmetic, as the kernel
            Y = a * y0 + np.float32((1.0 - s) * ey)
            plane = votes[k]
            if voting == "bilinear":
                ix = np.floor(X).astype(np.int64)
                iy = np.floor(Y).astype(np.int64)
                ok = (X >= 0) & (Y >= 0) & (ix + 1 < camera.width) & (iy + 1 < camera.height)
                X, Y, ix, iy = X[ok], Y[ok], ix[ok], iy[ok]
                fx = X - ix.astype(np.float32)
                fy = Y - iy.astype(np.float32)
                one = np.float32(1.0)
                np.add.at(plane, (iy, ix), (one - fx) * (one - fy))
                np.add.at(plane, (iy, ix + 1), fx * (one - fy))
                np.add.at(plane, (iy + 1, ix), (one - fx) * fy)
                np.add.at(plane, (iy + 1, ix + 1), fx * fy)
            else:
                ix = np.floor(X + np.float32(0.5)).astype(np.int64)
                iy = np.floor(Y + np.float32(0.5)).astype(np.int64)
                ok = (ix >= 0) & (iy >= 0) & (ix < camera.width) & (iy < camera.height)
                np.add.at(plane, (iy[ok], ix[ok]), 1.0)
    return votes


@pytest.fixture(scope="module")
def setup():
    sensor = distorted_sensor()
    table = sensor.undistortion_table(K_EV)
    trajectory = moving_trajectory()
    camera = virtual_camera()
    T_world_rv = pose([0.01, -0.015, 0.005], [0.0, 0.01, 0.0])
    grid = DsiGrid(camera, DepthPlanes(ZMIN, ZMAX, D), T_world_rv)
    return {
        "sensor": sensor,
        "table": table,
        "trajectory": trajectory,
        "camera": camera,
        "grid": grid,
        "posed": PosedCamera(table, trajectory),
    }


# --- (a) per-plane homothety == per-plane homography ---------------------------------------------


def test_homothety_equals_each_planes_own_homography():
    rng = np.random.default_rng(11)
    camera = PinholeCamera(30.0, 28.0, 19.5, 14.5, (W, H))  # fx != fy: the transfer is per axis
    planes = DepthPlanes(ZMIN, ZMAX, D)
    depths = plane_depths(ZMIN, ZMAX, D)
    T_world_rv = pose(rng.uniform(-0.5, 0.5, 3), rng.uniform(-1, 1, 3))
    num_poses = 6
    T_rv_ev = np.stack(
        [pose(rng.uniform(-0.15, 0.15, 3), rng.uniform(-0.3, 0.3, 3)) for _ in range(num_poses)]
    )
    T_world_ev = T_world_rv @ T_rv_ev
    grid = DsiGrid(camera, planes, T_world_rv)
    homographies, scale, shift_x, shift_y = _packet_geometry(T_world_ev, grid, K_EV)
    assert homographies.shape == (num_poses, 3, 3) and scale.shape == (num_poses, D)
    assert scale.dtype == np.float32

    u = rng.uniform(0, W, 200)
    v = rng.uniform(0, H, 200)
    uv1 = np.stack([u, v, np.ones_like(u)])
    Kv_inv = np.linalg.inv(camera.K)
    for p in range(num_poses):
        T_ev_rv = np.linalg.inv(T_world_ev[p]) @ T_world_rv
        R, t = T_ev_rv[:3, :3], T_ev_rv[:3, 3]
        q0 = homographies[p] @ uv1
        x0, y0 = q0[0] / q0[2], q0[1] / q0[2]
        for k, Z in enumerate(depths):
            Hk = np.linalg.inv(K_EV @ (Z * R + np.outer(t, [0.0, 0.0, 1.0])) @ Kv_inv)
            q = Hk @ uv1
            X, Y = q[0] / q[2], q[1] / q[2]
            X_h = np.float64(scale[p, k]) * x0 + np.float64(shift_x[p, k])
            Y_h = np.float64(scale[p, k]) * y0 + np.float64(shift_y[p, k])
            np.testing.assert_allclose(X_h, X, rtol=0, atol=1e-3)
            np.testing.assert_allclose(Y_h, Y, rtol=0, atol=1e-3)
        # Plane 0 itself: scale 1, no shift.
        np.testing.assert_allclose(scale[p, 0], 1.0, rtol=1e-7)
        np.testing.assert_allclose([shift_x[p, 0], shift_y[p, 0]], 0.0, atol=1e-6)


def test_sideways_translation_is_plain_disparity():
    # Event camera b metres to the right of the RV, same orientation and intrinsics: a raw pixel u
    # sees the point of virtual column x = u + f b / Z on the plane at depth Z.
    camera = virtual_camera()
    b = 0.2
    grid = DsiGrid(camera, DepthPlanes(ZMIN, ZMAX, D), np.eye(4))
    T_world_ev = pose([0, 0, 0], [b, 0, 0])[None]
    homographies, scale, shift_x, shift_y = _packet_geometry(T_world_ev, grid, camera.K)
    depths = plane_depths(ZMIN, ZMAX, D)
    np.testing.assert_allclose(scale[0], 1.0, rtol=1e-7)
    np.testing.assert_allclose(shift_x[0], 30.0 * b * (1.0 / depths - 1.0 / ZMAX), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(shift_y[0], 0.0, atol=1e-6)
    x0 = homographies[0] @ np.array([7.0, 9.0, 1.0])
    np.testing.assert_allclose(x0[:2] / x0[2], [7.0 + 30.0 * b / ZMAX, 9.0], atol=1e-12)


# --- (b) rays through a known 3-D point ------------------------------------------------------------


def undistorted_setup(T_world_ev_knots, t_knots):
    camera = virtual_camera()
    sensor = CameraModel(camera.K, np.zeros(0), "none", (W, H))
    table = sensor.undistortion_table(camera.K)
    return camera, PosedCamera(table, Trajectory(t_knots, T_world_ev_knots))


def test_single_pose_ray_votes_at_the_points_of_the_ray():
    T_world_ev = pose([0.02, -0.03, 0.01], [0.1, -0.05, 0.08])
    camera, posed = undistorted_setup(np.stack([T_world_ev, T_world_ev]), np.array([0, 100]))
    grid = DsiGrid(camera, DepthPlanes(ZMIN, ZMAX, D), np.eye(4))  # RV = world
    u, v, n = 22, 13, 10
    events = EventArray(np.arange(n), np.full(n, u), np.full(n, v), np.ones(n), (W, H))
    votes = accumulate_dsi(events, posed, grid).votes

    # The event ray in the RV (= world) frame: c + lam * d.
    R, c = T_world_ev[:3, :3], T_world_ev[:3, 3]
    d = R @ np.linalg.solve(camera.K, [u, v, 1.0])
    for k, Z in enumerate(plane_depths(ZMIN, ZMAX, D)):
        point = c + (Z - c[2]) / d[2] * d  # the ray's point on the plane Z = Z_k
        x, y = camera.fx * point[0] / Z + camera.cx, camera.fy * point[1] / Z + camera.cy
        assert 0 <= x < W - 1 and 0 <= y < H - 1
        ix, iy = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - ix, y - iy
        expected = np.zeros((H, W))
        expected[iy, ix] = (1 - fx) * (1 - fy)
        expected[iy, ix + 1] = fx * (1 - fy)
        expected[iy + 1, ix] = (1 - fx) * fy
        expected[iy + 1, ix + 1] = fx * fy
        np.testing.assert_allclose(votes[k], n * expected, rtol=0, atol=1e-3)
        # The peak of the plane is the voxel nearest to the ray's point.
        assert np.unravel_index(np.argmax(votes[k]), (H, W)) == (round(y), round(x))


def test_rays_from_several_poses_peak_at_the_points_voxel():
    depths = plane_depths(ZMIN, ZMAX, D)
    k_star, y_star, x_star = 5, 14, 20
    f = virtual_camera().fx
    Z = depths[k_star]
    # Cameras shifted b_i along x see the point (on voxel (k*, y*, x*) of the RV) at integer pixels.
    disparities = [-6, -3, 3, 6]
    baselines = [dd * Z / f for dd in disparities]
    t_knots = np.array([1000 * i for i in range(len(disparities))])
    knots = np.stack([pose([0, 0, 0], [b, 0, 0]) for b in baselines])
    camera, posed = undistorted_setup(knots, t_knots)
    grid = DsiGrid(camera, DepthPlanes(ZMIN, ZMAX, D), np.eye(4))
    per_pose = 4
    t = np.repeat(t_knots, per_pose)
    x = np.repeat([x_star - dd for dd in disparities], per_pose)
    y = np.full(t.size, y_star)
    events = EventArray(t, x, y, np.ones(t.size), (W, H))
    votes = accumulate_dsi(events, posed, grid, packet_size=per_pose).votes

    assert np.unravel_index(np.argmax(votes), votes.shape) == (k_star, y_star, x_star)
    np.testing.assert_allclose(votes[k_star, y_star, x_star], t.size, atol=1e-3)
    np.testing.assert_allclose(votes[k_star].sum() - votes[k_star, y_star, x_star], 0.0, atol=1e-3)
    ray = votes[:, y_star, x_star]
    assert np.all(np.delete(ray, k_star) < 0.75 * t.size)


# --- (c) against a naive implementation ------------------------------------------------------------


@pytest.mark.parametrize("voting", ["bilinear", "nearest"])
def test_accumulate_dsi_matches_naive_numpy(setup, voting):
    rng = np.random.default_rng(5)
    events = random_events(rng, 5000)  # 4 full packets and a partial one of 904 events
    grid = setup["grid"]
    dsi = accumulate_dsi(events, setup["posed"], grid, voting=voting)
    expected = naive_dsi(
        events,
        setup["table"].undistorted_xy,
        K_EV,
        setup["trajectory"],
        setup["camera"],
        grid.T_world_rv,
        plane_depths(ZMIN, ZMAX, D),
        voting,
    )
    assert dsi.votes.dtype == np.float32 and dsi.votes.shape == (D, H, W)
    assert dsi.grid is grid
    # The comparison is meaningful: most events vote, but the bounds rule drops some (near planes).
    per_plane = expected.sum(axis=(1, 2))
    assert np.all(per_plane > 0.9 * len(events)) and per_plane[-1] < 0.98 * len(events)
    np.testing.assert_allclose(dsi.votes, expected, rtol=1e-5, atol=1e-4)


def test_bilinear_bounds_rule_drops_the_last_row_and_column_strip():
    # RV = event camera, no distortion: on every plane, event (x, y) lands on (x, y) exactly
    # (fx = fy = 0), so the last column / row (floor(X) + 1 = W) gets no vote.
    camera = virtual_camera()
    sensor = CameraModel(camera.K, np.zeros(0), "none", (W, H))
    posed = PosedCamera(
        sensor.undistortion_table(camera.K), Trajectory(np.array([0, 10]), np.stack([np.eye(4)] * 2))
    )
    grid = DsiGrid(camera, DepthPlanes(ZMIN, ZMAX, 3), np.eye(4))
    yy, xx = np.mgrid[0:H, 0:W]
    n = xx.size
    events = EventArray(np.zeros(n, np.int64), xx.ravel(), yy.ravel(), np.ones(n), (W, H))
    bilinear = accumulate_dsi(events, posed, grid).votes
    expected = np.zeros((H, W))
    expected[: H - 1, : W - 1] = 1.0
    for k in range(3):
        np.testing.assert_allclose(bilinear[k], expected, atol=1e-5)
    nearest = accumulate_dsi(events, posed, grid, voting="nearest").votes
    np.testing.assert_allclose(nearest, 1.0, atol=0)


# --- (d) unit mass per event and plane ------------------------------------------------------------


@pytest.mark.parametrize("voting", ["bilinear", "nearest"])
def test_each_in_bounds_event_adds_total_weight_one_per_plane(setup, voting):
    rng = np.random.default_rng(8)
    # Events in the sensor centre: their rays stay inside the DSI on every plane.
    events = random_events(rng, 3000, x_range=(12, 28), y_range=(9, 21))
    votes = accumulate_dsi(events, setup["posed"], setup["grid"], voting=voting).votes
    np.testing.assert_allclose(votes.sum(axis=(1, 2), dtype=np.float64), 3000.0, rtol=1e-5)
    assert np.all(votes >= 0)


# --- (e) partial last packet ----------------------------------------------------------------------


def test_partial_last_packet_is_included_and_posed_at_its_own_middle(setup):
    rng = np.random.default_rng(9)
    events = random_events(rng, 1124, x_range=(12, 28), y_range=(9, 21))
    grid, posed = setup["grid"], setup["posed"]
    full = accumulate_dsi(events, posed, grid).votes
    # Every plane holds all 1124 votes, not only the 1024 of the full packet.
    np.testing.assert_allclose(full.sum(axis=(1, 2), dtype=np.float64), 1124.0, rtol=1e-5)
    # Building the two packets separately (the second one posed at its own middle event 1024 + 50)
    # and adding them gives the same volume up to float32 rounding (each call sums its votes in a
    # private plane before adding it to ``out``, so the order of additions differs).
    split = accumulate_dsi(events.slice_count(0, 1024), posed, grid).votes
    accumulate_dsi(events.slice_count(1024, 1124), posed, grid, out=split)
    np.testing.assert_allclose(full, split, rtol=1e-6, atol=1e-5)


def test_packet_size_changes_the_pose_per_event(setup):
    rng = np.random.default_rng(10)
    events = random_events(rng, 2048, x_range=(12, 28), y_range=(9, 21))
    grid, posed = setup["grid"], setup["posed"]
    small = accumulate_dsi(events, posed, grid, packet_size=64).votes
    expected = naive_dsi(
        events,
        setup["table"].undistorted_xy,
        K_EV,
        setup["trajectory"],
        setup["camera"],
        grid.T_world_rv,
        plane_depths(ZMIN, ZMAX, D),
        "bilinear",
        packet_size=64,
    )
    np.testing.assert_allclose(small, expected, rtol=1e-5, atol=1e-4)
    default = accumulate_dsi(events, posed, grid).votes
    assert np.max(np.abs(default - small)) > 0.05  # the poses differ, so the votes do


# --- (f) out= --------------------------------------------------------------------------------------


def test_out_accumulates_into_the_given_array(setup):
    rng = np.random.default_rng(12)
    events = random_events(rng, 1500)
    grid, posed = setup["grid"], setup["posed"]
    fresh = accumulate_dsi(events, posed, grid).votes
    out = np.full(grid.shape, 2.0, np.float32)
    dsi = accumulate_dsi(events, posed, grid, out=out)
    assert dsi.votes is out
    np.testing.assert_allclose(out, 2.0 + fresh, rtol=1e-6, atol=1e-5)
    accumulate_dsi(events, posed, grid, out=out)
    np.testing.assert_allclose(out, 2.0 + 2.0 * fresh, rtol=1e-6, atol=1e-5)


# --- (g) threads -----------------------------------------------------------------------------------


@pytest.mark.parametrize("voting", ["bilinear", "nearest"])
def test_thread_count_does_not_change_the_result(setup, voting):
    rng = np.random.default_rng(13)
    events = random_events(rng, 4000)
    grid, posed = setup["grid"], setup["posed"]
    before = numba.get_num_threads()
    one = accumulate_dsi(events, posed, grid, voting=voting, num_threads=1).votes
    assert numba.get_num_threads() == before
    two = accumulate_dsi(events, posed, grid, voting=voting, num_threads=2).votes
    assert numba.get_num_threads() == before
    np.testing.assert_array_equal(one, two)
    assert one.sum() > 1000


def test_thread_count_above_numbas_limit_is_clamped(setup):
    rng = np.random.default_rng(14)
    events = random_events(rng, 1200)
    grid, posed = setup["grid"], setup["posed"]
    np.testing.assert_array_equal(
        accumulate_dsi(events, posed, grid, num_threads=64).votes,
        accumulate_dsi(events, posed, grid, num_threads=1).votes,
    )


# --- other properties -----------------------------------------------------------------------------


def test_polarity_is_ignored(setup):
    rng = np.random.default_rng(15)
    ev = random_events(rng, 1500)
    flipped = EventArray(ev.t_us, ev.x, ev.y, -ev.p, ev.sensor_wh)
    grid, posed = setup["grid"], setup["posed"]
    np.testing.assert_array_equal(
        accumulate_dsi(ev, posed, grid).votes, accumulate_dsi(flipped, posed, grid).votes
    )


def test_reference_view_pose_shifts_along_the_cameras_x_axis(setup):
    trajectory = setup["trajectory"]
    T = trajectory.interpolate(400_000)
    rv = reference_view_pose(trajectory, 400_000, offset_x_m=0.3)
    np.testing.assert_allclose(rv[:3, :3], T[:3, :3], atol=1e-15)
    np.testing.assert_allclose(rv[:3, 3], T[:3, 3] + 0.3 * T[:3, 0], atol=1e-15)
    np.testing.assert_array_equal(reference_view_pose(trajectory, 400_000), T)
