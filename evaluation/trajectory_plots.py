"""Report figures of a trajectory evaluation: the top view and the errors over time (PNG, headless)."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # reports are written without a display
import matplotlib.pyplot as plt
import numpy as np

from evaluation.trajectory_metrics import TrajectoryErrors
from geometry.trajectory import Trajectory


def _ground_plane_axes(positions: np.ndarray) -> tuple[int, int]:
    """The two world axes with the largest spread (the ground plane for cars and drones alike)."""
    spread = positions.max(axis=0) - positions.min(axis=0)
    a, b = np.sort(np.argsort(spread)[-2:])
    return int(a), int(b)


def plot_top_view(
    ground_truth: Trajectory, errors: TrajectoryErrors, path: str | os.PathLike, title: str = ""
) -> Path:
    """Ground truth and the aligned estimate seen from above, the start marked."""
    gt = ground_truth.positions
    est = errors.aligned_estimate.positions
    a, b = _ground_plane_axes(gt)
    names = "xyz"
    fig, ax = plt.subplots(figsize=(6.4, 5.4), dpi=110)
    ax.plot(gt[:, a], gt[:, b], color="0.35", lw=2.0, label="ground truth")
    ax.plot(est[:, a], est[:, b], color="tab:red", lw=1.2, label=f"estimate ({errors.alignment} aligned)")
    ax.plot(gt[0, a], gt[0, b], "o", color="0.2", ms=6, label="start")
    ax.set_xlabel(f"{names[a]} [m]")
    ax.set_ylabel(f"{names[b]} [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or f"ATE RMSE {errors.ate_m.rmse:.3f} m, ARE RMSE {errors.are_deg.rmse:.2f}°")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_errors_over_time(errors: TrajectoryErrors, path: str | os.PathLike) -> Path:
    """Translation [m] and rotation [deg] error of each evaluated pose against time [s]."""
    t_s = (errors.t_us - errors.t_us[0]) / 1e6
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.0, 4.8), dpi=110, sharex=True)
    top.plot(t_s, errors.ate_per_pose_m, color="tab:blue", lw=1.0)
    top.axhline(errors.ate_m.rmse, color="tab:blue", ls="--", lw=0.8, label=f"RMSE {errors.ate_m.rmse:.3f} m")
    top.set_ylabel("translation error [m]")
    bottom.plot(t_s, errors.are_per_pose_deg, color="tab:orange", lw=1.0)
    bottom.axhline(
        errors.are_deg.rmse, color="tab:orange", ls="--", lw=0.8, label=f"RMSE {errors.are_deg.rmse:.2f}°"
    )
    bottom.set_ylabel("rotation error [deg]")
    bottom.set_xlabel("time since the first evaluated pose [s]")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
        ax.set_ylim(bottom=0)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
