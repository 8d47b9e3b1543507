"""Semi-dense depth from a DSI: the EMVS / MC-EMVS argmax baseline.

Pipeline (MC-EMVS ``getDepthMapFromDSI``): argmax over depth and its confidence -> 8-bit confidence
(pinned by ``max_confidence``) -> adaptive Gaussian threshold -> lower median of the plane indices
of selected pixels in a ``median_size`` window -> border removal -> plane depth lookup. The paper's
"MC-EMVS + MF" rows add a 4-neighbour morphological filter (:func:`morphological_filter`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numba
import numpy as np

from core.errors import ConfigError, InputError
from mapping.depth_map import SemiDenseDepth
from mapping.dsi import Dsi
from mapping.pixel_selection import (
    PixelFilter,
    adaptive_threshold_mask,
    confidence_and_argmax,
    confidence_to_u8,
    pixel_filter,
)


@dataclass(frozen=True)
class ArgmaxDepthConfig:
    """Parameters of the argmax baseline.

    Attributes:
        pixel_filter: adaptive threshold (default: DSEC ``F_orig``, 5 / -4).
        max_confidence: 8-bit scale pin (0 = per-DSI max).
        median_size: odd window of the masked lower-median filter on plane indices (1 disables it).
    """

    pixel_filter: PixelFilter = field(default_factory=lambda: pixel_filter("orig", "dsec"))
    max_confidence: float = 0.0
    median_size: int = 5

    def __post_init__(self) -> None:
        if self.median_size < 1 or self.median_size % 2 == 0:
            raise ConfigError(f"median_size must be odd and >= 1, got {self.median_size}")

    @property
    def border_margin(self) -> int:
        """MC-EMVS removes ``b = max(median_size // 2, 1)`` border pixels (see mcemvs_border_mask)."""
        return max(self.median_size // 2, 1)


@numba.njit(parallel=True, nogil=True, cache=True)
def _masked_lower_median(index: np.ndarray, mask: np.ndarray, radius: int, out: np.ndarray) -> None:
    height, width = index.shape
    window = 2 * radius + 1
    for y in numba.prange(height):
        values = np.empty(window * window, np.int16)
        for x in range(width):
            out[y, x] = index[y, x]
            if not mask[y, x]:
                continue
            n = 0
            for yy in range(max(0, y - radius), min(height, y + radius + 1)):
                for xx in range(max(0, x - radius), min(width, x + radius + 1)):
                    if mask[yy, xx]:
                        # insertion sort while collecting: windows hold at most a few dozen values
                        v = index[yy, xx]
                        j = n
                        while j > 0 and values[j - 1] > v:
                            values[j] = values[j - 1]
                            j -= 1
                        values[j] = v
                        n += 1
            out[y, x] = values[(n - 1) // 2]


def masked_lower_median(index: np.ndarray, mask: np.ndarray, size: int) -> np.ndarray:
    """Lower median of the indices of masked pixels in a ``size x size`` window, at masked pixels.

    The lower median of n values is the ((n + 1) // 2)-th smallest, as MC-EMVS' Huang filter.
    Pixels outside the mask keep their value; pixels outside the image or mask are ignored.

    Args:
        index: (H, W) integer plane indices.
        mask: (H, W) bool selection.
        size: odd window size.
    """
    if size < 1 or size % 2 == 0:
        raise ConfigError(f"median filter size must be odd and >= 1, got {size}")
    if index.shape != mask.shape:
        raise InputError(f"index map {index.shape} and mask {mask.shape} differ in shape")
    out = np.empty(index.shape, np.int16)
    _masked_lower_median(index.astype(np.int16), mask.astype(np.bool_), size // 2, out)
    return out


def mcemvs_border_mask(shape_hw: tuple[int, int], margin: int) -> np.ndarray:
    """MC-EMVS' border removal: keep ``margin < x < W - margin`` and ``margin < y < H - margin``."""
    h, w = shape_hw
    keep = np.zeros(shape_hw, bool)
    keep[margin + 1 : max(margin + 1, h - margin), margin + 1 : max(margin + 1, w - margin)] = True
    return keep


def argmax_depth(
    dsi: Dsi,
    config: ArgmaxDepthConfig | None = None,
    *,
    confidence_and_index: tuple[np.ndarray, np.ndarray] | None = None,
) -> SemiDenseDepth:
    """The MC-EMVS argmax depth map of a DSI.

    Args:
        dsi: the DSI.
        config: pixel filter, 8-bit scale pin, median filter size, border.
        confidence_and_index: ``confidence_and_argmax(dsi.votes)`` when the caller has it (both
            (H, W)); None computes it (a pass over the whole DSI).
    """
    config = config or ArgmaxDepthConfig()
    if confidence_and_index is None:
        confidence, index = confidence_and_argmax(dsi.votes)
    else:
        confidence, index = confidence_and_index
        if confidence.shape != dsi.votes.shape[1:] or index.shape != dsi.votes.shape[1:]:
            raise InputError(
                f"confidence_and_index have shapes {confidence.shape} and {index.shape}, the DSI's "
                f"images are {dsi.votes.shape[1:]}"
            )
    mask = adaptive_threshold_mask(confidence_to_u8(confidence, config.max_confidence), config.pixel_filter)
    if config.median_size > 1:
        index = masked_lower_median(index, mask, config.median_size)
    mask &= mcemvs_border_mask(mask.shape, config.border_margin)
    depth = dsi.grid.planes.depths_m.astype(np.float32)[index]
    depth[~mask] = np.nan
    return SemiDenseDepth(depth, confidence, dsi.grid.camera, dsi.grid.T_world_rv)


_CROSS = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))  # == the 4-neighbour cross


def morphological_filter(depth: SemiDenseDepth) -> SemiDenseDepth:
    """Grow the depth map by one pixel: each pixel takes the nearest depth of itself and its 4 neighbours.

    This is the "MF" of the paper's "MC-EMVS + MF" rows (MC-EMVS' ``thicken_edges``: an erosion with
    the 3x3 cross on a depth image whose missing value is the maximum).
    """
    missing = np.float32(np.finfo(np.float32).max)
    filled = np.where(np.isfinite(depth.depth_m), depth.depth_m, missing).astype(np.float32)
    grown = cv2.erode(filled, _CROSS, borderType=cv2.BORDER_CONSTANT, borderValue=float(missing))
    grown[grown == missing] = np.nan
    return SemiDenseDepth(grown, depth.confidence, depth.camera, depth.T_world_rv)
