"""Point clouds from semi-dense depth maps, in the reference-view and world frames."""

import numpy as np

from geometry.camera import PinholeCamera
from geometry.se3 import make_pose
from geometry.so3 import exp_so3
from mapping.depth_map import SemiDenseDepth, point_cloud


def test_point_cloud_frames_and_outlier_removal():
    cam = PinholeCamera(100.0, 100.0, 10.0, 10.0, (21, 21))
    depth = np.full((21, 21), np.nan, np.float32)
    # Five pixels in a row at 2 m lie 2 cm apart: the end ones have 2 others within 5 cm (dropped),
    # the middle three have 3 or 4 (kept).
    depth[10, 8:13] = 2.0
    depth[0, 0] = 5.0  # an isolated point
    T_world_rv = make_pose(exp_so3(np.array([0.0, 0.0, np.pi / 2])), np.array([1.0, 2.0, 3.0]))
    d = SemiDenseDepth(depth, np.ones_like(depth), cam, T_world_rv)

    rv, uv = point_cloud(d, frame="rv", min_neighbors=0)
    assert len(rv) == 6
    np.testing.assert_allclose(rv[uv[:, 0] == 8][0], [(8 - 10) / 100 * 2, 0.0, 2.0])

    kept, uv_kept = point_cloud(d, frame="rv")
    np.testing.assert_array_equal(np.sort(uv_kept[:, 0]), [9, 10, 11])

    world, _ = point_cloud(d, frame="world")
    expected = kept @ T_world_rv[:3, :3].T + T_world_rv[:3, 3]
    np.testing.assert_allclose(world, expected)
