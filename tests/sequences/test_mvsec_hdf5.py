from pathlib import Path

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.errors import InputError
from geometry import make_pose
from geometry.camera import CameraModel
from sequences.mvsec import MvsecDataFile, MvsecGroundTruthFile, seconds_to_us, undistort_depth

T0_S = 1504645177.5  # indoor_flying1 starts about here (UNIX seconds)
T0_US = 1504645177_500000
REFERENCE = Path(__file__).resolve().parents[2] / ".." / "shared" / "reference" / "mvsec" / "indoor_flying"


def _events(rng, n, start_us):
    """(N, 4) float64 rows [x, y, t_s, p] with whole-µs stamps, as in MVSEC."""
    t_us = start_us + np.sort(rng.integers(0, 2_000_000, size=n))
    t_us[100:150] = t_us[100]  # a burst of equal stamps
    rows = np.stack(
        [
            rng.integers(0, 346, size=n),
            rng.integers(0, 260, size=n),
            t_us / 1e6,
            rng.choice([-1.0, 1.0], size=n),
        ],
        axis=1,
    )
    return rows, t_us


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    rng = np.random.default_rng(3)
    path = tmp_path_factory.mktemp("mvsec") / "indoor_flying1_data.hdf5"
    streams = {}
    with h5py.File(path, "w") as f:
        for camera, n in (("left", 5000), ("right", 3000)):
            rows, t_us = _events(rng, n, T0_US)
            f.create_dataset(f"davis/{camera}/events", data=rows, chunks=(512, 4))
            f.create_dataset(f"davis/{camera}/image_raw_ts", data=np.array([T0_S, T0_S + 0.03]))
            streams[camera] = (rows, t_us)
    return path, streams


def test_float_seconds_become_exact_microseconds():
    stamps = T0_US + np.array([0, 1, 7, 999_999, 123_456_789])
    np.testing.assert_array_equal(seconds_to_us(stamps / 1e6), stamps)
    assert seconds_to_us(12.3456784) == 12_345_678 and seconds_to_us(12.3456786) == 12_345_679


def test_event_windows_match_brute_force(data_file):
    path, streams = data_file
    with MvsecDataFile(path) as f:
        for camera, (rows, t_us) in streams.items():
            assert f.num_events(camera) == len(rows)
            assert f.time_range_us(camera) == (t_us[0], t_us[-1])
            for t0, t1 in [
                (T0_US + 250_000, T0_US + 750_001),
                (t_us[100], t_us[100] + 1),
                (0, 2**62),
                (0, T0_US),
            ]:
                ev = f.read_events(camera, t0, t1)
                keep = (t_us >= t0) & (t_us < t1)
                np.testing.assert_array_equal(ev.t_us, t_us[keep])
                np.testing.assert_array_equal(ev.x, rows[keep, 0].astype(np.uint16))
                np.testing.assert_array_equal(ev.y, rows[keep, 1].astype(np.uint16))
                np.testing.assert_array_equal(ev.p, rows[keep, 3].astype(np.int8))
                assert ev.t_us.dtype == np.int64 and ev.sensor_wh == (346, 260)
        t_burst = streams["left"][1][100]
        assert len(f.read_events("left", t_burst, t_burst + 1)) >= 50


def test_bad_events_name_the_file_and_dataset(tmp_path):
    path = tmp_path / "bad_data.hdf5"
    rows = np.array([[10.0, 5.0, T0_S, 1.0], [400.0, 5.0, T0_S + 1e-3, -1.0], [1.0, 1.0, T0_S + 2e-3, 0.0]])
    with h5py.File(path, "w") as f:
        f.create_dataset("davis/left/events", data=rows[:2])
        f.create_dataset("davis/right/events", data=rows[[0, 2]])
    with MvsecDataFile(path) as f:
        with pytest.raises(
            InputError, match=r"bad_data\.hdf5: '/davis/left/events' rows 0\.\.2: .*outside the 346x260"
        ):
            f.read_events("left", 0, 2**62)
        with pytest.raises(InputError, match=r"column 3 \(p\) must be -1 or \+1"):
            f.read_events("right", 0, 2**62)
        with pytest.raises(InputError, match=r"camera must be 'left' or 'right'"):
            f.read_events("center", 0, 1)
        with pytest.raises(InputError, match=r"window end lies before its start"):
            f.read_events("left", 10, 5)
    with h5py.File(path, "w") as f:
        f.create_dataset("davis/left/image_raw_ts", data=[T0_S])
    with (
        MvsecDataFile(path) as f,
        pytest.raises(
            InputError, match=r"has no dataset 'davis/left/events' \(it has: davis/left/image_raw_ts\)"
        ),
    ):
        f.read_events("left", 0, 1)


def test_missing_and_non_hdf5_files(tmp_path):
    with pytest.raises(InputError, match=r"not found: .*nope\.hdf5.*_data\.hdf5"):
        MvsecDataFile(tmp_path / "nope.hdf5")
    junk = tmp_path / "junk_gt.hdf5"
    junk.write_bytes(b"not hdf5")
    with pytest.raises(InputError, match=r"Cannot open .*junk_gt\.hdf5 as HDF5"):
        MvsecGroundTruthFile(junk)


@pytest.fixture(scope="module")
def gt_file(tmp_path_factory):
    rng = np.random.default_rng(8)
    path = tmp_path_factory.mktemp("mvsec") / "indoor_flying1_gt.hdf5"
    depth = rng.uniform(1.0, 6.5, size=(3, 260, 346)).astype(np.float32)
    depth[:, :20] = np.nan  # MVSEC marks pixels without LiDAR/mocap depth with NaN
    depth[1, 100, 100] = 0.0
    depth_ts = T0_S + 0.05 * np.arange(3)
    pose_ts = T0_S + np.array([0.0, 0.01, 0.02, 0.035])
    poses = make_pose(Rotation.random(4, random_state=rng).as_matrix(), rng.normal(size=(4, 3)))
    with h5py.File(path, "w") as f:
        for camera in ("left", "right"):
            f.create_dataset(f"davis/{camera}/depth_image_raw", data=depth)
            f.create_dataset(f"davis/{camera}/depth_image_raw_ts", data=depth_ts)
            f.create_dataset(f"davis/{camera}/depth_image_rect", data=depth[:2] + 1)
            f.create_dataset(f"davis/{camera}/depth_image_rect_ts", data=depth_ts[:2])
        f.create_dataset("davis/left/pose", data=poses)
        f.create_dataset("davis/left/pose_ts", data=pose_ts)
        f.create_dataset("davis/left/odometry", data=poses[:2])
        f.create_dataset("davis/left/odometry_ts", data=pose_ts[:2])
    return path, depth, poses


def test_depth_images_and_stamps(gt_file):
    path, depth, _ = gt_file
    with MvsecGroundTruthFile(path) as gt:
        assert gt.num_depth_images() == 3
        np.testing.assert_array_equal(gt.depth_timestamps_us(), [T0_US, T0_US + 50_000, T0_US + 100_000])
        np.testing.assert_array_equal(
            gt.depth_timestamps_us("right", rectified=True), [T0_US, T0_US + 50_000]
        )
        d1 = gt.read_depth(1)
        assert d1.dtype == np.float32 and d1.shape == (260, 346)
        expected = depth[1].copy()
        expected[100, 100] = np.nan  # 0 is no depth either
        np.testing.assert_array_equal(d1, expected)
        np.testing.assert_array_equal(gt.read_depth(0, rectified=True)[30:], depth[0, 30:] + 1)
        with pytest.raises(
            InputError, match=r"depth image 3 requested, '/davis/left/depth_image_raw' holds 3"
        ):
            gt.read_depth(3)


def test_poses_are_a_trajectory_of_the_left_davis(gt_file):
    path, _, poses = gt_file
    with MvsecGroundTruthFile(path) as gt:
        traj = gt.trajectory()
        np.testing.assert_array_equal(traj.t_us, [T0_US, T0_US + 10_000, T0_US + 20_000, T0_US + 35_000])
        np.testing.assert_allclose(traj.T_world_body, poses, atol=1e-12)
        assert len(gt.trajectory("odometry")) == 2
        with pytest.raises(InputError, match=r"source must be 'pose' or 'odometry'"):
            gt.trajectory("cartographer")


def test_bad_pose_stamps_name_the_file(tmp_path):
    path = tmp_path / "x_gt.hdf5"
    with h5py.File(path, "w") as f:
        f.create_dataset("davis/left/pose", data=np.broadcast_to(np.eye(4), (3, 4, 4)))
        f.create_dataset("davis/left/pose_ts", data=[T0_S, T0_S])
    with (
        MvsecGroundTruthFile(path) as gt,
        pytest.raises(InputError, match=r"x_gt\.hdf5: 'davis/left/pose_ts' has 2 stamps for 3"),
    ):
        gt.trajectory()
    with h5py.File(path, "w") as f:
        f.create_dataset("davis/left/pose", data=np.broadcast_to(np.eye(4), (2, 4, 4)))
        f.create_dataset("davis/left/pose_ts", data=[T0_S + 1, T0_S])
    with (
        MvsecGroundTruthFile(path) as gt,
        pytest.raises(InputError, match=r"x_gt\.hdf5: '/davis/left/pose'.*strictly increasing"),
    ):
        gt.trajectory()


def _camchain_left():
    """The indoor_flying left camera (values of camchain-imucam-indoor_flying.yaml) and its P."""
    K = np.array(
        [[226.38018519795807, 0, 173.6470807871759], [0, 226.15002947047415, 133.73271487507847], [0, 0, 1]]
    )
    D = [-0.048031442223833355, 0.011330957517194437, -0.055378166304281135, 0.021500973881459395]
    P = np.array(
        [[199.6530123165822, 0, 177.43276376280926], [0, 199.6530123165822, 126.81215684365904], [0, 0, 1]]
    )
    return CameraModel(K, D, "equidistant", (346, 260)), P


def test_undistorted_depth_lands_at_the_undistorted_pixel():
    camera, P = _camchain_left()
    # A raw depth map whose value encodes the undistorted column of each raw pixel: after resampling,
    # output pixel (u, v) must hold 1 + u / 100 (bilinear error of a smooth field: < 1e-3)
    v, u = np.mgrid[0:260, 0:346]
    raw_px = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    und = camera.undistort_pixels(raw_px, P).reshape(260, 346, 2)
    depth_raw = (1.0 + und[..., 0] / 100.0).astype(np.float32)
    depth_raw[200:, 300:] = np.nan
    out = undistort_depth(depth_raw, camera, P)
    assert out.dtype == np.float32 and out.shape == (260, 346)
    valid = np.isfinite(out)
    assert valid[20:-20, 20:200].all()
    np.testing.assert_allclose(out[valid], (1.0 + u / 100.0)[valid], atol=1e-3)
    # Pixels whose raw position falls in the NaN block are NaN, never blended with 0
    corner = camera.project(np.array([[(330 - P[0, 2]) / P[0, 0], (240 - P[1, 2]) / P[1, 1], 1.0]]))[0]
    assert corner[0] > 300 and corner[1] > 200
    assert np.isnan(out[240, 330])
    assert np.nanmin(out) > 0.9


def test_undistort_depth_checks_the_shape():
    camera, P = _camchain_left()
    with pytest.raises(InputError, match=r"depth_raw has shape \(346, 260\).*346x260"):
        undistort_depth(np.ones((346, 260)), camera, P)
