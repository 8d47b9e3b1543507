"""``slam-eval run RUN_DIR`` (or ``slam-eval RUN_DIR``): re-evaluate a finished ``slam-run`` folder.

Recomputes ATE / ARE from the run's trajectories (``--alignment`` to change it) and, for reprojection
runs, every depth metric from its window files (:mod:`slam.run_evaluation`), prints the report and
writes ``report.json``, ``report.md`` and the plots into a new folder (default
``RUN_DIR/eval/<time>/``; the run's own files are never touched).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from evaluation.trajectory_plots import plot_errors_over_time, plot_top_view
from slam.cli.common import default_run_dir, fresh_output_dir, require_new_output_dir
from slam.run_evaluation import reevaluate_run
from slam.run_report import DEPTH_FIGURE, report_markdown, tracking_markdown


def add_parser(sub) -> None:
    run = sub.add_parser(
        "run",
        help="re-evaluate a slam-run folder from its own files (also: slam-eval RUN_DIR)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    run.add_argument("run_dir", type=Path, help="a finished slam-run folder")
    run.add_argument(
        "--alignment", choices=["se3", "sim3", "none"], default=None, help="default: the run's own"
    )
    run.add_argument("--out", type=Path, help="new output folder (default RUN_DIR/eval/<time>)")


def run_eval(args: argparse.Namespace) -> int:
    out = args.out or default_run_dir(args.run_dir, "eval")
    require_new_output_dir(out)
    report, errors, gt = reevaluate_run(args.run_dir, args.alignment)
    tracking_only = report["mode"] in ("offline", "online")
    markdown = tracking_markdown(report) if tracking_only else report_markdown(report)
    with fresh_output_dir(out) as staging:
        (staging / "report.json").write_text(json.dumps(report, indent=2))
        (staging / "report.md").write_text(markdown)
        plot_top_view(gt, errors, staging / "trajectory_top_view.png")
        plot_errors_over_time(errors, staging / "trajectory_errors.png")
        if (args.run_dir / DEPTH_FIGURE).is_file():
            shutil.copy2(args.run_dir / DEPTH_FIGURE, staging / DEPTH_FIGURE)
    print(markdown.split("\n![")[0])
    print(f"re-evaluation of {args.run_dir} -> {out}/ (report.md, report.json, plots)")
    return 0
