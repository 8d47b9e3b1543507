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
    for source_dir in sources:
        files = sorted(source_dir.glob("*.npz"), key=lambda p: int(p.stem))
        estimates: dict[tuple[str, str], list[np.ndarray]] = {}
        truths: dict[tuple[str, str], list[np.ndarray]] = {}
        constants = None
        for path in files:
            with np.load(path) as w:
                if constants is None:
                    constants = StereoConstants(
                        float(w["bad_pix_baseline_m"]), float(w["bad_pix_focal_px"]), str(w["bad_pix_name"])
                    )
                gt = w["depth_gt"]
                for method in REPORT_METHODS:
                    for f in FILTERS:
                        key = f"depth_{method}_{f}"
                        if key not in w:
                            continue
                        d = w[key]
                        has = np.isfinite(d)
                        estimates.setdefault((method, f), []).append(d[has])
                        truths.setdefault((method, f), []).append(gt[has])
        if constants is None:
            raise InputError(f"{source_dir} holds no window files")
        by_method: dict[str, dict[str, DepthMetrics]] = {}
        for (method, f), est in estimates.items():
            est_all = np.concatenate(est)
            by_method.setdefault(method, {})[f] = compute_depth_metrics(
                est_all, np.concatenate(truths[(method, f)]), constants, int(est_all.size)
            )
        metrics[source_dir.name] = by_method
    return PoseSourceDepth({}, metrics)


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
