"""Write a stereo event rig as a DSEC ``cam_to_cam.yaml``, so one reader serves real and synthetic data.

DSEC's chain has four cameras (cam0 left events, cam1/cam2 frames, cam3 right events). A rig with
only the two event cameras is written with cam1 = cam2 = cam3 (``T_21 = T_32 = I``,
``T_10 = T_right_left``), so ``T_30 = T_32 T_21 T_10`` is the real extrinsic. The rectified pair
(``R_rect0``, ``R_rect3``, ``camRect0``/``camRect3`` and ``Q``) comes from OpenCV's stereo
rectification of the two event cameras (``cv2.fisheye.stereoRectify`` for equidistant lenses), with
zero disparity at infinity as in DSEC.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import yaml

from core.atomic import atomic_output
from core.errors import InputError
from geometry.camera import CameraModel
from geometry.se3 import check_rigid, inverse


def _intrinsics(camera: CameraModel, camera_type: str, location: str) -> dict:
    K = camera.K
    return {
        "camera_type": camera_type,
        "camera_location": location,
        "is_rectified": False,
        "camera_model": "pinhole",
        "distortion_coeffs": [float(v) for v in camera.distortion],
        "distortion_model": camera.model if camera.model != "none" else "radtan",
        "resolution": list(camera.resolution_wh),
        "camera_matrix": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
    }


def _rectified(P: np.ndarray, resolution_wh: tuple[int, int], location: str) -> dict:
    return {
        "camera_type": "event",
        "camera_location": location,
        "is_rectified": True,
        "camera_model": "pinhole",
        "camera_matrix": [float(P[0, 0]), float(P[1, 1]), float(P[0, 2]), float(P[1, 2])],
        "resolution": list(resolution_wh),
    }


def _coefficients(camera: CameraModel) -> np.ndarray:
    if camera.model == "none":
        return np.zeros(4)
    return np.asarray(camera.distortion, np.float64)


def stereo_rectification(
    left: CameraModel, right: CameraModel, T_right_left: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """OpenCV rectification of an event-camera pair.

    Returns:
        R_rect0, R_rect3 (3, 3) raw -> rectified rotations; P0, P3 (3, 4) rectified projections;
        Q (4, 4) disparity-to-depth matrix in the rectified left view.
    """
    if left.model != right.model:
        raise InputError(f"both cameras need the same lens model, got {left.model!r} and {right.model!r}")
    R = np.ascontiguousarray(T_right_left[:3, :3])
    t = np.ascontiguousarray(T_right_left[:3, 3]).reshape(3, 1)
    size = left.resolution_wh
    if left.model == "equidistant":
        R0, R3, P0, P3, Q = cv2.fisheye.stereoRectify(
            left.K, _coefficients(left), right.K, _coefficients(right), size, R, t,
            flags=cv2.CALIB_ZERO_DISPARITY, newImageSize=size, balance=0.0, fov_scale=1.0,
        )  # fmt: skip
    else:
        R0, R3, P0, P3, Q, _, _ = cv2.stereoRectify(
            left.K, _coefficients(left), right.K, _coefficients(right), size, R, t,
            flags=cv2.CALIB_ZERO_DISPARITY, alpha=0,
        )  # fmt: skip
    if not Q[3, 2] > 0:
        raise InputError(
            "the right camera must sit to the right of the left one (positive x in the left frame) "
            f"to write a DSEC calibration; T_left_right translation is {inverse(T_right_left)[:3, 3]}"
        )
    return R0, R3, P0, P3, Q


def write_dsec_calibration(
    path: str | os.PathLike, left: CameraModel, right: CameraModel, T_left_right: np.ndarray
) -> Path:
    """Write ``cam_to_cam.yaml`` for a stereo event rig (see the module docstring for the layout).

    Args:
        path: output file (its folder must exist); replaced atomically.
        left, right: the event cameras (cam0, cam3), same resolution and lens model.
        T_left_right: (4, 4) pose of the right camera in the left camera frame.
    """
    path = Path(path)
    if left.resolution_wh != right.resolution_wh:
        raise InputError(f"left {left.resolution_wh} and right {right.resolution_wh} resolutions differ")
    T_right_left = inverse(check_rigid(np.asarray(T_left_right, np.float64), name="T_left_right"))
    R0, R3, P0, P3, Q = stereo_rectification(left, right, T_right_left)
    wh = left.resolution_wh
    identity = np.eye(4).tolist()
    data = {
        "intrinsics": {
            "cam0": _intrinsics(left, "event", "left"),
            "camRect0": _rectified(P0, wh, "left"),
            "cam1": {**_intrinsics(right, "frame", "left"), "T_cn_cnm1": T_right_left.tolist()},
            "camRect1": _rectified(P3, wh, "left"),
            "cam2": {**_intrinsics(right, "frame", "right"), "T_cn_cnm1": identity},
            "camRect2": _rectified(P3, wh, "right"),
            "cam3": {**_intrinsics(right, "event", "right"), "T_cn_cnm1": identity},
            "camRect3": _rectified(P3, wh, "right"),
        },
        "extrinsics": {
            "T_10": T_right_left.tolist(),
            "T_21": identity,
            "T_32": identity,
            "R_rect0": R0.tolist(),
            "R_rect1": R3.tolist(),
            "R_rect2": R3.tolist(),
            "R_rect3": R3.tolist(),
        },
        "disparity_to_depth": {"cams_03": Q.tolist(), "cams_12": np.eye(4).tolist()},
    }
    with atomic_output(path) as tmp:
        tmp.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path
