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

``--config FILE`` takes the options from a YAML preset (``configs/run/``); flags given on the command
line override it (:mod:`slam.cli.presets`).

The run folder (default ``runs/<sequence>/<time>/``, never an existing one) holds ``config.yaml`` (the
resolved options, itself a preset), ``trajectories/{gt,estimate|map_poses}.tum``, ``report.json``
(schemas in :mod:`slam.run_report`), ``report.md``, the plots, the per-keyframe and per-window depth
maps and point clouds (:mod:`slam.run_outputs`) and, when asked for, ``recording.rrd``. It is marked
``INCOMPLETE`` until the run has finished (:mod:`slam.run_folder`). ``slam-eval run RUN_DIR``
re-evaluates it.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from core.errors import ConfigError, SlamError
from evaluation.trajectory_metrics import trajectory_errors
from evaluation.trajectory_plots import plot_errors_over_time, plot_top_view
from geometry.trajectory import Trajectory
from mapping.depth_planes import DepthPlanes
from mapping.derdnet.inference import thread_limit
from sequences.registry import DEFAULT_SEQUENCE, open_sequence
from sequences.tum import read_tum, write_tum
from slam.cli.common import default_run_dir, require_new_output_dir, run_cli
from slam.cli.presets import parse_with_preset, write_resolved
from slam.cli.run_figures import write_depth_grid
from slam.depth_comparison import (
    ComparisonConfig,
    ComparisonWeights,
    bad_pix_constants,
    check_weights,
    default_weights,
)
from slam.observer import NullObserver, ObserverGroup
from slam.offline_tracking import (
    MapNetworks,
    OfflineTrackingConfig,
    OfflineTrackingResult,
    run_offline_tracking,
)
from slam.online_slam import OnlineConfig, OnlineResult, run_online
from slam.reprojection import GtPoseWindows, depth_by_pose_source
from slam.run_folder import run_folder
from slam.run_outputs import WINDOWS, KeyframeWriter, WindowWriter
from slam.run_report import DEPTH_FIGURE, build_report, report_markdown, tracking_markdown, tracking_report
from slam.window_dsi import DsiConfig


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slam-run",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--config",
        type=Path,
        help="YAML preset of these options (e.g. configs/run/zurich_city_04a.yaml); flags override it",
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
    parser.add_argument(
        "--multipixel",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="multi-pixel (3x3) DERD-Net for the maps and the depth rows (default: single-pixel)",
    )
    parser.add_argument(
        "--monocular",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="left-camera DSIs only (default: stereo)",
    )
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
    parser.add_argument(
        "--relocalize",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="after a tracking loss, search the pose again against the latest map (no ground truth)",
    )
    online = OnlineConfig()
    parser.add_argument(
        "--keyframe-ratio",
        type=float,
        default=online.keyframe_baseline_ratio,
        help="online: a new keyframe when the distance moved / the last keyframe's median depth exceeds this",
    )
    parser.add_argument(
        "--map-latency",
        type=int,
        default=online.map_latency_windows,
        metavar="WINDOWS",
        help="online: DSI windows (0.1 s on DSEC) between a keyframe's time and its entry into the map",
    )
    parser.add_argument(
        "--parallel-mapping",
        action=argparse.BooleanOptionalAction,
        default=online.parallel_mapping,
        help="online: build keyframes in a mapping thread while tracking goes on (the same poses)",
    )
    parser.add_argument("--out", type=Path, help="new run folder (default runs/<sequence>/<time>)")
    rerun = parser.add_mutually_exclusive_group()
    rerun.add_argument(
        "--rerun-save", type=Path, help="write the Rerun recording of the tracking and mapping here"
    )
    rerun.add_argument("--rerun-spawn", action="store_true", help="stream the recording to a new viewer")
    rerun.add_argument("--rerun-connect", metavar="ADDR", help="stream the recording to a running viewer")
    rerun.add_argument(
        "--rerun",
        action=argparse.BooleanOptionalAction,
        default=False,
        help="record into <run folder>/recording.rrd (open with slam-view)",
    )
    parser.add_argument("--threads", type=int, default=None, help="numba / torch threads (default: all)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (DERD-Net)")
    parser.add_argument(
        "--precision",
        choices=["float32", "bfloat16"],
        default="float32",
        help="DERD-Net arithmetic of the depth comparison and of every keyframe map "
        "(bfloat16: bf16 conv and input GEMMs, mm changes)",
    )
    parser.add_argument(
        "--map-members",
        type=int,
        default=None,
        metavar="N",
        help="offline / online: keyframe maps run the first N DERD-Net ensemble members (default: all; "
        "1 maps twice as fast, depth error a little higher)",
    )
    return parser


def track(
    seq, args: argparse.Namespace, weights: ComparisonWeights, time_range, observer=None, gt_windows=None
) -> OfflineTrackingResult | OnlineResult:
    """Offline (maps on GT poses) or online (maps from tracked poses after a GT bootstrap) tracking.

    ``gt_windows`` (offline, DERD-Net maps): a :class:`~slam.reprojection.GtPoseWindows` that makes the
    keyframe maps and evaluates their windows for the reprojection table on the way.
    """
    options = {
        "map_source": args.map_source,
        "pixel_filter": args.filter,
        "t0_us": None if time_range is None else time_range[0],
        "t1_us": None if time_range is None else time_range[1],
        "dsi": DsiConfig(num_planes=args.num_planes, cameras="left" if args.monocular else "stereo"),
        "relocalize": args.relocalize,
        "networks": _keyframe_networks(args),
    }
    nets = _map_networks(weights)
    if args.mode == "online":
        config = OnlineConfig(**options, **_online_schedule(args))
        return run_online(seq, config, derdnet=nets, progress=True, observer=observer)
    if gt_windows is not None:
        options["dsi"] = gt_windows.dsi_config
    return run_offline_tracking(
        seq,
        OfflineTrackingConfig(**options),
        derdnet=nets,
        progress=True,
        observer=observer,
        keyframe_mapper=gt_windows,
    )


def _keyframe_networks(args: argparse.Namespace) -> MapNetworks:
    """How offline and online keyframe maps run DERD-Net."""
    return MapNetworks(members=args.map_members, device=args.device, precision=args.precision)


def _online_schedule(args: argparse.Namespace) -> dict:
    """The keyframe and mapping schedule of online mode (OnlineConfig fields)."""
    return {
        "keyframe_baseline_ratio": args.keyframe_ratio,
        "map_latency_windows": args.map_latency,
        "parallel_mapping": args.parallel_mapping,
    }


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
    extra = {}
    if isinstance(tracking, OnlineResult):
        extra = {
            "keyframes": len(tracking.keyframe_times_us),
            "loop_realtime_factor": tracking.loop_realtime_factor,
            "mapping_wait_s": tracking.mapping_wait_s,
            "bootstrap_s": tracking.bootstrap_s,
        }
    return {
        **extra,
        "frames": len(tracking.results),
        "lost": tracking.num_lost,
        "relocalizations": tracking.relocalizations,
        "relocalize_attempts": tracking.relocalize_attempts,
        "relocalize_s": tracking.relocalize_s,
        "realtime_factor": tracking.realtime_factor,
        "tracking_s": tracking.tracking_s,
        "mapping_s": tracking.mapping_s,
    }


def _finish_offline(args, seq, out: Path, tracking, estimate: Trajectory, alignment: str, started) -> dict:
    errors = trajectory_errors(estimate, seq.trajectory, alignment=alignment)
    unaligned = trajectory_errors(estimate, seq.trajectory, alignment="none")
    report = tracking_report(seq.name, args.mode, _cameras(args), args.map_source, errors, unaligned)
    report["tracking"].update(_tracking_summary(tracking))
    report["timing_s"] = {
        "total": time.perf_counter() - started,
        "tracking": tracking.tracking_s,
        "mapping": tracking.mapping_s,
    }
    write_tum(out / "trajectories" / "estimate.tum", estimate)
    plot_top_view(seq.trajectory, errors, out / "trajectory_top_view.png")
    plot_errors_over_time(errors, out / "trajectory_errors.png")
    return report


def _cameras(args: argparse.Namespace) -> str:
    return "monocular" if args.monocular else "stereo"


def _weights(args: argparse.Namespace) -> ComparisonWeights:
    """One ensemble: single-pixel (monocular ones for --monocular when shipped) or multi-pixel."""
    if args.weights is None:
        weights = default_weights()
        if args.multipixel:
            return ComparisonWeights(multi=weights.multi)
        if args.monocular and weights.single_monocular:
            return ComparisonWeights(single=weights.single_monocular)
        return ComparisonWeights(single=weights.single)
    weights = ComparisonWeights.load(**{"multi" if args.multipixel else "single": args.weights})
    wanted = 9 if args.multipixel else 1
    for ckpt in _map_networks(weights):
        if ckpt.metadata.outputs != wanted:
            kind = "multi-pixel (--multipixel)" if args.multipixel else "single-pixel"
            raise ConfigError(
                f"--weights {ckpt.source} has {ckpt.metadata.outputs} output(s); {kind} networks have "
                f"{wanted}" + ("" if args.multipixel else " (add --multipixel for 9-output networks)")
            )
    return weights


def _map_networks(weights: ComparisonWeights):
    return weights.single or weights.multi


def run(args: argparse.Namespace, observer_factory=None) -> int:
    if args.mode != "reprojection" and args.map_poses is not None:
        raise ConfigError(
            f"--map-poses belongs to --mode reprojection; {args.mode} mode tracks the poses itself"
        )
    if args.mode == "online" and args.map_source == "gt":
        raise ConfigError("--mode online maps from tracked poses: use --map-source derdnet or argmax")
    if args.mode == "reprojection" and args.map_members is not None:
        raise ConfigError(
            "--map-members belongs to --mode offline / online: the reprojection run's keyframe maps are "
            "the depth table's DERD-Net rows, which use the whole ensemble"
        )
    _keyframe_networks(args)  # a bad member count fails before the run folder exists
    if args.mode == "online":
        OnlineConfig(**_online_schedule(args))  # bad schedules fail before the run folder exists
    name = Path(args.sequence).name if Path(args.sequence).is_dir() else args.sequence
    args.out = args.out or default_run_dir(Path("runs"), name)
    out = args.out
    require_new_output_dir(out)
    weights = _weights(args)
    seq = open_sequence(args.sequence, data_root=args.data_root, poses=args.poses)
    if args.map_source == "derdnet" or args.mode == "reprojection":  # D and depth range, before any work
        check_weights(weights, DepthPlanes(*seq.depth_range_m, args.num_planes), (_cameras(args),))
    map_poses = read_tum(args.map_poses) if args.map_poses is not None else None
    alignment = args.alignment or ("sim3" if args.monocular else "se3")
    time_range = None if args.time_range is None else tuple(round(t * 1e6) for t in args.time_range)
    with run_folder(out), thread_limit(args.threads):
        write_resolved(out / "config.yaml", _parser(), args)
        (out / "trajectories").mkdir()
        write_tum(out / "trajectories" / "gt.tum", seq.trajectory)
        started = time.perf_counter()
        tracking = None
        viewer = make_observer(args, out / "recording.rrd", observer_factory)
        observer = ObserverGroup(KeyframeWriter(out), viewer)
        comparison = ComparisonConfig(
            num_planes=args.num_planes, num_threads=args.threads, device=args.device, precision=args.precision
        )
        writer = WindowWriter(out, _cameras(args), bad_pix_constants(seq))
        gt_windows = None
        if args.mode == "reprojection" and map_poses is None and args.map_source == "derdnet":
            gt_windows = GtPoseWindows(
                seq,
                weights,
                config=comparison,
                cameras=_cameras(args),
                map_filter=args.filter,
                on_window=writer,
            )
        if map_poses is None:
            tracking = track(seq, args, weights, time_range, observer, gt_windows)
            map_poses = tracked_trajectory(tracking)
        observer.on_finish(map_poses, {"sequence": seq.name, "mode": args.mode})
        if args.mode in ("offline", "online"):
            report = _finish_offline(args, seq, out, tracking, map_poses, alignment, started)
            markdown = tracking_markdown(report)
        else:
            report = _finish_reprojection(
                args, seq, out, weights, tracking, map_poses, alignment, time_range,
                comparison=comparison, writer=writer, gt_windows=gt_windows,
            )  # fmt: skip
            report["timing_s"]["total"] = time.perf_counter() - started
            markdown = report_markdown(report)
        (out / "report.json").write_text(json.dumps(report, indent=2))
        (out / "report.md").write_text(markdown)
    print(markdown.split("\n![")[0])
    print(f"run folder: {out}/ (report.md, report.json, config.yaml, trajectories/, keyframes/, plots)")
    return 0


def _finish_reprojection(
    args,
    seq,
    out: Path,
    weights,
    tracking,
    map_poses,
    alignment,
    time_range,
    *,
    comparison,
    writer,
    gt_windows,
) -> dict:
    """Depth from DSIs on GT and on ``map_poses``: the report, with every window written by ``writer``.

    ``gt_windows`` (a :class:`~slam.reprojection.GtPoseWindows` or None) holds the GT-pose windows the
    offline tracker evaluated already.
    """
    evaluators = {} if gt_windows is None else {"gt": gt_windows.evaluator}
    depth = depth_by_pose_source(
        seq,
        {"gt": seq.trajectory, "tracked": map_poses},
        weights,
        config=comparison,
        cameras=_cameras(args),
        time_range_us=time_range,
        max_windows=args.max_windows,
        progress=True,
        on_window=writer,
        evaluators=evaluators,
    )
    if gt_windows is not None:  # keyframe windows outside the tracked span are not in the table
        for t_us in set(gt_windows.evaluator.windows_us) - set(depth.comparisons["gt"].windows_us):
            writer.discard("gt", t_us)
    windows = depth.comparisons["tracked"].windows_us
    window_us = (windows[0], windows[-1])
    figure_t_us = write_depth_grid(out / WINDOWS, *seq.depth_range_m, out / DEPTH_FIGURE)
    errors = trajectory_errors(map_poses, seq.trajectory, alignment=alignment, window_us=window_us)
    unaligned = trajectory_errors(map_poses, seq.trajectory, alignment="none", window_us=window_us)
    timings = {}
    for source, comparison in depth.comparisons.items():
        for stage, seconds in comparison.timings_s.items():
            timings[f"{source}.{stage}"] = seconds
    report = build_report(seq.name, args.mode, _cameras(args), depth, errors, unaligned, timings)
    report["tracking"]["window_us"] = list(window_us)
    report["figures"] = {"depth_comparison": {"file": DEPTH_FIGURE, "t_us": figure_t_us}}
    report["tracking"].update(_tracking_summary(tracking))
    if tracking is not None:
        report["timing_s"].update({"tracking": tracking.tracking_s, "mapping": tracking.mapping_s})
    write_tum(out / "trajectories" / ("map_poses.tum" if tracking is None else "estimate.tum"), map_poses)
    plot_top_view(seq.trajectory, errors, out / "trajectory_top_view.png")
    plot_errors_over_time(errors, out / "trajectory_errors.png")
    return report


def main(argv: list[str] | None = None, observer_factory=None) -> int:
    return run_cli(lambda a: run(parse_with_preset(_parser(), a), observer_factory), argv)
