"""Keyframes and the local map: world points, weights, outlier removal, keyframe window, coverage."""

import numpy as np
import pytest

from core.errors import ConfigError, InputError
from geometry.camera import PinholeCamera
from geometry.se3 import make_pose
from geometry.so3 import exp_so3
from mapping.depth_map import SemiDenseDepth
from mapping.local_map import Keyframe, LocalMap

CAM = PinholeCamera(50.0, 50.0, 31.5, 23.5, (64, 48))


def keyframe(t_us, x_m=0.0, depth_m=4.0, step=4, isolated=False):
    depth = np.full(CAM.shape_hw, np.nan, np.float32)
    depth[::step, ::step] = depth_m
    if isolated:
        depth[1, 1] = 40.0  # far from every other point
    conf = np.where(np.isfinite(depth), 2.0, 0.0).astype(np.float32)
    conf[0, 0] = 4.0
    return Keyframe(t_us, SemiDenseDepth(depth, conf, CAM, make_pose(np.eye(3), [x_m, 0.0, 0.0])))


def test_points_are_the_depth_map_in_world_coordinates_with_normalised_weights():
    m = LocalMap(min_neighbors=0)
    n = m.add_keyframe(keyframe(0, x_m=1.0))
    kf = keyframe(0, x_m=1.0)
    np.testing.assert_allclose(m.points, kf.depth.points_world())
    assert n == len(m.points) and m.weights.max() == 1.0 and m.weights.min() == 0.5


def test_radius_outlier_removal_drops_isolated_points():
    m = LocalMap(radius_m=0.5, min_neighbors=3)
    n = m.add_keyframe(keyframe(0, isolated=True))
    assert n == keyframe(0).depth.num_points  # only the isolated one is gone
    assert np.all(m.points[:, 2] < 10)


def test_keeps_the_newest_keyframes_and_drops_old_ones():
    m = LocalMap(max_keyframes=2, min_neighbors=0)
    v0 = m.version
    for t in (0, 100, 200):
        m.add_keyframe(keyframe(t, x_m=t / 100))
    assert m.keyframe_times_us == [100, 200] and m.version == v0 + 3
    assert len(m.points) == 2 * keyframe(0).depth.num_points
    assert m.drop_before(150) == 1 and m.keyframe_times_us == [200]
    m.clear()
    assert len(m.points) == 0 and m.coverage(np.eye(4), CAM) == 0.0 and m.visibility(np.eye(4), CAM) == 0.0


def test_coverage_and_visibility_of_a_view():
    m = LocalMap(min_neighbors=0)
    m.add_keyframe(keyframe(0, step=8))
    assert m.visibility(np.eye(4), CAM) == pytest.approx(1.0)
    assert 0.5 < m.coverage(np.eye(4), CAM, radius_px=7) <= 1.0
    assert m.coverage(np.eye(4), CAM, radius_px=1) < 0.3
    turned = make_pose(exp_so3(np.array([0.0, np.pi / 2, 0.0])), np.zeros(3))
    assert m.coverage(turned, CAM) == 0.0 and m.visibility(turned, CAM) == 0.0
    with pytest.raises(InputError):
        m.coverage(np.full((4, 4), np.nan), CAM)


def test_bad_parameters_and_keyframes_are_refused():
    with pytest.raises(ConfigError):
        LocalMap(max_keyframes=0)
    bad = SemiDenseDepth(
        np.ones(CAM.shape_hw, np.float32), np.ones(CAM.shape_hw, np.float32), CAM, np.eye(4) * 2
    )
    with pytest.raises(InputError):
        Keyframe(0, bad)


def test_grow_px_thickens_the_filtered_map_and_not_its_outliers():
    """DSI maps are 1-px lines, thinner than 640x480 event edges: ``grow_px`` widens them (MC-EMVS' MF)
    after the outlier removal, so an isolated outlier does not gain neighbours and survive."""
    depth = np.full(CAM.shape_hw, np.nan, np.float32)
    depth[20, 10:50] = 4.0  # a 1-px edge line
    depth[40, 5] = 40.0  # an isolated outlier
    conf = np.where(np.isfinite(depth), 2.0, 1.0).astype(np.float32)
    kf = Keyframe(0, SemiDenseDepth(depth, conf, CAM, np.eye(4)))
    thin = LocalMap(radius_m=0.5, min_neighbors=3)
    assert thin.add_keyframe(kf) == 40
    grown = LocalMap(radius_m=0.5, min_neighbors=3, grow_px=1)
    assert grown.add_keyframe(kf) == 3 * 40 + 2  # the line, a row above and below, one pixel at each end
    uv = CAM.project(grown.points)
    assert np.all(grown.points[:, 2] < 10)  # the outlier is gone, grown or not
    assert set(np.rint(uv[:, 1]).astype(int)) == {19, 20, 21}
    assert np.all((grown.weights > 0) & (grown.weights <= 1))
    with pytest.raises(ConfigError):
        LocalMap(grow_px=-1)
