"""Numba kernels that evaluate the procedural textures of :mod:`sequences.synthetic.scene`.

All edges are box-filtered over the pixel footprint ``fp`` [m] (the width of one pixel on the
surface): a step becomes a linear ramp of width ``fp``, which is what a pixel integrating light over
its area sees, so an edge sweeping across a pixel changes its intensity gradually rather than at one
instant. Block octaves with cells smaller than two footprints fade out and vanish below one.
"""

from __future__ import annotations

import numba
import numpy as np

from sequences.synthetic.scene import (
    PATTERN_GRID,
    PATTERN_ROAD,
    PATTERN_WINDOWS,
    TEX_BASE,
    TEX_BLOB_AMP,
    TEX_BLOB_SCALE,
    TEX_BLOB_THRESHOLD,
    TEX_BLOCKS_AMP,
    TEX_CELL_U,
    TEX_CELL_V,
    TEX_GAIN,
    TEX_OCTAVES,
    TEX_PARAMS,
    TEX_PATTERN,
    TEX_RATIO,
)

_M32 = 0xFFFFFFFF
_INV32 = 1.0 / 4294967296.0


@numba.njit(inline="always", cache=True, error_model="numpy")
def hash01(ix: int, iy: int, seed: int) -> float:
    """A uniform value in [0, 1) for the integer cell (ix, iy) (lowbias32 finaliser)."""
    h = ((ix * 0x27D4EB2D) ^ (iy * 0x165667B1) ^ seed) & _M32
    h ^= h >> 16
    h = (h * 0x7FEB352D) & _M32
    h ^= h >> 15
    h = (h * 0x846CA68B) & _M32
    h ^= h >> 16
    return h * _INV32


@numba.njit(inline="always", cache=True, error_model="numpy")
def _ramp(x: float) -> float:
    """clamp(x + 0.5, 0, 1): coverage of a pixel whose centre lies x footprints inside an edge."""
    y = x + 0.5
    if y <= 0.0:
        return 0.0
    if y >= 1.0:
        return 1.0
    return y


@numba.njit(inline="always", cache=True, error_model="numpy")
def _cover(d: float, half: float, fp: float) -> float:
    """Fraction of a pixel footprint fp centred at distance d from the centre of an interval ±half."""
    lo = max(d - 0.5 * fp, -half)
    hi = min(d + 0.5 * fp, half)
    if hi <= lo:
        return 0.0
    return (hi - lo) / fp


@numba.njit(inline="always", cache=True, error_model="numpy")
def _filtered_cells(X: float, Y: float, kx: float, ky: float, seed: int) -> float:
    """Piecewise-constant random cells at (X, Y) [cell units], box-filtered by widths (1/kx, 1/ky).

    The filter widths are passed as their inverses (cells per footprint): multiplications are
    several times cheaper than divisions in this innermost loop.
    """
    ax = np.floor(X + 0.5)
    ay = np.floor(Y + 0.5)
    bx = _ramp((X - ax) * kx)
    by = _ramp((Y - ay) * ky)
    ix = np.int64(ax)
    iy = np.int64(ay)
    v = 0.0
    if bx < 1.0:
        if by < 1.0:
            v += (1.0 - bx) * (1.0 - by) * hash01(ix - 1, iy - 1, seed)
        if by > 0.0:
            v += (1.0 - bx) * by * hash01(ix - 1, iy, seed)
    if bx > 0.0:
        if by < 1.0:
            v += bx * (1.0 - by) * hash01(ix, iy - 1, seed)
        if by > 0.0:
            v += bx * by * hash01(ix, iy, seed)
    return v


@numba.njit(inline="always", cache=True, error_model="numpy")
def _smooth_noise(X: float, Y: float, seed: int) -> float:
    """Bilinear value noise with smoothstep weights, in [0, 1]."""
    fx = np.floor(X)
    fy = np.floor(Y)
    ix = np.int64(fx)
    iy = np.int64(fy)
    tx = X - fx
    ty = Y - fy
    tx = tx * tx * (3.0 - 2.0 * tx)
    ty = ty * ty * (3.0 - 2.0 * ty)
    a = hash01(ix, iy, seed)
    b = hash01(ix + 1, iy, seed)
    c = hash01(ix, iy + 1, seed)
    d = hash01(ix + 1, iy + 1, seed)
    return (a + (b - a) * tx) * (1.0 - ty) + (c + (d - c) * tx) * ty


@numba.njit(inline="always", cache=True, error_model="numpy")
def _centred(x: float, period: float) -> float:
    """x wrapped into [-period/2, period/2)."""
    return x - period * np.floor(x / period + 0.5)


@numba.njit(cache=True, error_model="numpy")
def texture_log(
    p: int, s: float, t: float, fp: float, tex: np.ndarray, seeds: np.ndarray, octaves: np.ndarray
) -> float:
    """Log intensity of primitive ``p``'s texture at surface coordinates (s, t) [m], footprint fp [m]."""
    seed = seeds[p]
    value = tex[p, TEX_BASE]
    # block octaves: sums of random rectangles at decreasing scales
    amp = tex[p, TEX_BLOCKS_AMP]
    if amp != 0.0:
        cu = tex[p, TEX_CELL_U]
        cv = tex[p, TEX_CELL_V]
        ratio = tex[p, TEX_RATIO]
        gain = tex[p, TEX_GAIN]
        # reciprocals once per call: the octave loop then needs no division
        inv_fp = 1.0 / fp
        icu = 1.0 / cu
        icv = 1.0 / cv
        inv_ratio = 1.0 / ratio
        for o in range(np.int64(tex[p, TEX_OCTAVES])):
            cmin = min(cu, cv)
            if cmin <= fp:
                break
            weight = min(1.0, cmin * inv_fp - 1.0)
            c = octaves[p, o, 0]
            sn = octaves[p, o, 1]
            X = (c * s + sn * t) * icu + octaves[p, o, 2]
            Y = (c * t - sn * s) * icv + octaves[p, o, 3]
            cell = _filtered_cells(X, Y, cu * inv_fp, cv * inv_fp, seed + 7919 * (o + 1))
            value += weight * amp * (cell - 0.5)
            amp *= gain
            cu *= ratio
            cv *= ratio
            icu *= inv_ratio
            icv *= inv_ratio
    # thresholded value noise: blobs with sharp curved edges
    bamp = tex[p, TEX_BLOB_AMP]
    if bamp != 0.0:
        scale = tex[p, TEX_BLOB_SCALE]
        if scale > 2.0 * fp:
            X = s / scale
            Y = t / scale
            n = 0.65 * _smooth_noise(X, Y, seed + 104729) + 0.35 * _smooth_noise(
                2.13 * X + 17.3, 2.13 * Y - 5.1, seed + 130363
            )
            width = max(0.02, 1.2 * fp / scale)
            value += bamp * _ramp((n - tex[p, TEX_BLOB_THRESHOLD]) / width)
    pattern = np.int64(tex[p, TEX_PATTERN])
    if pattern == PATTERN_WINDOWS:
        q = TEX_PARAMS
        pu = tex[p, q]
        pv = tex[p, q + 1]
        ww = tex[p, q + 2]
        wh = tex[p, q + 3]
        U = s - tex[p, q + 4]
        V = t - tex[p, q + 5]
        i = np.int64(np.floor(U / pu))
        j = np.int64(np.floor(V / pv))
        if 0 <= i < np.int64(tex[p, q + 9]) and 0 <= j < np.int64(tex[p, q + 10]):
            lu = abs(U - (i + 0.5) * pu)
            lv = V - (j + 0.5) * pv
            frame = tex[p, q + 7]
            h = hash01(i, j, seed + 31337)
            if j == 0 and h < tex[p, q + 8]:
                # a door from the ground to 2.2 m
                lv = V - 0.5 * min(2.2, pv - 0.2)
                hh = 0.5 * min(2.2, pv - 0.2)
                glass = -0.4 - 0.8 * h
            else:
                hh = 0.5 * wh
                glass = -tex[p, q + 6] * (0.5 + hash01(i, j, seed + 4242))
                if h > 0.85:
                    glass = 0.5  # a lit or reflecting pane
            inner = _cover(lu, 0.5 * ww, fp) * _cover(lv, hh, fp)
            outer = _cover(lu, 0.5 * ww + frame, fp) * _cover(lv, hh + frame, fp)
            value += 0.35 * (outer - inner) + glass * inner
    elif pattern == PATTERN_ROAD:
        q = TEX_PARAMS
        lw = 0.5 * tex[p, q + 2]
        dash = _cover(_centred(s, tex[p, q + 1]), 0.5 * tex[p, q], fp)
        centre = _cover(t, lw, fp) * dash
        edge = _cover(abs(t) - tex[p, q + 3], lw, fp)
        value += tex[p, q + 4] * max(centre, edge)
    elif pattern == PATTERN_GRID:
        q = TEX_PARAMS
        lw = 0.5 * tex[p, q + 2]
        lu = _cover(_centred(s, tex[p, q]), lw, fp)
        lv = _cover(_centred(t, tex[p, q + 1]), lw, fp)
        value += tex[p, q + 3] * max(lu, lv)
    return value
