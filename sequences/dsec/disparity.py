"""DSEC disparity ground truth: PNG files, their timestamps, and conversion to and from depth.

DSEC's event disparity (``<seq>/disparity/event/000000.png``, ``000002.png``, ...) lies in the
*rectified* left event view camRect0 and is stored as uint16 PNG with ``disparity = value / 256``
px and ``0 = invalid``. MC-EMVS and DERD-Net evaluate depth in the *undistorted, unrectified* left
camera (the DSI frame, pinhole ``DsecCalibration.virtual_P``) instead;
:func:`disparity_to_depth_unrectified` follows their protocol (MC-EMVS'
``evaluate_mcemvs_dsec.py``) and :func:`depth_to_disparity_rectified` is its inverse, for
simulators that write DSEC-style ground truth.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from core.atomic import atomic_output
from core.errors import InputError
from geometry.camera import PinholeCamera
from sequences.dsec.calibration import DsecCalibration

DISPARITY_SCALE = 256.0
# MC-EMVS masks ground-truth depth below this value [m] (out_d < 0.05)
MIN_GT_DEPTH_M = 0.05
_UINT16_MAX = np.iinfo(np.uint16).max
_LAYOUT = "<seq>/disparity/event/000000.png (uint16 PNG, disparity = value / 256, 0 = invalid)"


def _as_image(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2:
        raise InputError(f"{name} must be a single (H, W) image, got shape {a.shape}.")
    return a


def read_disparity_png(path: str | os.PathLike) -> np.ndarray:
    """Read a DSEC disparity PNG.

    Returns:
        (H, W) float32 disparity [px] in camRect0; pixels stored as 0 (no ground truth) are NaN.

    Raises:
        InputError: the file is missing, not a PNG, or not 16-bit single-channel.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"Disparity file not found: {path}. Expected the layout {_LAYOUT}.")
    # imdecode of the bytes instead of imread: works with any file name encoding
    raw = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(f"Cannot decode {path} as an image; expected {_LAYOUT}.")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise InputError(
            f"{path} is a {raw.dtype} image of shape {raw.shape}; DSEC disparity is a single-channel "
            "uint16 PNG."
        )
    disparity = raw.astype(np.float32) / np.float32(DISPARITY_SCALE)
    disparity[raw == 0] = np.nan
    return disparity


def encode_disparity(disparity: np.ndarray) -> np.ndarray:
    """(H, W) disparity [px] -> uint16 ``round(256 d)``; NaN and d <= 0 give 0 (invalid).

    Valid values are clipped to [1, 65535], so a tiny positive disparity never turns into "invalid"
    and values above 255.996 px saturate.
    """
    d = _as_image(disparity, "disparity")
    valid = np.isfinite(d) & (d > 0)
    scaled = np.round(np.where(valid, d, 0.0) * DISPARITY_SCALE)
    return np.where(valid, np.clip(scaled, 1, _UINT16_MAX), 0).astype(np.uint16)


def write_disparity_png(path: str | os.PathLike, disparity: np.ndarray) -> None:
    """Write (H, W) disparity [px] as a DSEC uint16 PNG (see :func:`encode_disparity`), atomically."""
    path = Path(path)
    ok, buffer = cv2.imencode(".png", encode_disparity(disparity))
    if not ok:  # pragma: no cover - PNG encoding of uint16 does not fail
        raise InputError(f"OpenCV could not encode the disparity for {path}.")
    with atomic_output(path) as tmp:
        tmp.write_bytes(buffer.tobytes())


def read_disparity_timestamps(path: str | os.PathLike) -> np.ndarray:
    """Read ``<seq>/disparity/timestamps.txt``: one integer µs (DSEC clock) per line, one per PNG.

    Blank lines and lines starting with ``#`` are skipped; of comma-separated lines (the test
    split's ``timestamp_us, file_index``) the first field is used.

    Returns:
        (N,) int64 timestamps [µs], strictly increasing.

    Raises:
        InputError: the file is missing, a line is not an integer, or the stamps do not increase.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(
            f"Cannot read disparity timestamps {path}: {exc}. Expected <seq>/disparity/timestamps.txt "
            "(<seq>_disparity_timestamps.txt in the DSEC download)."
        ) from exc
    stamps: list[int] = []
    line_nos: list[int] = []
    for line_no, line in enumerate(lines, start=1):
        text = line.split(",")[0].strip()
        if not text or text.startswith("#"):
            continue
        try:
            stamps.append(int(text))
        except ValueError as exc:
            raise InputError(f"{path}, line {line_no}: {text!r} is not an integer timestamp in µs.") from exc
        line_nos.append(line_no)
        if len(stamps) > 1 and stamps[-1] <= stamps[-2]:
            raise InputError(
                f"{path}, line {line_no}: timestamp {stamps[-1]} is not after {stamps[-2]} on line "
                f"{line_nos[-2]}; disparity timestamps must increase strictly."
            )
    return np.array(stamps, dtype=np.int64)


def disparity_png_name(index: int) -> str:
    """File name of the ``index``-th disparity frame: DSEC numbers them 000000, 000002, ... (every 2nd
    image), one per line of the timestamps file; MC-EMVS opens ``str(2 * index).zfill(6) + ".png"``."""
    if index < 0:
        raise InputError(f"disparity frame index must be >= 0, got {index}.")
    return f"{2 * int(index):06d}.png"


def nearest_disparity_index(timestamps_us: np.ndarray, t_us: int, max_dt_us: int = 100_000) -> int | None:
    """Index of the disparity frame nearest to ``t_us`` (µs, DSEC clock), or None if it is
    ``max_dt_us`` or more away (MC-EMVS skips a DSI when ``|dt| >= 0.1 s``). Ties go to the earlier frame.

    Args:
        timestamps_us: (N,) int64 from :func:`read_disparity_timestamps`, increasing.
        t_us: query time [µs].
        max_dt_us: exclusive tolerance [µs].
    """
    ts = np.asarray(timestamps_us, dtype=np.int64)
    if ts.ndim != 1 or ts.size == 0:
        raise InputError(f"timestamps_us must be a non-empty 1-D array, got shape {ts.shape}.")
    index = int(np.argmin(np.abs(ts - int(t_us))))  # argmin returns the first of equal distances
    return index if abs(int(ts[index]) - int(t_us)) < max_dt_us else None


def _splat_nearest(rows: np.ndarray, cols: np.ndarray, depth: np.ndarray, shape_hw) -> np.ndarray:
    """(H, W) float32 image of ``depth`` at integer pixels; where several points land on one pixel
    the nearest (smallest depth) wins, a z-buffer; NaN where none lands or outside the image."""
    h, w = shape_hw
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    image = np.full(h * w, np.inf)
    np.minimum.at(image, rows[inside] * w + cols[inside], depth[inside])
    image[np.isinf(image)] = np.nan
    return image.reshape(h, w).astype(np.float32)


def _require_shape(image: np.ndarray, shape_hw: tuple[int, int], name: str, camera: str) -> None:
    if image.shape != tuple(shape_hw):
        raise InputError(
            f"{name} has shape {image.shape}, but {camera} is {shape_hw[1]}x{shape_hw[0]} (W x H); "
            "images are (H, W) arrays."
        )


def disparity_to_depth_unrectified(
    disparity: np.ndarray, calib: DsecCalibration, out_camera: PinholeCamera | None = None
) -> np.ndarray:
    """DSEC disparity (camRect0) -> metric depth in the undistorted, unrectified left camera.

    MC-EMVS's ground-truth protocol: ``pts = cv2.reprojectImageTo3D(disp, Q)`` (camRect0 frame),
    ``P0 = R_rect0ᵀ pts``, projection with ``out_camera``'s K, and splatting to the pixel
    ``(int(v), int(u))``. As in the reference, coordinates are *truncated* toward zero (not rounded),
    so a point lands on average half a pixel up-left of its projection, and one in (-1, 0) lands on
    pixel 0. Depths below 0.05 m are not ground truth (the reference keeps ``depth >= 0.05``).

    Deliberate departures from the reference, which only matter at image borders and occlusions:
    points that fall outside the image are dropped (the reference wraps negative indices around,
    or loses the whole frame to an IndexError), and when several points land on one pixel the
    nearest depth wins (a z-buffer; the reference keeps whichever numpy writes last).

    Args:
        disparity: (H, W) disparity [px] in camRect0, NaN or <= 0 where invalid, H x W = camRect0's size.
        calib: DSEC calibration (Q, R_rect0).
        out_camera: pinhole of the output depth map; default
            :attr:`DsecCalibration.undistorted_left_camera`, i.e. ``K_0 = virtual_P`` at 640x480 as in
            MC-EMVS. (Passing ``dsi_virtual_camera(calib.virtual_P, ...)`` gives the DSI's fx = fy variant.)

    Returns:
        (H_out, W_out) float32 depth Z [m] along out_camera's optical axis; NaN where there is no GT.
    """
    out_camera = calib.undistorted_left_camera if out_camera is None else out_camera
    d = _as_image(disparity, "disparity")
    _require_shape(d, calib.rect_resolution_wh[::-1], "disparity", "camRect0")
    valid = np.isfinite(d) & (d > 0)
    pts_rect = cv2.reprojectImageTo3D(np.where(valid, d, 0.0).astype(np.float32), calib.Q)
    P0 = pts_rect[valid].astype(np.float64) @ calib.R_rect0  # rows of R_rect0ᵀ p
    P0 = P0[P0[:, 2] >= MIN_GT_DEPTH_M]
    uv = out_camera.project(P0)
    # int() truncation as in the reference (astype(int) rounds toward zero)
    cols, rows = np.trunc(uv[:, 0]).astype(np.int64), np.trunc(uv[:, 1]).astype(np.int64)
    return _splat_nearest(rows, cols, P0[:, 2], out_camera.shape_hw)


def depth_to_disparity_rectified(
    depth_m: np.ndarray, calib: DsecCalibration, camera: PinholeCamera | None = None
) -> np.ndarray:
    """Depth in the undistorted, unrectified left camera -> DSEC disparity in camRect0.

    The inverse of :func:`disparity_to_depth_unrectified`, for simulators that write DSEC-style
    disparity PNGs. It is a backward warp (a gather), so the disparity image has no holes: every
    rectified pixel ``(i, j)`` casts its ray ``r = R_rect0ᵀ K_rect⁻¹ [i, j, 1]`` into the left
    camera, finds the pixel that the reader will assign it to (``int()`` truncation of its
    projection, exactly as :func:`disparity_to_depth_unrectified`), and takes that pixel's depth
    ``Z``. The point on ``r`` at depth ``Z`` has rectified depth ``Z_rect = Z / r_z`` and disparity
    ``d = (Q[2,3] / Z_rect - Q[3,3]) / Q[3,2]`` (``f · b / Z_rect`` for DSEC). K_rect is taken from
    ``Q`` (:attr:`DsecCalibration.rect_camera`), the intrinsics that ``cv2.reprojectImageTo3D``
    applies on the way back.

    Round trip: reading the result back (also through :func:`write_disparity_png`) with
    :func:`disparity_to_depth_unrectified` and the same ``camera`` returns every depth pixel that a
    rectified ray reaches, to the PNG's disparity step of 1/256 px (a relative depth error of at most
    ``0.5 / 256 / d``), because the reconstructed point lies on the same ray. Left-camera pixels
    outside the rectified field of view stay NaN.

    Args:
        depth_m: (H, W) depth Z [m] in ``camera``, NaN or <= 0 where unknown.
        calib: DSEC calibration (Q, R_rect0).
        camera: the pinhole of ``depth_m``; default :attr:`DsecCalibration.undistorted_left_camera`.

    Returns:
        (H_rect, W_rect) float32 disparity [px] in camRect0; NaN where the ray leaves ``camera``'s
        image or meets no valid depth.
    """
    camera = calib.undistorted_left_camera if camera is None else camera
    z = _as_image(depth_m, "depth_m")
    _require_shape(z, camera.shape_hw, "depth_m", "the camera")
    rays_rect = calib.rect_camera.pixel_rays()  # (H_rect, W_rect, 3), z = 1
    rays = rays_rect @ calib.R_rect0  # rows of R_rect0ᵀ r: the rays in the left camera frame
    h, w = camera.shape_hw
    with np.errstate(invalid="ignore", divide="ignore"):
        uv = camera.project(rays.reshape(-1, 3)).reshape(*rays.shape[:2], 2)
        # Truncation toward zero, as the reader (and MC-EMVS) assigns points to pixels
        cols, rows = np.trunc(uv[..., 0]), np.trunc(uv[..., 1])
    inside = (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)  # False for NaN (rays behind)
    depth = np.full(rays.shape[:2], np.nan)
    depth[inside] = z[rows[inside].astype(np.int64), cols[inside].astype(np.int64)]
    valid = np.isfinite(depth) & (depth > 0)
    z_rect = np.where(valid, depth, np.nan) / rays[..., 2]
    Q = calib.Q
    with np.errstate(invalid="ignore"):
        disparity = (Q[2, 3] / z_rect - Q[3, 3]) / Q[3, 2]
    return disparity.astype(np.float32)
