from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from core.errors import InputError
from sequences.mvsec import load_mvsec_calibration

REFERENCE = Path(__file__).resolve().parents[2] / ".." / "shared" / "reference" / "mvsec" / "indoor_flying"
CAMCHAIN = REFERENCE / "camchain-imucam-indoor_flying.yaml"


def require(*paths):
    for path in paths:
        if not path.is_file():
            pytest.skip(f"MVSEC reference file {path} is not available")


@pytest.fixture(scope="module")
def calib():
    require(CAMCHAIN)
    return load_mvsec_calibration(CAMCHAIN)


def test_cameras_are_equidistant_346x260(calib):
    assert calib.left.model == calib.right.model == "equidistant"
    assert calib.left.resolution_wh == calib.right.resolution_wh == (346, 260)
    np.testing.assert_allclose(
        calib.left.K, [[226.38019, 0, 173.64708], [0, 226.15003, 133.73271], [0, 0, 1]], atol=1e-5
    )
    np.testing.assert_allclose(calib.left.distortion, [-0.048031, 0.011331, -0.055378, 0.021501], atol=1e-6)
    assert calib.right.K[0, 2] == pytest.approx(174.54336, abs=1e-5)


def test_baseline_and_stereo_direction(calib):
    assert calib.baseline_m == pytest.approx(0.0999, abs=1e-4)
    assert calib.baseline_m == pytest.approx(0.0998821, abs=1e-7)
    # The rectified projection encodes the same baseline: -Tx / f = 19.9418 / 199.653
    assert calib.rectified_baseline_m == pytest.approx(calib.baseline_m, rel=1e-9)
    # T_cn_cnm1 maps left to right, so the right camera sits at +x in the left frame
    np.testing.assert_allclose(calib.T_right_left[:3, 3], [-0.0998814, -0.0003927, 1.888e-6], atol=1e-7)
    assert calib.T_left_right[0, 3] == pytest.approx(0.09987, abs=1e-5)
    np.testing.assert_allclose(calib.T_left_right @ calib.T_right_left, np.eye(4), atol=1e-12)


def test_virtual_pinhole_is_the_projection_matrix(calib):
    np.testing.assert_allclose(
        calib.virtual_P, [[199.65301, 0, 177.43276], [0, 199.65301, 126.81216], [0, 0, 1]], atol=1e-5
    )
    cam = calib.dsi_camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (
        calib.P_left[0, 0],
        calib.P_left[0, 0],
        calib.P_left[0, 2],
        calib.P_left[1, 2],
    )
    assert cam.resolution_wh == calib.undistorted_camera.resolution_wh == (346, 260)
    assert not calib.virtual_P.flags.writeable


def test_calibration_reproduces_mvsec_rectification_maps(calib):
    """Independent check: MVSEC's x/y maps are fisheye.undistortPoints(K, D, R_rect, P) of each pixel."""
    x_map_path = REFERENCE / "indoor_flying_left_x_map.txt"
    y_map_path = REFERENCE / "indoor_flying_left_y_map.txt"
    require(x_map_path, y_map_path)
    x_map, y_map = np.loadtxt(x_map_path), np.loadtxt(y_map_path)
    assert x_map.shape == y_map.shape == (260, 346)
    v, u = np.mgrid[0:260:5, 0:346:5]
    pix = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64).reshape(-1, 1, 2)
    rect = cv2.fisheye.undistortPoints(
        pix, calib.left.K, calib.left.distortion, R=calib.R_rect_left, P=calib.P_left[:, :3]
    ).reshape(-1, 2)
    assert np.abs(rect[:, 0] - x_map[v.ravel(), u.ravel()]).max() < 2e-4
    assert np.abs(rect[:, 1] - y_map[v.ravel(), u.ravel()]).max() < 2e-4


def _modified_copy(tmp_path, edit):
    require(CAMCHAIN)
    tree = yaml.safe_load(CAMCHAIN.read_text())
    edit(tree)
    path = tmp_path / "camchain.yaml"
    path.write_text(yaml.safe_dump(tree))
    return path


def test_missing_key_names_file_and_key(tmp_path):
    path = _modified_copy(tmp_path, lambda t: t["cam1"].pop("T_cn_cnm1"))
    with pytest.raises(InputError, match=r"camchain\.yaml: missing key 'cam1\.T_cn_cnm1'"):
        load_mvsec_calibration(path)
    path = _modified_copy(tmp_path, lambda t: t["cam0"].pop("projection_matrix"))
    with pytest.raises(InputError, match=r"missing key 'cam0\.projection_matrix'.*projection_matrix"):
        load_mvsec_calibration(path)


def test_malformed_values_are_rejected(tmp_path):
    path = _modified_copy(tmp_path, lambda t: t["cam0"].__setitem__("distortion_model", "fov"))
    with pytest.raises(InputError, match=r"'cam0\.distortion_model' is 'fov'"):
        load_mvsec_calibration(path)
    path = _modified_copy(tmp_path, lambda t: t["cam0"]["distortion_coeffs"].pop())
    with pytest.raises(InputError, match=r"'cam0'.*equidistant distortion needs 4"):
        load_mvsec_calibration(path)
    path = _modified_copy(tmp_path, lambda t: t["cam1"]["T_cn_cnm1"][0].__setitem__(0, 1.5))
    with pytest.raises(InputError, match=r"cam1\.T_cn_cnm1"):
        load_mvsec_calibration(path)
    path = _modified_copy(tmp_path, lambda t: t["cam1"]["projection_matrix"][0].__setitem__(0, 200.0))
    with pytest.raises(InputError, match=r"projection_matrix differ"):
        load_mvsec_calibration(path)


def test_missing_and_unparsable_files(tmp_path):
    with pytest.raises(InputError, match=r"not found: .*nope\.yaml.*indoor_flying_calib\.zip"):
        load_mvsec_calibration(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("cam0: [unclosed\n")
    with pytest.raises(InputError, match=r"Cannot parse .*bad\.yaml"):
        load_mvsec_calibration(bad)
