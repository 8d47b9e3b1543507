"""MVSEC calibration: the Kalibr camchain ``camchain-imucam-<scene>.yaml`` of ``<scene>_calib.zip``.

``cam0`` is the left DAVIS 346 and ``cam1`` the right one: equidistant (OpenCV fisheye) lenses,
346x260 pixels. ``cam1.T_cn_cnm1`` maps left-camera coordinates to the right camera
(``T_right_left``). MVSEC adds each camera's stereo rectification (``rectification_matrix``) and
rectified ``projection_matrix`` P (3x4, shared intrinsics, the right one with ``P[0, 3] = -f b``).

Event data are processed unrectified (docs/CONVENTIONS.md): as in MC-EMVS
(``calib.cpp::get_camera_calib_yaml_mvsec``), the events of both cameras are undistorted with
R = identity into the pinhole ``K' = P[:3, :3]`` (:attr:`MvsecCalibration.virtual_P`), and the rig
geometry is the unrectified ``T_left_right``; ``R_rect`` is only needed for MVSEC's rectified
products (``depth_image_rect``, the ``*_{x,y}_map.txt`` rectification maps).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from core.errors import InputError
from geometry.camera import CameraModel, PinholeCamera, dsi_virtual_camera
from geometry.se3 import inverse
from sequences.yaml_tree import YamlTree

# Kalibr distortion names -> geometry.camera models
_MODELS = {"equidistant": "equidistant", "radtan": "radtan", "none": "none"}
_SOURCE = "camchain-imucam-<scene>.yaml from MVSEC's <scene>_calib.zip (e.g. indoor_flying_calib.zip)"


def _read_only(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class MvsecCalibration:
    """The MVSEC stereo DAVIS rig.

    Attributes:
        left, right: sensor models of cam0 (left DAVIS) and cam1 (right DAVIS), (W, H) = (346, 260).
        T_right_left: (4, 4) left -> right camera, Kalibr's ``cam1.T_cn_cnm1`` [m] (MC-EMVS's ``T_1_0``).
        P_left, P_right: (3, 4) rectified projection matrices [px]; ``P_right[0, 3] = -f b``.
        R_rect_left, R_rect_right: (3, 3) raw -> rectified rotations.
        T_left_imu: (4, 4) left DAVIS IMU -> left camera (``cam0.T_cam_imu``), or None if absent.
        source: the yaml file this was read from (for messages).
    """

    left: CameraModel
    right: CameraModel
    T_right_left: np.ndarray
    P_left: np.ndarray
    P_right: np.ndarray
    R_rect_left: np.ndarray
    R_rect_right: np.ndarray
    T_left_imu: np.ndarray | None = None
    source: Path | None = None

    @cached_property
    def T_left_right(self) -> np.ndarray:
        """(4, 4) right -> left: the right camera's pose in the left frame, about (+0.0999, 0, 0) m."""
        return _read_only(inverse(self.T_right_left))

    @property
    def baseline_m(self) -> float:
        """Distance between the camera centres [m] (0.0999 m for indoor_flying)."""
        return float(np.linalg.norm(self.T_right_left[:3, 3]))

    @property
    def rectified_baseline_m(self) -> float:
        """Baseline encoded in the rectified projections, ``-P_right[0, 3] / P_right[0, 0]`` [m]."""
        return float(-self.P_right[0, 3] / self.P_right[0, 0])

    @property
    def virtual_P(self) -> np.ndarray:
        """(3, 3) undistorted pinhole shared by both cameras: ``P_left[:3, :3]`` (MC-EMVS's ``K'``)."""
        return _read_only(self.P_left[:, :3])

    @property
    def undistorted_camera(self) -> PinholeCamera:
        """The undistorted, unrectified camera with intrinsics ``virtual_P`` at the sensor resolution.

        Events of either camera, undistorted with R = identity into ``virtual_P``, and DERD-Net's
        ground-truth depth (``cv2.fisheye.undistortImage(depth_image_raw, K, D, Knew=P)``) live here.
        """
        return PinholeCamera.from_matrix(self.virtual_P, self.left.resolution_wh)

    @property
    def dsi_camera(self) -> PinholeCamera:
        """The DSI's virtual camera, ``dsi_virtual_camera(virtual_P, (W, H))`` (fx = fy = P[0, 0])."""
        return dsi_virtual_camera(self.virtual_P, self.left.resolution_wh)


class _Camchain(YamlTree):
    """A parsed camchain yaml that reports missing or malformed keys by dotted path and file."""

    def __init__(self, path: Path) -> None:
        super().__init__(
            path,
            not_found="MVSEC calibration file not found: {path}. Expected the Kalibr " + _SOURCE + ".",
            expected=f"the Kalibr {_SOURCE}",
            missing_key_advice=f"Use the unmodified {_SOURCE}; MVSEC's version also holds "
            "rectification_matrix and projection_matrix for each camera.",
            parse_hint=True,
        )

    def camera(self, cam: str) -> CameraModel:
        model = self.get(f"{cam}.camera_model")
        if model != "pinhole":
            raise InputError(
                f"{self.path}: '{cam}.camera_model' is {model!r}; only Kalibr's 'pinhole' is supported."
            )
        name = self.get(f"{cam}.distortion_model")
        if name not in _MODELS:
            raise InputError(
                f"{self.path}: '{cam}.distortion_model' is {name!r}; supported: {sorted(_MODELS)}."
            )
        fx, fy, cx, cy = self.array(f"{cam}.intrinsics", (4,))
        distortion = np.array(self.get(f"{cam}.distortion_coeffs"), dtype=np.float64).reshape(-1)
        w, h = self.array(f"{cam}.resolution", (2,))
        if w <= 0 or h <= 0 or w != round(w) or h != round(h):
            raise InputError(f"{self.path}: '{cam}.resolution' must be two positive integers [W, H].")
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        try:
            return CameraModel(
                K=K, distortion=distortion, model=_MODELS[name], resolution_wh=(int(w), int(h))
            )
        except InputError as exc:
            raise InputError(f"{self.path}: '{cam}': {exc}") from exc

    def projection(self, cam: str) -> np.ndarray:
        P = self.array(f"{cam}.projection_matrix", (3, 4))
        if P[0, 0] <= 0 or P[1, 1] <= 0 or not np.allclose(P[2], [0, 0, 1, 0]):
            raise InputError(
                f"{self.path}: '{cam}.projection_matrix' must be a rectified [[f, 0, cx, Tx], [0, f, cy, 0], "
                f"[0, 0, 1, 0]] with f > 0, got {P.tolist()}."
            )
        return P


def load_mvsec_calibration(camchain_path: str | os.PathLike) -> MvsecCalibration:
    """Load MVSEC's Kalibr camchain (e.g. ``camchain-imucam-indoor_flying.yaml``).

    Raises:
        InputError: the file is missing or unparsable, a key is missing or malformed (the message
            names the file and the dotted key, e.g. ``cam1.T_cn_cnm1``), the cameras differ in
            resolution, or the two projection matrices do not share their intrinsics.
    """
    chain = _Camchain(Path(camchain_path))
    left, right = chain.camera("cam0"), chain.camera("cam1")
    if left.resolution_wh != right.resolution_wh:
        raise InputError(
            f"{chain.path}: cam0 is {left.resolution_wh} and cam1 {right.resolution_wh} (W, H); the MVSEC "
            "rig has two identical sensors."
        )
    P_left, P_right = chain.projection("cam0"), chain.projection("cam1")
    # Both cameras are undistorted into P_left[:3, :3]; that is only right if the rectified views share it
    if not np.allclose(P_left[:, :3], P_right[:, :3], rtol=1e-9, atol=1e-9):
        raise InputError(
            f"{chain.path}: cam0 and cam1 projection_matrix differ in their 3x3 part; a stereo rectification "
            "gives both cameras the same intrinsics."
        )
    return MvsecCalibration(
        left=left,
        right=right,
        T_right_left=_read_only(chain.rigid("cam1.T_cn_cnm1")),
        P_left=_read_only(P_left),
        P_right=_read_only(P_right),
        R_rect_left=_read_only(chain.rotation("cam0.rectification_matrix")),
        R_rect_right=_read_only(chain.rotation("cam1.rectification_matrix")),
        T_left_imu=_read_only(chain.rigid("cam0.T_cam_imu")) if chain.has("cam0.T_cam_imu") else None,
        source=chain.path,
    )
