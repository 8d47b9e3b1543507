"""Semi-dense depth from a DSI (MC-EMVS getDepthMapFromDSI), the MF filter and point clouds."""

import numpy as np
import pytest

from core.errors import ConfigError, InputError
from geometry.camera import PinholeCamera
from mapping.depth_from_dsi import (
    ArgmaxDepthConfig,
    argmax_depth,
    masked_lower_median,
    mcemvs_border_mask,
    morphological_filter,
)
from mapping.depth_map import SemiDenseDepth, radius_outlier_mask
from mapping.depth_planes import DepthPlanes
from mapping.dsi import Dsi, DsiGrid
from mapping.pixel_selection import PixelFilter, confidence_and_argmax


def naive_masked_lower_median(index, mask, size):
    h, w = index.shape
    r = size // 2
    out = index.astype(np.int64).copy()
    for y in range(h):
        for x in range(w):
            if not mask[y, x]:
                continue
            values = sorted(
                int(index[yy, xx])
                for yy in range(y - r, y + r + 1)
                for xx in range(x - r, x + r + 1)
                if 0 <= yy < h and 0 <= xx < w and mask[yy, xx]
            )
            out[y, x] = values[(len(values) - 1) // 2]
    return out


# --- masked lower median --------------------------------------------------------------------------


@pytest.mark.parametrize("size", [3, 5, 9])
@pytest.mark.parametrize("seed", [0, 1])
def test_masked_lower_median_against_a_double_loop(size, seed):
    rng = np.random.default_rng(seed)
    index = rng.integers(0, 100, size=(17, 23))
    mask = rng.random((17, 23)) < 0.35
    out = masked_lower_median(index, mask, size)
    assert out.dtype == np.int16
    np.testing.assert_array_equal(out, naive_masked_lower_median(index, mask, size))
    # Unmasked pixels keep their value.
    np.testing.assert_array_equal(out[~mask], index[~mask])


def test_masked_lower_median_hand_values():
    index = np.array([[1, 9, 4], [7, 2, 8], [3, 6, 5]])
    full = np.ones((3, 3), bool)
    # Centre: sorted 1..9 -> 5th smallest is 5.
    assert masked_lower_median(index, full, 3)[1, 1] == 5
    # Corner (0, 0): window {1, 9, 7, 2} -> sorted 1, 2, 7, 9 -> lower median 2.
    assert masked_lower_median(index, full, 3)[0, 0] == 2
    # Two masked pixels: the lower of the two values (the farther plane) wins for both.
    mask = np.zeros((3, 3), bool)
    mask[0, 1] = mask[1, 2] = True
    out = masked_lower_median(index, mask, 3)
    assert out[0, 1] == 8 and out[1, 2] == 8
    np.testing.assert_array_equal(out[~mask], index[~mask])


def test_masked_lower_median_size_one_and_empty_mask_are_identity():
    rng = np.random.default_rng(3)
    index = rng.integers(0, 50, size=(6, 7))
    np.testing.assert_array_equal(masked_lower_median(index, np.ones((6, 7), bool), 1), index)
    np.testing.assert_array_equal(masked_lower_median(index, np.zeros((6, 7), bool), 5), index)


def test_masked_lower_median_shape_mismatch_raises():
    with pytest.raises(InputError, match="differ in shape"):
        masked_lower_median(np.zeros((4, 5), np.int16), np.zeros((5, 4), bool), 3)


# --- border ---------------------------------------------------------------------------------------


def test_mcemvs_border_mask_keeps_the_open_interior():
    mask = mcemvs_border_mask((10, 12), 2)
    expected = np.zeros((10, 12), bool)
    expected[3:8, 3:10] = True  # 2 < y < 8, 2 < x < 10
    np.testing.assert_array_equal(mask, expected)
    for x in range(12):
        assert mask[5, x] == (2 < x < 12 - 2)
    assert not mcemvs_border_mask((6, 6), 3).any()
    assert mcemvs_border_mask((3, 3), 0).tolist() == [[False] * 3, [False, True, True], [False, True, True]]


@pytest.mark.parametrize(("median", "margin"), [(1, 1), (3, 1), (5, 2), (9, 4)])
def test_border_margin_from_median_size(median, margin):
    assert ArgmaxDepthConfig(median_size=median).border_margin == margin


@pytest.mark.parametrize("median", [0, 2, 4, -1])
def test_bad_median_size_raises(median):
    with pytest.raises(ConfigError, match="median_size"):
        ArgmaxDepthConfig(median_size=median)


def test_default_config_is_dsec_orig():
    config = ArgmaxDepthConfig()
    assert (config.pixel_filter.block_size, config.pixel_filter.c) == (5, -4)
    assert config.median_size == 5 and config.max_confidence == 0.0


# --- argmax_depth ---------------------------------------------------------------------------------

H, W, D = 20, 24, 10


def synthetic_dsi():
    """Blank DSI with a few bright rays peaking at chosen planes."""
    camera = PinholeCamera(20.0, 20.0, 11.5, 9.5, (W, H))
    T = np.eye(4)
    T[:3, 3] = [1.0, -2.0, 0.5]
    grid = DsiGrid(camera, DepthPlanes(1.0, 6.0, D), T)
    votes = np.zeros((D, H, W), np.float32)
    peaks = {(5, 5): 2, (10, 12): 7, (15, 18): 0, (5, 2): 4, (14, 6): 3, (14, 7): 8}
    for (y, x), k in peaks.items():
        votes[:, y, x] = 1.0
        votes[k, y, x] = 10.0
        if k + 1 < D:
            votes[k + 1, y, x] = 3.0
        if k > 0:
            votes[k - 1, y, x] = 3.0
    return Dsi(votes, grid), peaks


def test_argmax_depth_returns_the_peak_planes():
    dsi, _ = synthetic_dsi()
    z = dsi.grid.planes.depths_m.astype(np.float32)
    depth = argmax_depth(dsi)
    expected = np.full((H, W), np.nan, np.float32)
    expected[5, 5] = z[2]
    expected[10, 12] = z[7]
    expected[15, 18] = z[0]
    # (14, 6) and (14, 7) share a median window: the lower median of {3, 8} is 3 for both.
    expected[14, 6] = z[3]
    expected[14, 7] = z[3]
    # (5, 2) is selected but lies on the border (x <= 2 with median 5).
    np.testing.assert_array_equal(depth.depth_m, expected)
    assert depth.num_points == 5
    np.testing.assert_array_equal(depth.confidence, dsi.votes.max(axis=0))
    assert depth.camera == dsi.grid.camera
    np.testing.assert_array_equal(depth.T_world_rv, dsi.grid.T_world_rv)


def test_argmax_depth_given_the_confidence_and_index_is_the_same_map_and_leaves_them_alone():
    dsi, _ = synthetic_dsi()
    confidence, index = confidence_and_argmax(dsi.votes)
    kept = confidence.copy(), index.copy()
    given = argmax_depth(dsi, confidence_and_index=(confidence, index))
    np.testing.assert_array_equal(given.depth_m, argmax_depth(dsi).depth_m)
    assert given.num_points == 5
    np.testing.assert_array_equal(confidence, kept[0])  # shared by both filters: the median
    np.testing.assert_array_equal(index, kept[1])  # filter must not write into the caller's index
    shifted = np.roll(index, 1, axis=1)  # another DSI's argmax gives another map
    assert not np.array_equal(
        argmax_depth(dsi, confidence_and_index=(confidence, shifted)).depth_m, given.depth_m, equal_nan=True
    )
    with pytest.raises(InputError, match="confidence_and_index have shapes"):
        argmax_depth(dsi, confidence_and_index=(confidence[1:], index[1:]))


def test_argmax_depth_without_median_keeps_each_pixels_own_plane():
    dsi, peaks = synthetic_dsi()
    z = dsi.grid.planes.depths_m.astype(np.float32)
    depth = argmax_depth(dsi, ArgmaxDepthConfig(median_size=1))
    # Border margin 1: every peak pixel (x >= 2) is kept with its own plane.
    expected = np.full((H, W), np.nan, np.float32)
    for (y, x), k in peaks.items():
        expected[y, x] = z[k]
    np.testing.assert_array_equal(depth.depth_m, expected)


def test_argmax_depth_pinned_confidence_drops_weak_peaks():
    dsi, _ = synthetic_dsi()
    # Pinned at 1000, the peaks of 10 become round(2.55) = 3 grey levels: below the C = -4 margin.
    depth = argmax_depth(dsi, ArgmaxDepthConfig(max_confidence=1000.0))
    assert depth.num_points == 0
    # Pinned at 50, they are 51 grey levels: all selected again.
    assert argmax_depth(dsi, ArgmaxDepthConfig(max_confidence=50.0)).num_points == 5


def test_argmax_depth_with_a_stricter_filter_selects_nothing():
    dsi, _ = synthetic_dsi()
    # An isolated 255 pixel has mean round(255 * 36 / 256) = 36: kept iff 219 > -ceil(C).
    assert (
        argmax_depth(dsi, ArgmaxDepthConfig(pixel_filter=PixelFilter(5, -219), median_size=1)).num_points == 0
    )
    # The adjacent pair has mean round(255 * 60 / 256) = 60, so its margin is 195: with C = -200,
    # only the three isolated interior peaks and the border peak (kept with margin 1) survive.
    depth = argmax_depth(dsi, ArgmaxDepthConfig(pixel_filter=PixelFilter(5, -200), median_size=1))
    assert sorted(map(tuple, np.argwhere(depth.mask))) == [(5, 2), (5, 5), (10, 12), (15, 18)]


# --- morphological filter -------------------------------------------------------------------------


def depth_map(values):
    camera = PinholeCamera(10.0, 10.0, 4.5, 3.5, (9, 7))
    depth = np.full((7, 9), np.nan, np.float32)
    for (y, x), z in values.items():
        depth[y, x] = z
    return SemiDenseDepth(depth, np.ones((7, 9), np.float32), camera, np.eye(4))


def test_morphological_filter_grows_a_pixel_into_the_cross():
    grown = morphological_filter(depth_map({(3, 4): 2.0})).depth_m
    expected = np.full((7, 9), np.nan, np.float32)
    for y, x in [(3, 4), (2, 4), (4, 4), (3, 3), (3, 5)]:
        expected[y, x] = 2.0
    np.testing.assert_array_equal(grown, expected)


def test_morphological_filter_takes_the_nearer_depth_where_crosses_overlap():
    grown = morphological_filter(depth_map({(3, 2): 2.0, (3, 4): 3.0})).depth_m
    expected = np.full((7, 9), np.nan, np.float32)
    for y, x in [(2, 2), (4, 2), (3, 1)]:
        expected[y, x] = 2.0
    for y, x in [(2, 4), (4, 4), (3, 5)]:
        expected[y, x] = 3.0
    expected[3, 2] = 2.0
    expected[3, 3] = 2.0  # neighbour of both: the nearer one
    expected[3, 4] = 3.0  # its own neighbour (3, 3) had no depth before the filter
    np.testing.assert_array_equal(grown, expected)


def test_morphological_filter_a_nearer_neighbour_overrides_a_pixel():
    grown = morphological_filter(depth_map({(3, 3): 2.0, (3, 4): 3.0})).depth_m
    assert grown[3, 4] == 2.0 and grown[3, 3] == 2.0 and grown[3, 5] == 3.0 and grown[2, 4] == 3.0
    assert grown[2, 3] == 2.0 and np.isnan(grown[2, 2])


def test_morphological_filter_at_the_image_corner():
    result = morphological_filter(depth_map({(0, 0): 1.5}))
    assert sorted(map(tuple, np.argwhere(result.mask))) == [(0, 0), (0, 1), (1, 0)]
    assert np.all(result.depth_m[result.mask] == 1.5)
    np.testing.assert_array_equal(result.confidence, np.ones((7, 9), np.float32))


# --- outlier removal and point clouds -------------------------------------------------------------


def test_radius_outlier_mask_pcl_semantics():
    cluster_a = [[0, 0, 0], [0.04, 0, 0], [0, 0.04, 0], [0, 0, -0.04]]  # the centre has 3 others
    cluster_b = [[10, 0, 0], [10.03, 0, 0], [10, 0.03, 0]]  # each has exactly 2 others
    cluster_c = [[0, 10, 0], [0.049, 10, 0], [0, 10.049, 0], [0, 10, 0.051]]  # one just too far
    points = np.array(cluster_a + cluster_b + cluster_c, dtype=np.float64)
    keep = radius_outlier_mask(points)
    # Cluster A's outer points are 0.0566 m apart, so they only see the centre.
    expected = [True, False, False, False, False, False, False, False, False, False, False]
    np.testing.assert_array_equal(keep, expected)
    np.testing.assert_array_equal(
        radius_outlier_mask(points, min_neighbors=2),
        [True, False, False, False, True, True, True, True, False, False, False],
    )
    np.testing.assert_array_equal(radius_outlier_mask(points, radius_m=0.06, min_neighbors=3)[:4], [True] * 4)
    assert radius_outlier_mask(np.zeros((0, 3))).shape == (0,)


def test_points_rv_backprojects_pixels():
    camera = PinholeCamera(100.0, 200.0, 5.0, 4.0, (10, 8))
    depth = np.full((8, 10), np.nan, np.float32)
    depth[2, 7] = 2.0  # (u, v) = (7, 2)
    depth[6, 1] = 0.5  # (u, v) = (1, 6)
    sd = SemiDenseDepth(depth, np.zeros((8, 10), np.float32), camera, np.eye(4))
    points, uv = sd.points_rv()
    # Row-major order: (7, 2) first.
    np.testing.assert_array_equal(uv, [[7, 2], [1, 6]])
    np.testing.assert_allclose(
        points,
        [[(7 - 5) / 100 * 2.0, (2 - 4) / 200 * 2.0, 2.0], [(1 - 5) / 100 * 0.5, (6 - 4) / 200 * 0.5, 0.5]],
    )
    np.testing.assert_allclose(points, [[0.04, -0.02, 2.0], [-0.02, 0.005, 0.5]], atol=1e-15)
    assert sd.num_points == 2


def test_points_world_applies_the_reference_view_pose():
    camera = PinholeCamera(100.0, 200.0, 5.0, 4.0, (10, 8))
    depth = np.full((8, 10), np.nan, np.float32)
    depth[2, 7] = 2.0  # RV point (0.04, -0.02, 2.0)
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # 90° about z
    T[:3, 3] = [1.0, 2.0, 3.0]
    sd = SemiDenseDepth(depth, np.zeros((8, 10), np.float32), camera, T)
    # R p + t = (0.02, 0.04, 2.0) + (1, 2, 3)
    np.testing.assert_allclose(sd.points_world(), [[1.02, 2.04, 5.0]], atol=1e-12)


def test_semi_dense_depth_shape_mismatch_raises():
    camera = PinholeCamera(100.0, 200.0, 5.0, 4.0, (10, 8))
    with pytest.raises(InputError, match=r"must match the camera's \(H, W\) = \(8, 10\)"):
        SemiDenseDepth(np.zeros((10, 8), np.float32), np.zeros((8, 10), np.float32), camera, np.eye(4))


def test_even_median_window_is_rejected():
    with pytest.raises(ConfigError, match="odd"):
        masked_lower_median(np.zeros((4, 4), np.int16), np.ones((4, 4), bool), 4)
