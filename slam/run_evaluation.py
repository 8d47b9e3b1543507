"""Re-evaluate a finished ``slam-run`` folder from its own files (``slam-eval run RUN_DIR``).

ATE / ARE come from ``trajectories/`` (optionally with another alignment); the depth metrics of a
reprojection run are pooled again from ``windows/<pose source>/*.npz`` exactly as the run pooled
them, so an unchanged run reproduces its ``report.json`` and a changed metric definition or alignment
can be applied to old runs without rebuilding a single DSI.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from core.errors import InputError
from evaluation.depth_metrics import DepthMetrics, StereoConstants, compute_depth_metrics
from evaluation.gt_classes import NO_GT, class_errors
from evaluation.paired_errors import PairedError, paired_error, pool_paired_errors
from evaluation.trajectory_metrics import TrajectoryErrors, trajectory_errors
from geometry.trajectory import Trajectory
from sequences.tum import read_tum
from slam.depth_comparison import FILTERS
from slam.reprojection import REPORT_METHODS, PoseSourceDepth
from slam.run_folder import require_complete_run
from slam.run_outputs import WINDOWS
from slam.run_report import build_report, tracking_report


def window_depth(folder: Path) -> PoseSourceDepth:
    """Depth metrics per pose source, method and filter pooled over ``folder/<source>/*.npz``."""
    sources = sorted(p for p in Path(folder).iterdir() if p.is_dir()) if Path(folder).is_dir() else []
    if not sources:
        raise InputError(f"{folder} holds no window files; only reprojection runs write them")
    metrics: dict[str, dict[str, dict[str, DepthMetrics]]] = {}
    by_class: dict[str, dict[str, dict[str, dict]]] = {}
    paired: dict[str, dict[str, PairedError]] = {}
    for source_dir in sources:
        files = sorted(source_dir.glob("*.npz"), key=lambda p: int(p.stem))
        # (method, filter) -> per window (estimates, GT, GT class or None in files that predate classes)
        pooled: dict[tuple[str, str], list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]] = {}
        pairs: dict[str, list[PairedError]] = {}  # filter -> per window DERD-Net against MC-EMVS
        constants, depth_range = None, None
        for path in files:
            with np.load(path) as w:
                if constants is None:
                    constants = StereoConstants(
                        float(w["bad_pix_baseline_m"]), float(w["bad_pix_focal_px"]), str(w["bad_pix_name"])
                    )
                gt = w["depth_gt"]
                classes = w["gt_class"] if "gt_class" in w else None
                if "dsi_depth_range_m" in w:
                    depth_range = tuple(float(v) for v in w["dsi_depth_range_m"])
                for method in REPORT_METHODS:
                    for f in FILTERS:
                        key = f"depth_{method}_{f}"
                        if key not in w:
                            continue
                        d = w[key]
                        has = np.isfinite(d)
                        part = (d[has], gt[has], None if classes is None else classes[has])
                        pooled.setdefault((method, f), []).append(part)
                for f in FILTERS:
                    if f"depth_derdnet_{f}" in w and f"depth_mcemvs_{f}" in w:
                        pair = paired_error(w[f"depth_derdnet_{f}"], w[f"depth_mcemvs_{f}"], gt)
                        pairs.setdefault(f, []).append(pair)
        if constants is None:
            raise InputError(f"{source_dir} holds no window files")
        by_method: dict[str, dict[str, DepthMetrics]] = {}
        for (method, f), parts in pooled.items():
            est_all, gt_all = (np.concatenate([p[i] for p in parts]) for i in range(2))
            by_method.setdefault(method, {})[f] = compute_depth_metrics(
                est_all, gt_all, constants, int(est_all.size)
            )
            if depth_range is not None and all(p[2] is not None for p in parts):
                classes_all = np.concatenate([p[2] for p in parts])
                with_gt = classes_all != NO_GT
                by_class.setdefault(source_dir.name, {}).setdefault(method, {})[f] = class_errors(
                    est_all[with_gt], gt_all[with_gt], classes_all[with_gt], depth_range
                )
        metrics[source_dir.name] = by_method
        if pairs:
            paired[source_dir.name] = {f: pool_paired_errors(parts) for f, parts in pairs.items()}
    return PoseSourceDepth({}, metrics, by_class, paired)


def _estimate(run_dir: Path) -> Trajectory:
    for name in ("estimate.tum", "map_poses.tum"):
        if (run_dir / "trajectories" / name).is_file():
            return read_tum(run_dir / "trajectories" / name)
    raise InputError(f"{run_dir}/trajectories holds neither estimate.tum nor map_poses.tum")


def reevaluate_run(run_dir: Path, alignment: str | None = None) -> tuple[dict, TrajectoryErrors, Trajectory]:
    """The run's report recomputed from its files (timings left out), its errors and the GT.

    Args:
        run_dir: a complete ``slam-run`` folder.
        alignment: ``"se3"``, ``"sim3"`` or ``"none"``; None = the run's own.
    """
    run_dir = require_complete_run(run_dir)
    original = json.loads((run_dir / "report.json").read_text())
    gt = read_tum(run_dir / "trajectories" / "gt.tum")
    estimate = _estimate(run_dir)
    alignment = alignment or original["tracking"]["alignment"]
    name, mode, cameras = original["sequence"], original["mode"], original["cameras"]
    if mode in ("offline", "online"):
        errors = trajectory_errors(estimate, gt, alignment=alignment)
        unaligned = trajectory_errors(estimate, gt, alignment="none")
        return tracking_report(name, mode, cameras, original["map_source"], errors, unaligned), errors, gt
    window_us = tuple(original["tracking"]["window_us"])
    errors = trajectory_errors(estimate, gt, alignment=alignment, window_us=window_us)
    unaligned = trajectory_errors(estimate, gt, alignment="none", window_us=window_us)
    report = build_report(name, mode, cameras, window_depth(run_dir / WINDOWS), errors, unaligned, {})
    report["tracking"]["window_us"] = list(window_us)
    if "figures" in original:
        report["figures"] = original["figures"]
    return report, errors, gt
