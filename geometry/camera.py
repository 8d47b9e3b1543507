"""Camera models: an undistorted pinhole, and sensor cameras with radtan or equidistant distortion.

Axes are OpenCV's (x right, y down, z forward). A pixel (u, v) is (column, row) and integer values
sit at pixel centres. Resolutions are ``(W, H)`` and are named ``resolution_wh``; image arrays are
``(H, W)``.

Undistortion goes through OpenCV (``cv2.undistortPoints`` / ``cv2.fisheye.undistortPoints``) exactly
as EMVS and MC-EMVS do, so lookup tables built here match the reference tools pixel for pixel. The
forward distortion models are written out here because OpenCV only offers them bundled with a
full projection.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from core.errors import InputError

DistortionModel = Literal["none", "radtan", "equidistant"]

_N_COEFFS = {"none": (0,), "radtan": (4, 5), "equidistant": (4,)}


def _check_resolution(resolution_wh: tuple[int, int]) -> tuple[int, int]:
    w, h = (int(v) for v in resolution_wh)
    if w <= 0 or h <= 0:
        raise InputError(f"resolution_wh must be two positive integers (W, H), got {resolution_wh}")
    return w, h


@dataclass(frozen=True)
class PinholeCamera:
    """An ideal pinhole camera without distortion, e.g. the DSI's virtual camera.

    Attributes:
        fx, fy, cx, cy: intrinsics in pixels.
        resolution_wh: image size (W, H) in pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    resolution_wh: tuple[int, int]

    def __post_init__(self) -> None:
        object.__setattr__(self, "resolution_wh", _check_resolution(self.resolution_wh))
        if not all(np.isfinite([self.fx, self.fy, self.cx, self.cy])) or self.fx <= 0 or self.fy <= 0:
            raise InputError(f"pinhole intrinsics must be finite with fx, fy > 0, got {self}")

    @classmethod
    def from_matrix(cls, K: np.ndarray, resolution_wh: tuple[int, int]) -> PinholeCamera:
        """Build from a 3x3 (or the left 3x3 block of a 3x4 projection) matrix."""
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), resolution_wh)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def width(self) -> int:
        return self.resolution_wh[0]

    @property
    def height(self) -> int:
        return self.resolution_wh[1]

    @property
    def shape_hw(self) -> tuple[int, int]:
        """Image array shape (H, W)."""
        return self.resolution_wh[1], self.resolution_wh[0]

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project camera-frame points (N, 3) [m] to pixels (N, 2); points with z <= 0 give NaN."""
        p = np.asarray(points_cam, dtype=np.float64)
        z = np.where(p[:, 2] > 0, p[:, 2], np.nan)
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)

    def backproject(self, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """Points (N, 3) [m] in the camera frame at depth Z = depth_m (N,) along pixel rays uv (N, 2)."""
        uv = np.asarray(uv, dtype=np.float64)
        z = np.asarray(depth_m, dtype=np.float64)
        return np.stack([(uv[:, 0] - self.cx) / self.fx * z, (uv[:, 1] - self.cy) / self.fy * z, z], axis=1)

    def pixel_rays(self) -> np.ndarray:
        """Rays (H, W, 3) with z = 1 through every pixel centre."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], axis=-1)


@dataclass(frozen=True)
class UndistortionTable:
    """Per-pixel lookup table from raw sensor pixels to undistorted pixels of a new pinhole ``P``.

    Attributes:
        undistorted_xy: (H, W, 2) float32; ``[y, x]`` holds the undistorted (u, v) of raw pixel (x, y).
        P: (3, 3) float64 intrinsics of the undistorted image.
    """

    undistorted_xy: np.ndarray
    P: np.ndarray

    def lookup(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted float32 coordinates (u, v) of integer raw pixels x, y (N,)."""
        uv = self.undistorted_xy[y, x]
        return uv[:, 0], uv[:, 1]


@dataclass(frozen=True)
class CameraModel:
    """A sensor camera: intrinsics K, lens distortion and resolution.

    Attributes:
        K: (3, 3) intrinsics [px].
        distortion: coefficients in OpenCV order: radtan ``(k1, k2, p1, p2[, k3])``, equidistant
            ``(k1, k2, k3, k4)``, none ``()``.
        model: ``"radtan"`` (ROS ``plumb_bob``), ``"equidistant"`` (OpenCV fisheye) or ``"none"``.
        resolution_wh: (W, H) [px].
    """

    K: np.ndarray
    distortion: np.ndarray
    model: DistortionModel
    resolution_wh: tuple[int, int]

    def __post_init__(self) -> None:
        K = np.array(self.K, dtype=np.float64)
        dist = np.array(self.distortion, dtype=np.float64).reshape(-1)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise InputError(f"camera K must be a finite 3x3 matrix with fx, fy > 0, got {K.tolist()}")
        if self.model not in _N_COEFFS:
            raise InputError(f"camera model must be one of {sorted(_N_COEFFS)}, got {self.model!r}")
        if dist.size not in _N_COEFFS[self.model]:
            raise InputError(
                f"{self.model} distortion needs {' or '.join(map(str, _N_COEFFS[self.model]))} "
                f"coefficients, got {dist.size}"
            )
        K.flags.writeable = False
        dist.flags.writeable = False
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "distortion", dist)
        object.__setattr__(self, "resolution_wh", _check_resolution(self.resolution_wh))

    @property
    def shape_hw(self) -> tuple[int, int]:
        return self.resolution_wh[1], self.resolution_wh[0]

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Apply the lens model to normalised image coordinates (N, 2) (x = X/Z, y = Y/Z)."""
        xy = np.asarray(xy, dtype=np.float64)
        x, y = xy[:, 0], xy[:, 1]
        d = self.distortion
        if self.model == "none":
            return xy.copy()
        r2 = x * x + y * y
        if self.model == "radtan":
            k3 = d[4] if d.size == 5 else 0.0
            radial = 1.0 + r2 * (d[0] + r2 * (d[1] + r2 * k3))
            xd = x * radial + 2.0 * d[2] * x * y + d[3] * (r2 + 2.0 * x * x)
            yd = y * radial + d[2] * (r2 + 2.0 * y * y) + 2.0 * d[3] * x * y
            return np.stack([xd, yd], axis=1)
        r = np.sqrt(r2)
        theta = np.arctan(r)
        t2 = theta * theta
        theta_d = theta * (1.0 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))
        # r -> 0: theta_d / r -> 1 (the polynomial's constant term).
        scale = np.divide(theta_d, r, out=np.ones_like(r), where=r > 1e-12)
        return xy * scale[:, None]

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project camera-frame points (N, 3) [m] to raw (distorted) pixels (N, 2); z <= 0 gives NaN."""
        p = np.asarray(points_cam, dtype=np.float64)
        z = np.where(p[:, 2] > 0, p[:, 2], np.nan)
        xy = self.distort_normalized(p[:, :2] / z[:, None])
        K = self.K
        return np.stack(
            [K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]], axis=1
        )

    def undistort_pixels(self, uv: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Undistort raw pixels (N, 2) into the pixel frame of the pinhole ``P`` (3x3), with R = identity."""
        pts = np.ascontiguousarray(np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2))
        P = np.asarray(P, dtype=np.float64)[:3, :3]
        if self.model == "none":
            xn = (pts[:, 0, :] - self.K[:2, 2]) / np.diag(self.K)[:2]
            return xn * np.diag(P)[:2] + P[:2, 2]
        if self.model == "radtan":
            out = cv2.undistortPoints(pts, self.K, self.distortion, R=None, P=P)
        else:
            out = cv2.fisheye.undistortPoints(pts, self.K, self.distortion, R=np.eye(3), P=P)
        return out.reshape(-1, 2)

    def undistortion_table(self, P: np.ndarray) -> UndistortionTable:
        """Lookup table (H, W, 2) of every raw pixel centre undistorted into the pinhole ``P``."""
        w, h = self.resolution_wh
        v, u = np.mgrid[0:h, 0:w]
        uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
        table = self.undistort_pixels(uv, P).reshape(h, w, 2).astype(np.float32)
        table.flags.writeable = False
        P33 = np.array(np.asarray(P, dtype=np.float64)[:3, :3])
        P33.flags.writeable = False
        return UndistortionTable(table, P33)

    def optimal_new_camera_matrix(self) -> np.ndarray:
        """The undistorted pinhole (3x3) that keeps only valid pixels (OpenCV alpha = 0 / balance = 0).

        This is how MC-EMVS picks the DSEC virtual camera (``cv2.getOptimalNewCameraMatrix(K, D,
        (W, H), 0)``). For MVSEC prefer the calibration's own projection matrix.
        """
        if self.model == "none":
            return np.array(self.K)
        if self.model == "radtan":
            P, _ = cv2.getOptimalNewCameraMatrix(self.K, self.distortion, self.resolution_wh, 0)
            return P
        return cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
            self.K, self.distortion, self.resolution_wh, np.eye(3), balance=0.0
        )


def dsi_virtual_camera(P: np.ndarray, resolution_wh: tuple[int, int]) -> PinholeCamera:
    """The DSI's virtual pinhole as in MC-EMVS: ``fx = fy = P[0, 0]``, principal point ``(P[0, 2], P[1, 2])``.

    ``P`` is the undistorted projection (3x3 or 3x4) shared by all cameras of the rig; its ``fy`` is
    deliberately ignored, exactly as the reference does (image_geometry's ``fx()`` is used for both).
    """
    P = np.asarray(P, dtype=np.float64)
    return PinholeCamera(float(P[0, 0]), float(P[0, 0]), float(P[0, 2]), float(P[1, 2]), resolution_wh)
