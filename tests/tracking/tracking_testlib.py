"""A small analytic edge scene for tracker unit tests (no simulator): random 3D line segments 3-12 m in
front of a 160x120 pinhole; "events" are the projections of dense segment samples, rounded to raw
pixels, with an identity undistortion table."""

import numpy as np

from events import EventArray
from geometry.camera import PinholeCamera, UndistortionTable
from geometry.se3 import inverse, transform_points

CAMERA = PinholeCamera(140.0, 140.0, 79.5, 59.5, (160, 120))


def identity_table(camera: PinholeCamera) -> UndistortionTable:
    v, u = np.mgrid[0 : camera.height, 0 : camera.width].astype(np.float32)
    return UndistortionTable(np.stack([u, v], axis=-1), camera.K)


def segment_points(rng, n_segments=60, step_m=0.01, depth=(3.0, 12.0)):
    pts = []
    for _ in range(n_segments):
        z = rng.uniform(*depth)
        c = np.array([rng.uniform(-0.6, 0.6) * z, rng.uniform(-0.45, 0.45) * z, z])
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        length = rng.uniform(0.5, 2.0)
        s = np.arange(-length / 2, length / 2, step_m)
        pts.append(c + s[:, None] * d)
    return np.concatenate(pts)


def events_at(points_world, T_world_cam, camera=CAMERA, t0_us=0, duration_us=10_000, noise=0, rng=None):
    """Raw-pixel events of map points seen from T_world_cam (each point one event), time-sorted."""
    p = transform_points(inverse(T_world_cam), points_world)
    p = p[p[:, 2] > 0.1]
    uv = np.rint(camera.project(p))
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    uv = uv[ok]
    if noise:
        uv = np.concatenate(
            [uv, np.stack([rng.integers(0, camera.width, noise), rng.integers(0, camera.height, noise)], 1)]
        )
    n = len(uv)
    order = (rng or np.random.default_rng(0)).permutation(n)
    uv = uv[order]
    t = t0_us + np.sort(np.linspace(0, duration_us - 1, n).astype(np.int64))
    return EventArray(
        t, uv[:, 0].astype(np.uint16), uv[:, 1].astype(np.uint16), np.ones(n, np.int8), camera.resolution_wh
    )
