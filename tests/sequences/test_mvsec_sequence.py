import pickle
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from core.errors import InputError
from geometry import make_pose
from sequences.mvsec import load_mvsec_calibration
from sequences.mvsec.sequence import open_mvsec_sequence
from sequences.sequence import DEFAULT_DSI_WINDOWS

T0_US = 1504645177_500000  # indoor_flying1 starts about here (UNIX time)
WH = (64, 48)
F_P, CX_P, CY_P, BASELINE = 38.0, 33.0, 25.0, 0.1
Z_PLANE = 3.0
REFERENCE = Path(__file__).resolve().parents[2] / ".." / "shared" / "reference" / "mvsec" / "indoor_flying"


def _rows(a):
    return np.asarray(a, dtype=float).tolist()


T_RIGHT_LEFT = make_pose(Rotation.from_rotvec([0.01, -0.004, 0.011]).as_matrix(), [-0.0999, -0.0004, 0.0])


def camchain() -> dict:
    """A small 64x48 equidistant stereo rig in the Kalibr camchain layout of MVSEC."""
    P0 = [[F_P, 0, CX_P, 0], [0, F_P, CY_P, 0], [0, 0, 1, 0]]
    P1 = [[F_P, 0, CX_P, -F_P * BASELINE], [0, F_P, CY_P, 0], [0, 0, 1, 0]]
    cam = {
        "camera_model": "pinhole",
        "distortion_model": "equidistant",
        "distortion_coeffs": [-0.048, 0.011, -0.055, 0.021],
        "intrinsics": [42.0, 41.8, 32.2, 24.4],
        "resolution": list(WH),
        "rectification_matrix": _rows(np.eye(3)),
        "projection_matrix": P0,
        "T_cam_imu": _rows(np.eye(4)),
    }
    right = dict(
        cam, intrinsics=[41.7, 41.9, 31.6, 23.2], projection_matrix=P1, T_cn_cnm1=_rows(T_RIGHT_LEFT)
    )
    return {"cam0": cam, "cam1": right}


def pose_stream(n=30, dt_us=50_000):
    t_us = T0_US - 100_000 + dt_us * np.arange(n)
    s = (t_us - t_us[0]) / 1e6
    R = Rotation.from_rotvec(np.outer(s, [0.2, -0.1, 0.3])).as_matrix()
    return t_us, make_pose(R, np.stack([0.3 * s, np.sin(s), 0.1 * s], axis=1))


def write_recording(folder: Path, right=True, seed=0) -> dict:
    """<seq>_data.hdf5, <seq>_gt.hdf5 and the camchain of a 1.2 s recording; returns the ground truth."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    truth = {"camchain": folder / "camchain-imucam-indoor_flying.yaml", "rows": {}}
    truth["camchain"].write_text(yaml.safe_dump(camchain()))
    truth["data"] = folder / "indoor_flying1_data.hdf5"
    with h5py.File(truth["data"], "w") as f:
        for camera, n in (("left", 4000), ("right", 3000)) if right else (("left", 4000),):
            t_us = T0_US + np.sort(rng.integers(0, 1_200_000, n))
            rows = np.stack(
                [
                    rng.integers(0, WH[0], n),
                    rng.integers(0, WH[1], n),
                    t_us / 1e6,
                    rng.choice([-1.0, 1.0], n),
                ],
                axis=1,
            )
            f.create_dataset(f"davis/{camera}/events", data=rows, chunks=(256, 4))
            truth["rows"][camera] = (t_us, rows)
    truth["gt"] = folder / "indoor_flying1_gt.hdf5"
    truth["pose_t_us"], truth["poses"] = pose_stream()
    # A fronto-parallel wall at Z_PLANE, whose left third is unknown (NaN)
    depth = np.full((4, WH[1], WH[0]), Z_PLANE, np.float32)
    depth[:, :, :20] = np.nan
    depth[2] = 2.0  # frame 2 (T0 + 0.15 s) at another distance, to tell frames apart
    truth["depth_t_us"] = T0_US + 50_000 * np.arange(1, 5)
    with h5py.File(truth["gt"], "w") as f:
        f.create_dataset("davis/left/pose", data=truth["poses"])
        f.create_dataset("davis/left/pose_ts", data=truth["pose_t_us"] / 1e6)
        f.create_dataset("davis/left/depth_image_raw", data=depth)
        f.create_dataset("davis/left/depth_image_raw_ts", data=truth["depth_t_us"] / 1e6)
    return truth


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return write_recording(tmp_path_factory.mktemp("mvsec"))


def open_recording(truth, **kwargs):
    return open_mvsec_sequence(truth["data"], truth["gt"], truth["camchain"], **kwargs)


def test_protocol_rig_and_name(recording):
    with open_recording(recording) as seq:
        assert seq.name == "indoor_flying1" and seq.dataset == "mvsec"
        assert seq.depth_range_m == (1.0, 6.5)
        assert seq.dsi_windows == DEFAULT_DSI_WINDOWS["mvsec"]
        assert seq.dsi_windows.window_at(T0_US + 600_000) == (T0_US + 100_000, T0_US + 1_100_000)
        assert seq.cameras == ("left", "right")
        assert seq.rig.cameras["left"].model == "equidistant"
        # The DSI pinhole is the projection matrix (R_rect ignored)
        np.testing.assert_array_equal(seq.rig.virtual_P, [[F_P, 0, CX_P], [0, F_P, CY_P], [0, 0, 1]])
        np.testing.assert_allclose(seq.rig.T_left_cam["right"], np.linalg.inv(T_RIGHT_LEFT), atol=1e-12)
        assert seq.rig.baseline_m == pytest.approx(np.linalg.norm([0.0999, 0.0004]), abs=1e-9)
    assert open_recording(recording, name="flying").name == "flying"


def test_events_read_back_for_a_window(recording):
    seq = open_recording(recording)
    t0, t1 = T0_US + 200_000, T0_US + 700_000
    for camera, (t_us, rows) in recording["rows"].items():
        source = seq.events[camera]
        assert source.sensor_wh == WH and source.num_events == len(t_us)
        assert source.time_range_us == (t_us[0], t_us[-1])
        ev = source.read(t0, t1)
        keep = (t_us >= t0) & (t_us < t1)
        np.testing.assert_array_equal(ev.t_us, t_us[keep])
        np.testing.assert_array_equal(ev.x, rows[keep, 0])
        np.testing.assert_array_equal(ev.y, rows[keep, 1])
        np.testing.assert_array_equal(ev.p, rows[keep, 3])
    copy = pickle.loads(pickle.dumps(seq))
    np.testing.assert_array_equal(copy.events["left"].read(t0, t1).t_us, seq.events["left"].read(t0, t1).t_us)
    copy.close()
    seq.close()


def test_poses_are_the_left_davis_and_right_follows_the_extrinsic(recording):
    seq = open_recording(recording)
    np.testing.assert_array_equal(seq.trajectory.t_us, recording["pose_t_us"])
    np.testing.assert_allclose(seq.trajectory.T_world_body, recording["poses"], atol=1e-12)
    right = seq.camera_trajectory("right")
    np.testing.assert_allclose(
        right.T_world_body, recording["poses"] @ np.linalg.inv(T_RIGHT_LEFT), atol=1e-12
    )
    assert "indoor_flying1_gt.hdf5" in seq.pose_source
    # poses [T0 - 0.1 s, T0 + 1.35 s]; events [~T0, ~T0 + 1.2 s]
    first = max(int(t[0]) for t, _ in recording["rows"].values())
    last = min(int(t[-1]) for t, _ in recording["rows"].values())
    assert seq.time_range_us == (first, last)


def test_depth_gt_is_undistorted_into_the_projection(recording):
    seq = open_recording(recording)
    np.testing.assert_array_equal(seq.depth_gt.t_us, recording["depth_t_us"])
    t, depth = seq.depth_gt.nearest(T0_US + 90_000, max_dt_us=25_000)
    assert t == T0_US + 100_000 and seq.depth_gt.nearest(T0_US + 175_000, 10_000) is None
    assert depth.shape == (WH[1], WH[0]) and depth.dtype == np.float32
    # Where each undistorted pixel looks in the raw image: cols < 20 are unknown there
    calib = load_mvsec_calibration(recording["camchain"])
    rays = seq.rig.dsi_camera.pixel_rays().reshape(-1, 3)
    raw = calib.left.project(rays).reshape(WH[1], WH[0], 2)
    inside = (raw[..., 0] > 21) & (raw[..., 0] < WH[0] - 2) & (raw[..., 1] > 1) & (raw[..., 1] < WH[1] - 2)
    unknown = raw[..., 0] < 18.5
    assert inside.sum() > 0.4 * inside.size and unknown.sum() > 0.2 * unknown.size
    np.testing.assert_allclose(depth[inside], Z_PLANE, rtol=1e-5)  # a fronto-parallel wall keeps its Z
    assert np.isnan(depth[unknown]).all()
    assert np.nanmax(seq.depth_gt.load(2)) == pytest.approx(2.0)
    seq.close()


def test_monocular_without_right_events(tmp_path):
    truth = write_recording(tmp_path, right=False)
    seq = open_recording(truth)
    assert seq.cameras == ("left",) and not seq.rig.is_stereo


def test_gt_without_depth_has_no_depth_gt(tmp_path):
    truth = write_recording(tmp_path)
    with h5py.File(truth["gt"], "a") as f:
        del f["davis/left/depth_image_raw"], f["davis/left/depth_image_raw_ts"]
    assert open_recording(truth).depth_gt is None


def test_missing_and_broken_files_are_named(tmp_path):
    truth = write_recording(tmp_path)
    with pytest.raises(InputError, match=r"MVSEC data file not found: .*nope_data\.hdf5"):
        open_mvsec_sequence(tmp_path / "nope_data.hdf5", truth["gt"], truth["camchain"])
    with pytest.raises(InputError, match=r"MVSEC ground-truth file not found: .*nope_gt\.hdf5"):
        open_mvsec_sequence(truth["data"], tmp_path / "nope_gt.hdf5", truth["camchain"])
    with pytest.raises(InputError, match=r"MVSEC calibration file not found: .*nope\.yaml"):
        open_mvsec_sequence(truth["data"], truth["gt"], tmp_path / "nope.yaml")
    with h5py.File(truth["gt"], "a") as f:
        del f["davis/left/pose_ts"]
    with pytest.raises(InputError, match=r"indoor_flying1_gt\.hdf5 has no dataset 'davis/left/pose_ts'"):
        open_recording(truth)


def test_depth_of_another_resolution_is_refused(tmp_path):
    truth = write_recording(tmp_path)
    with h5py.File(truth["gt"], "a") as f:
        del f["davis/left/depth_image_raw"]
        f.create_dataset("davis/left/depth_image_raw", data=np.ones((4, 260, 346), np.float32))
    with pytest.raises(InputError, match=r"depth_image_raw' images are 346x260 but the calibration"):
        open_recording(truth)


def test_poses_on_another_clock_are_refused(tmp_path):
    truth = write_recording(tmp_path)
    with h5py.File(truth["gt"], "a") as f:
        f["davis/left/pose_ts"][...] = truth["pose_t_us"] / 1e6 - 1000.0
    with pytest.raises(InputError, match=r"do not overlap in time.*indoor_flying1_gt\.hdf5"):
        open_recording(truth)


def test_real_camchain_opens_a_346x260_recording(tmp_path):
    """The official indoor_flying calibration with a tiny synthetic recording (skipped without it)."""
    camchain_path = REFERENCE / "camchain-imucam-indoor_flying.yaml"
    if not camchain_path.is_file():
        pytest.skip(f"MVSEC reference calibration {camchain_path} is not available")
    truth = write_recording(tmp_path)
    with h5py.File(truth["gt"], "a") as f:
        del f["davis/left/depth_image_raw"]
        f.create_dataset("davis/left/depth_image_raw", data=np.full((4, 260, 346), 4.0, np.float32))
    with h5py.File(truth["data"], "a") as f:
        del f["davis/right"]  # the small synthetic events fit any sensor; keep one camera
    seq = open_mvsec_sequence(truth["data"], truth["gt"], camchain_path)
    assert seq.rig.cameras["left"].resolution_wh == (346, 260)
    assert seq.rig.dsi_camera.fx == pytest.approx(199.65301, abs=1e-5)
    depth = seq.depth_gt.load(0)
    valid = np.isfinite(depth)
    assert valid.mean() > 0.9
    np.testing.assert_allclose(depth[valid], 4.0, rtol=1e-5)
