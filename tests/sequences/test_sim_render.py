"""Ray caster of the synthetic scenes: analytic depths, z-buffering, lens models, textures."""

import numpy as np
import pytest

from core.errors import InputError
from geometry.camera import CameraModel, PinholeCamera
from geometry.se3 import make_pose
from sequences.synthetic import (
    SceneBuilder,
    Texture,
    camera_pose_looking,
    pixel_rays,
    prepare_rays,
    render,
    render_depth_pinhole,
    street_scene,
    street_trajectory,
)

CAM = PinholeCamera(30.0, 30.0, 19.5, 14.5, (40, 30))
EYE = np.eye(4)


def plane_scene(z=5.0, half=100.0, level=0.2):
    return (
        SceneBuilder(seed=1)
        .add_rect((0, 0, z), (1, 0, 0), (0, 1, 0), half, half, Texture.uniform(level))
        .build()
    )


def test_fronto_parallel_plane_has_constant_depth():
    depth = render_depth_pinhole(plane_scene(5.0), CAM, EYE)
    assert depth.shape == (30, 40) and depth.dtype == np.float32
    np.testing.assert_allclose(depth, 5.0, rtol=1e-6)


def test_tilted_plane_depth_is_analytic():
    # plane through (0, 0, 6) with normal n = (0, sin a, cos a): Z = (n . c) / (n . ray) for rays with z = 1
    a = np.deg2rad(35.0)
    n = np.array([0.0, np.sin(a), np.cos(a)])
    u = np.array([1.0, 0.0, 0.0])
    v = np.cross(n, u)
    scene = SceneBuilder().add_rect((0, 0, 6.0), u, v, 50, 50, Texture.uniform(0.0)).build()
    depth = render_depth_pinhole(scene, CAM, EYE)
    rays = CAM.pixel_rays()
    expected = 6.0 * np.cos(a) / (rays @ n)
    np.testing.assert_allclose(depth, expected, rtol=1e-5)


def test_box_and_cylinder_depth_is_analytic():
    b = SceneBuilder()
    b.add_box((0.0, 0.0, 10.0), (1.0, 1.0, 1.0), Texture.uniform(0.0))
    b.add_cylinder((5.0, 0.0, 20.0), 2.0, 3.0, Texture.uniform(0.0), axis=(0, 1, 0))  # axis along y
    scene = b.build()
    cam = PinholeCamera(100.0, 100.0, 50.0, 50.0, (101, 101))
    depth = render_depth_pinhole(scene, cam, EYE)
    assert depth[50, 50] == pytest.approx(9.0, abs=1e-5)  # front face of the box at z = 10 - 1
    inside = np.abs(cam.pixel_rays()[..., :2] * 9.0).max(axis=-1) < 0.99
    np.testing.assert_allclose(depth[inside], 9.0, rtol=1e-6)
    # the ray through the cylinder's axis point (5, 0, 20) hits its side at distance r before the axis
    ray = np.array([5.0, 0.0, 20.0]) / np.linalg.norm([5.0, 0.0, 20.0])
    z_side = (np.linalg.norm([5.0, 0.0, 20.0]) - 2.0) * ray[2]
    u = 50.0 + 100.0 * 5.0 / 20.0
    assert depth[50, int(u)] == pytest.approx(z_side, rel=1e-5)
    assert np.isnan(depth[0, 0])  # nothing there: NaN ground truth


def test_z_buffer_picks_the_nearer_primitive_in_any_order():
    near = ((0, 0, 5.0), (1, 0, 0), (0, 1, 0), 1.0, 1.0, Texture.uniform(0.9))
    far = ((0, 0, 8.0), (1, 0, 0), (0, 1, 0), 30.0, 30.0, Texture.uniform(-0.7))
    rays = CAM.pixel_rays()
    outs = []
    for order in ((near, far), (far, near)):
        b = SceneBuilder(seed=2)
        for args in order:
            b.add_rect(*args)
        outs.append(render(b.build(), rays, EYE))
    (log_a, depth_a), (log_b, depth_b) = outs
    np.testing.assert_array_equal(depth_a, depth_b)
    np.testing.assert_array_equal(log_a, log_b)
    covered = np.all(np.abs(rays[..., :2] * 5.0) < 0.99, axis=-1)
    assert covered.sum() > 20 and (~covered).sum() > 20
    np.testing.assert_allclose(depth_a[covered], 5.0, rtol=1e-6)
    np.testing.assert_allclose(depth_a[~covered], 8.0, rtol=1e-6)
    near_only = SceneBuilder(seed=2).add_rect(*near).build()
    np.testing.assert_array_equal(log_a[covered], render(near_only, rays, EYE)[0][covered])
    assert np.all(log_a[covered] > log_a[~covered].max())


def test_hits_behind_the_camera_or_missed_are_sky():
    scene = plane_scene(-5.0)
    log_i, depth = render(scene, CAM.pixel_rays(), EYE)
    assert np.all(np.isinf(depth)) and np.all(log_i == np.float32(scene.sky_log))


@pytest.mark.parametrize("model", ["radtan", "none"])
def test_zero_distortion_renders_like_the_pinhole(model):
    scene = street_scene(seed=0, length_m=60.0)
    pose = street_trajectory(0.1).interpolate(0)
    cam = CameraModel(CAM.K, [] if model == "none" else [0.0] * 4, model, CAM.resolution_wh)
    rays = pixel_rays(cam)
    np.testing.assert_allclose(rays, CAM.pixel_rays(), atol=1e-6)
    log_d, depth_d = render(scene, rays, pose)
    log_p, depth_p = render(scene, CAM.pixel_rays(), pose)
    np.testing.assert_allclose(depth_d, depth_p, rtol=1e-5)
    np.testing.assert_allclose(log_d, log_p, atol=1e-3)


def test_equidistant_without_coefficients_is_the_f_theta_fisheye():
    # r_d = theta = atan(r): zero equidistant coefficients are not a pinhole
    cam = CameraModel(CAM.K, [0.0] * 4, "equidistant", CAM.resolution_wh)
    rays = pixel_rays(cam)
    xd = CAM.pixel_rays()[..., :2]
    r_d = np.linalg.norm(xd, axis=-1)
    r = np.linalg.norm(rays[..., :2], axis=-1)
    np.testing.assert_allclose(r, np.tan(r_d), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    ("model", "dist"),
    [("radtan", [-0.09356, 0.19446, 7.6e-5, 0.00196]), ("equidistant", [-0.048, 0.0113, -0.0554, 0.0215])],
)
def test_distorted_rays_reproject_to_their_pixels(model, dist):
    cam = CameraModel(CAM.K, dist, model, CAM.resolution_wh)
    rays = pixel_rays(cam).reshape(-1, 3).astype(np.float64)
    v, u = np.mgrid[0:30, 0:40]
    np.testing.assert_allclose(cam.project(rays * 3.0), np.stack([u.ravel(), v.ravel()], 1), atol=2e-3)


def test_textures_are_deterministic_per_seed_and_differ_between_seeds():
    pose = camera_pose_looking((5.0, 0.0, 1.4), (1.0, 0.0, 0.0))
    a1, d1 = render(street_scene(seed=3, length_m=60.0), CAM.pixel_rays(), pose)
    a2, d2 = render(street_scene(seed=3, length_m=60.0), CAM.pixel_rays(), pose)
    b, _ = render(street_scene(seed=4, length_m=60.0), CAM.pixel_rays(), pose)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(d1, d2)
    assert np.mean(a1 != b) > 0.5
    # a textured surface: the same geometry and texture parameters, other seed -> other pattern
    tex = Texture(blocks_amp=1.0, blocks_cell=(0.5, 0.5), blocks_octaves=3, blocks_rotate=True)
    imgs = [
        render(
            SceneBuilder(seed=s).add_rect((0, 0, 4), (1, 0, 0), (0, 1, 0), 9, 9, tex).build(),
            CAM.pixel_rays(),
            EYE,
        )[0]
        for s in (7, 7, 8)
    ]
    np.testing.assert_array_equal(imgs[0], imgs[1])
    assert np.std(imgs[0]) > 0.05 and np.mean(np.abs(imgs[0] - imgs[2])) > 0.05


def test_prepared_rays_reuse_gives_the_same_frame():
    scene = street_scene(seed=0, length_m=60.0)
    pose = street_trajectory(0.1).interpolate(50_000)
    rays = CAM.pixel_rays()
    for a, b in zip(render(scene, rays, pose), render(scene, prepare_rays(rays), pose), strict=True):
        np.testing.assert_array_equal(a, b)


def test_bad_inputs_name_the_parameter():
    scene = plane_scene()
    with pytest.raises(InputError, match="rays_cam"):
        render(scene, np.zeros((4, 4, 2)), EYE)
    with pytest.raises(InputError, match="T_world_cam"):
        render(scene, CAM.pixel_rays(), np.ones((4, 4)))
    with pytest.raises(InputError, match="scene"):
        render("scene", CAM.pixel_rays(), EYE)
    with pytest.raises(InputError, match="PinholeCamera"):
        render_depth_pinhole(scene, CameraModel(CAM.K, [], "none", (40, 30)), EYE)
    with pytest.raises(InputError, match="extents"):
        SceneBuilder().add_box((0, 0, 0), (1, 0, 1), Texture())
    with pytest.raises(InputError, match="R_world_box"):
        SceneBuilder().add_box((0, 0, 0), (1, 1, 1), Texture(), R_world_box=2 * np.eye(3))
    assert make_pose(np.eye(3), np.zeros(3)).shape == (4, 4)


def test_rendering_a_subset_of_tiles_gives_the_same_pixels():
    from sequences.synthetic.render import TILE, all_tiles, render_tiles_into

    scene = street_scene(seed=0, length_m=60.0)
    pose = street_trajectory(0.1).interpolate(20_000)
    cam = CameraModel(
        np.array([[50.0, 0, 39.5], [0, 50.0, 29.5], [0, 0, 1]]), [-0.1, 0.02, 0, 0], "radtan", (80, 60)
    )
    rays = prepare_rays(pixel_rays(cam))
    full = render(scene, rays, pose)
    tiles = all_tiles(rays)
    assert tiles.size == 5 * 4
    subset = tiles[[0, 3, 7, 12, 19]]
    log_i = np.full((60, 80), -99.0, np.float32)
    depth = np.full((60, 80), -99.0, np.float32)
    render_tiles_into(scene, rays, np.linalg.inv(pose), subset, log_i, depth)
    mask = np.zeros((60, 80), bool)
    for k in subset:
        j, i = divmod(int(k), 5)
        mask[j * TILE : (j + 1) * TILE, i * TILE : (i + 1) * TILE] = True
    np.testing.assert_array_equal(log_i[mask], full[0][mask])
    np.testing.assert_array_equal(depth[mask], full[1][mask])
    assert np.all(log_i[~mask] == -99.0) and np.all(depth[~mask] == -99.0)
