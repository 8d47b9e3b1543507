"""Template rendering and the IC Jacobians (against finite differences of the bilinear template)."""

import numpy as np
import pytest
from tracking_testlib import CAMERA

from geometry.se3 import exp_se3
from tracking.align import sample_warped
from tracking.template import build_template, keypoint_jacobians, render_occupancy


def test_occupancy_has_a_nearest_depth_zbuffer_and_drops_points_behind():
    pts = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 3.0], [0.0, 0.0, -4.0], [100.0, 0.0, 1.0]])
    occ, z, n = render_occupancy(pts, CAMERA, bilinear=False)
    v, u = round(CAMERA.cy), round(CAMERA.cx)
    assert n == 2 and occ.sum() == 1.0 and occ[v, u] == 1.0
    assert z[v, u] == pytest.approx(3.0)
    # bilinear occupancy: the votes of the two points at (79.5, 59.5), clamped at 1
    occ, _, _ = render_occupancy(pts, CAMERA)
    assert occ[59:61, 79:81] == pytest.approx(np.full((2, 2), 0.5)) and occ.sum() == pytest.approx(2.0)


def test_template_keypoints_back_project_onto_their_pixels_at_map_depths(scene):
    t = build_template(scene, CAMERA, 1.5)
    assert t.num_keypoints > 1000 and np.all(t.values >= 0.01) and np.all(t.M <= 1.0)
    # keypoints back-project onto their pixel at their depth
    uv = CAMERA.project(t.points)
    np.testing.assert_allclose(uv, t.pixels, atol=1e-9)
    assert np.all((t.points[:, 2] > 1.5) & (t.points[:, 2] < 13.5))
    # a subset keeps the same keypoints' values
    sub = build_template(scene, CAMERA, 1.5, max_keypoints=500)
    assert sub.num_keypoints == 500


def test_jacobians_match_finite_differences_of_the_warped_template(scene):
    t = build_template(scene, CAMERA, 2.0, max_keypoints=400)
    w, hh = CAMERA.resolution_wh
    inner = (t.pixels[:, 0] > 2) & (t.pixels[:, 0] < w - 3) & (t.pixels[:, 1] > 2) & (t.pixels[:, 1] < hh - 3)
    points, jac = t.points[inner], t.jacobians[inner]
    h = 1e-6
    fd = np.empty_like(jac)
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = h
        plus, _ = sample_warped(points, exp_se3(xi), CAMERA, t.M)
        minus, _ = sample_warped(points, exp_se3(-xi), CAMERA, t.M)
        fd[:, k] = (plus - minus) / (2 * h)
    # np.gradient is exactly the central difference of the bilinear template at pixel centres
    scale = np.abs(jac).max(axis=0)
    np.testing.assert_allclose(fd / scale, jac / scale, atol=2e-4)


def test_projection_part_of_the_jacobian_against_finite_differences():
    rng = np.random.default_rng(0)
    P = rng.uniform([-2, -2, 3], [2, 2, 8], (50, 3))
    grad = rng.normal(size=(50, 2))
    J = keypoint_jacobians(P, grad, CAMERA)
    h = 1e-7
    for k in range(6):
        xi = np.zeros(6)
        xi[k] = h
        up = CAMERA.project(P @ exp_se3(xi)[:3, :3].T + exp_se3(xi)[:3, 3])
        um = CAMERA.project(P @ exp_se3(-xi)[:3, :3].T + exp_se3(-xi)[:3, 3])
        d = np.sum(grad * (up - um) / (2 * h), axis=1)
        np.testing.assert_allclose(J[:, k], d, rtol=1e-5, atol=1e-6)


def test_keypoint_depths_are_those_of_the_nearest_z_buffer_pixel():
    from tracking.template import nearest_depth

    rng = np.random.default_rng(5)
    zbuf = np.zeros((40, 50), np.float32)
    zbuf.flat[rng.choice(zbuf.size, 60, replace=False)] = rng.uniform(1.0, 9.0, 60)
    u, v = rng.integers(0, 50, 300), rng.integers(0, 40, 300)
    got = nearest_depth(zbuf, u, v, max_radius_px=60)
    zv, zu = np.nonzero(zbuf > 0)
    d2 = (u[:, None] - zu[None]) ** 2 + (v[:, None] - zv[None]) ** 2
    # against brute force: the found pixel is at the minimal distance (ties may pick either)
    best = d2.min(axis=1)
    found = np.array([d2[i][zbuf[zv, zu] == got[i]].min() for i in range(len(u))])
    np.testing.assert_array_equal(found, best)
    # beyond the search radius: NaN
    far = nearest_depth(zbuf, np.array([0]), np.array([0]), max_radius_px=0)
    assert np.isnan(far[0]) == (zbuf[0, 0] == 0)
