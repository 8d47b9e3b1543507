"""Streets along a path: the straight street is unchanged, local frames, path splitting, curved roads."""

import hashlib

import numpy as np
import pytest

from core.errors import ConfigError, InputError
from geometry.camera import PinholeCamera
from sequences.synthetic.render import prepare_rays, render, render_depth
from sequences.synthetic.scene import (
    KIND_BOX,
    SceneBuilder,
    Texture,
    camera_pose_looking,
    rot_z,
    simplify_path,
    street_scene,
    street_scene_along,
)

_INTEGER_ARRAYS = ("kind", "seed")
_FLOAT_ARRAYS = ("centre", "R_world_prim", "half", "texture", "octaves", "shade", "light_local")


def _integer_digest(scene) -> str:
    h = hashlib.sha256()
    for name in _INTEGER_ARRAYS:
        h.update(np.ascontiguousarray(getattr(scene, name)).tobytes())
    return h.hexdigest()[:16]


def _weighted_sum(values: np.ndarray) -> tuple[float, float]:
    """``sum(w * values)`` with fixed pseudo-random weights in [0.5, 1.5], and ``sum(w * |values|)``
    (its scale). Any change of a value beyond rounding moves it by far more than 1e-12 of the scale;
    the last-bit differences between CPUs' sin / cos / exp (numpy dispatches them per instruction
    set) do not, which is why the float arrays are not compared bit for bit."""
    a = np.asarray(values, np.float64).ravel()
    w = np.random.default_rng(0).uniform(0.5, 1.5, a.size)
    return float(np.dot(a, w)), float(np.dot(np.abs(a), w))


# The straight street as it was before street_scene was split into _street_segment: recorded with
# the split code after its arrays had matched the earlier code's bit for bit on one machine.
_REFERENCE = {
    0: (487, "65a194c5f2ac51e6", 45755.93437432093, 2024.1684041614449, {
        "centre": 47062.13374079265, "R_world_prim": 725.205081481983, "half": 1997.4484047146832,
        "texture": 3319.047246466871, "octaves": 3906.0901092654185, "shade": -1573.3868307773648,
        "light_local": 325.9025679445328}),
    7: (480, "df0dd81edc591d1f", 40800.91009773888, 1990.4371474319755, {
        "centre": 41451.0784302735, "R_world_prim": 699.0689241168877, "half": 1871.7611761602523,
        "texture": 3082.914833322212, "octaves": 3796.5628436612556, "shade": -1557.398884040963,
        "light_local": 302.06386611914843}),
}  # fmt: skip
_REFERENCE_RENDERS = [  # 64 x 48, f = 40 px, seed 0: (sum of log intensity, sum of finite depth)
    (((5.0, 0.3, 1.4), (1.0, 0.05, 0.0)), -1758.508098094957, 32236.130071163177),
    (((60.0, -1.0, 1.4), (1.0, -0.3, 0.02)), -2171.9784584753215, 32285.49543571472),
]


@pytest.mark.parametrize("seed", sorted(_REFERENCE))
def test_street_scene_is_unchanged_by_the_segment_refactor(seed):
    n, digest, centre_sum, half_sum, weighted = _REFERENCE[seed]
    scene = street_scene(seed=seed)
    assert len(scene) == n
    assert _integer_digest(scene) == digest  # kinds and texture seeds bit for bit
    assert scene.centre.sum() == pytest.approx(centre_sum, rel=1e-13)
    assert scene.half.sum() == pytest.approx(half_sum, rel=1e-13)
    for name in _FLOAT_ARRAYS:
        value, scale = _weighted_sum(getattr(scene, name))
        assert abs(value - weighted[name]) <= 1e-12 * scale, name


def test_street_scene_renders_as_before():
    scene = street_scene(seed=0)
    rays = PinholeCamera.from_matrix(np.array([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]]), (64, 48))
    for (position, forward), log_sum, depth_sum in _REFERENCE_RENDERS:
        log_i, depth = render(scene, rays.pixel_rays(), camera_pose_looking(position, forward))
        assert log_i.astype(np.float64).sum() == pytest.approx(log_sum, rel=1e-6)
        finite_sum = np.where(np.isfinite(depth), depth, 0).astype(np.float64).sum()
        assert finite_sum == pytest.approx(depth_sum, rel=1e-6)


def test_builder_frame_moves_centres_and_axes():
    T = np.eye(4)
    T[:3, :3] = rot_z(np.pi / 2)
    T[:3, 3] = (10.0, -2.0, 0.5)
    tex = Texture.uniform(0.0)
    b = SceneBuilder()
    b.frame = T
    b.add_box((1.0, 0.0, 0.0), (2.0, 0.5, 0.5), tex, yaw=0.0)
    b.frame = None
    b.add_box((1.0, 0.0, 0.0), (2.0, 0.5, 0.5), tex)
    scene = b.build()
    np.testing.assert_allclose(scene.centre[0], (10.0, -1.0, 0.5), atol=1e-12)  # local +x is world +y
    np.testing.assert_allclose(scene.R_world_prim[0][:, 0], (0.0, 1.0, 0.0), atol=1e-12)
    np.testing.assert_array_equal(scene.centre[1], (1.0, 0.0, 0.0))
    with pytest.raises(InputError, match="frame"):
        b.frame = np.diag([2.0, 1.0, 1.0, 1.0])


def test_keep_filter_drops_whole_groups():
    tex = Texture.uniform(0.0)
    b = SceneBuilder()
    b.keep = lambda kind, centre, R, half: centre[0] < 5.0
    with b.group():  # one part beyond x = 5: the whole group goes
        b.add_box((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), tex)
        b.add_box((6.0, 0.0, 0.0), (1.0, 1.0, 1.0), tex)
    with b.group():
        b.add_box((1.0, 0.0, 0.0), (1.0, 1.0, 1.0), tex)
        b.add_cylinder((2.0, 0.0, 0.0), 0.5, 1.0, tex)
    b.add_box((7.0, 0.0, 0.0), (1.0, 1.0, 1.0), tex)  # alone, rejected
    b.keep = None
    b.add_box((8.0, 0.0, 0.0), (1.0, 1.0, 1.0), tex)
    scene = b.build()
    np.testing.assert_array_equal(scene.centre[:, 0], [1.0, 2.0, 8.0])
    assert scene.kind[0] == KIND_BOX


def test_simplify_path_finds_the_corners_of_a_noisy_l():
    rng = np.random.default_rng(1)
    leg1 = np.c_[np.linspace(0, 30, 61), np.zeros(61), np.zeros(61)]
    leg2 = np.c_[np.full(41, 30.0), np.linspace(0, 20, 41), np.linspace(0, 1.0, 41)]
    path = np.vstack([leg1, leg2[1:]])
    path[:, :2] += rng.uniform(-0.3, 0.3, size=(len(path), 2))  # within the 1 m tolerance
    path[:, 2] += rng.uniform(-0.03, 0.03, size=len(path))
    v = simplify_path(path)
    assert len(v) == 3
    np.testing.assert_allclose(v[1], (30.0, 0.0, 0.0), atol=0.5)
    # a 2 m zig-zag is too short for a piece of its own
    zig = np.array([[0, 0, 0], [10, 0, 0], [11, 1.5, 0], [12, 0, 0], [25, 0, 0]], dtype=float)
    v = simplify_path(zig)
    assert np.all(np.linalg.norm(np.diff(v[:, :2], axis=0), axis=1) >= 8.0)
    with pytest.raises(InputError, match="path_xyz"):
        simplify_path(np.zeros((1, 3)))


def _turn_and_climb(step: float = 0.25) -> np.ndarray:
    """(N, 3) ground track: 20 m along +x, a 90° left turn of 15 m radius, 25 m along +y; 5 % climb."""
    radius = 15.0
    s1 = np.arange(0.0, 20.0, step)
    phi = np.arange(0.0, np.pi / 2, step / radius)
    s3 = np.arange(0.0, 25.0, step)
    xy = np.vstack(
        [
            np.c_[s1, np.zeros_like(s1)],
            np.c_[20.0 + radius * np.sin(phi), radius * (1 - np.cos(phi))],
            np.c_[np.full_like(s3, 20.0 + radius), radius + s3],
        ]
    )
    arc_length = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    return np.c_[xy, 0.05 * arc_length]


_CUBE = [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]


def test_street_along_a_turn_keeps_the_road_under_the_camera_and_nothing_near_it():
    track = _turn_and_climb()
    scene = street_scene_along(track, seed=3)
    # 90° faces of a cube map: every hit point lies at least its depth Z from the camera
    rays = prepare_rays(
        PinholeCamera.from_matrix(np.array([[8.0, 0, 7.5], [0, 8.0, 7.5], [0, 0, 1]]), (16, 16)).pixel_rays()
    )
    nearest, below = [], []
    for point in track[::8]:
        camera = point + np.array([0.0, 0.0, 1.4])
        for d in _CUBE:
            up = (0.0, 0.0, 1.0) if d[2] == 0 else (1.0, 0.0, 0.0)
            depth = render_depth(scene, rays, camera_pose_looking(camera, d, up=up))
            nearest.append(depth.min())
            if d[2] < 0:
                below.append(depth[8, 8])
    np.testing.assert_allclose(below, 1.4, atol=0.12)  # the road follows the climb
    assert min(nearest) > 1.0, "something comes within 1 m of the camera"
    # the street stays lined on both sides after the turn: facades within 14 m left and right
    camera = track[-40] + np.array([0.0, 0.0, 1.4])  # on the last leg, heading +y
    for side in ((1.0, 0.0, 0.0), (-1.0, 0.0, 0.0)):
        depth = render_depth(scene, rays, camera_pose_looking(camera, side))
        assert np.nanmin(depth[:4]) < 14.0  # the top rows look above the parked cars


def _corner(step: float = 0.25) -> np.ndarray:
    """(N, 3) ground track around a city corner: 30 m along +x, a right turn of 7 m radius, 30 m along -y."""
    radius = 7.0
    s1 = np.arange(0.0, 30.0, step)
    phi = np.arange(0.0, np.pi / 2, step / radius)
    s3 = np.arange(0.0, 30.0, step)
    xy = np.vstack(
        [
            np.c_[s1, np.zeros_like(s1)],
            np.c_[30.0 + radius * np.sin(phi), -radius * (1 - np.cos(phi))],
            np.c_[np.full_like(s3, 30.0 + radius), -radius - s3],
        ]
    )
    return np.c_[xy, np.zeros(len(xy))]


# Corner seeds 2 and 3 park a car where the 8 m piece across the corner strays 2 m from the track
# (blocked with clearance_m=0; with the corridor filter off, inner facades block the corner too).
@pytest.mark.parametrize(
    ("track", "seed"),
    [(_turn_and_climb(), 5), (_corner(), 2), (_corner(), 3)],
    ids=["turn_and_climb", "corner-2", "corner-3"],
)
def test_the_drive_along_the_track_is_never_blocked(track, seed):
    """Rays along the track, 2 m at a time, at three heights and ±1 m aside, reach their end."""
    scene = street_scene_along(track, seed=seed)
    ray = prepare_rays(PinholeCamera.from_matrix(np.eye(3), (1, 1)).pixel_rays())  # the optical axis
    up = np.array([0.0, 0.0, 1.0])
    blocked = []
    for i in range(0, len(track) - 8, 8):
        a, b = track[i], track[i + 8]
        aside = np.cross(up, b - a)
        aside /= np.linalg.norm(aside)
        for height in (0.5, 1.4, 2.5):
            for lateral in (-1.0, 0.0, 1.0):
                start = a + height * up + lateral * aside
                depth = render_depth(scene, ray, camera_pose_looking(start, b - a))[0, 0]
                if depth < np.linalg.norm(b - a):
                    blocked.append((i, height, lateral, float(depth)))
    assert not blocked, f"objects on the road: {blocked[:5]}"


def test_straight_track_gives_one_piece_and_short_tracks_use_the_heading():
    straight = np.c_[np.linspace(0, 50, 101), np.zeros(101), np.zeros(101)]
    scene = street_scene_along(straight, seed=0)
    roads = (scene.kind == 0) & (np.abs(scene.R_world_prim[:, 2, 2]) > 0.99) & (scene.centre[:, 2] < 0.05)
    assert np.count_nonzero(roads) == 1
    standing = np.zeros((5, 3))
    scene = street_scene_along(standing, seed=0, heading=(0.0, 1.0))
    road = np.flatnonzero((scene.kind == 0) & (scene.centre[:, 2] < 0.05))[0]
    np.testing.assert_allclose(scene.R_world_prim[road][:, 0], (0.0, 1.0, 0.0), atol=1e-12)
    with pytest.raises(ConfigError, match="ahead_m"):
        street_scene_along(straight, ahead_m=-1.0)
    with pytest.raises(InputError, match="path_xyz"):
        street_scene_along(np.zeros((4, 2)))
