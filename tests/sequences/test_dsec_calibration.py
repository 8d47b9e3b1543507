from pathlib import Path

import numpy as np
import pytest
import yaml

from core.errors import InputError
from geometry import inverse
from sequences.dsec import load_dsec_calibration

REFERENCE = Path(__file__).resolve().parents[2] / ".." / "shared" / "reference" / "dsec" / "zurich_city_04"
CAM_TO_CAM = REFERENCE / "cam_to_cam.yaml"
CAM_TO_LIDAR = REFERENCE / "cam_to_lidar.yaml"

# The official zurich_city_04 calibration, quoted to 5 decimals
T_LIDAR_CAM0 = [
    [-0.00756, -0.00637, 0.99995, 0.43405],
    [-0.99953, 0.02993, -0.00736, 0.29855],
    [-0.02988, -0.99953, -0.00660, -0.21425],
    [0.0, 0.0, 0.0, 1.0],
]


@pytest.fixture(scope="module")
def calib():
    if not (CAM_TO_CAM.is_file() and CAM_TO_LIDAR.is_file()):
        pytest.skip(f"DSEC reference calibration not found in {REFERENCE}")
    return load_dsec_calibration(CAM_TO_CAM, CAM_TO_LIDAR)


def test_left_and_right_event_cameras(calib):
    np.testing.assert_allclose(
        calib.left.K, [[553.469, 0, 346.653], [0, 553.399, 216.521], [0, 0, 1]], atol=1e-3
    )
    np.testing.assert_allclose(calib.left.distortion, [-0.09356, 0.19446, 7.6e-5, 0.00196], atol=1e-5)
    assert calib.left.model == "radtan"
    assert calib.left.resolution_wh == calib.right.resolution_wh == (640, 480)
    assert calib.right.K[0, 0] == pytest.approx(552.182, abs=1e-3)
    np.testing.assert_allclose(
        calib.K_rect0[[0, 1, 0, 1], [0, 1, 2, 2]], [569.287, 569.287, 336.268, 222.289], atol=1e-3
    )
    assert calib.rect_resolution_wh == (640, 480)


def test_stereo_extrinsics_and_baseline(calib):
    np.testing.assert_allclose(calib.T_right_left[:3, 3], [-0.599, -0.0049, 0.0016], atol=1e-3)
    # The right camera sits 0.6 m along the left camera's +x axis
    np.testing.assert_allclose(calib.T_left_right[:3, 3], [0.599, -0.0019, 0.0096], atol=1e-3)
    np.testing.assert_allclose(calib.T_left_right @ calib.T_right_left, np.eye(4), atol=1e-12)
    assert calib.baseline_m == pytest.approx(0.599, abs=1e-3)
    assert calib.disparity_baseline_m == pytest.approx(calib.baseline_m, abs=1e-6)
    assert calib.disparity_focal_px == pytest.approx(569.287, abs=1e-3)
    for R in (calib.R_rect0, calib.R_rect1, calib.R_rect3):
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)


def test_lidar_hand_eye_matches_the_quoted_chain(calib):
    np.testing.assert_allclose(calib.T_lidar_left, T_LIDAR_CAM0, atol=1e-4)
    np.testing.assert_allclose(inverse(calib.T_lidar_left) @ calib.T_lidar_left, np.eye(4), atol=1e-12)


def test_virtual_camera_is_opencv_optimal_new_matrix(calib):
    P = calib.virtual_P
    np.testing.assert_allclose(
        [P[0, 0], P[1, 1], P[0, 2], P[1, 2]], [557.97, 558.05, 345.95, 217.50], atol=0.01
    )
    cam = calib.undistorted_left_camera
    assert (cam.fx, cam.fy, cam.resolution_wh) == (P[0, 0], P[1, 1], (640, 480))


def test_arrays_are_read_only(calib):
    for a in (calib.T_10, calib.Q, calib.R_rect0, calib.T_right_left, calib.virtual_P, calib.T_lidar_left):
        assert not a.flags.writeable


def test_cam_to_lidar_next_to_cam_to_cam_is_read(calib):
    auto = load_dsec_calibration(CAM_TO_CAM)
    np.testing.assert_array_equal(auto.T_lidar_camRect1, calib.T_lidar_camRect1)
    assert auto.T_lidar_camRect1[0, 3] == 0.448  # cam_to_lidar.yaml's value


def test_hand_eye_needs_cam_to_lidar(calib, tmp_path):
    alone = tmp_path / "cam_to_cam.yaml"
    alone.write_bytes(CAM_TO_CAM.read_bytes())
    without = load_dsec_calibration(alone)
    assert without.T_lidar_camRect1 is None
    with pytest.raises(InputError, match=r"cam_to_cam\.yaml was loaded without cam_to_lidar\.yaml"):
        _ = without.T_lidar_left
    with pytest.raises(InputError, match=r"cam_to_lidar"):
        _ = without.T_lidar_right


def test_right_hand_eye_and_rectified_camera(calib):
    np.testing.assert_allclose(
        calib.T_lidar_right, calib.T_lidar_left @ inverse(calib.T_right_left), atol=1e-12
    )
    # The right camera sits 0.6 m along the left camera's +x, which points to the LiDAR's -y
    np.testing.assert_allclose(
        calib.T_lidar_right[:3, 3] - calib.T_lidar_left[:3, 3], 0.599 * calib.T_lidar_left[:3, 0], atol=0.015
    )
    rect = calib.rect_camera
    np.testing.assert_allclose(rect.K, calib.K_rect0, atol=1e-9)
    assert rect.resolution_wh == (640, 480)


def test_q_disagreeing_with_k_rect0_is_rejected(tmp_path):
    path = _modified_copy(
        tmp_path, lambda t: t["intrinsics"]["camRect0"]["camera_matrix"].__setitem__(0, 560.0)
    )
    with pytest.raises(
        InputError, match=r"camRect0\.camera_matrix.*disagrees with 'disparity_to_depth\.cams_03'"
    ):
        load_dsec_calibration(path)


def _modified_copy(tmp_path, edit):
    if not CAM_TO_CAM.is_file():
        pytest.skip(f"DSEC reference calibration not found in {REFERENCE}")
    tree = yaml.safe_load(CAM_TO_CAM.read_text())
    edit(tree)
    path = tmp_path / "cam_to_cam.yaml"
    path.write_text(yaml.safe_dump(tree))
    return path


def test_missing_key_names_key_path_and_file(tmp_path):
    path = _modified_copy(tmp_path, lambda t: t["intrinsics"]["cam3"].pop("distortion_coeffs"))
    with pytest.raises(
        InputError, match=r"cam_to_cam\.yaml: missing key 'intrinsics\.cam3\.distortion_coeffs'"
    ):
        load_dsec_calibration(path)


def test_missing_section_and_malformed_values(tmp_path):
    path = _modified_copy(tmp_path, lambda t: t.pop("disparity_to_depth"))
    with pytest.raises(InputError, match=r"missing key 'disparity_to_depth\.cams_03'"):
        load_dsec_calibration(path)
    path = _modified_copy(tmp_path, lambda t: t["extrinsics"]["T_10"].pop())
    with pytest.raises(InputError, match=r"'extrinsics\.T_10' must be a finite array of shape \(4, 4\)"):
        load_dsec_calibration(path)
    path = _modified_copy(tmp_path, lambda t: t["extrinsics"]["R_rect0"][0].__setitem__(0, 2.0))
    with pytest.raises(InputError, match=r"extrinsics\.R_rect0.*not orthonormal"):
        load_dsec_calibration(path)


def test_missing_or_broken_files(tmp_path):
    with pytest.raises(InputError, match=r"not found: .*nope\.yaml.*<seq>/calibration/cam_to_cam\.yaml"):
        load_dsec_calibration(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("intrinsics: [unclosed\n")
    with pytest.raises(InputError, match=r"bad\.yaml as yaml"):
        load_dsec_calibration(bad)
    bad.write_text("- a list\n")
    with pytest.raises(InputError, match=r"bad\.yaml is not a yaml mapping"):
        load_dsec_calibration(bad)
