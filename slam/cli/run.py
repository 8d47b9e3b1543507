"""``slam-run``: the toolkit's main job on a sequence, with a run folder and reports.

    slam-run --sequence synthetic_street                      # reprojection (the default mode)
    slam-run --sequence synthetic_street --mode offline
    slam-run --sequence zurich_city_04a --data-root /data/dsec --poses pose.bag \\
        --map-poses es-ptam/zurich_city_04_a/stamped_traj_estimate.txt

``online`` (ES-PTAM-like): after a GT bootstrap of the first keyframe, keyframe maps come only from the
tracked poses (baseline-to-depth and coverage keyframe policy); ATE / ARE against GT.
``offline`` (the paper's downstream tracking): keyframe maps from DERD-Net depth (or ``--map-source``
argmax / gt) of DSIs on ground-truth poses, the left camera tracked through the range against them,
ATE / ARE against GT. ``reprojection`` (the paper's "Reprojection" rows): ``offline``, then the DSIs
rebuilt with the tracked poses and depth measured again (MC-EMVS argmax and DERD-Net), with the
relative change against the GT-pose run; ``--map-poses FILE`` takes the poses from any TUM file of
the left camera on the sequence clock instead of tracking (e.g. ES-PTAM's estimate).

The run folder (default ``runs/<sequence>/<time>/``, never an existing one) holds ``config.json``,
``trajectories/{gt,map_poses}.tum``, ``report.json`` (schema in :func:`build_report`), ``report.md``
and the plots.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from core.errors import ConfigError, SlamError
from evaluation.depth_metrics import DepthMetrics
from evaluation.trajectory_metrics import TrajectoryErrors, trajectory_errors
from evaluation.trajectory_plots import plot_errors_over_time, plot_top_view
from geometry.trajectory import Trajectory
from sequences.registry import DEFAULT_SEQUENCE, open_sequence
from sequences.tum import read_tum, write_tum
from slam.cli.common import default_run_dir, fresh_output_dir, require_new_output_dir, run_cli
from slam.depth_comparison import ComparisonConfig, ComparisonWeights, default_weights
from slam.observer import NullObserver
from slam.offline_tracking import OfflineTrackingConfig, OfflineTrackingResult, run_offline_tracking
from slam.online_slam import OnlineConfig, OnlineResult, run_online
from slam.reprojection import REPORT_FIELDS, PoseSourceDepth, depth_by_pose_source
from slam.window_dsi import DsiConfig

REPORT_VERSION = 1


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slam-run",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--sequence",
        default=DEFAULT_SEQUENCE,
        help="registered sequence (slam-data list) or a DSEC-layout folder",
    )
    parser.add_argument(
        "--data-root", type=Path, help="folder with real datasets (default $DSEC_ROOT / $MVSEC_ROOT)"
    )
    parser.add_argument(
        "--poses", type=Path, help="ground-truth poses: LiDAR-IMU odometry bag or TUM file (DSEC)"
    )
    parser.add_argument(
        "--mode", choices=["offline", "reprojection", "online"], default="reprojection", help="what to run"
    )
    parser.add_argument(
        "--map-source",
        choices=["derdnet", "argmax", "gt"],
        default="derdnet",
        help="depth of the keyframe maps",
    )
    parser.add_argument(
        "--filter", choices=["orig", "denser"], default="orig", help="pixel filter of the maps"
    )
    parser.add_argument(
        "--map-poses", type=Path, help="TUM file whose poses rebuild the DSIs (left camera, sequence clock)"
    )
    parser.add_argument("--time-range", nargs=2, type=float, metavar=("T0", "T1"), help="[s], sequence clock")
    parser.add_argument("--max-windows", type=int, help="evaluate at most this many DSI windows")
    parser.add_argument("--monocular", action="store_true", help="left-camera DSIs only (default: stereo)")
    parser.add_argument("--num-planes", type=int, default=100, help="D of the DSIs (must match the weights)")
    parser.add_argument(
        "--weights",
        nargs=2,
        type=Path,
        metavar=("EVEN", "ODD"),
        help="DERD-Net ensemble (default: shipped weights)",
    )
    parser.add_argument(
        "--alignment",
        choices=["se3", "sim3", "none"],
        default=None,
        help="trajectory alignment for ATE/ARE (default: se3 stereo, sim3 monocular)",
    )
    parser.add_argument("--out", type=Path, help="new run folder (default runs/<sequence>/<time>)")
    rerun = parser.add_mutually_exclusive_group()
    rerun.add_argument(
        "--rerun-save", type=Path, help="write the Rerun recording of the tracking and mapping here"
    )
    rerun.add_argument("--rerun-spawn", action="store_true", help="stream the recording to a new viewer")
    rerun.add_argument("--rerun-connect", metavar="ADDR", help="stream the recording to a running viewer")
    rerun.add_argument(
        "--rerun", action="store_true", help="record into <run folder>/recording.rrd (open with slam-view)"
    )
    parser.add_argument("--threads", type=int, default=None, help="numba / torch threads (default: all)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (DERD-Net)")
    return parser


def track(
    seq, args: argparse.Namespace, weights: ComparisonWeights, time_range, observer=None
) -> OfflineTrackingResult | OnlineResult:
    """Offline (maps on GT poses) or online (maps from tracked poses after a GT bootstrap) tracking."""
    options = {
        "map_source": args.map_source,
        "pixel_filter": args.filter,
        "t0_us": None if time_range is None else time_range[0],
        "t1_us": None if time_range is None else time_range[1],
        "dsi": DsiConfig(num_planes=args.num_planes, cameras="left" if args.monocular else "stereo"),
    }
    if args.mode == "online":
        return run_online(
            seq, OnlineConfig(**options), derdnet=weights.single, progress=True, observer=observer
        )
    return run_offline_tracking(
        seq, OfflineTrackingConfig(**options), derdnet=weights.single, progress=True, observer=observer
    )


def make_observer(args: argparse.Namespace, default_path: Path, observer_factory=None):
    """The recorder the flags ask for, or a NullObserver (the loop runs the same either way).

    ``observer_factory(args, default_path)`` builds the recorder; the ``slam-run`` console script
    passes the Rerun one from :mod:`viz.run_entry` (the loop itself never imports a viewer).
    """
    if not (args.rerun or args.rerun_save or args.rerun_spawn or args.rerun_connect):
        return NullObserver()
    if observer_factory is None:
        raise ConfigError("Rerun recording needs the slam-run command (viz.run_entry), not slam.cli.run")
    return observer_factory(args, default_path)


def tracked_trajectory(tracking: OfflineTrackingResult | OnlineResult) -> Trajectory:
    """The tracker's OK poses as a trajectory (LOST frames are left out)."""
    ok = [r for r in tracking.results if r.ok]
    if len(ok) < 2:
        raise SlamError(
            f"the tracker lost the camera in {tracking.num_lost} of {len(tracking.results)} frames"
        )
    return Trajectory(np.array([r.t_us for r in ok], np.int64), np.stack([r.T_world_cam for r in ok]))


def _tracking_summary(tracking: OfflineTrackingResult | OnlineResult | None) -> dict:
    if tracking is None:
        return {}
    extra = {"keyframes": len(tracking.keyframe_times_us)} if isinstance(tracking, OnlineResult) else {}
    return {
        **extra,
        "frames": len(tracking.results),
        "lost": tracking.num_lost,
        "relocalizations": tracking.relocalizations,
        "realtime_factor": tracking.realtime_factor,
        "tracking_s": tracking.tracking_s,
        "mapping_s": tracking.mapping_s,
    }


def _finish_offline(args, seq, out, tracking, estimate, alignment, started, recording=None) -> int:
    errors = trajectory_errors(estimate, seq.trajectory, alignment=alignment)
    # The run starts at the GT pose, so unaligned errors are meaningful too; on a nearly straight drive
    # a position-only alignment barely constrains the roll about the driving direction.
    unaligned = trajectory_errors(estimate, seq.trajectory, alignment="none")
    report = {
        "version": REPORT_VERSION,
        "sequence": seq.name,
        "mode": args.mode,
        "cameras": "monocular" if args.monocular else "stereo",
        "map_source": args.map_source,
        "tracking": {
            **errors.to_dict(),
            **_tracking_summary(tracking),
            "unaligned": {"ate_rmse_m": unaligned.ate_m.rmse, "are_rmse_deg": unaligned.are_deg.rmse},
        },
        "timing_s": {
            "total": time.perf_counter() - started,
            "tracking": tracking.tracking_s,
            "mapping": tracking.mapping_s,
        },
    }
    t = report["tracking"]
    text = (
        f"# {seq.name}: {args.mode} tracking ({report['cameras']}, {args.map_source} maps)\n\n"
        f"ATE RMSE {t['ate_rmse_m']:.4f} m, ARE RMSE {t['are_rmse_deg']:.3f}° ({t['alignment']} alignment, "
        f"{t['num_pairs']} poses); {t['lost']} of {t['frames']} frames LOST; real-time factor "
        f"{t['realtime_factor']:.2f}.\n\n![trajectory](trajectory_top_view.png)\n\n![errors](trajectory_errors.png)\n"
    )
    with fresh_output_dir(out) as staging:
        (staging / "config.json").write_text(json.dumps(vars(args), indent=2, default=str))
        (staging / "trajectories").mkdir()
        write_tum(staging / "trajectories" / "gt.tum", seq.trajectory)
        write_tum(staging / "trajectories" / "estimate.tum", estimate)
        (staging / "report.json").write_text(json.dumps(report, indent=2))
        plot_top_view(seq.trajectory, errors, staging / "trajectory_top_view.png")
        plot_errors_over_time(errors, staging / "trajectory_errors.png")
        (staging / "report.md").write_text(text)
        if recording is not None and recording.is_file():
            recording.replace(staging / "recording.rrd")
    print(text.split("\n\n![")[0])
    print(f"run folder: {out}/ (report.md, report.json, trajectories/, plots)")
    return 0


def _metrics_subset(m: DepthMetrics) -> dict:
    d = m.to_dict()
    return {key: d[key] for key in REPORT_FIELDS}


def build_report(
    args: argparse.Namespace,
    sequence_name: str,
    depth: PoseSourceDepth,
    errors: TrajectoryErrors,
    timings_s: dict[str, float],
) -> dict:
    """``report.json``.

    Schema (version 1)::

        sequence, mode, cameras
        tracking: {ate_rmse_m, are_rmse_deg, alignment, scale, num_pairs, ate_m: {...}, are_deg: {...}}
                  (of the poses that rebuilt the DSIs, against ground truth)
        depth: {<pose source>: {<method>: {<filter>: {mae_m, median_ae_m, bad_pix_pct, n_points}}},
                relative_change: {<pose source>: {<method>: {<filter>: {same keys, relative}}}}}
               pose sources "gt" and "tracked"; methods "mcemvs" (argmax) and "derdnet"
        depth_full: all ten metrics, same nesting
        timing_s: {dsi, fusion, selection, network, ...}
    """
    full = depth.to_dict()
    short = {
        source: {m: {f: _metrics_subset(v) for f, v in by_f.items()} for m, by_f in by_m.items()}
        for source, by_m in depth.metrics.items()
    }
    short["relative_change"] = full.get("relative_change", {})
    return {
        "version": REPORT_VERSION,
        "sequence": sequence_name,
        "mode": args.mode,
        "cameras": "monocular" if args.monocular else "stereo",
        "tracking": errors.to_dict(),
        "depth": short,
        "depth_full": {k: v for k, v in full.items() if k != "relative_change"},
        "timing_s": timings_s,
    }


def report_markdown(report: dict) -> str:
    """report.md: the depth table in the paper's reprojection layout, ATE/ARE and the plots."""
    t = report["tracking"]
    lines = [
        f"# {report['sequence']}: {report['mode']} ({report['cameras']})",
        "",
        f"Poses that rebuilt the DSIs: ATE RMSE {t['ate_rmse_m']:.4f} m, ARE RMSE {t['are_rmse_deg']:.3f}° "
        f"({t['alignment']} alignment, {t['num_pairs']} poses).",
        "",
        "| Poses | Method | Pixels | Mean Err [m] | Median Err [m] | bad-pix [%] | #Points | Δ Mean "
        "| Δ Median |",
        "|:---|:---|:---|---:|---:|---:|---:|---:|---:|",
    ]
    names = {"mcemvs": "MC-EMVS" if report["cameras"] == "stereo" else "EMVS", "derdnet": "DERD-Net"}
    change = report["depth"].get("relative_change", {})
    for source in ("gt", "tracked"):
        for method, by_f in report["depth"][source].items():
            for f, m in by_f.items():
                rel = change.get(source, {}).get(method, {}).get(f)
                d_mean = f"{100 * rel['mae_m']:+.1f} %" if rel else "–"
                d_median = f"{100 * rel['median_ae_m']:+.1f} %" if rel else "–"
                lines.append(
                    f"| {source} | {names[method]} | F_{f} | {m['mae_m']:.3f} | {m['median_ae_m']:.3f} | "
                    f"{m['bad_pix_pct']:.2f} | {m['n_points']} | {d_mean} | {d_median} |"
                )
    lines += [
        "",
        "![trajectory](trajectory_top_view.png)",
        "",
        "![errors](trajectory_errors.png)",
        "",
    ]
    return "\n".join(lines)


def _weights(args: argparse.Namespace) -> ComparisonWeights:
    if args.weights is None:
        weights = default_weights()
        if args.monocular and weights.single_monocular:
            return ComparisonWeights(single=weights.single_monocular)
        return ComparisonWeights(single=weights.single)
    return ComparisonWeights.load(single=args.weights)


def run(args: argparse.Namespace, observer_factory=None) -> int:
    if args.mode != "reprojection" and args.map_poses is not None:
        raise ConfigError(
            f"--map-poses belongs to --mode reprojection; {args.mode} mode tracks the poses itself"
        )
    if args.mode == "online" and args.map_source == "gt":
        raise ConfigError("--mode online maps from tracked poses: use --map-source derdnet or argmax")
    name = Path(args.sequence).name if Path(args.sequence).is_dir() else args.sequence
    out = args.out or default_run_dir(Path("runs"), name)
    require_new_output_dir(out)
    weights = _weights(args)
    seq = open_sequence(args.sequence, data_root=args.data_root, poses=args.poses)
    cameras = "monocular" if args.monocular else "stereo"
    alignment = args.alignment or ("sim3" if args.monocular else "se3")
    time_range = None if args.time_range is None else tuple(round(t * 1e6) for t in args.time_range)
    started = time.perf_counter()
    tracking = None
    # --rerun records beside the run folder first and moves in with it when the run is complete
    out.parent.mkdir(parents=True, exist_ok=True)
    recording = out.parent / f".{out.name}.recording.rrd"
    observer = make_observer(args, recording, observer_factory)
    if args.map_poses is not None:
        map_poses = read_tum(args.map_poses)
    else:
        tracking = track(seq, args, weights, time_range, observer)
        map_poses = tracked_trajectory(tracking)
    observer.on_finish(map_poses, {"sequence": seq.name, "mode": args.mode})
    if args.mode in ("offline", "online"):
        return _finish_offline(args, seq, out, tracking, map_poses, alignment, started, recording)
    depth = depth_by_pose_source(
        seq,
        {"gt": seq.trajectory, "tracked": map_poses},
        weights,
        config=ComparisonConfig(num_planes=args.num_planes, num_threads=args.threads, device=args.device),
        cameras=cameras,
        time_range_us=time_range,
        max_windows=args.max_windows,
        progress=True,
    )
    windows = depth.comparisons["tracked"].windows_us
    errors = trajectory_errors(
        map_poses, seq.trajectory, alignment=alignment, window_us=(windows[0], windows[-1])
    )
    timings = {"total": time.perf_counter() - started}
    for source, comparison in depth.comparisons.items():
        for stage, seconds in comparison.timings_s.items():
            timings[f"{source}.{stage}"] = seconds
    report = build_report(args, seq.name, depth, errors, timings)
    report["tracking"].update(_tracking_summary(tracking))
    if tracking is not None:
        report["timing_s"].update({"tracking": tracking.tracking_s, "mapping": tracking.mapping_s})
    with fresh_output_dir(out) as staging:
        (staging / "config.json").write_text(json.dumps(vars(args), indent=2, default=str))
        (staging / "trajectories").mkdir()
        write_tum(staging / "trajectories" / "gt.tum", seq.trajectory)
        write_tum(
            staging / "trajectories" / ("map_poses.tum" if tracking is None else "estimate.tum"), map_poses
        )
        if recording.is_file():
            recording.replace(staging / "recording.rrd")
        (staging / "report.json").write_text(json.dumps(report, indent=2))
        plot_top_view(seq.trajectory, errors, staging / "trajectory_top_view.png")
        plot_errors_over_time(errors, staging / "trajectory_errors.png")
        (staging / "report.md").write_text(report_markdown(report))
    print(report_markdown(report).split("\n![")[0])
    print(f"run folder: {out}/ (report.md, report.json, trajectories/, plots)")
    return 0


def main(argv: list[str] | None = None, observer_factory=None) -> int:
    return run_cli(lambda a: run(_parser().parse_args(a), observer_factory), argv)
