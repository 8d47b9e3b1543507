"""Event images for edge alignment: bilinear votes of undistorted events, clamped, blurred, normalised.

The tracker compares an event image ``E`` with a template ``M`` rendered from the map (see
``tracking.template``). Both are made the same way (binary-ish occupancy, Gaussian blur of the same
σ, the same normalisation), so full Gauss-Newton steps are consistent: EVO's sharp event image
against a blurred template needs a hidden 1/8 step damping instead (background: tracking.md §8.2).

Normalisation: a blurred image is multiplied by ``sqrt(2π) σ``, which maps an infinitely long,
one-pixel-wide line of ones to a ridge of height 1 whatever σ, and then clipped to [0, 1].
"""

from __future__ import annotations

import math

import cv2
import numba
import numpy as np

from events.event_array import EventArray
from geometry.camera import UndistortionTable


@numba.njit(nogil=True, cache=True)
def _lookup(table: np.ndarray, x: np.ndarray, y: np.ndarray, out: np.ndarray) -> None:
    for i in range(x.shape[0]):
        out[i, 0] = table[y[i], x[i], 0]
        out[i, 1] = table[y[i], x[i], 1]


def undistort_events(events: EventArray, table: UndistortionTable) -> np.ndarray:
    """Undistorted pixel positions (N, 2) float32 (u, v) of the events, via the lookup table."""
    out = np.empty((len(events), 2), np.float32)
    if len(events):
        _lookup(np.ascontiguousarray(table.undistorted_xy, np.float32), events.x, events.y, out)
    return out


def level_coordinates(xy: np.ndarray, level: int) -> np.ndarray:
    """Full-resolution pixels (N, 2) expressed at pyramid level ``level``: ``(x + 0.5) / 2^l - 0.5``.

    Pixel centres sit at integers at every level (CONVENTIONS.md), as for 2x2 average pooling.
    """
    if level == 0:
        return xy
    s = 1.0 / (1 << level)
    return ((xy.astype(np.float32) + 0.5) * s - 0.5).astype(np.float32)


@numba.njit(nogil=True, cache=True, inline="always")
def splat_one(x, y, out) -> None:
    """Add the bilinear votes of one point (x, y) [px, float32] to ``out`` (h, w) float32."""
    h, w = out.shape
    if not (x > -1.0 and y > -1.0 and x < w and y < h):  # also rejects NaN
        return
    x0 = int(np.floor(x))
    y0 = int(np.floor(y))
    ax = x - x0
    ay = y - y0
    if 0 <= y0 < h:
        if 0 <= x0 < w:
            out[y0, x0] += (1.0 - ax) * (1.0 - ay)
        if 0 <= x0 + 1 < w:
            out[y0, x0 + 1] += ax * (1.0 - ay)
    if 0 <= y0 + 1 < h:
        if 0 <= x0 < w:
            out[y0 + 1, x0] += (1.0 - ax) * ay
        if 0 <= x0 + 1 < w:
            out[y0 + 1, x0 + 1] += ax * ay


@numba.njit(nogil=True, cache=True)
def _splat_bilinear(xy: np.ndarray, out: np.ndarray) -> None:
    for i in range(xy.shape[0]):
        splat_one(xy[i, 0], xy[i, 1], out)


def splat_bilinear(xy: np.ndarray, shape_hw: tuple[int, int], clamp: float | None = 1.0) -> np.ndarray:
    """Bilinear votes (H, W) float32 of points ``xy`` (N, 2) [px]; each pixel is clamped at ``clamp``.

    Points outside the image (or NaN) vote only into the pixels they touch, if any.
    """
    out = np.zeros(shape_hw, np.float32)
    if len(xy):
        _splat_bilinear(np.ascontiguousarray(xy, dtype=np.float32), out)
    if clamp is not None:
        np.minimum(out, np.float32(clamp), out=out)
    return out


def blur_normalised(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur (σ in pixels, zero padding) times ``sqrt(2π) σ``, clipped to [0, 1]; float32.

    ``sigma_px <= 0`` returns a clipped copy.
    """
    img = np.asarray(image, np.float32)
    if sigma_px <= 0:
        return np.clip(img, 0.0, 1.0)
    k = 2 * math.ceil(3.0 * sigma_px) + 1
    out = cv2.GaussianBlur(img, (k, k), sigma_px, borderType=cv2.BORDER_CONSTANT)
    out *= np.float32(math.sqrt(2.0 * math.pi) * sigma_px)
    return np.clip(out, 0.0, 1.0, out=out)


def event_image(
    xy: np.ndarray, shape_hw: tuple[int, int], sigma_px: float, clamp: float = 1.0, level: int = 0
) -> np.ndarray:
    """The event image E (h, w) float32 in [0, 1] at pyramid ``level`` of a (H, W) image.

    Args:
        xy: (N, 2) undistorted full-resolution pixel positions (u, v) of the events; polarity is ignored.
        shape_hw: full-resolution (H, W).
        sigma_px: blur in full-resolution pixels (divided by 2^level at the level).
        clamp: per-pixel saturation of the votes (EVO: 1).
        level: pyramid level; the image is (ceil(H / 2^l), ceil(W / 2^l)).
    """
    return blur_normalised(event_votes(xy, shape_hw, clamp, level), sigma_px / (1 << level))


def event_votes(xy: np.ndarray, shape_hw: tuple[int, int], clamp: float = 1.0, level: int = 0) -> np.ndarray:
    """The clamped votes (h, w) float32 of :func:`event_image` before the blur (shared by its σ)."""
    s = 1 << level
    h, w = -(-shape_hw[0] // s), -(-shape_hw[1] // s)
    return splat_bilinear(level_coordinates(xy, level), (h, w), clamp)
