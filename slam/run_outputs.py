"""The depth files of a run folder: one ``.npz`` of depth maps and one ``.ply`` point cloud per view.

Layout (times are µs on the sequence clock, depth in metres, NaN = no estimate)::

    keyframes/<index:04d>_<t_us>.npz    the tracking maps (offline / online modes)
        t_us, index, pose_source ("gt" | "tracked"), T_world_rv (4, 4), K (3, 3), size_wh (2,),
        selection (H, W) bool, depth_<map> (H, W) float32 for the map's source (derdnet | argmax | gt)
        and depth_gt, the ground truth at the pixels that have an estimate
    keyframes/<index:04d>_<t_us>.ply    the map's points in the world frame (fields depth, confidence)
    windows/<pose source>/<t_us>.npz    every window of the reprojection depth comparison
        t_us, T_world_rv, K, size_wh, cameras, bad_pix_baseline_m, bad_pix_focal_px, bad_pix_name,
        selection_<filter>, depth_<method>_<filter> (methods mcemvs / derdnet as in report.json,
        filters orig / denser), depth_gt and gt_class (int8, evaluation.gt_classes: 0 smooth,
        1 discontinuity, 2 beyond range, 3 beside an occluder, -1 none), both at the pixels that
        have an estimate, and dsi_depth_range_m (zmin, zmax) of the DSI
    windows/<pose source>/<t_us>.ply    DERD-Net's F_orig points in the world frame (field depth)

Ground truth is kept only where some estimate exists: that is all the depth metrics read, and it
keeps a 640 x 480 window at tens of kB (``np.savez_compressed``) instead of a dense map per file.
``slam-eval run RUN_DIR`` recomputes the report's depth metrics from the window files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from core.atomic import atomic_output
from evaluation.depth_metrics import StereoConstants
from evaluation.gt_classes import NO_GT
from geometry.camera import PinholeCamera
from mapping.depth_map import SemiDenseDepth
from mapping.ply import write_ply
from slam.depth_comparison import FILTERS, WindowMaps
from slam.observer import KeyframeView, NullObserver
from slam.reprojection import REPORT_METHODS

KEYFRAMES = "keyframes"
WINDOWS = "windows"


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)


def _at_estimates(values: np.ndarray, estimates: list[np.ndarray], fill: float) -> np.ndarray:
    """``values`` (H, W) where any estimate exists, ``fill`` elsewhere (same dtype)."""
    has = np.zeros(values.shape, bool)
    for d in estimates:
        has |= np.isfinite(d)
    return np.where(has, values, fill).astype(values.dtype)


def _points_world(depth_m: np.ndarray, camera: PinholeCamera, T_world_rv: np.ndarray) -> np.ndarray:
    blank = np.zeros(camera.shape_hw, np.float32)
    return SemiDenseDepth(depth_m, blank, camera, T_world_rv).points_world()


def _camera_arrays(camera: PinholeCamera, T_world_rv: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "T_world_rv": np.asarray(T_world_rv, np.float64),
        "K": np.asarray(camera.K, np.float64),
        "size_wh": np.asarray(camera.resolution_wh, np.int64),
    }


class KeyframeWriter(NullObserver):
    """Writes every keyframe the loop reports into ``<folder>/keyframes/`` (see the module docstring)."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder) / KEYFRAMES
        self.folder.mkdir(parents=True, exist_ok=True)

    def on_keyframe(self, keyframe: KeyframeView) -> None:
        kf = keyframe
        maps = {name: d for name, d in kf.depth_maps_m.items() if name != "gt"}
        arrays = {
            "t_us": np.int64(kf.t_us),
            "index": np.int64(kf.index),
            "pose_source": np.str_(kf.pose_source),
            **_camera_arrays(kf.camera, kf.T_world_rv),
            "selection": np.asarray(kf.selection, bool),
            **{f"depth_{name}": np.asarray(d, np.float32) for name, d in maps.items()},
        }
        if "gt" in kf.depth_maps_m:
            arrays["depth_gt"] = _at_estimates(
                np.asarray(kf.depth_maps_m["gt"], np.float32), list(maps.values()), np.nan
            )
        stem = f"{kf.index:04d}_{kf.t_us}"
        _save_npz(self.folder / f"{stem}.npz", arrays)
        if maps:
            depth = np.asarray(next(iter(maps.values())), np.float32)
            has = np.isfinite(depth)
            points = _points_world(depth, kf.camera, kf.T_world_rv)
            fields = {"depth": depth[has], "confidence": np.asarray(kf.confidence, np.float32)[has]}
            write_ply(self.folder / f"{stem}.ply", points, fields)


class WindowWriter:
    """Writes the reprojection comparison's windows into ``<folder>/windows/<pose source>/``.

    Args:
        folder: the run folder.
        cameras: the comparison's camera setup (``"stereo"`` or ``"monocular"``).
        bad_pix: the stereo constants the report's bad-pix used (kept for re-evaluation).
    """

    def __init__(self, folder: Path, cameras: str, bad_pix: StereoConstants) -> None:
        self.folder = Path(folder) / WINDOWS
        self.cameras = cameras
        self.bad_pix = bad_pix

    def discard(self, pose_source: str, t_us: int) -> None:
        """Remove a window written before (one the comparison ended up not pooling)."""
        for suffix in (".npz", ".ply"):
            (self.folder / pose_source / f"{int(t_us)}{suffix}").unlink(missing_ok=True)

    def __call__(self, pose_source: str, maps: WindowMaps) -> None:
        out = self.folder / pose_source
        out.mkdir(parents=True, exist_ok=True)
        depth: dict[str, np.ndarray] = {}
        for name, candidates in REPORT_METHODS.items():  # the report's choice: the first one evaluated
            method = next((m for m in candidates if (self.cameras, m, FILTERS[0]) in maps.depth_m), None)
            for f in FILTERS if method is not None else ():
                depth[f"depth_{name}_{f}"] = np.asarray(maps.depth_m[(self.cameras, method, f)], np.float32)
        selection = {f"selection_{f}": np.asarray(maps.selection[(self.cameras, f)], bool) for f in FILTERS}
        arrays = {
            "t_us": np.int64(maps.t_ref_us),
            **_camera_arrays(maps.camera, maps.T_world_rv),
            "cameras": np.str_(self.cameras),
            "bad_pix_baseline_m": np.float64(self.bad_pix.baseline_m),
            "bad_pix_focal_px": np.float64(self.bad_pix.focal_px),
            "bad_pix_name": np.str_(self.bad_pix.name),
            **selection,
            **depth,
            "depth_gt": _at_estimates(np.asarray(maps.gt_m, np.float32), list(depth.values()), np.nan),
            "gt_class": _at_estimates(maps.gt_class, list(depth.values()), NO_GT),
            "dsi_depth_range_m": np.asarray(maps.depth_range_m, np.float64),
        }
        _save_npz(out / f"{maps.t_ref_us}.npz", arrays)
        if "depth_derdnet_orig" in depth:
            d = depth["depth_derdnet_orig"]
            points = _points_world(d, maps.camera, maps.T_world_rv)
            write_ply(out / f"{maps.t_ref_us}.ply", points, {"depth": d[np.isfinite(d)]})
