"""Absolute trajectory (ATE) and rotation (ARE) errors, with the conventions of ES-PTAM's published numbers.

ES-PTAM evaluates with rpg_trajectory_evaluation: estimate and ground truth are associated greedily,
closest pair first, when their stamps differ by less than 20 ms; the pairs are cropped to the
evaluation window by their ground-truth stamp; the estimate is aligned to the ground truth with
Umeyama over all pairs (SE(3) for stereo, Sim(3) for monocular, or not at all); then

* ATE_i = ||p_gt,i - (s R p_est,i + t)|| [m],
* ARE_i = angle(R R_est,i R_gt,i^T) [deg],

and the reported figures are RMSEs. The alignment and the per-pose errors use evo
(``evo.core.geometry.umeyama_alignment``, ``evo.core.metrics.APE``); the association and the window
crop are done here because evo's own (nearest stamp within 10 ms, no crop) do not reproduce the
published numbers.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from evo.core import geometry as evo_geometry
from evo.core import metrics as evo_metrics
from evo.core.trajectory import PoseTrajectory3D

from core.errors import InputError
from geometry.quaternion import pose_to_tum
from geometry.trajectory import Trajectory, format_time_range_s

Alignment = Literal["se3", "sim3", "none"]
RPG_MAX_DIFF_US = 20_000  # rpg_trajectory_evaluation's association tolerance
# Below this alignment_conditioning a position-only alignment leaves the roll about the path loose
POORLY_CONDITIONED = 0.02


@dataclass(frozen=True)
class ErrorStats:
    """Statistics of per-pose errors (metres for ATE, degrees for ARE)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    num_samples: int

    @classmethod
    def of(cls, errors: np.ndarray) -> ErrorStats:
        e = np.asarray(errors, np.float64)
        return cls(
            rmse=float(np.sqrt(np.mean(e**2))),
            mean=float(e.mean()),
            median=float(np.median(e)),
            std=float(e.std()),
            min=float(e.min()),
            max=float(e.max()),
            num_samples=int(e.size),
        )


@dataclass(frozen=True, eq=False)
class TrajectoryErrors:
    """ATE and ARE of an estimate against ground truth.

    Attributes:
        ate_m: translation error statistics [m].
        are_deg: rotation error statistics [deg].
        alignment: the alignment used.
        scale: the Sim(3) scale (1 for se3 / none).
        T_gt_est: (4, 4) the similarity applied to the estimate (rotation scaled by ``scale``).
        t_us: (M,) ground-truth stamps of the evaluated pairs.
        ate_per_pose_m, are_per_pose_deg: (M,) errors of each pair.
        aligned_estimate: the estimate's matched poses after alignment, at the paired ground-truth
            stamps (for plots).
        alignment_conditioning: sigma_2 / sigma_1 of the centred ground-truth positions of the pairs.
            Near 0 they lie on a line, and a position-only alignment (se3 / sim3) leaves the rotation
            about that line free: ARE then says little (compare the unaligned errors).
    """

    ate_m: ErrorStats
    are_deg: ErrorStats
    alignment: Alignment
    scale: float
    T_gt_est: np.ndarray
    t_us: np.ndarray
    ate_per_pose_m: np.ndarray
    are_per_pose_deg: np.ndarray
    aligned_estimate: Trajectory
    alignment_conditioning: float = float("nan")

    @property
    def poorly_conditioned(self) -> bool:
        """A position-only alignment on a nearly straight path (rotation about it unconstrained)."""
        return self.alignment != "none" and not self.alignment_conditioning >= POORLY_CONDITIONED

    def to_dict(self) -> dict:
        """The figures for reports (``ate_rmse_m``, ``are_rmse_deg``, statistics, alignment)."""
        return {
            "ate_rmse_m": self.ate_m.rmse,
            "are_rmse_deg": self.are_deg.rmse,
            "alignment": self.alignment,
            "scale": self.scale,
            "num_pairs": int(self.t_us.size),
            "ate_m": asdict(self.ate_m),
            "are_deg": asdict(self.are_deg),
            "T_gt_est": self.T_gt_est.tolist(),
            "alignment_conditioning": self.alignment_conditioning,
        }


def associate(
    est_t_us: np.ndarray, gt_t_us: np.ndarray, max_diff_us: int = RPG_MAX_DIFF_US
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy closest-first one-to-one association of two increasing stamp arrays.

    All pairs with ``|t_est - t_gt| < max_diff_us`` are ranked by their difference (ties by the
    estimate's, then the ground truth's index) and taken in that order when neither stamp is used yet.

    Returns:
        (K,) indices into the estimate and (K,) into the ground truth, ordered by ground-truth stamp.
    """
    est = np.asarray(est_t_us, np.int64)
    gt = np.asarray(gt_t_us, np.int64)
    lo = np.searchsorted(gt, est - max_diff_us, side="right")
    hi = np.searchsorted(gt, est + max_diff_us, side="left")
    counts = hi - lo
    i_est = np.repeat(np.arange(est.size), counts)
    i_gt = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi, strict=True)]) if est.size else i_est
    i_gt = i_gt.astype(np.int64)
    dt = np.abs(est[i_est] - gt[i_gt])
    order = np.lexsort((i_gt, i_est, dt))
    used_est = np.zeros(est.size, bool)
    used_gt = np.zeros(gt.size, bool)
    keep_est, keep_gt = [], []
    for k in order:
        a, b = i_est[k], i_gt[k]
        if not used_est[a] and not used_gt[b]:
            used_est[a] = used_gt[b] = True
            keep_est.append(a)
            keep_gt.append(b)
    keep_est, keep_gt = np.asarray(keep_est, np.int64), np.asarray(keep_gt, np.int64)
    by_gt = np.argsort(keep_gt, kind="stable")
    return keep_est[by_gt], keep_gt[by_gt]


def read_evaluation_window(path: str | os.PathLike) -> tuple[int, int]:
    """An ES-PTAM ``start_end_time.yaml`` (``start_time_sec``, ``end_time_sec``) as µs."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
        return round(float(data["start_time_sec"]) * 1e6), round(float(data["end_time_sec"]) * 1e6)
    except FileNotFoundError:
        raise InputError(f"evaluation window file {path} not found") from None
    except (KeyError, TypeError, ValueError, yaml.YAMLError) as exc:
        raise InputError(f"{path}: expected 'start_time_sec' and 'end_time_sec' in seconds ({exc})") from None


def _evo_trajectory(traj: Trajectory) -> PoseTrajectory3D:
    tum = pose_to_tum(traj.T_world_body)  # tx ty tz qx qy qz qw
    return PoseTrajectory3D(
        positions_xyz=tum[:, :3], orientations_quat_wxyz=tum[:, [6, 3, 4, 5]], timestamps=traj.t_us / 1e6
    )


def trajectory_errors(
    estimate: Trajectory,
    ground_truth: Trajectory,
    *,
    alignment: Alignment = "se3",
    max_diff_us: int = RPG_MAX_DIFF_US,
    window_us: tuple[int, int] | None = None,
) -> TrajectoryErrors:
    """ATE and ARE of ``estimate`` against ``ground_truth`` (both ``T_world_cam`` of the same camera).

    Args:
        estimate, ground_truth: the trajectories (their world frames may differ; see alignment).
        alignment: ``"se3"`` (stereo), ``"sim3"`` (monocular: scale is unobservable) or ``"none"``.
        max_diff_us: association tolerance (exclusive).
        window_us: keep only pairs whose ground-truth stamp is in [start, end].
    """
    if alignment not in ("se3", "sim3", "none"):
        raise InputError(f"alignment must be 'se3', 'sim3' or 'none', got {alignment!r}")
    i_est, i_gt = associate(estimate.t_us, ground_truth.t_us, max_diff_us)
    if window_us is not None:
        t_gt = ground_truth.t_us[i_gt]
        inside = (t_gt >= window_us[0]) & (t_gt <= window_us[1])
        i_est, i_gt = i_est[inside], i_gt[inside]
    if i_est.size < 3:
        window = "" if window_us is None else f" inside {format_time_range_s(*window_us)}"
        raise InputError(
            f"only {i_est.size} estimate/ground-truth pairs within {max_diff_us / 1e3:g} ms{window}: the "
            f"estimate covers {estimate.time_range_s}, the ground truth {ground_truth.time_range_s}; "
            "check that both use the same clock"
        )
    # Pairs are ordered by ground-truth stamp; both sides carry that stamp from here on (greedy
    # matching can, rarely, cross two pairs, which would make the estimate's stamps non-increasing).
    gt = Trajectory(ground_truth.t_us[i_gt], ground_truth.T_world_body[i_gt])
    est = Trajectory(gt.t_us, estimate.T_world_body[i_est])
    T = np.eye(4)
    scale = 1.0
    if alignment != "none":
        try:
            R, t, scale = evo_geometry.umeyama_alignment(
                est.positions.T, gt.positions.T, with_scale=alignment == "sim3"
            )
        except evo_geometry.GeometryException as exc:
            raise InputError(
                f"{alignment} alignment is undetermined: the {i_est.size} positions lie on a line (or a "
                "point); evaluate with alignment 'none' (--alignment none)"
            ) from exc
        T[:3, :3], T[:3, 3] = scale * R, t
    aligned = est.T_world_body.copy()
    aligned[:, :3, 3] = est.positions @ T[:3, :3].T + T[:3, 3]
    aligned[:, :3, :3] = (T[:3, :3] / scale) @ est.T_world_body[:, :3, :3]
    aligned_est = Trajectory(est.t_us, aligned)

    evo_gt, evo_est = _evo_trajectory(gt), _evo_trajectory(aligned_est)
    ape_t = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape_t.process_data((evo_gt, evo_est))
    ape_r = evo_metrics.APE(evo_metrics.PoseRelation.rotation_angle_deg)
    ape_r.process_data((evo_gt, evo_est))
    ate, are = np.asarray(ape_t.error), np.asarray(ape_r.error)
    if not (np.all(np.isfinite(ate)) and np.all(np.isfinite(are))):
        raise InputError("the estimate contains non-finite poses; drop LOST frames before evaluating")
    return TrajectoryErrors(
        ate_m=ErrorStats.of(ate),
        are_deg=ErrorStats.of(are),
        alignment=alignment,
        scale=float(scale) if math.isfinite(scale) else float("nan"),
        T_gt_est=T,
        t_us=gt.t_us.copy(),
        ate_per_pose_m=ate,
        are_per_pose_deg=are,
        aligned_estimate=aligned_est,
        alignment_conditioning=_conditioning(gt.positions),
    )


def _conditioning(positions: np.ndarray) -> float:
    """sigma_2 / sigma_1 of the centred (N, 3) positions (0: collinear or a single point)."""
    s = np.linalg.svd(positions - positions.mean(axis=0), compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0
