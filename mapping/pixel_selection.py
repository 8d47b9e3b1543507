"""Which pixels of a DSI get a depth: confidence map, 8-bit normalisation, adaptive Gaussian threshold.

This is the selection shared by MC-EMVS and DERD-Net: the confidence of a pixel is the maximum ray
density along its ray; it is scaled to 8 bits by ``max(max_confidence, max c)`` and a pixel is kept
when it exceeds its local Gaussian-weighted mean by more than ``-C`` grey levels (OpenCV's
``adaptiveThreshold``, used directly so that masks are bit-exact).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numba
import numpy as np

from core.errors import ConfigError, InputError

FilterName = Literal["orig", "denser"]
DatasetKind = Literal["mvsec", "dsec"]


@dataclass(frozen=True)
class PixelFilter:
    """Adaptive Gaussian threshold parameters.

    Attributes:
        block_size: odd window size of the Gaussian mean (OpenCV ``blockSize``).
        c: OpenCV's ``C``; negative values keep pixels brighter than the local mean by more than -c.
        name: label used in reports (e.g. ``"F_orig"``).
    """

    block_size: int
    c: float
    name: str = "custom"

    def __post_init__(self) -> None:
        if self.block_size < 3 or self.block_size % 2 == 0:
            raise ConfigError(f"pixel filter block_size must be odd and >= 3, got {self.block_size}")


# The paper's presets: F_orig are MC-EMVS' values, F_denser DERD-Net's denser selection.
PIXEL_FILTERS: dict[tuple[FilterName, DatasetKind], PixelFilter] = {
    ("orig", "mvsec"): PixelFilter(5, -14, "F_orig"),
    ("orig", "dsec"): PixelFilter(5, -4, "F_orig"),
    ("denser", "mvsec"): PixelFilter(9, -10, "F_denser"),
    ("denser", "dsec"): PixelFilter(9, -2, "F_denser"),
}


def pixel_filter(name: FilterName, dataset: DatasetKind) -> PixelFilter:
    """The paper's preset ``F_orig`` / ``F_denser`` for MVSEC-like or DSEC-like data."""
    try:
        return PIXEL_FILTERS[(name, dataset)]
    except KeyError:
        raise ConfigError(
            f"no pixel filter preset ({name!r}, {dataset!r}); names are 'orig' or 'denser', "
            "datasets 'mvsec' or 'dsec'"
        ) from None


@numba.njit(parallel=True, nogil=True, cache=True)
def _max_and_argmax(votes: np.ndarray, conf: np.ndarray, index: np.ndarray) -> None:
    num_planes, height, width = votes.shape
    for y in numba.prange(height):
        for x in range(width):
            conf[y, x] = votes[0, y, x]
            index[y, x] = 0
        for k in range(1, num_planes):
            for x in range(width):
                v = votes[k, y, x]
                if v > conf[y, x]:  # strict: ties keep the lower index, as std::max_element
                    conf[y, x] = v
                    index[y, x] = k


def confidence_and_argmax(votes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel maximum over depth and the plane index where it occurs.

    Args:
        votes: (D, H, W) float32.

    Returns:
        confidence (H, W) float32 and argmax (H, W) int16; ties (and empty rays) take the lowest
        index, i.e. the farthest plane.
    """
    if votes.ndim != 3 or votes.dtype != np.float32:
        raise InputError(f"a DSI must be (D, H, W) float32, got {votes.dtype} {votes.shape}")
    _, h, w = votes.shape
    conf = np.empty((h, w), np.float32)
    index = np.empty((h, w), np.int16)
    _max_and_argmax(np.ascontiguousarray(votes), conf, index)
    return conf, index


def confidence_to_u8(confidence: np.ndarray, max_confidence: float = 0.0) -> np.ndarray:
    """``round(255 c / max(max_confidence, max c))`` as uint8 (round half to even, as DERD-Net).

    ``max_confidence`` pins the scale across DSIs of a sequence (MC-EMVS cfgs do); 0 means per-DSI
    scaling. An all-zero map stays zero.
    """
    if max_confidence < 0:
        raise ConfigError(f"max_confidence must be >= 0, got {max_confidence}")
    norm = max(float(max_confidence), float(np.max(confidence)) if confidence.size else 0.0)
    if norm <= 0:
        return np.zeros(confidence.shape, np.uint8)
    return np.clip(np.around(confidence.astype(np.float64) * (255.0 / norm)), 0, 255).astype(np.uint8)


def adaptive_threshold_mask(confidence_u8: np.ndarray, pixel_filter: PixelFilter) -> np.ndarray:
    """Boolean (H, W) mask of ``cv2.adaptiveThreshold(GAUSSIAN_C, BINARY)`` on the 8-bit confidence."""
    if confidence_u8.dtype != np.uint8 or confidence_u8.ndim != 2:
        raise InputError(
            f"confidence must be a (H, W) uint8 image, got {confidence_u8.dtype} {confidence_u8.shape}"
        )
    mask = cv2.adaptiveThreshold(
        confidence_u8,
        1,
        cv2.ADAPTIVE_THRESH_GAUSSIAN_C,
        cv2.THRESH_BINARY,
        pixel_filter.block_size,
        pixel_filter.c,
    )
    return mask.astype(bool)


def border_mask(shape_hw: tuple[int, int], margin: int) -> np.ndarray:
    """True inside the image, False on a ``margin``-pixel frame: ``margin <= x < W - margin`` etc."""
    mask = np.zeros(shape_hw, bool)
    h, w = shape_hw
    if margin * 2 < min(h, w):
        mask[margin : h - margin, margin : w - margin] = True
    return mask
