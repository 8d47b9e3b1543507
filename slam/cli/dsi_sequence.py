"""``slam-dsi --sequence NAME``: the protocol's DSI window(s) of a sequence and their argmax depth.

Per window it writes ``dsi.npy`` (MC-EMVS layout, with its ``dsi.json`` geometry sidecar),
``depth_argmax.npy`` (metres, NaN = no depth), ``confidence.npy``, ``mask_orig.png`` and
``mask_denser.png`` (the pixels that get a depth with each pixel filter), ``depth_gt.npy`` (metres,
0 = no ground truth, in the DSI frame) when the sequence has ground truth at that time,
``overview.png`` and ``meta.json`` (virtual camera, depth planes, ``T_world_rv``, events, metrics).
One window goes straight into ``--out``; several go into ``window_000/``, ``window_001/``, ... with a
``summary.json`` that pools their metrics.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from core.errors import InputError
from evaluation import StereoConstants, compute_depth_metrics, format_metrics_table
from geometry.trajectory import format_time_range_s
from mapping import ArgmaxDepthConfig, argmax_depth, pixel_filter
from mapping.dsi_files import write_dsi_npy
from sequences.registry import open_sequence
from sequences.sequence import Sequence
from slam.cli.common import default_run_dir, fresh_output_dir, require_new_output_dir
from slam.cli.dsi import colorize_inverse_depth, overview_panel
from slam.window_dsi import DsiConfig, WindowDsi, WindowDsiBuilder


def reference_times(builder: WindowDsiBuilder, time_s: float | None, count: int) -> np.ndarray:
    """``count`` reference times from the window at ``time_s`` (sequence clock) on, one protocol step apart.

    Without ``time_s`` the first full window of the sequence is taken.
    """
    seq = builder.sequence
    available = builder.reference_times()
    if len(available) == 0:
        t0, t1 = seq.time_range_us
        raise InputError(
            f"{seq.name}: no full {seq.dsi_windows.duration_us / 1e6:g} s DSI window fits in its events "
            f"and poses ({format_time_range_s(t0, t1)})"
        )
    first = int(available[0]) if time_s is None else round(time_s * 1e6)
    times = first + seq.dsi_windows.step_us * np.arange(count, dtype=np.int64)
    lo, hi = int(available[0]), int(available[-1])
    if times[0] < lo or times[-1] > hi:
        raise InputError(
            f"--time {first / 1e6:.6f} s with --count {count} needs reference times up to "
            f"{times[-1] / 1e6:.6f} s, but {seq.name}'s full windows have them in "
            f"{format_time_range_s(lo, hi)} (seconds on the sequence clock)"
        )
    return times


def _meta(window: WindowDsi, seq: Sequence) -> dict:
    grid = window.grid
    planes = grid.planes
    return {
        "sequence": seq.name,
        "t_ref_us": window.t_ref_us,
        "window_us": list(window.window_us),
        "events": window.num_events,
        "cameras": list(window.per_camera),
        "virtual_K": grid.camera.K.tolist(),
        "resolution_wh": [grid.camera.width, grid.camera.height],
        "depth_planes": {
            "zmin_m": planes.zmin_m,
            "zmax_m": planes.zmax_m,
            "num_planes": planes.num_planes,
            "spacing": planes.spacing,
            "depths_m": planes.depths_m.tolist(),
        },
        "T_world_rv": grid.T_world_rv.tolist(),
        "timings_s": window.timings_s,
    }


def write_window(
    folder: Path, window: WindowDsi, seq: Sequence, filter_name: str, constants: StereoConstants
) -> tuple[dict, np.ndarray | None, np.ndarray | None]:
    """Write one window's files; returns its meta and the (estimate, GT) pairs on selected pixels."""
    zmin, zmax = window.grid.planes.zmin_m, window.grid.planes.zmax_m
    depths = {
        name: argmax_depth(window.fused, ArgmaxDepthConfig(pixel_filter=pixel_filter(name, seq.dataset)))
        for name in ("orig", "denser")
    }
    depth = depths[filter_name]
    write_dsi_npy(folder / "dsi.npy", window.fused)
    np.save(folder / "depth_argmax.npy", depth.depth_m.astype(np.float32))
    np.save(folder / "confidence.npy", depth.confidence.astype(np.float32))
    for name, d in depths.items():
        cv2.imwrite(str(folder / f"mask_{name}.png"), (d.mask * 255).astype(np.uint8))
    meta = _meta(window, seq)
    meta["pixel_filter"] = filter_name
    meta["n_points"] = depth.num_points
    conf = depth.confidence
    tiles = {
        f"argmax depth ({filter_name})": colorize_inverse_depth(depth.depth_m, zmin, zmax),
        "confidence": np.around(255 * conf / max(float(conf.max()), 1e-12)).astype(np.uint8),
        "selected pixels": (depth.mask * 255).astype(np.uint8),
    }
    found = seq.depth_gt.nearest(window.t_ref_us, seq.dsi_windows.step_us // 2) if seq.depth_gt else None
    estimate = truth = None
    if found is None:
        tiles["no ground truth"] = np.zeros_like(tiles["selected pixels"])
    else:
        t_gt, gt = found
        np.save(folder / "depth_gt.npy", np.nan_to_num(gt, nan=0.0).astype(np.float32))
        tiles["ground truth"] = colorize_inverse_depth(gt, zmin, zmax)
        estimate, truth = depth.depth_m[depth.mask], gt[depth.mask]
        metrics = compute_depth_metrics(estimate, truth, constants, n_points=depth.num_points)
        meta["depth_gt_t_us"] = t_gt
        meta["metrics"] = metrics.to_dict()
    cv2.imwrite(str(folder / "overview.png"), overview_panel(tiles))
    (folder / "meta.json").write_text(json.dumps(meta, indent=2))
    return meta, estimate, truth


def run_sequence(args: argparse.Namespace) -> int:
    name = Path(args.sequence).name if Path(args.sequence).is_dir() else args.sequence
    out = args.out or default_run_dir(Path("runs"), f"dsi_{name}")
    require_new_output_dir(out)
    seq = open_sequence(args.sequence, data_root=args.data_root, poses=args.poses)
    zmin, zmax = seq.depth_range_m
    config = DsiConfig(
        num_planes=args.num_planes or 100,
        depth_range_m=(zmin if args.zmin is None else args.zmin, zmax if args.zmax is None else args.zmax),
        voting=args.voting,
        cameras="left" if args.monocular or not seq.rig.is_stereo else "stereo",
    )
    builder = WindowDsiBuilder(seq, config)
    times = reference_times(builder, args.time, args.count)
    # bad-pix needs the rig's baseline; a monocular rig still reports it for its (virtual) stereo pair
    constants = StereoConstants(max(seq.rig.baseline_m, 1e-3), builder.dsi_camera.fx, seq.name)
    estimates, truths, metas = [], [], []
    with fresh_output_dir(out) as staging:
        for i, t_ref in enumerate(tqdm(times, desc=f"DSIs of {seq.name}", unit="window")):
            folder = staging if len(times) == 1 else staging / f"window_{i:03d}"
            folder.mkdir(exist_ok=True)
            meta, estimate, truth = write_window(
                folder, builder.build(int(t_ref)), seq, args.filter, constants
            )
            metas.append(meta)
            if estimate is not None:
                estimates.append(estimate)
                truths.append(truth)
        summary = {"sequence": seq.name, "cameras": config.cameras, "windows": [m["t_ref_us"] for m in metas]}
        table = None
        if estimates:
            n_points = sum(m["n_points"] for m in metas if "metrics" in m)
            pooled = compute_depth_metrics(
                np.concatenate(estimates), np.concatenate(truths), constants, n_points
            )
            summary["metrics"] = pooled.to_dict()
            unit = "cm" if seq.dataset == "mvsec" else "m"
            label = f"MC-EMVS argmax ({config.cameras}, F_{args.filter})"
            table = format_metrics_table([(label, pooled)], length_unit=unit)
        (staging / "summary.json").write_text(json.dumps(summary, indent=2))
    if table:
        print(table)
    print(f"{len(times)} window(s) of {seq.name} -> {out}/")
    return 0
