"""What the SLAM loop reports while it runs, for visualisation and logging.

The loop calls these hooks and never imports a viewer: with no observer (or :class:`NullObserver`)
it runs unchanged. Every hook receives plain data (arrays, the toolkit's own types), times as int64
µs on the sequence clock, poses as ``T_world_cam`` (4, 4) float64 in the ground truth's world frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from geometry.camera import CameraModel, PinholeCamera
from geometry.trajectory import Trajectory
from mapping import SemiDenseDepth
from mapping.dsi import Dsi
from sequences.sequence import Sequence
from tracking.tracker import TrackResult


@dataclass(frozen=True, eq=False)
class KeyframeView:
    """Everything the loop knows about one keyframe (one DSI window).

    Attributes:
        index: keyframe number (0, 1, ...).
        t_us: time of the reference view.
        T_world_rv: (4, 4) pose of the reference view.
        camera: the DSI's virtual pinhole.
        depths_m: plane depths (D,) [m], plane 0 the farthest.
        dsi: (D, H, W) float32 fused ray densities.
        confidence: (H, W) float32 max over depth.
        selection: (H, W) bool pixels that received a depth.
        depth_maps_m: named (H, W) float32 depth maps [m], NaN = none (e.g. ``derdnet``, ``mcemvs``,
            ``gt``).
        pose_source: ``"gt"`` or ``"tracked"`` (which poses built the DSI).
    """

    index: int
    t_us: int
    T_world_rv: np.ndarray
    camera: PinholeCamera
    depths_m: np.ndarray
    dsi: np.ndarray
    confidence: np.ndarray
    selection: np.ndarray
    depth_maps_m: dict[str, np.ndarray]
    pose_source: str = "gt"


@dataclass(frozen=True, eq=False)
class PoseUpdate:
    """One tracker output.

    Attributes:
        t_us: time of the pose.
        T_world_cam: (4, 4) estimated pose of the tracked (left) camera.
        status: ``"ok"``, ``"lost"``, ...
        diagnostics: scalars such as ``cost``, ``iterations``, ``inliers``, ``ate_so_far_m``.
        event_image: optional (H, W) float32 event image the tracker aligned.
        residual_image: optional (H, W) float32 residuals at the final pose.
    """

    t_us: int
    T_world_cam: np.ndarray
    status: str
    diagnostics: dict[str, float] = field(default_factory=dict)
    event_image: np.ndarray | None = None
    residual_image: np.ndarray | None = None


def keyframe_view(
    index: int,
    t_us: int,
    dsi: Dsi,
    depth: SemiDenseDepth,
    sequence: Sequence,
    map_source: str,
    pose_source: str,
) -> KeyframeView:
    """What observers are told about a keyframe: its DSI, selection and depth next to the GT."""
    maps = {map_source: depth.depth_m}
    if sequence.depth_gt is not None:
        found = sequence.depth_gt.nearest(t_us, sequence.dsi_windows.step_us // 2)
        if found is not None:
            maps["gt"] = found[1]
    grid = dsi.grid
    return KeyframeView(
        index=index,
        t_us=t_us,
        T_world_rv=grid.T_world_rv,
        camera=grid.camera,
        depths_m=grid.planes.depths_m,
        dsi=dsi.votes,
        confidence=depth.confidence,
        selection=np.isfinite(depth.depth_m),
        depth_maps_m=maps,
        pose_source=pose_source,
    )


def pose_update(r: TrackResult) -> PoseUpdate:
    """A tracker result as observers see it."""
    diagnostics = {"cost": r.cost, "iterations": r.iterations, "inliers": r.inliers}
    return PoseUpdate(
        r.t_us, r.T_world_cam, r.status.name.lower(), {k: float(v) for k, v in diagnostics.items()}
    )


class SlamObserver(Protocol):
    """Hooks of the loop; implement any subset by subclassing :class:`NullObserver`."""

    def on_start(
        self,
        name: str,
        cameras: dict[str, CameraModel],
        T_left_cam: dict[str, np.ndarray],
        gt: Trajectory | None,
    ) -> None: ...

    def on_events(self, camera: str, t_us: int, T_world_cam: np.ndarray, event_image: np.ndarray) -> None: ...

    def on_keyframe(self, keyframe: KeyframeView) -> None: ...

    def on_local_map(self, t_us: int, points_world: np.ndarray, weights: np.ndarray) -> None: ...

    def on_pose(self, update: PoseUpdate) -> None: ...

    def on_finish(self, estimate: Trajectory | None, report: dict) -> None: ...


class NullObserver:
    """Does nothing; the default observer, and a base class for partial ones."""

    def on_start(self, name, cameras, T_left_cam, gt) -> None:
        pass

    def on_events(self, camera, t_us, T_world_cam, event_image) -> None:
        pass

    def on_keyframe(self, keyframe) -> None:
        pass

    def on_local_map(self, t_us, points_world, weights) -> None:
        pass

    def on_pose(self, update) -> None:
        pass

    def on_finish(self, estimate, report) -> None:
        pass


class ObserverGroup(NullObserver):
    """Passes every hook to each of ``observers`` in order (e.g. the run folder writer and a viewer)."""

    def __init__(self, *observers: SlamObserver) -> None:
        self.observers = observers

    def on_start(self, name, cameras, T_left_cam, gt) -> None:
        for o in self.observers:
            o.on_start(name, cameras, T_left_cam, gt)

    def on_events(self, camera, t_us, T_world_cam, event_image) -> None:
        for o in self.observers:
            o.on_events(camera, t_us, T_world_cam, event_image)

    def on_keyframe(self, keyframe) -> None:
        for o in self.observers:
            o.on_keyframe(keyframe)

    def on_local_map(self, t_us, points_world, weights) -> None:
        for o in self.observers:
            o.on_local_map(t_us, points_world, weights)

    def on_pose(self, update) -> None:
        for o in self.observers:
            o.on_pose(update)

    def on_finish(self, estimate, report) -> None:
        for o in self.observers:
            o.on_finish(estimate, report)
