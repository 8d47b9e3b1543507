"""``slam-eval``: evaluate the toolkit's outputs against ground truth.

slam-eval depth --sequence NAME --weights-single EVEN ODD --weights-multi EVEN ODD [--max-windows N]

``depth`` runs the DERD-Net paper's depth comparison on a sequence (:mod:`slam.depth_comparison`):
(MC-)EMVS argmax, argmax + MF and DERD-Net single- / multi-pixel with and without the ensemble, on
the F_orig and F_denser pixel sets, stereo and monocular. It writes ``report.md`` (one table per
camera setup in the paper's layout and units), ``report.json`` (SI units) and ``fig_comparison.png``
(a grid like the paper's Fig. 3).

slam-eval traj EST GT [--alignment se3|sim3|none] [--window start_end_time.yaml] [--out DIR]

slam-eval run RUN_DIR [--alignment se3|sim3|none] [--out DIR]   (or just: slam-eval RUN_DIR)

``traj`` computes ATE / ARE of a TUM trajectory against ground truth (:mod:`slam.cli.eval_traj`).
``run`` re-evaluates a slam-run folder from its own files (:mod:`slam.cli.eval_run`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from core.errors import ConfigError
from evaluation.gt_classes import CLASS_LEGEND
from evaluation.paired_errors import PAIRED_LEGEND
from mapping.pixel_selection import confidence_to_u8
from sequences.registry import open_sequence
from slam.cli import eval_run, eval_traj
from slam.cli.common import default_run_dir, fresh_output_dir, require_new_output_dir, run_cli
from slam.cli.dsi import colorize_inverse_depth
from slam.depth_comparison import (
    ComparisonConfig,
    ComparisonWeights,
    DepthComparison,
    WindowMaps,
    comparison_table,
    default_weights,
    gt_class_table,
    method_label,
    paired_table,
    run_depth_comparison,
)

_COMMANDS = ("depth", "traj", "run", "-h", "--help")
FIGURE_COLUMNS = ("pixel selection map", "MC-EMVS", "MC-EMVS with F_denser", "DERD-Net", "ground truth")
# The DERD-Net column shows the first of these that was evaluated (the paper's figure: single-pixel).
_FIGURE_DERD = ("derdnet", "derdnet_member", "derdnet_multipixel", "derdnet_multipixel_member")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="slam-eval", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    depth = sub.add_parser(
        "depth",
        help="the DERD-Net paper's depth comparison on a sequence (Markdown, JSON, Fig. 3-like PNG)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    depth.add_argument(
        "--sequence", required=True, help="a registered sequence (see slam-data list) or a DSEC-layout folder"
    )
    depth.add_argument("--data-root", type=Path, help="folder with real datasets ($DSEC_ROOT / $MVSEC_ROOT)")
    depth.add_argument("--poses", type=Path, help="TUM file or LiDAR-IMU odometry bag (DSEC)")
    for flag, what in (
        ("--weights-single", "single-pixel DERD-Net checkpoints for stereo DSIs"),
        ("--weights-multi", "multi-pixel (3x3) DERD-Net checkpoints for stereo DSIs"),
        ("--weights-single-mono", "single-pixel checkpoints for monocular DSIs (default: --weights-single)"),
        ("--weights-multi-mono", "multi-pixel checkpoints for monocular DSIs (default: --weights-multi)"),
    ):
        depth.add_argument(flag, nargs=2, type=Path, metavar=("EVEN", "ODD"), help=f"{what}: the ensemble")
    windows = depth.add_mutually_exclusive_group()
    windows.add_argument(
        "--time-range",
        nargs=2,
        type=float,
        metavar=("T0", "T1"),
        help="windows inside [T0, T1] s (sequence clock)",
    )
    windows.add_argument("--max-windows", type=int, help="the first N windows (default: all)")
    depth.add_argument("--num-planes", type=int, default=100, help="D of the DSIs (must match the weights)")
    depth.add_argument(
        "--max-confidence", type=float, default=0.0, help="8-bit confidence scale pin (0 = per-DSI max)"
    )
    depth.add_argument("--figure-rows", type=int, default=1, help="windows shown in fig_comparison.png")
    depth.add_argument(
        "--out", type=Path, help="new output folder (default runs/eval_depth_<sequence>/<time>)"
    )
    depth.add_argument("--threads", type=int, default=None, help="torch / numba threads (default: all)")
    depth.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    depth.add_argument("--batch-size", type=int, default=2048, help="Sub-DSIs per forward pass")
    depth.add_argument(
        "--precision",
        choices=["float32", "bfloat16"],
        default="float32",
        help="DERD-Net arithmetic (bfloat16: bf16 conv and input GEMMs, depths change by mm)",
    )
    eval_traj.add_parser(sub)
    eval_run.add_parser(sub)
    return parser


def _weights(args: argparse.Namespace) -> ComparisonWeights:
    groups = (args.weights_single, args.weights_multi, args.weights_single_mono, args.weights_multi_mono)
    if all(g is None for g in groups):
        return default_weights()
    return ComparisonWeights.load(
        single=args.weights_single or (),
        multi=args.weights_multi or (),
        single_monocular=args.weights_single_mono,
        multi_monocular=args.weights_multi_mono,
    )


def _selection_tile(maps: WindowMaps, cameras: str) -> np.ndarray:
    """Grey confidence (dimmed), F_denser pixels light grey, F_orig pixels white."""
    tile = (confidence_to_u8(maps.confidence[cameras]) // 3).astype(np.uint8)
    tile[maps.selection[(cameras, "denser")]] = 160
    tile[maps.selection[(cameras, "orig")]] = 255
    return cv2.cvtColor(tile, cv2.COLOR_GRAY2BGR)


def figure_tiles(maps: WindowMaps, cameras: str, zmin: float, zmax: float) -> list[np.ndarray]:
    """The five (H, W, 3) BGR tiles of one figure row, in FIGURE_COLUMNS order.

    The GT tile is masked by the DERD-Net pixels, as in the paper ("GT masked by pixels with a valid
    depth estimate"); without DERD-Net rows it is masked by the F_denser argmax pixels.
    """
    derd = next((m for m in _FIGURE_DERD if (cameras, m, "denser") in maps.depth_m), None)
    shown = maps.depth_m[(cameras, derd or "argmax", "denser")]
    gt = np.where(np.isfinite(shown), maps.gt_m, np.nan)
    blank = np.zeros((*maps.gt_m.shape, 3), np.uint8)
    return [
        _selection_tile(maps, cameras),
        colorize_inverse_depth(maps.depth_m[(cameras, "argmax", "orig")], zmin, zmax),
        colorize_inverse_depth(maps.depth_m[(cameras, "argmax", "denser")], zmin, zmax),
        blank if derd is None else colorize_inverse_depth(shown, zmin, zmax),
        colorize_inverse_depth(gt, zmin, zmax),
    ]


def comparison_figure(result: DepthComparison) -> np.ndarray:
    """(rows * H, 5 * W, 3) uint8 BGR: one row per kept window, columns as the paper's Fig. 3.

    Stereo maps where the run has them, else monocular; column labels are drawn on the first row.
    """
    if not result.maps:
        raise ConfigError("the comparison kept no window maps; pass keep_maps to run_depth_comparison")
    cameras = "stereo" if "stereo" in result.camera_setups else "monocular"
    zmin, zmax = result.planes.zmin_m, result.planes.zmax_m
    rows = []
    for i, maps in enumerate(result.maps):
        tiles = figure_tiles(maps, cameras, zmin, zmax)
        if i == 0:
            labels = list(FIGURE_COLUMNS)
            if cameras == "monocular":
                labels[1:3] = ["EMVS", "EMVS with F_denser"]
            for tile, label in zip(tiles, labels, strict=True):
                (width, height), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)
                tile[: height + 6, : width + 6] //= 4  # darken behind the label so it stays legible
                cv2.putText(
                    tile,
                    label,
                    (3, height + 3),
                    cv2.FONT_HERSHEY_SIMPLEX,
                    0.35,
                    (255, 255, 255),
                    1,
                    cv2.LINE_AA,
                )
        rows.append(np.hstack(tiles))
    return np.vstack(rows)


def report_markdown(result: DepthComparison, figure_rows: int) -> str:
    """report.md: the settings, one table per camera setup, and notes on the protocol."""
    planes = result.planes
    w = result.windows_us
    lines = [
        f"# Depth comparison: {result.sequence}",
        "",
        f"- {len(w)} window(s) with ground truth, reference times {w[0] / 1e6:.6f}-{w[-1] / 1e6:.6f} s"
        + (f"; {len(result.skipped_us)} window(s) without GT skipped" if result.skipped_us else ""),
        f"- DSIs: D = {planes.num_planes}, {planes.zmin_m:g}-{planes.zmax_m:g} m ({planes.spacing} spacing), "
        f"{result.config.voting} votes, {result.config.fusion} stereo fusion",
        f"- bad-pix: b = {result.bad_pix.baseline_m:.4f} m, f = {result.bad_pix.focal_px:.2f} px",
    ]
    names = {
        "single": "single-pixel",
        "multi": "multi-pixel",
        "single_monocular": "monocular single-pixel",
        "multi_monocular": "monocular multi-pixel",
    }
    for group, sources in result.weights.items():
        if sources:
            lines.append(f"- DERD-Net {names[group]} weights: " + ", ".join(f"`{s}`" for s in sources))
    if result.weights.get("single_monocular") is None and result.weights["single"]:
        lines.append("- monocular single-pixel rows use the stereo single-pixel weights")
    if result.weights.get("multi_monocular") is None and result.weights["multi"]:
        lines.append("- monocular multi-pixel rows use the stereo multi-pixel weights")
    lines += [
        "",
        f"Units as the paper: Mean / Median Err in {result.length_unit}, bad-pix, AErrR and δ in %, SILog "
        "and log RMSE ×100, #Points in million (pixels that received a depth, with or without GT). "
        "Estimates and GT are pooled over the windows; GT is not clipped to the DSI range. "
        '"without EL" is the first (even) ensemble member alone. Multi-pixel maps average '
        "overlapping 3x3 predictions and count each pixel once (the reference counts each of the 9 "
        "outputs).",
    ]
    titles = {"stereo": "Stereo (fused DSIs)", "monocular": "Monocular (left DSIs)"}
    for cameras in result.camera_setups:
        lines += ["", f"## {titles[cameras]}", "", comparison_table(result, cameras).rstrip()]
        paired = paired_table(result, cameras)
        if paired:
            lines += ["", PAIRED_LEGEND.format(argmax=method_label("argmax", cameras)), "", paired.rstrip()]
        split = gt_class_table(result, cameras)
        if split:
            lines += ["", "Where the mean errors come from. " + CLASS_LEGEND, "", split.rstrip()]
    lines += [
        "",
        f"![comparison](fig_comparison.png) — {figure_rows} window(s); columns: "
        + ", ".join(FIGURE_COLUMNS)
        + f". Inverse depth in JET colours, near (red) to far (blue), {planes.zmin_m:g}-{planes.zmax_m:g} m; "
        "pixel selection: F_orig white, F_denser grey; GT masked by the DERD-Net pixels.",
        "",
    ]
    return "\n".join(lines)


def run_depth(args: argparse.Namespace) -> int:
    name = Path(args.sequence).name if Path(args.sequence).is_dir() else args.sequence
    out = args.out or default_run_dir(Path("runs"), f"eval_depth_{name}")
    require_new_output_dir(out)
    if args.figure_rows < 1:
        raise ConfigError(f"--figure-rows must be >= 1, got {args.figure_rows}")
    if args.max_windows is not None and args.max_windows < 1:
        raise ConfigError(f"--max-windows must be >= 1, got {args.max_windows}")
    weights = _weights(args)
    seq = open_sequence(args.sequence, data_root=args.data_root, poses=args.poses)
    config = ComparisonConfig(
        num_planes=args.num_planes,
        max_confidence=args.max_confidence,
        batch_size=args.batch_size,
        device=args.device,
        num_threads=args.threads,
        precision=args.precision,
    )
    time_range = None if args.time_range is None else tuple(round(t * 1e6) for t in args.time_range)
    result = run_depth_comparison(
        seq,
        weights,
        config=config,
        time_range_us=time_range,
        max_windows=args.max_windows,
        keep_maps=args.figure_rows,
        progress=True,
    )
    markdown = report_markdown(result, len(result.maps))
    figure = comparison_figure(result)
    with fresh_output_dir(out) as staging:
        (staging / "report.md").write_text(markdown)
        (staging / "report.json").write_text(json.dumps(result.to_dict(), indent=2, allow_nan=False))
        if not cv2.imwrite(str(staging / "fig_comparison.png"), figure):
            raise OSError(f"could not write {staging / 'fig_comparison.png'}")
    for cameras in result.camera_setups:
        print(f"\n{cameras}:\n{comparison_table(result, cameras)}")
    outputs = "report.md, report.json, fig_comparison.png"
    print(f"{len(result.windows_us)} window(s) of {seq.name} -> {out}/ ({outputs})")
    return 0


def _main(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] not in _COMMANDS and Path(argv[0]).is_dir():
        argv.insert(0, "run")  # slam-eval RUN_DIR
    args = _parser().parse_args(argv)
    if args.command == "depth":
        return run_depth(args)
    if args.command == "traj":
        return eval_traj.run_traj(args)
    if args.command == "run":
        return eval_run.run_eval(args)
    raise ConfigError(f"unknown command {args.command!r}")  # argparse refuses it first


def main(argv: list[str] | None = None) -> int:
    return run_cli(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
