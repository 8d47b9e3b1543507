"""A rig written as a DSEC cam_to_cam.yaml reads back through the DSEC reader with the same geometry."""

from pathlib import Path

import numpy as np
import pytest

from core.errors import InputError
from geometry.camera import CameraModel, dsi_virtual_camera
from geometry.se3 import exp_se3, inverse
from sequences.dsec import depth_to_disparity_rectified, disparity_to_depth_unrectified, load_dsec_calibration
from sequences.dsec.calibration_writer import write_dsec_calibration

REFERENCE = Path(__file__).resolve().parents[2].parent / "shared" / "reference"


def rig(model: str):
    K = np.array([[300.0, 0, 162.0], [0, 301.0, 119.0], [0, 0, 1]])
    dist = [-0.2, 0.05, 0.001, -0.0005] if model == "radtan" else [-0.03, 0.01, -0.005, 0.001]
    left = CameraModel(K, dist, model, (320, 240))
    right = CameraModel(K * [[1.01], [0.99], [1]], dist, model, (320, 240))
    T_left_right = exp_se3(np.array([0.3, 0.004, -0.002, 0.003, -0.01, 0.002]))
    return left, right, T_left_right


@pytest.mark.parametrize("model", ["radtan", "equidistant"])
def test_written_rig_reads_back(tmp_path, model):
    left, right, T_left_right = rig(model)
    calib = load_dsec_calibration(
        write_dsec_calibration(tmp_path / "cam_to_cam.yaml", left, right, T_left_right)
    )
    np.testing.assert_allclose(calib.left.K, left.K)
    np.testing.assert_allclose(calib.right.K, right.K)
    np.testing.assert_allclose(calib.left.distortion, left.distortion)
    assert calib.left.model == calib.right.model == model
    np.testing.assert_allclose(calib.T_left_right, T_left_right, atol=1e-12)
    # The rectified pair's baseline is the camera-centre distance.
    assert calib.disparity_baseline_m == pytest.approx(np.linalg.norm(T_left_right[:3, 3]), rel=1e-9)


@pytest.mark.parametrize("model", ["radtan", "equidistant"])
def test_disparity_of_a_plane_round_trips_to_its_depth(tmp_path, model):
    left, right, T_left_right = rig(model)
    calib = load_dsec_calibration(
        write_dsec_calibration(tmp_path / "cam_to_cam.yaml", left, right, T_left_right)
    )
    camera = dsi_virtual_camera(left.optimal_new_camera_matrix(), left.resolution_wh)
    depth = np.full(camera.shape_hw, 7.0, np.float32)
    disparity = depth_to_disparity_rectified(depth, calib, camera=camera)
    # Rectification rotates the view only slightly, so the plane's disparity stays close to f b / Z.
    expected = calib.disparity_focal_px * calib.disparity_baseline_m / 7.0
    assert np.nanmedian(disparity) == pytest.approx(expected, rel=0.01)
    back = disparity_to_depth_unrectified(disparity, calib, out_camera=camera)
    assert np.isfinite(back).mean() > 0.9
    np.testing.assert_allclose(back[np.isfinite(back)], 7.0, rtol=2e-3)


def test_right_camera_on_the_left_is_rejected(tmp_path):
    left, right, T_left_right = rig("radtan")
    with pytest.raises(InputError, match="right of the left"):
        write_dsec_calibration(tmp_path / "c.yaml", left, right, inverse(T_left_right))
    assert not (tmp_path / "c.yaml").exists()


def test_dsec_rig_rectifies_like_the_official_calibration(tmp_path):
    official = REFERENCE / "dsec" / "zurich_city_04" / "cam_to_cam.yaml"
    if not official.exists():
        pytest.skip(f"DSEC reference calibration not found at {official}")
    real = load_dsec_calibration(official)
    ours = load_dsec_calibration(
        write_dsec_calibration(tmp_path / "cam_to_cam.yaml", real.left, real.right, real.T_left_right)
    )
    # OpenCV's rectification with alpha = 0 reproduces DSEC's rectified event pair.
    assert ours.disparity_focal_px == pytest.approx(real.disparity_focal_px, rel=1e-6)
    assert ours.disparity_baseline_m == pytest.approx(real.disparity_baseline_m, rel=1e-6)
    np.testing.assert_allclose(ours.R_rect0, real.R_rect0, atol=1e-6)
