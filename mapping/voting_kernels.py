"""Numba kernels that cast event rays into a DSI.

The work is Θ(events × planes) scattered read-modify-writes, so the loops are plane-major: each
thread owns whole planes (no atomics), and a plane (0.36 MB at 346x260, 1.2 MB at 640x480) stays in
the core's L2 cache while all events stream through it.

Voting runs in two passes per packet and plane: the first computes every event's voxel index and
weights without touching the volume (branch-free, vectorisable); the second scatters them. Events
that miss the plane are sent to a padding voxel instead of being skipped, so the scatter loop has no
branch. Votes go to a private padded plane that is added to the volume at the end, or with
``overwrite`` written over it: a reused volume then needs no zeroing pass, and the plane is never
read (two passes over 123 MB fewer for a 640x480x100 DSI). Each voxel still receives its votes in
event order with the reference's float32 arithmetic, so a DSI built from zero (or overwritten) is
bit-identical to the straightforward loop (benchmarks/bench_dsi.py measures the gain).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(parallel=True, nogil=True, cache=True)
def warp_to_reference_plane(
    x: np.ndarray,
    y: np.ndarray,
    table_u: np.ndarray,
    table_v: np.ndarray,
    sensor_width: int,
    packet_starts: np.ndarray,
    homographies: np.ndarray,
    out_x0: np.ndarray,
    out_y0: np.ndarray,
) -> None:
    """Undistort each event through the lookup table, then map it onto the plane Z0 of the DSI.

    Args:
        x, y: (N,) uint16 raw event pixels.
        table_u, table_v: (H * W,) float32 undistorted coordinates of every raw pixel.
        sensor_width: W of the sensor.
        packet_starts: (P + 1,) int64 first event index of each packet, then N.
        homographies: (P, 3, 3) float64; maps undistorted event pixels to virtual pixels on Z0.
        out_x0, out_y0: (N,) float32 results.
    """
    for p in numba.prange(packet_starts.shape[0] - 1):
        h = homographies[p]
        for e in range(packet_starts[p], packet_starts[p + 1]):
            i = np.int64(y[e]) * sensor_width + np.int64(x[e])
            u = np.float64(table_u[i])
            v = np.float64(table_v[i])
            w = h[2, 0] * u + h[2, 1] * v + h[2, 2]
            out_x0[e] = (h[0, 0] * u + h[0, 1] * v + h[0, 2]) / w
            out_y0[e] = (h[1, 0] * u + h[1, 1] * v + h[1, 2]) / w


@numba.njit(nogil=True, cache=True)
def _max_packet_length(packet_starts: np.ndarray) -> int:
    longest = 0
    for p in range(packet_starts.shape[0] - 1):
        longest = max(longest, packet_starts[p + 1] - packet_starts[p])
    return longest


@numba.njit(parallel=True, nogil=True, cache=True)
def vote_bilinear(
    x0: np.ndarray,
    y0: np.ndarray,
    packet_starts: np.ndarray,
    scale: np.ndarray,
    shift_x: np.ndarray,
    shift_y: np.ndarray,
    votes: np.ndarray,
    overwrite: bool = False,
) -> None:
    """Add one bilinear vote per event and plane, exactly as EMVS' ``accumulateGridValueAt``.

    The event lands at ``X = scale[p, k] * x0 + shift_x[p, k]`` (same for Y) on plane k. A vote is
    cast only when ``X >= 0, Y >= 0, floor(X) + 1 < W, floor(Y) + 1 < H`` (for X >= 0 the last two
    read ``X < W - 1, Y < H - 1``), so the last row and column receive weight only from their inner
    neighbours, as in the reference.

    Args:
        x0, y0: (N,) float32 event positions on plane Z0 [virtual px].
        packet_starts: (P + 1,) int64.
        scale, shift_x, shift_y: (P, D) float32 per-packet, per-plane homothety coefficients.
        votes: (D, H, W) float32, accumulated in place (``overwrite``: replaced by the votes).
    """
    num_planes, height, width = votes.shape
    num_packets = packet_starts.shape[0] - 1
    stride = width + 1  # padded row: the +1 and +stride neighbours of any in-bounds base stay inside
    padding_voxel = height * stride  # first voxel of the two padding rows; absorbs misses
    longest = _max_packet_length(packet_starts)
    one = np.float32(1.0)
    zero = np.float32(0.0)
    x_limit = np.float32(width - 1)
    y_limit = np.float32(height - 1)
    for k in numba.prange(num_planes):
        padded = np.zeros((height + 2) * stride, np.float32)
        base = np.empty(longest, np.int32)
        wx = np.empty(longest, np.float32)
        wy = np.empty(longest, np.float32)
        for p in range(num_packets):
            a = scale[p, k]
            bx = shift_x[p, k]
            by = shift_y[p, k]
            first = packet_starts[p]
            n = packet_starts[p + 1] - first
            for j in range(n):
                fx_ = a * x0[first + j] + bx
                fy_ = a * y0[first + j] + by
                inside = (fx_ >= zero) & (fy_ >= zero) & (fx_ < x_limit) & (fy_ < y_limit)
                # clamping keeps the float->int conversion defined for misses; it is exact for hits
                ix = np.int32(min(max(fx_, zero), x_limit))
                iy = np.int32(min(max(fy_, zero), y_limit))
                base[j] = iy * stride + ix if inside else padding_voxel
                wx[j] = fx_ - np.float32(ix)
                wy[j] = fy_ - np.float32(iy)
            for j in range(n):
                i = base[j]
                dx = wx[j]
                dy = wy[j]
                padded[i] += (one - dx) * (one - dy)
                padded[i + 1] += dx * (one - dy)
                padded[i + stride] += (one - dx) * dy
                padded[i + stride + 1] += dx * dy
        plane = votes[k]
        for r in range(height):
            for c in range(width):
                plane[r, c] = padded[r * stride + c] if overwrite else plane[r, c] + padded[r * stride + c]


@numba.njit(parallel=True, nogil=True, cache=True)
def vote_nearest(
    x0: np.ndarray,
    y0: np.ndarray,
    packet_starts: np.ndarray,
    scale: np.ndarray,
    shift_x: np.ndarray,
    shift_y: np.ndarray,
    votes: np.ndarray,
    overwrite: bool = False,
) -> None:
    """Add one vote per event and plane to the nearest voxel (``floor(X + 0.5)``); see vote_bilinear."""
    num_planes, height, width = votes.shape
    num_packets = packet_starts.shape[0] - 1
    num_voxels = height * width  # index of the extra voxel that absorbs misses
    longest = _max_packet_length(packet_starts)
    half = np.float32(0.5)
    zero = np.float32(0.0)
    x_limit = np.float32(width)
    y_limit = np.float32(height)
    for k in numba.prange(num_planes):
        flat = np.zeros(num_voxels + 1, np.float32)
        index = np.empty(longest, np.int32)
        for p in range(num_packets):
            a = scale[p, k]
            bx = shift_x[p, k]
            by = shift_y[p, k]
            first = packet_starts[p]
            n = packet_starts[p + 1] - first
            for j in range(n):
                fx_ = a * x0[first + j] + bx + half
                fy_ = a * y0[first + j] + by + half
                inside = (fx_ >= zero) & (fy_ >= zero) & (fx_ < x_limit) & (fy_ < y_limit)
                ix = np.int32(min(max(fx_, zero), x_limit))
                iy = np.int32(min(max(fy_, zero), y_limit))
                index[j] = iy * width + ix if inside else num_voxels
            for j in range(n):
                flat[index[j]] += np.float32(1.0)
        plane = votes[k]
        for r in range(height):
            for c in range(width):
                plane[r, c] = flat[r * width + c] if overwrite else plane[r, c] + flat[r * width + c]
