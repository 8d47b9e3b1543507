"""``slam-dsi``: build DSIs from events and poses and extract depth.

``slam-dsi --demo`` runs the whole mapping core on a built-in scene of known geometry (a stereo rig
passing a fronto-parallel and a slanted textured patch) and writes what it produced next to the
ground truth, so a newcomer sees the core work in a minute.

``slam-dsi --sequence NAME`` builds the protocol's window DSIs of a registered sequence (synthetic,
DSEC or MVSEC) or of a folder in the DSEC layout, and compares the argmax depth with the ground truth.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from evaluation import StereoConstants, compute_depth_metrics, format_metrics_table
from geometry.camera import dsi_virtual_camera
from mapping import (
    ArgmaxDepthConfig,
    DepthPlanes,
    Dsi,
    DsiGrid,
    PosedCamera,
    accumulate_dsi,
    argmax_depth,
    fuse,
    pixel_filter,
    reference_view_pose,
)
from mapping.dsi_files import write_dsi_npy
from sequences.point_scene import render_depth, two_plane_sequence
from slam.cli.common import default_run_dir, fresh_output_dir, require_new_output_dir, run_cli

log = logging.getLogger(__name__)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="slam-dsi",
        description="Build Disparity Space Images (EMVS / MC-EMVS ray densities) and their argmax depth.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--demo", action="store_true", help="run on the built-in two-plane stereo scene")
    source.add_argument(
        "--sequence", help="a registered sequence (see slam-data list) or a folder in the DSEC layout"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="output folder (default: runs/<dsi_demo|sequence>/<time>)"
    )
    parser.add_argument("--num-planes", type=int, default=None, help="D (default: 50 demo, 100 sequences)")
    parser.add_argument(
        "--zmin", type=float, default=None, help="nearest depth [m] (default: 2 demo, protocol)"
    )
    parser.add_argument(
        "--zmax", type=float, default=None, help="farthest depth [m] (default: 12 demo, protocol)"
    )
    parser.add_argument(
        "--voting", choices=["bilinear", "nearest"], default="bilinear", help="vote splatting"
    )
    parser.add_argument("--filter", choices=["orig", "denser"], default="orig", help="pixel filter preset")
    parser.add_argument("--seed", type=int, default=0, help="scene seed (demo)")
    parser.add_argument(
        "--time",
        type=float,
        default=None,
        help="sequence: reference time T [s on the sequence clock]; the window ends at T (DSEC) or is "
        "centred on it (MVSEC) (default: the first full window)",
    )
    parser.add_argument("--count", type=int, default=1, help="sequence: consecutive windows from --time")
    parser.add_argument("--monocular", action="store_true", help="sequence: left camera only")
    parser.add_argument("--data-root", type=Path, help="sequence: folder with real datasets ($DSEC_ROOT)")
    parser.add_argument("--poses", type=Path, help="sequence: TUM file or LiDAR-IMU odometry bag")
    args = parser.parse_args(argv)
    if args.count < 1:
        parser.error("--count must be >= 1")
    return args


def colorize_inverse_depth(depth_m: np.ndarray, zmin: float, zmax: float) -> np.ndarray:
    """(H, W, 3) uint8 BGR: JET colours of normalised inverse depth (near = red), black where NaN."""
    inv = (1.0 / depth_m - 1.0 / zmax) / (1.0 / zmin - 1.0 / zmax)
    u8 = np.clip(np.nan_to_num(inv, nan=0.0) * 255.0, 0, 255).astype(np.uint8)
    colored = cv2.applyColorMap(u8, cv2.COLORMAP_JET)
    colored[~np.isfinite(depth_m)] = 0
    return colored


def overview_panel(tiles: dict[str, np.ndarray]) -> np.ndarray:
    """A 2x2 grid of labelled BGR or grey tiles of equal size (the demo's one-look summary)."""
    labelled = []
    for label, tile in tiles.items():
        tile = cv2.cvtColor(tile, cv2.COLOR_GRAY2BGR) if tile.ndim == 2 else tile.copy()
        cv2.putText(tile, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        labelled.append(tile)
    return np.vstack([np.hstack(labelled[:2]), np.hstack(labelled[2:4])])


def run_demo(args: argparse.Namespace) -> int:
    out = args.out or default_run_dir(Path("runs"), "dsi_demo")
    require_new_output_dir(out)
    zmin = 2.0 if args.zmin is None else args.zmin
    zmax = 12.0 if args.zmax is None else args.zmax
    planes = DepthPlanes(zmin, zmax, args.num_planes or 50)  # validate before any work
    steps = tqdm(total=5, desc="slam-dsi demo", unit="step")
    steps.set_postfix_str("simulating events")
    seq = two_plane_sequence(seed=args.seed)
    steps.update()

    P = seq.camera_left.optimal_new_camera_matrix()
    grid = DsiGrid(
        dsi_virtual_camera(P, seq.camera_left.resolution_wh),
        planes,
        reference_view_pose(seq.trajectory_left, 500_000),
    )
    steps.set_postfix_str("back-projecting events")
    t0 = time.perf_counter()
    left = accumulate_dsi(
        seq.events_left,
        PosedCamera(seq.camera_left.undistortion_table(P), seq.trajectory_left),
        grid,
        voting=args.voting,
    )
    right = accumulate_dsi(
        seq.events_right,
        PosedCamera(seq.camera_right.undistortion_table(P), seq.trajectory_right),
        grid,
        voting=args.voting,
    )
    t_dsi = time.perf_counter() - t0
    steps.update()
    steps.set_postfix_str("fusing")
    fused = Dsi(fuse([left.votes, right.votes], "harmonic"), grid)
    steps.update()

    steps.set_postfix_str("extracting depth")
    config = ArgmaxDepthConfig(pixel_filter=pixel_filter(args.filter, "mvsec"))
    depths = {"monocular": argmax_depth(left, config), "stereo": argmax_depth(fused, config)}
    gt = render_depth(seq.patches, grid.camera, grid.T_world_rv)
    baseline = float(np.linalg.norm(seq.T_left_right[:3, 3]))
    constants = StereoConstants(baseline, grid.camera.fx, "two-plane demo")
    metrics = {
        name: compute_depth_metrics(d.depth_m[d.mask], gt[d.mask], constants, n_points=d.num_points)
        for name, d in depths.items()
    }
    steps.update()

    steps.set_postfix_str("writing")
    with fresh_output_dir(out) as staging:
        stereo = depths["stereo"]
        conf = stereo.confidence
        images = {
            "depth_colored.png": colorize_inverse_depth(stereo.depth_m, zmin, zmax),
            "depth_gt_colored.png": colorize_inverse_depth(gt, zmin, zmax),
            "confidence.png": np.around(255 * conf / max(float(conf.max()), 1e-12)).astype(np.uint8),
            "selection_mask.png": (stereo.mask * 255).astype(np.uint8),
        }
        for name, image in images.items():
            cv2.imwrite(str(staging / name), image)
        labels = ["argmax depth (stereo)", "ground truth", "confidence", "selected pixels"]
        overview = overview_panel(dict(zip(labels, images.values(), strict=True)))
        cv2.imwrite(str(staging / "overview.png"), overview)
        np.save(staging / "depth_stereo_m.npy", stereo.depth_m)
        np.save(staging / "depth_gt_m.npy", gt.astype(np.float32))
        write_dsi_npy(staging / "dsi_fused.npy", fused)
        summary = {
            "events": {"left": len(seq.events_left), "right": len(seq.events_right)},
            "dsi_shape_dhw": list(grid.shape),
            "dsi_seconds_both_cameras": t_dsi,
            "metrics": {name: m.to_dict() for name, m in metrics.items()},
        }
        (staging / "summary.json").write_text(json.dumps(summary, indent=2))
    steps.update()
    steps.close()

    print(format_metrics_table(list(metrics.items()), length_unit="cm", title="Argmax depth vs ground truth"))
    print(f"\n{len(seq.events_left) + len(seq.events_right)} events -> DSI {grid.shape} in {t_dsi:.2f} s")
    print(f"wrote {out}/ (overview.png, depth and mask PNGs, dsi_fused.npy, summary.json)")
    return 0


def _main(argv: list[str] | None) -> int:
    args = parse_args(argv)
    if args.demo:
        return run_demo(args)
    from slam.cli.dsi_sequence import run_sequence

    return run_sequence(args)


def main(argv: list[str] | None = None) -> int:
    return run_cli(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
