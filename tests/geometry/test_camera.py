"""Camera models against OpenCV, undistortion tables and the DSI virtual camera."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from core.errors import InputError
from geometry.camera import CameraModel, PinholeCamera, dsi_virtual_camera

DSEC_CALIB = (
    Path(__file__).resolve().parents[2] / ".." / "shared/reference/dsec/zurich_city_04/cam_to_cam.yaml"
)

RADTAN = CameraModel(
    np.array([[553.47, 0, 346.65], [0, 553.40, 216.52], [0, 0, 1]]),
    [-0.0936, 0.1945, 7.6e-5, 0.00196],
    "radtan",
    (640, 480),
)
FISHEYE = CameraModel(
    np.array([[226.38, 0, 173.65], [0, 226.15, 133.73], [0, 0, 1]]),
    [-0.048, 0.0113, -0.0554, 0.0215],
    "equidistant",
    (346, 260),
)


def _points(n=500, seed=0):
    rng = np.random.default_rng(seed)
    return np.c_[rng.uniform(-0.5, 0.5, (n, 2)), np.ones(n)] * rng.uniform(1, 10, (n, 1))


@pytest.mark.parametrize("camera", [RADTAN, FISHEYE], ids=["radtan", "equidistant"])
def test_projection_matches_opencv(camera):
    X = _points()
    if camera.model == "radtan":
        ref, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), camera.K, camera.distortion)
    else:
        ref, _ = cv2.fisheye.projectPoints(
            X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera.K, camera.distortion
        )
    np.testing.assert_allclose(camera.project(X), ref.reshape(-1, 2), atol=1e-9)


@pytest.mark.parametrize("camera", [RADTAN, FISHEYE], ids=["radtan", "equidistant"])
def test_undistortion_inverts_projection_into_new_pinhole(camera):
    X = _points(seed=1)
    P = camera.optimal_new_camera_matrix()
    ideal = (X[:, :2] / X[:, 2:]) * np.diag(P)[:2] + P[:2, 2]
    np.testing.assert_allclose(camera.undistort_pixels(camera.project(X), P), ideal, atol=1e-3)


def test_undistortion_table_holds_each_raw_pixel_centre():
    P = FISHEYE.optimal_new_camera_matrix()
    table = FISHEYE.undistortion_table(P)
    assert table.undistorted_xy.shape == (260, 346, 2)
    x, y = np.array([0, 100, 345]), np.array([0, 50, 259])
    expected = FISHEYE.undistort_pixels(np.c_[x, y], P)
    np.testing.assert_allclose(np.c_[table.lookup(x, y)], expected, atol=1e-4)
    assert not table.undistorted_xy.flags.writeable


def test_pinhole_project_backproject_round_trip():
    cam = PinholeCamera(200.0, 210.0, 120.0, 90.0, (240, 180))
    X = _points(seed=2)
    np.testing.assert_allclose(cam.backproject(cam.project(X), X[:, 2]), X, atol=1e-12)
    assert np.isnan(cam.project(np.array([[0.0, 0.0, -1.0]]))).all()
    assert cam.shape_hw == (180, 240)


def test_virtual_camera_uses_p00_for_both_focal_lengths():
    P = np.array([[557.97, 0, 345.95, 0.0], [0, 558.05, 217.50, 0.0], [0, 0, 1, 0.0]])
    cam = dsi_virtual_camera(P, (640, 480))
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (557.97, 557.97, 345.95, 217.50)


def test_bad_cameras_are_rejected_with_the_reason():
    with pytest.raises(InputError, match="radtan distortion needs 4 or 5"):
        CameraModel(np.eye(3), [0.1, 0.2], "radtan", (10, 10))
    with pytest.raises(InputError, match="camera model"):
        CameraModel(np.eye(3), [], "kannala", (10, 10))
    with pytest.raises(InputError, match="resolution_wh"):
        PinholeCamera(1.0, 1.0, 0.0, 0.0, (0, 10))


def test_dsec_virtual_camera_from_official_calibration():
    if not DSEC_CALIB.is_file():
        pytest.skip(f"DSEC calibration not found at {DSEC_CALIB} (../shared/reference is absent)")
    cam0 = yaml.safe_load(DSEC_CALIB.read_text())["intrinsics"]["cam0"]
    fx, fy, cx, cy = cam0["camera_matrix"]
    camera = CameraModel(
        np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]),
        cam0["distortion_coeffs"],
        "radtan",
        tuple(cam0["resolution"]),
    )
    P = camera.optimal_new_camera_matrix()
    # The reference value for getOptimalNewCameraMatrix(alpha=0) on this calibration (OpenCV >= 4).
    np.testing.assert_allclose(
        [P[0, 0], P[1, 1], P[0, 2], P[1, 2]], [557.97, 558.05, 345.95, 217.50], atol=0.01
    )
