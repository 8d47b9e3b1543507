"""Voxel-wise fusion of DSIs from several cameras in the same reference view (MC-EMVS).

Fusion works on the raw vote counts; the cameras are not normalised against each other first, as in
MC-EMVS. The default is the harmonic mean ``2uv / (u + v + 0.1)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numba
import numpy as np

from core.errors import InputError

FusionMethod = Literal["min", "harmonic", "geometric", "arithmetic", "rms", "max"]

HARMONIC_EPS = np.float32(0.1)


# Method codes of the voxel-wise kernel: one cached kernel for all (a closure per method cannot be
# cached by numba, and compiling one cost 0.5 s at the start of every run).
_METHODS = {"min": 0, "max": 1, "harmonic": 2, "geometric": 3, "arithmetic": 4, "rms": 5}


@numba.njit(parallel=True, nogil=True, cache=True)
def _fuse_kernel(u: np.ndarray, v: np.ndarray, method: int, out: np.ndarray) -> None:
    """out[i] = fusion ``method`` of u[i] and v[i] over two equally shaped flat float32 volumes."""
    half = np.float32(0.5)
    for i in numba.prange(u.shape[0]):
        a, b = u[i], v[i]
        if method == 0:
            out[i] = min(a, b)
        elif method == 1:
            out[i] = max(a, b)
        elif method == 2:
            out[i] = np.float32(2.0) * a * b / (a + b + HARMONIC_EPS)
        elif method == 3:
            out[i] = np.sqrt(a * b)
        elif method == 4:
            out[i] = half * (a + b)
        else:
            out[i] = np.sqrt(half * (a * a + b * b))


def _flat(a: np.ndarray, name: str, shape: tuple[int, ...]) -> np.ndarray:
    if a.dtype != np.float32 or a.shape != shape:
        raise InputError(f"DSI {name} must be float32 of shape {shape}, got {a.dtype} {a.shape}")
    return np.ascontiguousarray(a).reshape(-1)


def _output(out: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    if out is None:
        return np.empty(shape, np.float32)
    if out.dtype != np.float32 or out.shape != shape or not out.flags.c_contiguous:
        raise InputError(
            f"fusion out= must be C-contiguous float32 of shape {shape}, got {out.dtype} {out.shape}"
        )
    return out


def fuse_two(
    u: np.ndarray, v: np.ndarray, method: FusionMethod = "harmonic", out: np.ndarray | None = None
) -> np.ndarray:
    """Fuse two (D, H, W) float32 volumes voxel by voxel.

    Methods: ``min``; ``harmonic`` 2uv/(u+v+0.1) (default); ``geometric`` sqrt(uv); ``arithmetic``
    (u+v)/2; ``rms`` sqrt((u²+v²)/2); ``max``.

    ``out`` (optional) receives the result and may be ``u`` or ``v`` itself: writing over an input
    spares allocating and first touching a volume as large as a DSI (at 640x480x100 in a busy
    process, 0.04 s per fusion instead of 0.11 s).
    """
    if method not in _METHODS:
        raise InputError(f"fusion method must be one of {sorted(_METHODS)}, got {method!r}")
    shape = u.shape
    flat_u, flat_v = _flat(u, "u", shape), _flat(v, "v", shape)
    out = _output(out, shape)
    _fuse_kernel(flat_u, flat_v, _METHODS[method], out.reshape(-1))
    return out


@numba.njit(parallel=True, nogil=True, cache=True)
def _harmonic_next(fused: np.ndarray, w: np.ndarray, n: int, out: np.ndarray) -> None:
    # MC-EMVS harmonicMeanTwoGrids(g, n): a = h / (n - 1), then n a w / (a + w + eps).
    for i in numba.prange(fused.shape[0]):
        a = fused[i] / np.float32(n - 1)
        out[i] = np.float32(n) * a * w[i] / (a + w[i] + HARMONIC_EPS)


def fuse(
    volumes: Sequence[np.ndarray], method: FusionMethod = "harmonic", out: np.ndarray | None = None
) -> np.ndarray:
    """Fuse the DSIs of 1, 2 or 3 cameras.

    With three cameras the harmonic mean is MC-EMVS' recursive form (``n a w / (a + w + 0.1)`` with
    ``a = h / (n - 1)``), ≈ 3 / (1/u + 1/v + 1/w); min and max apply pairwise. MC-EMVS silently skips
    the third camera for the other means; here they raise instead. ``out``: as in :func:`fuse_two`
    (it may be the first or second of ``volumes``).
    """
    if not 1 <= len(volumes) <= 3:
        raise InputError(f"fusion takes the DSIs of 1 to 3 cameras, got {len(volumes)}")
    shape = volumes[0].shape
    if len(volumes) == 1:
        single = _flat(volumes[0], "u", shape).reshape(shape)
        if out is None:
            return single.copy()
        out = _output(out, shape)
        if out is not volumes[0]:
            out[...] = single
        return out
    if len(volumes) == 3 and method not in ("min", "max", "harmonic"):
        raise InputError(f"three-camera fusion supports min, max and harmonic, not {method!r}")
    if len(volumes) == 3 and out is volumes[2]:
        raise InputError("fusion out= may be the first or second volume, not the third (read last)")
    fused = fuse_two(volumes[0], volumes[1], method, out=out)
    if len(volumes) == 3:
        if method in ("min", "max"):
            fused = fuse_two(fused, volumes[2], method, out=fused)
        else:
            w = _flat(volumes[2], "w", shape)
            _harmonic_next(fused.reshape(-1), w, 3, fused.reshape(-1))
    return fused
