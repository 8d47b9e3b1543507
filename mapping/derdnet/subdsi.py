"""Sub-DSIs: the network's input around each selected pixel.

For a pixel (row, col) the Sub-DSI is ``votes[:, row - r : row + r + 1, col - r : col + r + 1]``,
shape (D, S, S) with S = 2r + 1 (7x7 for the released r = 3). Two conventions of the official
checkpoints are applied here, at DERD-Net's input boundary:

- the depth axis is FLIPPED: our DSIs store plane 0 = farthest (docs/CONVENTIONS.md), the
  checkpoints were trained on planes ordered near -> far (the reference flips the MC-EMVS files);
- each Sub-DSI is divided by its own maximum over (D, S, S); an all-zero Sub-DSI stays zero.

Pixels closer than ``margin`` (3 in the reference, at least r) to the image border get no Sub-DSI.

:func:`confidence_and_sub_dsis` gives the same Sub-DSIs together with the DSI's confidence map in
one pass over the DSI (what :func:`~mapping.derdnet.inference.predict_depth` needs).
"""

from __future__ import annotations

import numba
import numpy as np

from core.errors import ConfigError, InputError
from mapping.derdnet.workers import run_parallel
from mapping.pixel_selection import (
    PixelFilter,
    adaptive_threshold_mask,
    border_mask,
    confidence_and_argmax,
    confidence_to_u8,
)

DEFAULT_RADIUS = 3
DEFAULT_MARGIN = 3


def selection_mask(
    votes: np.ndarray,
    pixel_filter: PixelFilter,
    *,
    max_confidence: float = 0.0,
    margin: int = DEFAULT_MARGIN,
    confidence: np.ndarray | None = None,
) -> np.ndarray:
    """DERD-Net's pixel selection: adaptive Gaussian threshold of the 8-bit confidence, minus a border.

    Args:
        votes: (D, H, W) float32 DSI.
        pixel_filter: block size and C (``pixel_filter("orig" | "denser", dataset)``).
        max_confidence: 8-bit scale pin (0 = per-DSI max), as MC-EMVS / DERD-Net.
        margin: border width [px] without selection (3 in the reference).
        confidence: the DSI's (H, W) confidence map (``confidence_and_argmax(votes)[0]``) when the
            caller has it; None computes it (a pass over the whole DSI).

    Returns:
        (H, W) bool.
    """
    if confidence is None:
        confidence, _ = confidence_and_argmax(votes)
    elif confidence.shape != votes.shape[1:]:
        raise InputError(f"confidence has shape {confidence.shape}, the DSI's images are {votes.shape[1:]}")
    mask = adaptive_threshold_mask(confidence_to_u8(confidence, max_confidence), pixel_filter)
    return mask & border_mask(confidence.shape, margin)


def selected_pixels(mask: np.ndarray, radius: int = DEFAULT_RADIUS) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns (int64, row-major order) of the pixels of ``mask`` at least ``radius`` px inside.

    Pixels nearer the border than ``radius`` are dropped: their Sub-DSI would leave the image.
    """
    if mask.ndim != 2:
        raise InputError(f"a pixel mask is (H, W), got shape {mask.shape}")
    h, w = mask.shape
    if 2 * radius >= min(h, w):
        return np.empty(0, np.int64), np.empty(0, np.int64)
    inner = np.asarray(mask[radius : h - radius, radius : w - radius], bool)  # border_mask(shape, radius)
    rows, cols = np.nonzero(inner)
    return rows.astype(np.int64) + radius, cols.astype(np.int64) + radius


PARALLEL_MIN = 256  # fewer Sub-DSIs are gathered on one thread: a parallel launch costs more than it saves
RELEASED_SIDE = 2 * DEFAULT_RADIUS + 1  # the window side the gather kernels unroll (7)


@numba.njit(nogil=True, inline="always")
def _copy_block(plane, r0, c0, side, scale, block) -> None:
    """``block[i, j] = plane[r0 + i, c0 + j] / scale`` (scale 1 copies exactly)."""
    for i in range(side):
        for j in range(side):
            block[i, j] = plane[r0 + i, c0 + j] / scale


@numba.njit(nogil=True, inline="always")
def _copy_window(plane, r0, c0, side, scale, block) -> None:
    """:func:`_copy_block`, unrolled for the released 7x7 window.

    With a run-time ``side`` the 7-float rows run through the vector loop's scalar tail; a constant
    side lets the compiler unroll and vectorise them, which halves the time of a Sub-DSI gather.
    """
    if side == RELEASED_SIDE:
        _copy_block(plane, r0, c0, RELEASED_SIDE, scale, block)
    else:
        _copy_block(plane, r0, c0, side, scale, block)


@numba.njit(nogil=True, cache=True)
def _gather_one(
    votes: np.ndarray, row: int, col: int, radius: int, flip: bool, normalise: bool, out: np.ndarray
) -> None:
    num_planes = votes.shape[0]
    side = 2 * radius + 1
    r0, c0 = row - radius, col - radius
    one = np.float32(1.0)
    peak = np.float32(0.0)
    for d in range(num_planes):
        k = num_planes - 1 - d if flip else d
        block = out[d]
        _copy_window(votes[k], r0, c0, side, one, block)
        for i in range(side):
            for j in range(side):
                peak = max(peak, block[i, j])
    if normalise and peak > 0:
        out /= peak  # the block is still in cache


@numba.njit(parallel=True, nogil=True, cache=True)
def _gather_parallel(votes, rows, cols, radius, flip, normalise, out) -> None:
    for n in numba.prange(rows.size):
        _gather_one(votes, rows[n], cols[n], radius, flip, normalise, out[n])


@numba.njit(nogil=True, cache=True)
def _gather_serial(votes, rows, cols, radius, flip, normalise, out) -> None:
    for n in range(rows.size):
        _gather_one(votes, rows[n], cols[n], radius, flip, normalise, out[n])


def _gather(votes, rows, cols, radius, flip, normalise, out) -> None:
    kernel = _gather_parallel if rows.size >= PARALLEL_MIN else _gather_serial
    kernel(votes, rows, cols, radius, flip, normalise, out)


def _check_centres(votes: np.ndarray, rows: np.ndarray, cols: np.ndarray, radius: int):
    if votes.ndim != 3:
        raise InputError(f"a DSI is (D, H, W), got shape {votes.shape}")
    if not isinstance(radius, int | np.integer) or radius < 0:
        raise ConfigError(f"Sub-DSI radius must be an integer >= 0, got {radius!r}")
    rows = np.ascontiguousarray(rows, np.int64).reshape(-1)
    cols = np.ascontiguousarray(cols, np.int64).reshape(-1)
    if rows.shape != cols.shape:
        raise InputError(f"rows and cols must have the same length, got {rows.shape} and {cols.shape}")
    _, h, w = votes.shape
    if rows.size and (
        rows.min() < radius or rows.max() >= h - radius or cols.min() < radius or cols.max() >= w - radius
    ):
        raise InputError(
            f"Sub-DSI centres must lie at least {radius} px inside the {w}x{h} image (rows "
            f"{rows.min()}..{rows.max()}, cols {cols.min()}..{cols.max()})"
        )
    return np.ascontiguousarray(votes, np.float32), rows, cols, int(radius)


BANDS_PER_WORKER = 4  # row bands of the streaming passes per worker thread (load balance)


@numba.njit(nogil=True, cache=True)
def _stream_band(votes, rows, cols, radius, y0, y1, first, stop, conf, out) -> None:
    """Rows y0..y1-1 of every plane, in DSI order: their confidence (max over planes) into ``conf``
    and the raw flipped blocks of Sub-DSIs first..stop-1 (centred in those rows) into ``out``
    (D, N, S, S), copied while the band's rows are in cache.
    """
    num_planes, _, width = votes.shape
    side = 2 * radius + 1
    for k in range(num_planes):
        for y in range(y0, y1):
            if k == 0:
                for x in range(width):
                    conf[y, x] = votes[0, y, x]
            else:
                for x in range(width):  # a select, not a branch: the loop vectorises
                    c, v = conf[y, x], votes[k, y, x]
                    conf[y, x] = v if v > c else c
        d = num_planes - 1 - k  # near -> far
        for n in range(first, stop):
            _copy_window(votes[k], rows[n] - radius, cols[n] - radius, side, np.float32(1.0), out[d, n])


@numba.njit(nogil=True, cache=True)
def _divide_planes(out, peaks, d0, d1) -> None:
    """``out[d, n] /= peaks[n]`` for planes d0..d1-1 of plane-major Sub-DSIs (read in memory order)."""
    _, count, side, _ = out.shape
    for d in range(d0, d1):
        blocks = out[d].reshape(count, side * side)  # one loop over a block's S^2 values vectorises
        for n in range(count):
            peak = peaks[n]
            for m in range(side * side):
                blocks[n, m] /= peak


@numba.njit(nogil=True, cache=True)
def _window_peaks(conf, rows, cols, radius, peaks) -> None:
    """Each Sub-DSI's max = the max of the confidence over its window; 1 where it is 0 (kept as is)."""
    side = 2 * radius + 1
    for n in range(rows.size):
        r0, c0 = rows[n] - radius, cols[n] - radius
        peak = np.float32(0.0)
        for i in range(side):
            for j in range(side):
                peak = max(peak, conf[r0 + i, c0 + j])
        peaks[n] = peak if peak > 0 else np.float32(1.0)


@numba.njit(nogil=True, cache=True)
def _gather_planes(votes, rows, cols, radius, peaks, first, stop, out) -> None:
    """Flipped, normalised blocks of Sub-DSIs first..stop-1 (rows ascending) into ``out`` (D, N, S, S).

    Plane by plane: within a plane the blocks of neighbouring centres share cache lines and pages,
    and they are written next to each other (plane-major), where a Sub-DSI at a time would take a
    cache miss for every 7-float row of every plane.
    """
    num_planes = votes.shape[0]
    side = 2 * radius + 1
    for k in range(num_planes):
        d = num_planes - 1 - k  # near -> far
        for n in range(first, stop):
            _copy_window(votes[k], rows[n] - radius, cols[n] - radius, side, peaks[n], out[d, n])


def _bands(length: int, workers: int) -> list[int]:
    """Edges of the ``BANDS_PER_WORKER * workers`` parts of 0..length (a part runs on one thread).

    Several parts even for one worker: a band of a 640-px image's rows then stays in the L2 cache
    between its confidence update and the block copies that read it back.
    """
    parts = max(1, min(length, BANDS_PER_WORKER * workers))
    return [part * length // parts for part in range(parts + 1)]


def confidence_and_sub_dsis(
    votes: np.ndarray,
    rows: np.ndarray,
    cols: np.ndarray,
    radius: int = DEFAULT_RADIUS,
    *,
    confidence: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The DSI's confidence map and :func:`extract_sub_dsis` of the given pixels, in one pass over the DSI.

    The same values as ``confidence_and_argmax(votes)[0]`` and ``extract_sub_dsis(votes, rows, cols,
    radius)``, in less time than those two: the Sub-DSI blocks are copied while the confidence pass
    streams the DSI plane by plane, and each Sub-DSI's max is the max of the confidence over its
    window. Runs on :mod:`~mapping.derdnet.workers` threads (``numba.get_num_threads()`` of them).

    Args:
        votes: (D, H, W) float32 DSI, plane 0 = farthest.
        rows, cols: (N,) pixel centres, at least ``radius`` px from the border.
        radius: half size r (S = 2r + 1).
        confidence: the confidence map this function returned for the same ``votes``, to gather
            further Sub-DSIs without recomputing it (it is returned as given).

    Returns:
        confidence (H, W) float32, and Sub-DSIs (N, D, S, S) float32 in the order of ``rows``: a
        transposed view of a plane-major (D, N, S, S) array (``np.ascontiguousarray`` for a copy).
    """
    votes, rows, cols, radius = _check_centres(votes, rows, cols, radius)
    num_planes, height, _ = votes.shape
    if confidence is not None and (confidence.shape != votes.shape[1:] or confidence.dtype != np.float32):
        raise InputError(
            f"confidence must be the DSI's (H, W) = {votes.shape[1:]} float32 map, got "
            f"{confidence.dtype} {confidence.shape}"
        )
    order = None
    if rows.size > 1 and np.any(rows[1:] < rows[:-1]):
        order = np.argsort(rows, kind="stable")
        rows, cols = rows[order], cols[order]
    workers = numba.get_num_threads()
    side = 2 * radius + 1
    out = np.empty((num_planes, rows.size, side, side), np.float32)
    peaks = np.empty(rows.size, np.float32)
    if confidence is None:
        # one streaming pass: confidence and raw blocks; then each block divided by its window's max
        confidence = np.empty(votes.shape[1:], np.float32)
        edges = _bands(height, workers)
        firsts = np.searchsorted(rows, edges)
        run_parallel(
            lambda i: _stream_band(
                votes, rows, cols, radius, edges[i], edges[i + 1], firsts[i], firsts[i + 1], confidence, out
            ),
            range(len(edges) - 1),
            workers,
        )
        _window_peaks(confidence, rows, cols, radius, peaks)
        planes = _bands(num_planes, workers)
        run_parallel(
            lambda i: _divide_planes(out, peaks, planes[i], planes[i + 1]), range(len(planes) - 1), workers
        )
    else:
        _window_peaks(confidence, rows, cols, radius, peaks)
        parts = _bands(rows.size, workers)
        run_parallel(
            lambda i: _gather_planes(votes, rows, cols, radius, peaks, parts[i], parts[i + 1], out),
            range(len(parts) - 1),
            workers,
        )
    if order is not None:
        unsorted = np.empty_like(out)
        unsorted[:, order] = out
        out = unsorted
    return confidence, out.transpose(1, 0, 2, 3)


def gather_sub_dsis(votes: np.ndarray, rows: np.ndarray, cols: np.ndarray, radius: int) -> np.ndarray:
    """Raw Sub-DSIs in the DSI's own plane order (no flip, no normalisation).

    Args:
        votes: (D, H, W) DSI.
        rows, cols: (N,) pixel centres, at least ``radius`` px from the border.

    Returns:
        (N, D, S, S) float32, a new C-contiguous array.
    """
    votes, rows, cols, radius = _check_centres(votes, rows, cols, radius)
    out = np.empty((rows.size, votes.shape[0], 2 * radius + 1, 2 * radius + 1), np.float32)
    _gather(votes, rows, cols, radius, False, False, out)
    return out


def normalise_by_max(sub_dsis: np.ndarray) -> np.ndarray:
    """Divide each Sub-DSI (axis 0) by its maximum over the other axes, in place; zero max -> unchanged."""
    peak = sub_dsis.reshape(len(sub_dsis), -1).max(axis=1) if sub_dsis.size else np.zeros(len(sub_dsis))
    scale = np.where(peak > 0, peak, 1.0).astype(sub_dsis.dtype)
    sub_dsis /= scale.reshape((-1,) + (1,) * (sub_dsis.ndim - 1))
    return sub_dsis


def extract_sub_dsis(
    votes: np.ndarray, rows: np.ndarray, cols: np.ndarray, radius: int = DEFAULT_RADIUS
) -> np.ndarray:
    """Network-ready Sub-DSIs: gathered, depth axis flipped to near -> far, each divided by its max.

    Args:
        votes: (D, H, W) float32 DSI, plane 0 = farthest (our layout).
        rows, cols: (N,) pixel centres, at least ``radius`` px from the border.
        radius: half size r (S = 2r + 1).

    Returns:
        (N, D, S, S) float32; index 1 runs from the nearest plane (0) to the farthest (D - 1).
    """
    votes, rows, cols, radius = _check_centres(votes, rows, cols, radius)
    out = np.empty((rows.size, votes.shape[0], 2 * radius + 1, 2 * radius + 1), np.float32)
    _gather(votes, rows, cols, radius, True, True, out)  # one pass: flip, copy and per-Sub-DSI max
    return out
