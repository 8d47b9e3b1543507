"""Keyframes and the local map the tracker aligns to.

A :class:`Keyframe` is a semi-dense depth map of a reference view (``T_world_rv``). The
:class:`LocalMap` keeps the last ``max_keyframes`` of them and exposes their union as world points
with weights (the depth confidence normalised per keyframe to [0, 1]), each keyframe's cloud filtered
by MC-EMVS' radius outlier removal and optionally grown by a few pixels (``grow_px``). ES-PTAM
replaces the map by the newest keyframe (``max_keyframes = 1``); a few keyframes give a wider map when
the camera turns.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.errors import ConfigError, InputError
from geometry.camera import PinholeCamera
from geometry.se3 import check_rigid, inverse, transform_points
from mapping.depth_from_dsi import morphological_filter
from mapping.depth_map import SemiDenseDepth, radius_outlier_mask


@dataclass(frozen=True, eq=False)
class Keyframe:
    """A depth map at a reference view.

    Attributes:
        t_us: time of the reference view [µs].
        depth: the semi-dense depth (its ``T_world_rv`` and ``camera`` are the keyframe's).
    """

    t_us: int
    depth: SemiDenseDepth

    def __post_init__(self) -> None:
        check_rigid(self.depth.T_world_rv, "keyframe T_world_rv")

    @property
    def T_world_rv(self) -> np.ndarray:
        return self.depth.T_world_rv

    @property
    def camera(self) -> PinholeCamera:
        return self.depth.camera


@dataclass(frozen=True)
class _Cloud:
    t_us: int
    points: np.ndarray  # (N, 3) world [m]
    weights: np.ndarray  # (N,) in [0, 1]
    T_world_rv: np.ndarray


class LocalMap:
    """World points of the most recent keyframes.

    Args:
        max_keyframes: keyframes kept; adding one more drops the oldest.
        radius_m, min_neighbors: radius outlier removal per keyframe (0 neighbours disables it).
        min_weight: points whose normalised confidence is below this are dropped.
        grow_px: after the outlier removal, grow each depth map by this many pixels (passes of the
            4-neighbour morphological filter, MC-EMVS' "MF": a new pixel takes its nearest neighbour's
            depth). DSI depth maps are 1-px-wide edge lines, thinner than the edges of a full-resolution
            event image, whose width is the motion over a frame; against such thin templates an aligned
            frame costs about as much as an empty event image, so the tracker reports it LOST.
    """

    def __init__(
        self,
        max_keyframes: int = 1,
        radius_m: float = 0.3,
        min_neighbors: int = 3,
        min_weight: float = 0.0,
        grow_px: int = 0,
    ):
        if max_keyframes < 1:
            raise ConfigError(f"max_keyframes must be >= 1, got {max_keyframes}")
        if radius_m <= 0 or min_neighbors < 0:
            raise ConfigError("radius_m must be > 0 and min_neighbors >= 0")
        if grow_px < 0:
            raise ConfigError(f"grow_px must be >= 0, got {grow_px}")
        self.max_keyframes = max_keyframes
        self.radius_m = radius_m
        self.min_neighbors = min_neighbors
        self.min_weight = min_weight
        self.grow_px = grow_px
        self._clouds: list[_Cloud] = []
        self.version = 0  # bumped on every change, so users can tell when to re-render

    def __len__(self) -> int:
        return len(self._clouds)

    @property
    def keyframe_times_us(self) -> list[int]:
        return [c.t_us for c in self._clouds]

    def add_keyframe(self, keyframe: Keyframe) -> int:
        """Add a keyframe (dropping the oldest beyond ``max_keyframes``); returns its number of points."""
        depth = keyframe.depth
        points_rv, uv = depth.points_rv()
        conf = depth.confidence[uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(np.float64)
        conf = np.where(np.isfinite(conf), conf, 0.0)
        top = conf.max() if conf.size else 0.0
        weights = conf / top if top > 0 else np.ones_like(conf)
        keep = weights >= self.min_weight
        if self.min_neighbors > 0 and len(points_rv):
            keep &= radius_outlier_mask(points_rv, self.radius_m, self.min_neighbors)
        if self.grow_px > 0 and keep.any():
            # grow the filtered map (growing first would give outliers neighbours of their own)
            u, v = uv[keep, 0].astype(int), uv[keep, 1].astype(int)
            d = np.full(depth.depth_m.shape, np.nan, np.float32)
            d[v, u] = depth.depth_m[v, u]
            grown = SemiDenseDepth(d, depth.confidence, depth.camera, depth.T_world_rv)
            for _ in range(self.grow_px):
                grown = morphological_filter(grown)
            points_rv, uv = grown.points_rv()
            conf = depth.confidence[uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(np.float64)
            conf = np.where(np.isfinite(conf), conf, 0.0)
            weights = conf / top if top > 0 else np.ones_like(conf)
            keep = np.ones(len(points_rv), bool)
        points = transform_points(keyframe.T_world_rv, points_rv[keep])
        self._clouds.append(_Cloud(int(keyframe.t_us), points, weights[keep], keyframe.T_world_rv.copy()))
        self._clouds.sort(key=lambda c: c.t_us)
        del self._clouds[: max(0, len(self._clouds) - self.max_keyframes)]
        self.version += 1
        return len(points)

    def drop_before(self, t_us: int) -> int:
        """Remove keyframes older than ``t_us``; returns how many were removed."""
        n = len(self._clouds)
        self._clouds = [c for c in self._clouds if c.t_us >= t_us]
        if len(self._clouds) != n:
            self.version += 1
        return n - len(self._clouds)

    def clear(self) -> None:
        self._clouds = []
        self.version += 1

    @property
    def points(self) -> np.ndarray:
        """(N, 3) world points [m] of all kept keyframes."""
        if not self._clouds:
            return np.empty((0, 3))
        return np.concatenate([c.points for c in self._clouds])

    @property
    def weights(self) -> np.ndarray:
        """(N,) weights in [0, 1] of :attr:`points`."""
        if not self._clouds:
            return np.empty(0)
        return np.concatenate([c.weights for c in self._clouds])

    def visibility(self, T_world_cam: np.ndarray, camera: PinholeCamera) -> float:
        """Fraction of map points in front of the camera whose projection falls inside the image
        (ES-PTAM's map-expansion *visibility*; 0 for an empty map)."""
        uv, front = self._project(T_world_cam, camera)
        if not front.any():
            return 0.0
        return float(np.mean(_inside(uv[front], camera)))

    def coverage(self, T_world_cam: np.ndarray, camera: PinholeCamera, radius_px: int = 7) -> float:
        """Fraction of image pixels within ``radius_px`` of a projected map point (ES-PTAM's *coverage*)."""
        uv, front = self._project(T_world_cam, camera)
        h, w = camera.shape_hw
        occ = np.zeros((h, w), np.uint8)
        uv = uv[front]
        uv = np.rint(uv[_inside(uv, camera)]).astype(int)
        occ[uv[:, 1], uv[:, 0]] = 1
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))
        return float(np.mean(cv2.dilate(occ, disc) > 0))

    def _project(self, T_world_cam: np.ndarray, camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise InputError(f"T_world_cam must be a finite (4, 4) pose, got shape {T.shape}")
        p = transform_points(inverse(T), self.points)
        front = p[:, 2] > 1e-6
        uv = np.full((len(p), 2), np.nan)
        uv[front] = camera.project(p[front])
        return uv, front


def _inside(uv: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    return (
        (uv[:, 0] >= -0.5)
        & (uv[:, 0] < camera.width - 0.5)
        & (uv[:, 1] >= -0.5)
        & (uv[:, 1] < camera.height - 0.5)
    )
