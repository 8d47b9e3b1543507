"""A scene of textured planar patches with exact geometry, and the events its points trigger.

This is the small analytic scene behind ``slam-dsi --demo`` and the DSI accuracy tests: points are
scattered on planar patches (fronto-parallel or slanted), and a point triggers an event whenever its
projection moves into a new pixel, so events only appear where the image moves, as with an edge.
Ground truth depth in any pinhole view is the exact ray-patch intersection. (The photometric event
simulator of the synthetic sequences lives next to this module; this one needs no rendering.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import InputError
from events import EventArray
from geometry.camera import CameraModel, PinholeCamera
from geometry.se3 import check_rigid, inverse, transform_points
from geometry.so3 import exp_so3
from geometry.trajectory import Trajectory


@dataclass(frozen=True, eq=False)
class PlanarPatch:
    """A rectangle in the world: ``centre + s * axis_u + t * axis_v`` for |s| <= half_u, |t| <= half_v.

    Attributes:
        centre: (3,) [m] world position.
        axis_u, axis_v: (3,) orthonormal in-plane directions.
        half_u, half_v: half extents [m].
    """

    centre: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    half_u: float
    half_v: float

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.axis_u, self.axis_v)
        return n / np.linalg.norm(n)

    @classmethod
    def facing_camera(
        cls,
        depth_m: float,
        size_m: tuple[float, float],
        offset_xy_m: tuple[float, float] = (0.0, 0.0),
        tilt_deg: float = 0.0,
    ) -> PlanarPatch:
        """A patch in front of a camera at the origin looking along +z, tilted about the y axis."""
        R = exp_so3(np.array([0.0, np.deg2rad(tilt_deg), 0.0]))
        return cls(
            centre=np.array([offset_xy_m[0], offset_xy_m[1], depth_m], dtype=np.float64),
            axis_u=R @ np.array([1.0, 0.0, 0.0]),
            axis_v=R @ np.array([0.0, 1.0, 0.0]),
            half_u=size_m[0] / 2,
            half_v=size_m[1] / 2,
        )

    def sample_points(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) points uniformly on the patch."""
        s = rng.uniform(-self.half_u, self.half_u, n)
        t = rng.uniform(-self.half_v, self.half_v, n)
        return self.centre + s[:, None] * self.axis_u + t[:, None] * self.axis_v

    def ray_depth(self, rays_cam: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
        """Depth Z [m] where camera rays (..., 3) with z = 1 hit the patch; NaN on a miss."""
        T_cam_world = inverse(T_world_cam)
        c = T_cam_world[:3, :3] @ self.centre + T_cam_world[:3, 3]
        n = T_cam_world[:3, :3] @ self.normal
        u = T_cam_world[:3, :3] @ self.axis_u
        v = T_cam_world[:3, :3] @ self.axis_v
        denom = rays_cam @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (c @ n) / denom
        hit = rays_cam * z[..., None] - c
        inside = (np.abs(hit @ u) <= self.half_u) & (np.abs(hit @ v) <= self.half_v) & (z > 0)
        return np.where(inside, z, np.nan)


def render_depth(patches: list[PlanarPatch], camera: PinholeCamera, T_world_cam: np.ndarray) -> np.ndarray:
    """(H, W) float64 depth [m] of the nearest patch at every pixel centre; NaN where none is seen."""
    rays = camera.pixel_rays()
    depth = np.full(camera.shape_hw, np.nan)
    for patch in patches:
        depth = np.fmin(depth, patch.ray_depth(rays, T_world_cam))
    return depth


def simulate_point_events(
    points_world: np.ndarray,
    camera: CameraModel,
    trajectory: Trajectory,
    t_samples_us: np.ndarray,
    rng: np.random.Generator,
) -> EventArray:
    """Events of points crossing pixel boundaries while the camera moves.

    A point emits one event, stamped at the later sample, at its nearest raw (distorted) pixel each
    time its projection passes a pixel centre between consecutive time samples. Choose samples dense
    enough that points move at most about one pixel between them. Occlusion is ignored.

    Args:
        points_world: (M, 3) [m].
        camera: the sensor camera (with distortion) that sees the points.
        trajectory: T_world_cam of this camera, covering the samples.
        t_samples_us: (S,) increasing int64 sample times.
        rng: polarity source.
    """
    t_samples_us = np.asarray(t_samples_us, dtype=np.int64)
    if t_samples_us.ndim != 1 or len(t_samples_us) < 2 or np.any(np.diff(t_samples_us) <= 0):
        raise InputError("t_samples_us must be at least two strictly increasing timestamps")
    w, h = camera.resolution_wh
    poses = trajectory.interpolate(t_samples_us)
    previous_cell = None
    chunks_t, chunks_x, chunks_y = [], [], []
    for t, T_world_cam in zip(t_samples_us, poses, strict=True):
        uv = camera.project(transform_points(inverse(check_rigid(T_world_cam)), points_world))
        # A point passes a pixel centre when floor(uv) changes; it is then nearest to that centre.
        cell = np.floor(uv)
        pixel = np.floor(uv + 0.5)
        inside = np.all(np.isfinite(pixel), axis=1) & (pixel[:, 0] >= 0) & (pixel[:, 0] < w)
        inside &= (pixel[:, 1] >= 0) & (pixel[:, 1] < h)
        cell = np.where(inside[:, None], cell, -1)
        if previous_cell is not None:
            moved = inside & np.any(cell != previous_cell, axis=1)
            chunks_t.append(np.full(np.count_nonzero(moved), t, np.int64))
            chunks_x.append(pixel[moved, 0].astype(np.uint16))
            chunks_y.append(pixel[moved, 1].astype(np.uint16))
        previous_cell = cell
    t_us = np.concatenate(chunks_t)
    polarity = rng.choice(np.array([-1, 1], np.int8), size=len(t_us))
    return EventArray(t_us, np.concatenate(chunks_x), np.concatenate(chunks_y), polarity, (w, h))


@dataclass(frozen=True, eq=False)
class StereoPointSequence:
    """A stereo event sequence of a point scene with exact geometry.

    Attributes:
        camera_left, camera_right: sensor cameras.
        T_left_right: (4, 4) pose of the right camera in the left camera frame.
        trajectory_left: T_world_left over the sequence.
        events_left, events_right: the events of each camera.
        patches: the scene.
    """

    camera_left: CameraModel
    camera_right: CameraModel
    T_left_right: np.ndarray
    trajectory_left: Trajectory
    events_left: EventArray
    events_right: EventArray
    patches: list[PlanarPatch]

    @property
    def trajectory_right(self) -> Trajectory:
        return self.trajectory_left.right_multiply(self.T_left_right)


def two_plane_sequence(seed: int = 0, points_per_patch: int = 4000) -> StereoPointSequence:
    """One second of a stereo rig (240x180, radtan, 0.25 m baseline) sweeping 1 m sideways past a
    fronto-parallel patch at 3 m and a patch at 5 m tilted by 35°, with a gentle rotation."""
    rng = np.random.default_rng(seed)
    K = np.array([[200.0, 0.0, 121.3], [0.0, 199.5, 88.7], [0.0, 0.0, 1.0]])
    camera = CameraModel(K, [-0.05, 0.01, 0.0005, -0.0003], "radtan", (240, 180))
    patches = [
        PlanarPatch.facing_camera(3.0, (1.6, 2.0), (-0.9, 0.0)),
        PlanarPatch.facing_camera(5.0, (4.0, 4.0), (1.6, 0.0), tilt_deg=35.0),
    ]
    points = np.concatenate([p.sample_points(points_per_patch, rng) for p in patches])
    knots_us = np.linspace(0, 1_000_000, 11).astype(np.int64)
    s = knots_us / 1e6
    rotations = exp_so3(np.stack([np.zeros_like(s), 0.02 * s, 0.01 * s], axis=1))
    translations = np.stack([s - 0.5, 0.05 * np.sin(3.0 * s), np.zeros_like(s)], axis=1)
    poses = np.tile(np.eye(4), (len(s), 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = rotations, translations
    trajectory = Trajectory(knots_us, poses)
    T_left_right = np.eye(4)
    T_left_right[0, 3] = 0.25
    samples_us = np.arange(0, 1_000_001, 1000, dtype=np.int64)
    left = simulate_point_events(points, camera, trajectory, samples_us, rng)
    right = simulate_point_events(points, camera, trajectory.right_multiply(T_left_right), samples_us, rng)
    return StereoPointSequence(camera, camera, T_left_right, trajectory, left, right, patches)
