"""``slam-eval traj EST GT``: ATE / ARE of any TUM trajectory against a ground-truth TUM file.

Association, window crop and alignment follow ES-PTAM's published evaluation (see
:mod:`evaluation.trajectory_metrics`); the figures are printed as JSON, and with ``--out`` the
folder also gets ``trajectory_errors.json``, ``trajectory_top_view.png`` and ``trajectory_errors.png``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from evaluation.trajectory_metrics import RPG_MAX_DIFF_US, read_evaluation_window, trajectory_errors
from evaluation.trajectory_plots import plot_errors_over_time, plot_top_view
from sequences.tum import read_tum
from slam.cli.common import fresh_output_dir, require_new_output_dir


def add_parser(sub) -> None:
    traj = sub.add_parser(
        "traj",
        help="ATE / ARE of a TUM trajectory against ground truth (rpg / ES-PTAM conventions)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    traj.add_argument("estimate", type=Path, help="estimated trajectory (TUM: t tx ty tz qx qy qz qw)")
    traj.add_argument("ground_truth", type=Path, help="ground-truth trajectory of the same camera (TUM)")
    traj.add_argument(
        "--alignment", choices=["se3", "sim3", "none"], default="se3", help="se3: stereo, sim3: monocular"
    )
    traj.add_argument(
        "--max-diff-ms", type=float, default=RPG_MAX_DIFF_US / 1e3, help="association tolerance [ms]"
    )
    window = traj.add_mutually_exclusive_group()
    window.add_argument("--window", type=Path, help="ES-PTAM start_end_time.yaml evaluation window")
    window.add_argument("--time-range", nargs=2, type=float, metavar=("T0", "T1"), help="window [s]")
    traj.add_argument("--out", type=Path, help="new folder for the JSON and the plots")


def run_traj(args: argparse.Namespace) -> int:
    if args.out is not None:
        require_new_output_dir(args.out)
    estimate, ground_truth = read_tum(args.estimate), read_tum(args.ground_truth)
    window = None
    if args.window is not None:
        window = read_evaluation_window(args.window)
    elif args.time_range is not None:
        window = (round(args.time_range[0] * 1e6), round(args.time_range[1] * 1e6))
    errors = trajectory_errors(
        estimate,
        ground_truth,
        alignment=args.alignment,
        max_diff_us=round(args.max_diff_ms * 1e3),
        window_us=window,
    )
    result = {"estimate": str(args.estimate), "ground_truth": str(args.ground_truth), **errors.to_dict()}
    text = json.dumps(result, indent=2)
    if args.out is not None:
        with fresh_output_dir(args.out) as staging:
            (staging / "trajectory_errors.json").write_text(text)
            plot_top_view(ground_truth, errors, staging / "trajectory_top_view.png")
            plot_errors_over_time(errors, staging / "trajectory_errors.png")
    print(text)
    return 0
