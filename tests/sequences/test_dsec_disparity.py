from pathlib import Path

import cv2
import numpy as np
import pytest

from core.errors import InputError
from sequences.dsec import (
    depth_to_disparity_rectified,
    disparity_png_name,
    disparity_to_depth_unrectified,
    load_dsec_calibration,
    nearest_disparity_index,
    read_disparity_png,
    read_disparity_timestamps,
    write_disparity_png,
)
from sequences.dsec.disparity import encode_disparity

REFERENCE = Path(__file__).resolve().parents[2] / ".." / "shared" / "reference" / "dsec" / "zurich_city_04"


@pytest.fixture(scope="module")
def calib():
    path = REFERENCE / "cam_to_cam.yaml"
    if not path.is_file():
        pytest.skip(f"DSEC reference calibration {path} is not available")
    return load_dsec_calibration(path)


def test_png_round_trip_to_a_256th_of_a_pixel(tmp_path):
    rng = np.random.default_rng(0)
    d = rng.uniform(0.5, 120.0, size=(48, 64)).astype(np.float32)
    d[rng.random(d.shape) < 0.3] = np.nan
    d[0, :3] = [0.0, -2.0, np.inf]
    path = tmp_path / "000002.png"
    write_disparity_png(path, d)
    back = read_disparity_png(path)
    assert back.dtype == np.float32 and back.shape == (48, 64)
    valid = np.isfinite(d) & (d > 0)
    np.testing.assert_array_equal(np.isfinite(back), valid)
    assert np.max(np.abs(back[valid] - d[valid])) <= 0.5 / 256 + 1e-6
    assert [p.name for p in tmp_path.iterdir()] == ["000002.png"]
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[0, 0] == 0


def test_encoding_clips_to_uint16():
    np.testing.assert_array_equal(
        encode_disparity(np.array([[1e-4, 300.0, 1.0, np.nan]])), [[1, 65535, 256, 0]]
    )


def test_bad_png_files(tmp_path):
    with pytest.raises(InputError, match=r"not found: .*x\.png.*<seq>/disparity/event/000000\.png"):
        read_disparity_png(tmp_path / "x.png")
    eight_bit = tmp_path / "8bit.png"
    cv2.imwrite(str(eight_bit), np.zeros((4, 4), np.uint8))
    with pytest.raises(InputError, match=r"8bit\.png is a uint8 image"):
        read_disparity_png(eight_bit)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"no png")
    with pytest.raises(InputError, match=r"Cannot decode .*junk\.png"):
        read_disparity_png(junk)


def test_timestamps(tmp_path):
    path = tmp_path / "timestamps.txt"
    path.write_text("# timestamp_us, file_index\n36470699680, 0\n\n36470799680\n")
    ts = read_disparity_timestamps(path)
    assert ts.dtype == np.int64
    np.testing.assert_array_equal(ts, [36470699680, 36470799680])
    path.write_text("36470699680\n36470699680\n")
    with pytest.raises(InputError, match=r"timestamps\.txt, line 2: .* not after"):
        read_disparity_timestamps(path)
    path.write_text("36470699680.5\n")
    with pytest.raises(InputError, match=r"line 1: '36470699680\.5' is not an integer"):
        read_disparity_timestamps(path)
    with pytest.raises(InputError, match=r"nope\.txt"):
        read_disparity_timestamps(tmp_path / "nope.txt")


def _plane_depth(cam, normal, offset_m):
    """Depth (H, W) [m] of the plane n·X = offset seen by the pinhole cam; NaN where it is behind."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    with np.errstate(divide="ignore"):
        depth = offset_m / (cam.pixel_rays() @ n)
    depth[~(depth > 0)] = np.nan
    return depth


@pytest.mark.parametrize(
    ("normal", "offset_m"),
    [((0.0, 0.0, 1.0), 12.5), ((0.0, -0.5, -1.0), -10.0), ((0.3, 0.1, 1.0), 20.0)],
    ids=["fronto-parallel", "ground-like", "oblique"],
)
def test_plane_depth_round_trips_through_the_png(calib, tmp_path, normal, offset_m):
    cam = calib.undistorted_left_camera
    depth = _plane_depth(cam, normal, offset_m)
    path = tmp_path / "000000.png"
    write_disparity_png(path, depth_to_disparity_rectified(depth, calib, cam))
    disparity = read_disparity_png(path)
    assert disparity.shape == (480, 640)
    # The gather leaves no holes: every rectified ray that meets the left image gets a disparity
    assert np.isfinite(disparity[10:-10, 10:-10]).all()
    back = disparity_to_depth_unrectified(disparity, calib, cam)
    # Away from the border (outside the rectified field of view) every pixel comes back ...
    interior = (slice(20, -20), slice(20, -20))
    assert np.isfinite(back[interior]).all()
    # ... to the PNG's disparity step: |dZ| / Z <= (0.5 / 256) / d, d = f b / Z
    bound = 0.5 / 256 * depth / (calib.disparity_focal_px * calib.disparity_baseline_m) + 1e-6
    both = np.isfinite(back) & np.isfinite(depth)
    rel = np.abs(back[both] - depth[both]) / depth[both]
    within = rel <= bound[both]
    # cv2.reprojectImageTo3D returns float32 points, which flip the truncation of rays that pass within
    # ~1e-5 px of a pixel edge (about 50 of 300k pixels): those get a neighbour's depth, one pixel off
    assert within.mean() > 0.999
    assert rel.max() < 2e-3
    assert not np.any(np.isfinite(back) & np.isnan(depth))


def test_disparity_of_a_plane_has_the_known_value(calib):
    cam = calib.undistorted_left_camera
    depth = np.full(cam.shape_hw, 12.5)
    disparity = depth_to_disparity_rectified(depth, calib, cam)
    # Independent answer at rectified pixel (336, 222): the ray in cam0 is R_rect0ᵀ K_rect⁻¹ [336, 222, 1];
    # the point on it at Z0 = 12.5 m has rectified depth 12.5 / r_z and disparity f b r_z / 12.5
    f, cx, cy = 569.2873535700672, 336.2678413391113, 222.2889060974121
    b = 1.0 / 1.6693566743882104
    r = calib.R_rect0.T @ [(336 - cx) / f, (222 - cy) / f, 1.0]
    assert disparity[222, 336] == pytest.approx(f * b * r[2] / 12.5, rel=1e-6)
    assert disparity[222, 336] == pytest.approx(27.28, abs=0.01)
    # Where the left camera has no depth, the rectified rays that meet those pixels get no disparity
    depth[:100] = np.nan
    disparity = depth_to_disparity_rectified(depth, calib, cam)
    assert np.isnan(disparity[:80]).all() and np.isfinite(disparity[120:]).all()


def test_depth_from_disparity_follows_the_reference_protocol(calib):
    cam = calib.undistorted_left_camera
    disparity = np.full(calib.rect_resolution_wh[::-1], np.nan, np.float32)
    disparity[222, 336] = 10.0  # next to the rectified principal point
    depth = disparity_to_depth_unrectified(disparity, calib, cam)
    points = cv2.reprojectImageTo3D(np.nan_to_num(disparity, nan=0.0), calib.Q)[222, 336]
    P0 = calib.R_rect0.T @ points.astype(np.float64)
    u, v = cam.project(P0[None])[0]
    assert np.count_nonzero(np.isfinite(depth)) == 1
    assert depth[int(v), int(u)] == pytest.approx(P0[2], rel=1e-6)
    assert P0[2] == pytest.approx(569.287 * 0.59903 / 10.0, rel=1e-2)


def _target_pixels(calib, cam, row, disparity_px):
    """Unrectified (col, row) that MC-EMVS's splatting gives to each rectified pixel of one row."""
    d = np.zeros(calib.rect_resolution_wh[::-1], np.float32)
    d[row] = disparity_px
    P0 = cv2.reprojectImageTo3D(d, calib.Q)[row].astype(np.float64) @ calib.R_rect0
    return np.trunc(cam.project(P0)).astype(int), P0[:, 2]


def test_z_buffer_keeps_the_nearest_depth(calib):
    cam = calib.undistorted_left_camera
    row = 100
    far, near = 20.0, 30.0
    px, _ = _target_pixels(calib, cam, row, far)
    # The rectified view is ~2 % wider in focal length, so neighbours sometimes share a target pixel;
    # the ray direction does not depend on disparity, so they still collide at other depths
    cols = np.flatnonzero(np.all(px[1:] == px[:-1], axis=1))
    assert cols.size
    c = int(cols[cols > 20][0])
    disparity = np.full(calib.rect_resolution_wh[::-1], np.nan, np.float32)
    disparity[row, c], disparity[row, c + 1] = near, far
    depth = disparity_to_depth_unrectified(disparity, calib, cam)
    _, z_near = _target_pixels(calib, cam, row, near)
    u, v = _target_pixels(calib, cam, row, far)[0][c]
    assert np.count_nonzero(np.isfinite(depth)) == 1
    assert depth[v, u] == pytest.approx(z_near[c], rel=1e-6)
    disparity[row, c], disparity[row, c + 1] = far, near
    depth = disparity_to_depth_unrectified(disparity, calib, cam)
    assert depth[v, u] == pytest.approx(z_near[c + 1], rel=1e-6)


def test_shape_mismatch_is_rejected(calib):
    cam = calib.undistorted_left_camera
    with pytest.raises(InputError, match=r"disparity has shape \(640, 480\).*640x480"):
        disparity_to_depth_unrectified(np.zeros((640, 480)), calib, cam)
    with pytest.raises(InputError, match=r"depth_m has shape"):
        depth_to_disparity_rectified(np.zeros((10, 10)), calib, cam)


def test_frame_selection_follows_mc_emvs():
    ts = np.array([36470699680, 36470799680, 36470899680])
    assert nearest_disparity_index(ts, 36470799680) == 1
    assert nearest_disparity_index(ts, 36470749680) == 0  # a tie goes to the earlier frame
    assert nearest_disparity_index(ts, 36470999679) == 2  # 99.999 ms after the last
    assert nearest_disparity_index(ts, 36470999680) is None  # |dt| >= 0.1 s is skipped
    assert nearest_disparity_index(ts, 36470599680, max_dt_us=100_001) == 0
    assert [disparity_png_name(i) for i in (0, 1, 17)] == ["000000.png", "000002.png", "000034.png"]
    with pytest.raises(InputError, match="non-empty"):
        nearest_disparity_index(np.array([], np.int64), 0)


def test_default_camera_is_the_undistorted_left_camera(calib):
    depth = np.full((480, 640), 20.0)
    cam = calib.undistorted_left_camera
    d_default = depth_to_disparity_rectified(depth, calib)
    np.testing.assert_array_equal(d_default, depth_to_disparity_rectified(depth, calib, cam))
    np.testing.assert_array_equal(
        disparity_to_depth_unrectified(d_default, calib),
        disparity_to_depth_unrectified(d_default, calib, cam),
    )
