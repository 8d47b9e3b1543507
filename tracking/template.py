"""The reference template: the local map rendered into a reference view, with IC-LK keypoints.

For a reference pose ``T_world_ref`` and a pinhole ``camera``:

* every map point in front of the camera (z > z_min) is projected; the occupancy ``O`` gets its
  bilinear votes clamped at 1 (exactly like the event image; EVO: 1 at the rounded pixel), and a
  z-buffer at the rounded pixel keeps the nearest depth;
* ``M = norm(G_σ * O)`` (``tracking.event_image.blur_normalised``); each keypoint takes the depth of
  its nearest z-buffer pixel in Euclidean distance (EVO uses the blurred mean ``G_σ * (O Z) / G_σ * O``,
  which mixes foreground and background depths around occlusion edges and biases the pose under
  parallax). Only keypoints are looked up, by a ring search: a keypoint lies within the blur radius of
  an occupied pixel, so the search is short, where a distance transform of the whole canvas cost
  more than the rest of a render;
* keypoints are pixels with ``M >= min_template``, a non-zero gradient and at least 2σ + 1 px from the
  canvas border (where the zero-padded blur fakes edges); each gets its 3D point
  ``P_q = D(q) K^-1 [x, y, 1]`` and its inverse-compositional Jacobian (1 x 6, ``xi = (rho, phi)``)

  ``J_q = ∇M(q)ᵀ · [[fx/z, 0, -fx X/z²], [0, fy/z, -fy Y/z²]] · [I₃ | -[P_q]×]``,

  the derivative of ``M(π(exp(xi^) P_q))`` at xi = 0. ``∇M`` is the true derivative (central
  differences), not EVO's 8x Sobel, so steps need no hidden damping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from geometry.camera import PinholeCamera
from geometry.se3 import inverse, transform_points
from tracking.event_image import blur_normalised, splat_one


@dataclass(frozen=True, eq=False)
class Template:
    """A rendered template at one blur σ and its keypoints.

    Attributes:
        sigma_px: blur σ [px of the reference camera].
        M: (H, W) float32 template in [0, 1].
        points: (K, 3) float64 keypoint 3D points in the reference frame [m].
        values: (K,) float64 template values M(q).
        jacobians: (K, 6) float64 ∂M(π(exp(xi) P_q))/∂xi at 0 [1/m for rho, 1/rad for phi].
        pixels: (K, 2) float64 keypoint pixels (u, v).
    """

    sigma_px: float
    M: np.ndarray
    points: np.ndarray
    values: np.ndarray
    jacobians: np.ndarray
    pixels: np.ndarray

    @property
    def num_keypoints(self) -> int:
        return len(self.values)

    def hessian(self) -> np.ndarray:
        """(6, 6) unweighted Gauss-Newton matrix Σ J_qᵀ J_q."""
        return self.jacobians.T @ self.jacobians


@numba.njit(nogil=True, cache=True)
def _render(points, fx, fy, cx, cy, z_min, bilinear, occ, zbuf) -> int:
    """Project points (N, 3); z-buffer the nearest depth at the rounded pixel; occupancy as bilinear
    votes (unclamped) or 1 at the rounded pixel. Returns the number of points on a rounded pixel."""
    h, w = occ.shape
    n_inside = 0
    for i in range(points.shape[0]):
        z = points[i, 2]
        if not z > z_min:
            continue
        uf = fx * points[i, 0] / z + cx
        vf = fy * points[i, 1] / z + cy
        if bilinear:
            splat_one(np.float32(uf), np.float32(vf), occ)
        u, v = np.rint(uf), np.rint(vf)
        if not (u >= 0 and u < w and v >= 0 and v < h):
            continue
        ui, vi = int(u), int(v)
        n_inside += 1
        zf = np.float32(z)
        if zbuf[vi, ui] == 0.0 or zf < zbuf[vi, ui]:  # depths are > z_min >= 0: 0 is "empty"
            zbuf[vi, ui] = zf
        if not bilinear:
            occ[vi, ui] = 1.0
    return n_inside


def render_occupancy(
    points_ref: np.ndarray, camera: PinholeCamera, z_min_m: float = 0.1, bilinear: bool = True
) -> tuple[np.ndarray, np.ndarray, int]:
    """Occupancy (H, W) float32 in [0, 1] and nearest depth (H, W) float32 [m] (0 where no point rounds to).

    Args:
        points_ref: (N, 3) map points in the reference frame [m].
        camera: the reference pinhole.
        z_min_m: points with z <= z_min_m are dropped (EVO has no such test, a bug).
        bilinear: occupancy from bilinear votes clamped at 1, exactly like the event image (sub-pixel
            accurate, so the cost is smooth in the reference pose); False: EVO's binary occupancy of
            the rounded pixels. The depth z-buffer always uses the rounded pixels.

    Returns:
        occupancy, depth and the number of map points that landed in the image.
    """
    h, w = camera.shape_hw
    occ = np.zeros((h, w), np.float32)
    zbuf = np.zeros((h, w), np.float32)
    if len(points_ref) == 0:
        return occ, zbuf, 0
    p = np.ascontiguousarray(points_ref, np.float64)
    n = _render(p, camera.fx, camera.fy, camera.cx, camera.cy, float(max(z_min_m, 0.0)), bilinear, occ, zbuf)
    np.minimum(occ, np.float32(1.0), out=occ)
    return occ, zbuf, n


@numba.njit(nogil=True, cache=True)
def _nearest_depths(zbuffer, u, v, max_radius, out):
    h, w = zbuffer.shape
    for i in range(u.shape[0]):
        best_d2 = np.inf
        best = np.nan
        for r in range(max_radius + 1):
            if best_d2 <= r * r:  # every pixel of ring r and beyond is at least r away
                break
            for dy in range(-r, r + 1):
                y = v[i] + dy
                if y < 0 or y >= h:
                    continue
                # on the ring: all of the top and bottom rows, only the two ends of the others
                step = 1 if (dy == -r or dy == r) else max(2 * r, 1)
                for dx in range(-r, r + 1, step):
                    x = u[i] + dx
                    if x < 0 or x >= w or zbuffer[y, x] <= 0.0:
                        continue
                    d2 = dx * dx + dy * dy
                    if d2 < best_d2:
                        best_d2 = d2
                        best = zbuffer[y, x]
        out[i] = best


def nearest_depth(zbuffer: np.ndarray, u: np.ndarray, v: np.ndarray, max_radius_px: int) -> np.ndarray:
    """(K,) float64 depth of the z-buffer pixel (> 0) nearest to each pixel (u, v) (K,) int [px], NaN
    where none lies within ``max_radius_px`` (Chebyshev); of equally near ones the first found (rings of
    growing Chebyshev radius, each in raster order).
    """
    out = np.empty(len(u))
    if len(u):
        _nearest_depths(
            np.ascontiguousarray(zbuffer, np.float32),
            np.ascontiguousarray(u, np.int64),
            np.ascontiguousarray(v, np.int64),
            int(max_radius_px),
            out,
        )
    return out


@numba.njit(nogil=True, cache=True)
def _candidates(M, min_template, border, u, v, grad):
    """Pixels at least ``border`` px inside with M >= min_template and a non-zero central-difference
    gradient, in raster order, written to u, v, grad (K, 2); returns K."""
    h, w = M.shape
    k = 0
    for y in range(border, h - border):
        for x in range(border, w - border):
            if not M[y, x] >= min_template or M[y, x] <= 0.0:
                continue
            gx = 0.5 * (np.float64(M[y, x + 1]) - np.float64(M[y, x - 1]))
            gy = 0.5 * (np.float64(M[y + 1, x]) - np.float64(M[y - 1, x]))
            if gx == 0.0 and gy == 0.0:
                continue
            u[k] = x
            v[k] = y
            grad[k, 0] = gx
            grad[k, 1] = gy
            k += 1
    return k


@numba.njit(nogil=True, cache=True, inline="always")
def _jacobian_row(X, Y, Z, gx_px, gy_px, fx, fy, out) -> None:
    """The IC Jacobian (6,) of one keypoint at P = (X, Y, Z) with template gradient (gx, gy) [1/px]."""
    iz = 1.0 / Z
    gx = gx_px * fx
    gy = gy_px * fy
    # a = ∇M · dπ/dP
    a0 = gx * iz
    a1 = gy * iz
    a2 = -(gx * X + gy * Y) * iz * iz
    out[0], out[1], out[2] = a0, a1, a2
    # a · (-[P]×) = (P × a)ᵀ... written out: -[P]× φ = φ × P, so a·(φ × P) = φ·(P × a)
    out[3] = Y * a2 - Z * a1
    out[4] = Z * a0 - X * a2
    out[5] = X * a1 - Y * a0


@numba.njit(nogil=True, cache=True)
def _jacobians(points, grad, fx, fy, out) -> None:
    for i in range(points.shape[0]):
        _jacobian_row(points[i, 0], points[i, 1], points[i, 2], grad[i, 0], grad[i, 1], fx, fy, out[i])


def keypoint_jacobians(points: np.ndarray, grad: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """IC Jacobians (K, 6) of keypoints with 3D points (K, 3) [m] and template gradients (K, 2) [1/px]."""
    J = np.empty((len(points), 6))
    _jacobians(np.ascontiguousarray(points, np.float64), np.ascontiguousarray(grad, np.float64),
               camera.fx, camera.fy, J)  # fmt: skip
    return J


@numba.njit(nogil=True, cache=True)
def _keypoint_rows(u, v, depth, grad, M, fx, fy, cx, cy, pixels, points, values, jacobians) -> int:
    """Keypoints with a finite depth, packed: pixels, 3D points (Z = depth along the pixel ray), template
    values and IC Jacobians (as ``camera.backproject`` and :func:`keypoint_jacobians`). Returns the count."""
    k = 0
    for i in range(u.shape[0]):
        z = np.float64(depth[i])
        if not np.isfinite(z):
            continue
        uf, vf = np.float64(u[i]), np.float64(v[i])
        X = (uf - cx) / fx * z
        Y = (vf - cy) / fy * z
        pixels[k, 0], pixels[k, 1] = uf, vf
        points[k, 0], points[k, 1], points[k, 2] = X, Y, z
        values[k] = M[v[i], u[i]]
        _jacobian_row(X, Y, z, grad[i, 0], grad[i, 1], fx, fy, jacobians[k])
        k += 1
    return k


def build_template(
    points_ref: np.ndarray,
    camera: PinholeCamera,
    sigma_px: float,
    *,
    min_template: float = 0.01,
    max_keypoints: int | None = None,
    z_min_m: float = 0.1,
    seed: int = 0,
    occupancy: tuple[np.ndarray, np.ndarray] | None = None,
) -> Template:
    """Render the template of map points ``points_ref`` (N, 3) [m, reference frame] at blur ``sigma_px``.

    Args:
        camera: the reference pinhole.
        min_template: keypoints need ``M >= min_template`` (EVO: 0.01).
        max_keypoints: keep at most this many keypoints (a fixed-seed random subset); None keeps all.
        occupancy: a precomputed ``(occupancy, depth)`` from :func:`render_occupancy` (reused across σ).
    """
    occ, zbuf = occupancy if occupancy is not None else render_occupancy(points_ref, camera, z_min_m)[:2]
    M = blur_normalised(occ, sigma_px)
    # The blur pads with zeros: map edges cut by the canvas border would look like edges there.
    border = int(np.ceil(2.0 * sigma_px)) + 1
    h, w = M.shape
    n_max = max(h - 2 * border, 0) * max(w - 2 * border, 0)
    u, v, grad = np.empty(n_max, np.int64), np.empty(n_max, np.int64), np.empty((n_max, 2))
    k = _candidates(M, np.float32(min_template), border, u, v, grad)
    u, v, grad = u[:k], v[:k], grad[:k]
    if max_keypoints is not None and k > max_keypoints:
        pick = np.sort(np.random.default_rng(seed).choice(k, max_keypoints, replace=False))
        u, v, grad = u[pick], v[pick], grad[pick]
    # M > 0 needs an occupied pixel within the blur radius, and an occupied (bilinear) pixel lies
    # within 1 px of a z-buffer pixel; the nearest one is then within √2 of that radius.
    radius = int(np.ceil(np.sqrt(2.0) * (np.ceil(3.0 * sigma_px) + 1))) + 1
    depth = nearest_depth(zbuf, u, v, radius)
    n = len(u)
    pixels, points, values, J = np.empty((n, 2)), np.empty((n, 3)), np.empty(n), np.empty((n, 6))
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    k = _keypoint_rows(u, v, depth, grad, M, fx, fy, cx, cy, pixels, points, values, J)
    return Template(float(sigma_px), M, points[:k], values[:k], J[:k], pixels[:k])


def points_in_reference(points_world: np.ndarray, T_world_ref: np.ndarray) -> np.ndarray:
    """Map points (N, 3) [m] moved from the world into the reference frame."""
    return transform_points(inverse(T_world_ref), np.asarray(points_world, np.float64))
