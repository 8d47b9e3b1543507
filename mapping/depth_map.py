"""Semi-dense depth maps of a reference view and the point clouds made from them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from core.errors import InputError
from geometry.camera import PinholeCamera
from geometry.se3 import transform_points


@dataclass(frozen=True, eq=False)
class SemiDenseDepth:
    """Depth at a subset of the pixels of a reference view.

    Attributes:
        depth_m: (H, W) float32 depth along the optical axis [m]; NaN where no depth was estimated.
        confidence: (H, W) float32 ray-density maximum (the selection's input), or per-pixel weights.
        camera: the virtual pinhole of the reference view.
        T_world_rv: (4, 4) pose of the reference view.
    """

    depth_m: np.ndarray
    confidence: np.ndarray
    camera: PinholeCamera
    T_world_rv: np.ndarray

    def __post_init__(self) -> None:
        if self.depth_m.shape != self.camera.shape_hw or self.confidence.shape != self.camera.shape_hw:
            raise InputError(
                f"depth {self.depth_m.shape} and confidence {self.confidence.shape} must match the "
                f"camera's (H, W) = {self.camera.shape_hw}"
            )

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: pixels with a depth."""
        return np.isfinite(self.depth_m)

    @property
    def num_points(self) -> int:
        return int(np.count_nonzero(self.mask))

    def points_rv(self) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) [m] in the reference-view frame and their pixels (N, 2) as (u, v)."""
        v, u = np.nonzero(self.mask)
        uv = np.stack([u, v], axis=1).astype(np.float64)
        return self.camera.backproject(uv, self.depth_m[v, u]), uv

    def points_world(self) -> np.ndarray:
        """Points (N, 3) [m] in the world frame."""
        return transform_points(self.T_world_rv, self.points_rv()[0])


def radius_outlier_mask(points: np.ndarray, radius_m: float = 0.05, min_neighbors: int = 3) -> np.ndarray:
    """Keep points with at least ``min_neighbors`` OTHER points within ``radius_m`` (PCL semantics).

    Args:
        points: (N, 3) [m].

    Returns:
        (N,) bool mask of the points to keep.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return np.zeros(0, bool)
    counts = cKDTree(points).query_ball_point(points, r=radius_m, return_length=True)
    return counts - 1 >= min_neighbors


def point_cloud(
    depth: SemiDenseDepth, *, frame: str = "world", radius_m: float = 0.05, min_neighbors: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """The depth map as a point cloud with MC-EMVS' radius outlier removal.

    Args:
        depth: the semi-dense depth map.
        frame: ``"world"`` or ``"rv"`` (the reference view).
        radius_m, min_neighbors: keep points with at least min_neighbors others within radius_m
            (0 neighbours disables the filter).

    Returns:
        points (N, 3) [m] in the requested frame and their pixels (N, 2) as (u, v).
    """
    if frame not in ("world", "rv"):
        raise InputError(f"point cloud frame must be 'world' or 'rv', got {frame!r}")
    points, uv = depth.points_rv()
    if min_neighbors > 0:
        keep = radius_outlier_mask(points, radius_m, min_neighbors)  # rigid motion keeps distances
        points, uv = points[keep], uv[keep]
    if frame == "world":
        points = transform_points(depth.T_world_rv, points)
    return points, uv
