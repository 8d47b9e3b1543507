"""A numba ray caster for :class:`~sequences.synthetic.scene.Scene`: log intensity and depth per pixel.

Each frame:

1. every primitive is moved into the camera frame and its bounding box is clipped at the near plane
   and projected to a rectangle in normalised image coordinates (x/z, y/z) — exact and conservative,
   because a perspective projection maps the clipped convex box onto the hull of its vertices;
   primitives entirely behind the camera are dropped and the rest are sorted by their nearest depth;
2. the image is cut into 16 x 16 pixel tiles whose normalised bounds are precomputed from the rays
   (:func:`prepare_rays`), and each tile keeps the primitives whose rectangle overlaps it;
3. each pixel walks its tile's list front to back, keeps the nearest hit (z-buffer) and stops when the
   next primitive starts behind it; only the winning hit evaluates its texture and shading.

:func:`render_tiles_into` renders only a list of tiles into existing buffers (the event simulator
re-renders only the tiles whose motion needs a new sample); a pixel's values never depend on which
other tiles are rendered with it.

Rays are the directions of the raw (distorted) sensor pixels, so the images live on the sensor grid
and simulated events come out in raw pixel coordinates, as a real camera's do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from core.errors import InputError
from geometry.camera import CameraModel, PinholeCamera
from geometry.se3 import check_rigid, inverse
from sequences.synthetic.scene import KIND_BOX, KIND_RECT, Scene
from sequences.synthetic.textures import texture_log

TILE = 16
NEAR_M = 0.01
_BIG = 1e30


@dataclass(frozen=True, eq=False)
class PreparedRays:
    """Pixel rays with their per-tile bounds, reusable for every frame of one camera.

    Attributes:
        rays: (H, W, 3) float32 camera-frame ray directions (any positive scale).
        tile_bounds: (TY, TX, 4) float64 ``[xmin, xmax, ymin, ymax]`` of the normalised coordinates
            (x/z, y/z) of each tile's rays; infinite where a ray has z <= 0.
        pixel_angle: angular size of one pixel [rad] near the image centre (sets texture filtering).
    """

    rays: np.ndarray
    tile_bounds: np.ndarray
    pixel_angle: float

    @property
    def shape_hw(self) -> tuple[int, int]:
        return self.rays.shape[0], self.rays.shape[1]


def pixel_rays(camera: CameraModel) -> np.ndarray:
    """Directions (H, W, 3) float32 with z = 1 of every raw sensor pixel centre of ``camera``.

    Each pixel centre is undistorted into normalised coordinates (``undistort_pixels`` with
    P = identity), so rendering along these rays reproduces the lens distortion.
    """
    w, h = camera.resolution_wh
    v, u = np.mgrid[0:h, 0:w]
    uv = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    xy = camera.undistort_pixels(uv, np.eye(3)).reshape(h, w, 2)
    rays = np.empty((h, w, 3), np.float32)
    rays[..., :2] = xy
    rays[..., 2] = 1.0
    return rays


@numba.njit(parallel=True, cache=True, error_model="numpy")
def _tile_bounds(rays: np.ndarray, tile: int) -> np.ndarray:
    h, w = rays.shape[0], rays.shape[1]
    ty, tx = (h + tile - 1) // tile, (w + tile - 1) // tile
    out = np.empty((ty, tx, 4))
    for k in numba.prange(ty * tx):
        j, i = k // tx, k % tx
        x0, x1, y0, y1 = _BIG, -_BIG, _BIG, -_BIG
        behind = False
        for y in range(j * tile, min(h, (j + 1) * tile)):
            for x in range(i * tile, min(w, (i + 1) * tile)):
                dz = np.float64(rays[y, x, 2])
                if dz <= 1e-9:
                    behind = True
                    continue
                a = rays[y, x, 0] / dz
                b = rays[y, x, 1] / dz
                x0, x1, y0, y1 = min(x0, a), max(x1, a), min(y0, b), max(y1, b)
        if behind:
            x0, x1, y0, y1 = -np.inf, np.inf, -np.inf, np.inf
        out[j, i, 0], out[j, i, 1], out[j, i, 2], out[j, i, 3] = x0, x1, y0, y1
    return out


def prepare_rays(rays_cam: np.ndarray) -> PreparedRays:
    """Validate rays (H, W, 3) and precompute their tile bounds (do this once per camera)."""
    rays = np.ascontiguousarray(rays_cam, dtype=np.float32)
    if rays.ndim != 3 or rays.shape[2] != 3 or rays.shape[0] < 1 or rays.shape[1] < 1:
        raise InputError(f"rays_cam must have shape (H, W, 3), got {np.shape(rays_cam)}")
    if not np.all(np.isfinite(rays)) or np.any(np.linalg.norm(rays, axis=2) < 1e-9):
        raise InputError("rays_cam must hold finite, non-zero directions")
    h, w = rays.shape[:2]
    c = rays[h // 2, w // 2].astype(np.float64)
    n = rays[h // 2, min(w - 1, w // 2 + 1)].astype(np.float64) if w > 1 else rays[min(h - 1, h // 2 + 1), 0]
    cosang = float(c @ n / (np.linalg.norm(c) * np.linalg.norm(n)))
    angle = float(np.arccos(np.clip(cosang, -1.0, 1.0))) if (w > 1 or h > 1) else 1e-3
    rays.flags.writeable = False
    return PreparedRays(rays, _tile_bounds(rays, TILE), max(angle, 1e-6))


@numba.njit(cache=True, error_model="numpy")
def _frame_setup(kind, centre, R_world_prim, half, T_cam_world, near):
    """Primitives in the camera frame, their projected bounds and nearest depth; sorted visible list."""
    p_count = kind.shape[0]
    R_cw = T_cam_world[:3, :3]
    t_cw = T_cam_world[:3, 3]
    c_cam = np.empty((p_count, 3))
    R_cam = np.empty((p_count, 3, 3))
    o_loc = np.empty((p_count, 3))
    bounds = np.empty((p_count, 4))
    zmin = np.empty(p_count)
    visible = np.zeros(p_count, np.bool_)
    corners = np.empty((8, 3))
    for p in range(p_count):
        for a in range(3):
            c_cam[p, a] = (
                R_cw[a, 0] * centre[p, 0] + R_cw[a, 1] * centre[p, 1] + R_cw[a, 2] * centre[p, 2] + t_cw[a]
            )
            for b in range(3):
                R_cam[p, a, b] = (
                    R_cw[a, 0] * R_world_prim[p, 0, b]
                    + R_cw[a, 1] * R_world_prim[p, 1, b]
                    + (R_cw[a, 2] * R_world_prim[p, 2, b])
                )
        for b in range(3):
            o_loc[p, b] = -(
                R_cam[p, 0, b] * c_cam[p, 0] + R_cam[p, 1, b] * c_cam[p, 1] + R_cam[p, 2, b] * c_cam[p, 2]
            )
        for i in range(8):
            su = half[p, 0] if i & 1 else -half[p, 0]
            sv = half[p, 1] if i & 2 else -half[p, 1]
            sw = half[p, 2] if i & 4 else -half[p, 2]
            for a in range(3):
                corners[i, a] = c_cam[p, a] + R_cam[p, a, 0] * su + R_cam[p, a, 1] * sv + R_cam[p, a, 2] * sw
        x0, x1, y0, y1 = _BIG, -_BIG, _BIG, -_BIG
        zlo = _BIG
        any_front = False
        for i in range(8):
            z = corners[i, 2]
            zlo = min(zlo, z)
            if z >= near:
                any_front = True
                a = corners[i, 0] / z
                b = corners[i, 1] / z
                x0, x1, y0, y1 = min(x0, a), max(x1, a), min(y0, b), max(y1, b)
        if not any_front:
            continue
        # edges crossing the near plane contribute their crossing point
        for i in range(8):
            for k in range(3):
                j = i ^ (1 << k)
                if j < i:
                    continue
                za, zb = corners[i, 2], corners[j, 2]
                if (za - near) * (zb - near) < 0.0:
                    f = (near - za) / (zb - za)
                    a = (corners[i, 0] + f * (corners[j, 0] - corners[i, 0])) / near
                    b = (corners[i, 1] + f * (corners[j, 1] - corners[i, 1])) / near
                    x0, x1, y0, y1 = min(x0, a), max(x1, a), min(y0, b), max(y1, b)
        visible[p] = True
        zmin[p] = max(near, zlo)
        bounds[p, 0], bounds[p, 1], bounds[p, 2], bounds[p, 3] = x0, x1, y0, y1
    idx = np.flatnonzero(visible)
    order = idx[np.argsort(zmin[idx], kind="mergesort")]
    return c_cam, R_cam, o_loc, bounds, zmin, order


@numba.njit(cache=True, error_model="numpy")
def _tile_lists(tile_bounds, tiles, order, bounds):
    """Per listed tile, the visible primitives (front to back) whose projected rectangle overlaps it."""
    tx = tile_bounds.shape[1]
    n = order.shape[0]
    m = tiles.shape[0]
    lists = np.empty((m, max(n, 1)), np.int32)
    counts = np.zeros(m, np.int64)
    for kk in range(m):
        k = tiles[kk]
        j, i = k // tx, k % tx
        tx0, tx1 = tile_bounds[j, i, 0], tile_bounds[j, i, 1]
        ty0, ty1 = tile_bounds[j, i, 2], tile_bounds[j, i, 3]
        c = 0
        for q in range(n):
            p = order[q]
            if bounds[p, 1] >= tx0 and bounds[p, 0] <= tx1 and bounds[p, 3] >= ty0 and bounds[p, 2] <= ty1:
                lists[kk, c] = p
                c += 1
        counts[kk] = c
    return lists, counts


@numba.njit(inline="always", cache=True, error_model="numpy")
def _local_dir(R_cam, p, dx, dy, dz):
    return (
        R_cam[p, 0, 0] * dx + R_cam[p, 1, 0] * dy + R_cam[p, 2, 0] * dz,
        R_cam[p, 0, 1] * dx + R_cam[p, 1, 1] * dy + R_cam[p, 2, 1] * dz,
        R_cam[p, 0, 2] * dx + R_cam[p, 1, 2] * dy + R_cam[p, 2, 2] * dz,
    )


@numba.njit(inline="always", cache=True, error_model="numpy")
def _intersect(kind, p, o_loc, half, lu, lv, lw, tmin):
    """Ray parameter of the first hit with t > tmin (inf on a miss) and the face code."""
    ou, ov, ow = o_loc[p, 0], o_loc[p, 1], o_loc[p, 2]
    k = kind[p]
    if k == KIND_RECT:
        if lw == 0.0:
            return np.inf, 0
        t = -ow / lw
        if t <= tmin:
            return np.inf, 0
        if abs(ou + t * lu) <= half[p, 0] and abs(ov + t * lv) <= half[p, 1]:
            return t, 4 if lw > 0.0 else 5
        return np.inf, 0
    if k == KIND_BOX:
        tn = -np.inf
        tf = np.inf
        face = 0
        for a in range(3):
            if a == 0:
                o, d = ou, lu
            elif a == 1:
                o, d = ov, lv
            else:
                o, d = ow, lw
            h = half[p, a]
            if d == 0.0:
                if abs(o) > h:
                    return np.inf, 0
                continue
            inv = 1.0 / d
            t1 = (-h - o) * inv
            t2 = (h - o) * inv
            if t1 > t2:
                t1, t2 = t2, t1
            if t1 > tn:
                tn = t1
                face = 2 * a + (1 if d < 0.0 else 0)
            tf = min(tf, t2)
            if tn > tf:
                return np.inf, 0
        if tn <= tmin:
            return np.inf, 0
        return tn, face
    # cylinder about local w
    r = half[p, 0]
    hw = half[p, 2]
    best = np.inf
    face = 0
    a2 = lu * lu + lv * lv
    if a2 > 1e-18:
        b = ou * lu + ov * lv
        c = ou * ou + ov * ov - r * r
        disc = b * b - a2 * c
        if disc >= 0.0:
            t = (-b - np.sqrt(disc)) / a2
            if t > tmin and abs(ow + t * lw) <= hw:
                best = t
                face = 6
    if lw != 0.0 and abs(ow) > hw:
        cap = hw if ow > 0.0 else -hw
        t = (cap - ow) / lw
        if tmin < t < best:
            u = ou + t * lu
            v = ov + t * lv
            if u * u + v * v <= r * r:
                best = t
                face = 5 if ow > 0.0 else 4
    return best, face


@numba.njit(parallel=True, cache=True, error_model="numpy")
def _render_kernel(
    rays,
    tile_bounds,
    tiles,
    lists,
    counts,
    zmin,
    kind,
    o_loc,
    R_cam,
    half,
    tex,
    seeds,
    octaves,
    shade,
    light_local,
    ambient,
    sky_log,
    pixel_angle,
    near,
    with_texture,
    out_log,
    out_depth,
):
    h, w = rays.shape[0], rays.shape[1]
    tx = tile_bounds.shape[1]
    for kk in numba.prange(tiles.shape[0]):
        k = tiles[kk]
        j0 = (k // tx) * TILE
        i0 = (k % tx) * TILE
        n = counts[kk]
        for y in range(j0, min(h, j0 + TILE)):
            for x in range(i0, min(w, i0 + TILE)):
                dx = np.float64(rays[y, x, 0])
                dy = np.float64(rays[y, x, 1])
                dz = np.float64(rays[y, x, 2])
                best_t = np.inf
                best_p = -1
                best_face = 0
                if dz > 1e-9:
                    tmin = near / dz
                    best_z = np.inf
                    for q in range(n):
                        p = lists[kk, q]
                        if zmin[p] >= best_z:
                            break
                        lu, lv, lw = _local_dir(R_cam, p, dx, dy, dz)
                        t, face = _intersect(kind, p, o_loc, half, lu, lv, lw, tmin)
                        if t < best_t:
                            best_t = t
                            best_p = p
                            best_face = face
                            best_z = t * dz
                if best_p < 0:
                    out_depth[y, x] = np.inf
                    out_log[y, x] = sky_log
                    continue
                out_depth[y, x] = best_t * dz
                if not with_texture:
                    continue
                p = best_p
                lu, lv, lw = _local_dir(R_cam, p, dx, dy, dz)
                qu = o_loc[p, 0] + best_t * lu
                qv = o_loc[p, 1] + best_t * lv
                qw = o_loc[p, 2] + best_t * lw
                norm_d = np.sqrt(dx * dx + dy * dy + dz * dz)
                if best_face == 6:  # cylinder side
                    r = half[p, 0]
                    nu = qu / r
                    nv = qv / r
                    s = r * np.arctan2(qv, qu)
                    tt = qw
                    cosi = abs(lu * nu + lv * nv) / norm_d
                    lit = max(0.0, nu * light_local[p, 0] + nv * light_local[p, 1])
                    sh = np.log(ambient + (1.0 - ambient) * lit)
                else:
                    axis = best_face // 2
                    sh = shade[p, best_face]
                    if axis == 0:
                        s, tt, cosi = qv + 53.0 * best_face, qw, abs(lu) / norm_d
                    elif axis == 1:
                        s, tt, cosi = qu + 53.0 * best_face, qw, abs(lv) / norm_d
                    else:
                        off = 0.0 if kind[p] == KIND_RECT else 53.0 * best_face
                        s, tt, cosi = qu + off, qv, abs(lw) / norm_d
                fp = max(1e-6, best_t * norm_d * pixel_angle / max(cosi, 0.2))
                out_log[y, x] = texture_log(p, s, tt, fp, tex, seeds, octaves) + sh


def _as_prepared(rays_cam) -> PreparedRays:
    return rays_cam if isinstance(rays_cam, PreparedRays) else prepare_rays(rays_cam)


def _check_frame(scene: Scene, T_world_cam: np.ndarray) -> np.ndarray:
    if not isinstance(scene, Scene):
        raise InputError(f"scene must be a Scene, got {type(scene).__name__}")
    T_cam_world = inverse(check_rigid(T_world_cam, name="T_world_cam"))
    if T_cam_world.shape != (4, 4):
        raise InputError(f"T_world_cam must be a single (4, 4) pose, got {np.shape(T_world_cam)}")
    return T_cam_world


def all_tiles(prepared: PreparedRays) -> np.ndarray:
    """Indices ``row * tiles_x + col`` of every tile of ``prepared`` (int64), in raster order."""
    ty, tx = prepared.tile_bounds.shape[:2]
    return np.arange(ty * tx, dtype=np.int64)


def render_tiles_into(
    scene: Scene,
    prepared: PreparedRays,
    T_cam_world: np.ndarray,
    tiles: np.ndarray,
    log_out: np.ndarray,
    depth_out: np.ndarray,
    with_texture: bool = True,
) -> None:
    """Render only the pixels of ``tiles`` (int64 tile indices) into ``log_out`` / ``depth_out`` (H, W).

    The internal fast path of :func:`render` (no input checks; ``T_cam_world`` is the inverse pose):
    the event simulator re-renders only the tiles whose image motion needs a new sample. A pixel's
    values do not depend on which other tiles are rendered with it.
    """
    _c, R_cam, o_loc, bounds, zmin, order = _frame_setup(
        scene.kind, scene.centre, scene.R_world_prim, scene.half, T_cam_world, NEAR_M
    )
    # the parallel loop hands each thread one contiguous share of the list: deal the tiles out
    # alternately so that each share mixes cheap (sky) and costly (near, finely textured) tiles
    tiles = np.concatenate([tiles[0::2], tiles[1::2]])
    lists, counts = _tile_lists(prepared.tile_bounds, tiles, order, bounds)
    _render_kernel(
        prepared.rays,
        prepared.tile_bounds,
        tiles,
        lists,
        counts,
        zmin,
        scene.kind,
        o_loc,
        R_cam,
        scene.half,
        scene.texture,
        scene.seed,
        scene.octaves,
        scene.shade,
        scene.light_local,
        float(scene.ambient),
        float(scene.sky_log),
        float(prepared.pixel_angle),
        NEAR_M,
        with_texture,
        log_out,
        depth_out,
    )


def _frame(scene: Scene, prepared: PreparedRays, T_world_cam: np.ndarray, with_texture: bool):
    T_cam_world = _check_frame(scene, T_world_cam)
    h, w = prepared.shape_hw
    log_i = np.empty((h, w), np.float32)
    depth = np.empty((h, w), np.float32)
    render_tiles_into(scene, prepared, T_cam_world, all_tiles(prepared), log_i, depth, with_texture)
    return log_i, depth


def render(
    scene: Scene, rays_cam: np.ndarray | PreparedRays, T_world_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Render log intensity and depth of every ray.

    Args:
        scene: the scene.
        rays_cam: (H, W, 3) camera-frame directions (unit or z = 1) of the pixels, e.g.
            :func:`pixel_rays`, or a :class:`PreparedRays` from :func:`prepare_rays` (faster when
            rendering many frames of one camera).
        T_world_cam: (4, 4) camera pose.

    Returns:
        ``log_intensity`` (H, W) float32 (``scene.sky_log`` where nothing is hit) and ``depth_z``
        (H, W) float32, the depth Z along the optical axis of the nearest hit [m], ``inf`` where
        nothing is hit within the scene. Hits closer than 1 cm are ignored.
    """
    return _frame(scene, _as_prepared(rays_cam), T_world_cam, True)


def render_depth(scene: Scene, rays_cam: np.ndarray | PreparedRays, T_world_cam: np.ndarray) -> np.ndarray:
    """Depth Z (H, W) float32 of the nearest hit along each ray, ``inf`` on a miss (no texturing)."""
    return _frame(scene, _as_prepared(rays_cam), T_world_cam, False)[1]


def render_depth_pinhole(
    scene: Scene, camera: PinholeCamera, T_world_cam: np.ndarray, rays: PreparedRays | None = None
) -> np.ndarray:
    """Ground-truth depth Z (H, W) float32 [m] in an undistorted pinhole view; NaN where nothing is hit.

    NaN (not inf) marks missing ground truth, as the evaluation expects. Pass ``rays`` (from
    ``prepare_rays(camera.pixel_rays())``) to reuse them over many frames.
    """
    if not isinstance(camera, PinholeCamera):
        raise InputError(f"camera must be a PinholeCamera, got {type(camera).__name__}")
    if rays is None:
        rays = prepare_rays(camera.pixel_rays())
    elif rays.shape_hw != camera.shape_hw:
        raise InputError(
            f"rays have shape {rays.shape_hw} but the camera's image is {camera.shape_hw} (H, W)"
        )
    depth = render_depth(scene, rays, T_world_cam)
    depth[~np.isfinite(depth)] = np.nan
    return depth
