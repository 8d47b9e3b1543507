"""DSEC calibration: ``calibration/cam_to_cam.yaml`` and ``cam_to_lidar.yaml``.

Camera indices follow DSEC: cam0 is the left event camera, cam1 the left frame camera, cam2 the
right frame camera and cam3 the right event camera. ``T_10`` maps cam0 coordinates to cam1
(``p_1 = T_10 p_0``), and so on along the chain 0 -> 1 -> 2 -> 3. ``R_rect<i>`` rotates raw camera
``i`` into its rectified view ``camRect<i>``. ``Q`` (``disparity_to_depth.cams_03``) is OpenCV's
disparity-to-depth matrix of the rectified event pair, in camRect0.

Event data are processed unrectified (see docs/CONVENTIONS.md): the rectified quantities are only
needed to convert DSEC's disparity ground truth and to chain the LiDAR hand-eye calibration.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from core.errors import InputError
from geometry.camera import CameraModel, PinholeCamera
from geometry.se3 import compose, inverse, make_pose
from sequences.yaml_tree import YamlTree

_MODELS = {"radtan": "radtan", "plumb_bob": "radtan", "equidistant": "equidistant", "none": "none"}


def _read_only(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class DsecCalibration:
    """The DSEC event-camera rig of one sequence.

    Attributes:
        left, right: sensor models of the left (cam0) and right (cam3) event cameras.
        T_10, T_21, T_32: (4, 4) Kalibr chain cam0 -> cam1 -> cam2 -> cam3 (``p_1 = T_10 p_0``) [m].
        R_rect0, R_rect1, R_rect3: (3, 3) raw -> rectified rotations of cam0, cam1 and cam3.
        K_rect0: (3, 3) intrinsics of the rectified left event view camRect0 [px].
        rect_resolution_wh: (W, H) of camRect0 (disparity maps have this size).
        Q: (4, 4) OpenCV disparity-to-depth matrix of the event pair (camRect0).
        T_lidar_camRect1: (4, 4) LiDAR <- rectified left frame camera (cam_to_lidar.yaml), or None.
        source: the cam_to_cam.yaml this was read from (for messages).
    """

    left: CameraModel
    right: CameraModel
    T_10: np.ndarray
    T_21: np.ndarray
    T_32: np.ndarray
    R_rect0: np.ndarray
    R_rect1: np.ndarray
    R_rect3: np.ndarray
    K_rect0: np.ndarray
    rect_resolution_wh: tuple[int, int]
    Q: np.ndarray
    T_lidar_camRect1: np.ndarray | None = None
    source: Path | None = None

    @cached_property
    def T_right_left(self) -> np.ndarray:
        """(4, 4) left -> right event camera, ``T_30 = T_32 T_21 T_10`` (MC-EMVS's ``T_1_0``).

        Its translation is about (-0.599, -0.005, 0.002) m for zurich_city_04: the left camera's
        origin seen from the right camera, which sits 0.6 m to its right.
        """
        return _read_only(self.T_32 @ self.T_21 @ self.T_10)

    @cached_property
    def T_left_right(self) -> np.ndarray:
        """(4, 4) right -> left, the inverse of ``T_right_left``.

        Its translation is the right camera's origin in the left camera frame: about
        (+0.599, -0.002, +0.010) m for zurich_city_04, i.e. along +x (to the right), as expected.
        """
        return _read_only(inverse(self.T_right_left))

    @cached_property
    def baseline_m(self) -> float:
        """Distance between the two event cameras' centres [m] (|t| of T_right_left, ≈ 1 / Q[3, 2])."""
        return float(np.linalg.norm(self.T_right_left[:3, 3]))

    @cached_property
    def T_lidar_left(self) -> np.ndarray:
        """(4, 4) hand-eye ``T_lidar_cam0 = T_lidar_camRect1 · R_rect1 (as 4x4) · T_10``.

        This is the chain of MC-EMVS's ``get_camera_calib_dsec_yaml`` and ES-PTAM: the LiDAR was
        calibrated against the *rectified* left frame camera, so the chain goes camRect1 <- cam1
        (``R_rect1``) <- cam0 (``T_10``).

        Raises:
            InputError: the calibration was loaded without cam_to_lidar.yaml.
        """
        if self.T_lidar_camRect1 is None:
            raise InputError(
                f"The DSEC calibration from {self.source} was loaded without cam_to_lidar.yaml, so the "
                "LiDAR hand-eye is unknown; put cam_to_lidar.yaml next to cam_to_cam.yaml or pass "
                "cam_to_lidar_path to load_dsec_calibration()."
            )
        T_camRect1_cam1 = make_pose(self.R_rect1, np.zeros(3))
        return _read_only(compose(compose(self.T_lidar_camRect1, T_camRect1_cam1), self.T_10))

    @cached_property
    def T_lidar_right(self) -> np.ndarray:
        """(4, 4) hand-eye of the right event camera, ``T_lidar_cam3 = T_lidar_cam0 · T_30⁻¹``."""
        return _read_only(compose(self.T_lidar_left, self.T_left_right))

    @cached_property
    def virtual_P(self) -> np.ndarray:
        """(3, 3) undistorted pinhole shared by the rig.

        ``cv2.getOptimalNewCameraMatrix(K0, D0, (640, 480), 0)``, as MC-EMVS picks it for DSEC.
        """
        return _read_only(self.left.optimal_new_camera_matrix())

    @property
    def undistorted_left_camera(self) -> PinholeCamera:
        """The undistorted, unrectified left camera with intrinsics ``virtual_P`` (fx and fy kept apart).

        This is MC-EMVS's ``K_0`` of the depth ground-truth protocol; the DSI itself uses
        ``geometry.camera.dsi_virtual_camera(virtual_P, ...)`` (fx = fy).
        """
        return PinholeCamera.from_matrix(self.virtual_P, self.left.resolution_wh)

    @property
    def disparity_focal_px(self) -> float:
        """f [px] of the rectified pair (``Q[2, 3]``); depth Z = f · b / d."""
        return float(self.Q[2, 3])

    @property
    def disparity_baseline_m(self) -> float:
        """b [m] of the rectified pair (``1 / Q[3, 2]``); depth Z = f · b / d."""
        return float(1.0 / self.Q[3, 2])

    @property
    def rect_camera(self) -> PinholeCamera:
        """The rectified left event view camRect0 as ``Q`` encodes it: f = Q[2,3], c = (-Q[0,3], -Q[1,3]).

        These are the intrinsics that ``cv2.reprojectImageTo3D(disparity, Q)`` implies; for DSEC they
        equal ``K_rect0`` (checked at load time).
        """
        Q = self.Q
        return PinholeCamera(Q[2, 3], Q[2, 3], -Q[0, 3], -Q[1, 3], self.rect_resolution_wh)


class _YamlTree(YamlTree):
    """A DSEC calibration file (``what``: its name) that reports missing keys by dotted path and file."""

    def __init__(self, path: Path, what: str) -> None:
        super().__init__(
            path,
            not_found="DSEC calibration file not found: {path}. Expected "
            + what
            + " from <seq>_calibration.zip, "
            "i.e. <seq>/calibration/cam_to_cam.yaml and cam_to_lidar.yaml.",
            expected=f"the DSEC {what}",
            missing_key_advice="The file should be an unmodified DSEC calibration file; restore the key from "
            "the sequence's calibration zip.",
            parse_hint=False,
        )

    def vector(self, key: str, sizes: tuple[int, ...]) -> np.ndarray:
        value = self.get(key)
        try:
            a = np.array(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{self.path}: '{key}' must be a list of numbers, got {value!r}") from exc
        if a.ndim != 1 or a.size not in sizes or not np.all(np.isfinite(a)):
            sizes_text = " or ".join(map(str, sizes))
            raise InputError(
                f"{self.path}: '{key}' must be a list of {sizes_text} finite numbers, got {value!r}"
            )
        return a

    def resolution(self, key: str) -> tuple[int, int]:
        wh = self.vector(key, (2,))
        if np.any(wh <= 0) or np.any(wh != np.round(wh)):
            raise InputError(f"{self.path}: '{key}' must be two positive integers [W, H], got {wh.tolist()}")
        return int(wh[0]), int(wh[1])


def _intrinsic_matrix(fx_fy_cx_cy: np.ndarray) -> np.ndarray:
    fx, fy, cx, cy = fx_fy_cx_cy
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _camera(tree: _YamlTree, cam: str) -> CameraModel:
    base = f"intrinsics.{cam}"
    # Official DSEC files always say radtan; synthetic rigs (e.g. MVSEC-like fisheye) may say equidistant
    key = f"{base}.distortion_model"
    name = str(tree.get(key)) if tree.has(key) else "radtan"
    if name not in _MODELS:
        raise InputError(f"{tree.path}: '{base}.distortion_model' is {name!r}; supported: {sorted(_MODELS)}.")
    K = _intrinsic_matrix(tree.vector(f"{base}.camera_matrix", (4,)))
    distortion = tree.vector(f"{base}.distortion_coeffs", (4, 5))
    resolution_wh = tree.resolution(f"{base}.resolution")
    try:
        return CameraModel(K=K, distortion=distortion, model=_MODELS[name], resolution_wh=resolution_wh)
    except InputError as exc:
        raise InputError(f"{tree.path}: '{base}': {exc}") from exc


def load_dsec_calibration(
    cam_to_cam_path: str | os.PathLike, cam_to_lidar_path: str | os.PathLike | None = None
) -> DsecCalibration:
    """Load a DSEC sequence's calibration.

    Args:
        cam_to_cam_path: ``<seq>/calibration/cam_to_cam.yaml``.
        cam_to_lidar_path: ``cam_to_lidar.yaml`` (``T_lidar_camRect1``). When None, the
            ``cam_to_lidar.yaml`` next to ``cam_to_cam_path`` is read if it exists; without it,
            :attr:`DsecCalibration.T_lidar_left` raises. Its ``calibration_details`` (e.g.
            ``temporal_offset_us``) describe how the calibration was estimated and are not applied:
            MC-EMVS and ES-PTAM use the pose stamps as they are.

    A camera's ``distortion_model`` may be ``radtan`` (``plumb_bob``), ``equidistant`` or ``none``;
    when the key is absent it is ``radtan``, as in every official DSEC file. This lets synthetic rigs
    with fisheye lenses (MVSEC-like) be stored in the same format.

    Raises:
        InputError: a file is missing or unparsable, or a key is missing or malformed; the message
            names the file and the dotted key path (e.g. ``intrinsics.cam3.distortion_coeffs``).
    """
    cam = _YamlTree(Path(cam_to_cam_path), "cam_to_cam.yaml")
    if cam_to_lidar_path is None:
        sibling = cam.path.with_name("cam_to_lidar.yaml")
        cam_to_lidar_path = sibling if sibling.is_file() else None
    T_lidar_camRect1 = None
    if cam_to_lidar_path is not None:
        T_lidar_camRect1 = _YamlTree(Path(cam_to_lidar_path), "cam_to_lidar.yaml").rigid("T_lidar_camRect1")
    Q = cam.array("disparity_to_depth.cams_03", (4, 4))
    if Q[3, 2] <= 0 or Q[2, 3] <= 0:
        raise InputError(
            f"{cam.path}: 'disparity_to_depth.cams_03' must have Q[2,3] = f > 0 and Q[3,2] = 1/b > 0, "
            f"got {Q[2, 3]} and {Q[3, 2]}."
        )
    K_rect0 = _intrinsic_matrix(cam.vector("intrinsics.camRect0.camera_matrix", (4,)))
    # Q and K_rect0 describe the same rectified view; disagreement means files from two sequences
    q_intrinsics = [Q[2, 3], Q[2, 3], -Q[0, 3], -Q[1, 3]]
    if not np.allclose(K_rect0[[0, 1, 0, 1], [0, 1, 2, 2]], q_intrinsics, atol=1e-3):
        raise InputError(
            f"{cam.path}: 'intrinsics.camRect0.camera_matrix' {K_rect0[[0, 1, 0, 1], [0, 1, 2, 2]].tolist()} "
            f"disagrees with 'disparity_to_depth.cams_03' (f, f, cx, cy = {q_intrinsics}); use an "
            "unmodified cam_to_cam.yaml of one sequence."
        )
    rigid = {key: _read_only(cam.rigid(f"extrinsics.{key}")) for key in ("T_10", "T_21", "T_32")}
    rot = {key: _read_only(cam.rotation(f"extrinsics.{key}")) for key in ("R_rect0", "R_rect1", "R_rect3")}
    return DsecCalibration(
        left=_camera(cam, "cam0"),
        right=_camera(cam, "cam3"),
        **rigid,
        **rot,
        K_rect0=_read_only(K_rect0),
        rect_resolution_wh=cam.resolution("intrinsics.camRect0.resolution"),
        Q=_read_only(Q),
        T_lidar_camRect1=None if T_lidar_camRect1 is None else _read_only(T_lidar_camRect1),
        source=cam.path,
    )
