"""Stereo camera presets of the simulator against the official DSEC and MVSEC calibration files."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from core.errors import InputError
from sequences.synthetic import camera_preset_names, load_camera_preset

REFERENCE = Path(__file__).resolve().parents[2] / ".." / "shared" / "reference"
DSEC_CALIB = REFERENCE / "dsec" / "zurich_city_04" / "cam_to_cam.yaml"
MVSEC_CALIB = REFERENCE / "mvsec" / "indoor_flying" / "camchain-imucam-indoor_flying.yaml"


def test_presets_ship_with_the_package():
    assert {"dsec_zurich_city_04", "mvsec_indoor_flying"} <= set(camera_preset_names())


def test_dsec_preset_cameras_and_baseline():
    rig = load_camera_preset("dsec_zurich_city_04")
    assert rig.left.resolution_wh == rig.right.resolution_wh == (640, 480)
    assert rig.left.model == rig.right.model == "radtan"
    assert rig.baseline_m == pytest.approx(0.599, abs=0.001)
    assert rig.T_left_right[0, 3] > 0.59  # the right camera sits at +x in the left camera's frame
    P = cv2.getOptimalNewCameraMatrix(rig.left.K, rig.left.distortion, (640, 480), 0)[0]
    np.testing.assert_allclose(rig.virtual_P, P, rtol=1e-12)
    assert rig.dsi_camera().fx == rig.dsi_camera().fy == P[0, 0]


@pytest.mark.skipif(not DSEC_CALIB.is_file(), reason=f"reference calibration {DSEC_CALIB} is absent")
def test_dsec_preset_matches_the_official_cam_to_cam_yaml():
    calib = yaml.safe_load(DSEC_CALIB.read_text())
    ext = {k: np.array(v) for k, v in calib["extrinsics"].items()}
    T_30 = ext["T_32"] @ ext["T_21"] @ ext["T_10"]
    rig = load_camera_preset("dsec_zurich_city_04")
    np.testing.assert_allclose(rig.T_left_right, np.linalg.inv(T_30), atol=1e-12)
    assert abs(rig.baseline_m - np.linalg.norm(np.linalg.inv(T_30)[:3, 3])) < 1e-3
    for cam, key in ((rig.left, "cam0"), (rig.right, "cam3")):
        fx, fy, cx, cy = calib["intrinsics"][key]["camera_matrix"]
        np.testing.assert_array_equal(cam.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        np.testing.assert_array_equal(cam.distortion, calib["intrinsics"][key]["distortion_coeffs"])


def test_mvsec_preset_cameras_and_baseline():
    rig = load_camera_preset("mvsec_indoor_flying")
    assert rig.left.resolution_wh == (346, 260) and rig.left.model == "equidistant"
    assert rig.baseline_m == pytest.approx(0.0999, abs=1e-4)
    assert rig.virtual_P[0, 0] == pytest.approx(199.653, abs=1e-3)


@pytest.mark.skipif(not MVSEC_CALIB.is_file(), reason=f"reference calibration {MVSEC_CALIB} is absent")
def test_mvsec_preset_matches_the_official_camchain():
    calib = yaml.safe_load(MVSEC_CALIB.read_text())
    rig = load_camera_preset("mvsec_indoor_flying")
    np.testing.assert_allclose(rig.T_left_right @ np.array(calib["cam1"]["T_cn_cnm1"]), np.eye(4), atol=1e-12)
    np.testing.assert_array_equal(rig.virtual_P, np.array(calib["cam0"]["projection_matrix"])[:, :3])
    for cam, key in ((rig.left, "cam0"), (rig.right, "cam1")):
        fx, fy, cx, cy = calib[key]["intrinsics"]
        np.testing.assert_array_equal(cam.K, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
        np.testing.assert_array_equal(cam.distortion, calib[key]["distortion_coeffs"])


def test_preset_from_a_path_and_bad_presets(tmp_path):
    src = Path(load_camera_preset.__code__.co_filename).parent / "presets" / "mvsec_indoor_flying.yaml"
    assert load_camera_preset(src).name == "mvsec_indoor_flying"
    with pytest.raises(InputError, match="known presets"):
        load_camera_preset("kitti")
    with pytest.raises(InputError, match="does not exist"):
        load_camera_preset(tmp_path / "missing.yaml")
    data = yaml.safe_load(src.read_text())
    del data["T_left_right"]
    (tmp_path / "a.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(InputError, match=r"a\.yaml.*T_left_right"):
        load_camera_preset(tmp_path / "a.yaml")
    data = yaml.safe_load(src.read_text())
    del data["left"]["distortion"]
    (tmp_path / "b.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(InputError, match="distortion"):
        load_camera_preset(tmp_path / "b.yaml")
