"""Numba kernels that cast event rays into a DSI.

The work is Θ(events × planes) scattered read-modify-writes, so the loops are plane-major: each
thread owns whole planes (no atomics), and a plane (0.36 MB at 346x260, 1.2 MB at 640x480) stays in
the core's L2 cache while all events stream through it.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(parallel=True, cache=True)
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


@numba.njit(parallel=True, cache=True)
def vote_bilinear(
    x0: np.ndarray,
    y0: np.ndarray,
    packet_starts: np.ndarray,
    scale: np.ndarray,
    shift_x: np.ndarray,
    shift_y: np.ndarray,
    votes: np.ndarray,
) -> None:
    """Add one bilinear vote per event and plane, exactly as EMVS' ``accumulateGridValueAt``.

    The event lands at ``X = scale[p, k] * x0 + shift_x[p, k]`` (same for Y) on plane k. A vote is
    cast only when ``X >= 0, Y >= 0, floor(X) + 1 < W, floor(Y) + 1 < H``, so the last row and column
    receive weight only from their inner neighbours, as in the reference.

    Args:
        x0, y0: (N,) float32 event positions on plane Z0 [virtual px].
        packet_starts: (P + 1,) int64.
        scale, shift_x, shift_y: (P, D) float32 per-packet, per-plane homothety coefficients.
        votes: (D, H, W) float32, accumulated in place.
    """
    num_planes, height, width = votes.shape
    num_packets = packet_starts.shape[0] - 1
    for k in numba.prange(num_planes):
        plane = votes[k]
        for p in range(num_packets):
            a = scale[p, k]
            bx = shift_x[p, k]
            by = shift_y[p, k]
            for e in range(packet_starts[p], packet_starts[p + 1]):
                fx_ = a * x0[e] + bx
                fy_ = a * y0[e] + by
                if fx_ >= 0.0 and fy_ >= 0.0:
                    ix = np.int64(fx_)
                    iy = np.int64(fy_)
                    if ix + 1 < width and iy + 1 < height:
                        dx = fx_ - np.float32(ix)
                        dy = fy_ - np.float32(iy)
                        plane[iy, ix] += (np.float32(1.0) - dx) * (np.float32(1.0) - dy)
                        plane[iy, ix + 1] += dx * (np.float32(1.0) - dy)
                        plane[iy + 1, ix] += (np.float32(1.0) - dx) * dy
                        plane[iy + 1, ix + 1] += dx * dy


@numba.njit(parallel=True, cache=True)
def vote_nearest(
    x0: np.ndarray,
    y0: np.ndarray,
    packet_starts: np.ndarray,
    scale: np.ndarray,
    shift_x: np.ndarray,
    shift_y: np.ndarray,
    votes: np.ndarray,
) -> None:
    """Add one vote per event and plane to the nearest voxel (``floor(X + 0.5)``); see vote_bilinear."""
    num_planes, height, width = votes.shape
    num_packets = packet_starts.shape[0] - 1
    half = np.float32(0.5)
    for k in numba.prange(num_planes):
        plane = votes[k]
        for p in range(num_packets):
            a = scale[p, k]
            bx = shift_x[p, k]
            by = shift_y[p, k]
            for e in range(packet_starts[p], packet_starts[p + 1]):
                fx_ = a * x0[e] + bx + half
                fy_ = a * y0[e] + by + half
                if fx_ >= 0.0 and fy_ >= 0.0:
                    ix = np.int64(fx_)
                    iy = np.int64(fy_)
                    if ix < width and iy < height:
                        plane[iy, ix] += np.float32(1.0)
