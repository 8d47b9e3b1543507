"""``slam-data``: list, generate and inspect the toolkit's sequences.

slam-data list
slam-data generate synthetic_street [--out DIR]
slam-data generate synthetic_street --trajectory FILE [--calibration-dir DIR] [--trajectory-start S]
    [--duration S] [--resolution-scale F] [--out DIR]
slam-data info synthetic_street_tiny

``--trajectory`` drives the street sequence along a recorded path: a TUM file of T_world_left, or
a DSEC LiDAR-IMU odometry bag (T_world_lidar) with ``--calibration-dir`` holding the drive's
cam_to_cam.yaml and cam_to_lidar.yaml, e.g. the real zurich_city_04a drive from 131 s on::

    slam-data generate synthetic_street --trajectory lidar_imu_odometry_pose.bag \\
        --calibration-dir zurich_city_04/ --trajectory-start 131 --duration 10 --out zc04_sim

The street is laid out along the path (see sequences.synthetic.generate). Without ``--out`` the
result is cached under a key that includes the files' contents.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from core.errors import InputError
from sequences.registry import (
    SYNTHETIC,
    available_sequences,
    cache_root,
    discover_sequences,
    ensure_synthetic,
    ensure_synthetic_spec,
    open_sequence,
    synthetic_path,
)
from sequences.synthetic.generate import generate_synthetic_sequence
from slam.cli.common import run_cli


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="slam-data", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    lst = sub.add_parser("list", help="registered and discovered sequences, and the synthetic cache")
    lst.add_argument("--data-root", type=Path, help="folder with DSEC drives (default $DSEC_ROOT)")
    gen = sub.add_parser("generate", help="simulate synthetic sequences (into the cache by default)")
    gen.add_argument("names", nargs="+", metavar="NAME", help="synthetic sequence names")
    gen.add_argument(
        "--out", type=Path, help="write into this new folder instead of the cache (one name only)"
    )
    gen.add_argument(
        "--trajectory",
        type=Path,
        help="drive along this path: TUM file of T_world_left, or a DSEC odometry .bag (street only)",
    )
    gen.add_argument(
        "--calibration-dir", type=Path, help="folder with cam_to_cam.yaml and cam_to_lidar.yaml (for a .bag)"
    )
    gen.add_argument(
        "--trajectory-start", type=float, default=0.0, metavar="S", help="seconds after the file's first pose"
    )
    gen.add_argument("--duration", type=float, metavar="S", help="length of the sequence [s]")
    gen.add_argument(
        "--resolution-scale", type=float, metavar="F", help="scale both sensors, e.g. 0.25 for a quick look"
    )
    info = sub.add_parser("info", help="JSON: cameras, time range, events, ground truth, pose source")
    info.add_argument("name", help="a registered name or a folder in the DSEC layout")
    info.add_argument(
        "--data-root", type=Path, help="folder with real datasets (default $DSEC_ROOT/$MVSEC_ROOT)"
    )
    info.add_argument("--poses", type=Path, help="TUM file or LiDAR-IMU odometry bag (DSEC)")
    return parser


def _list(data_root: Path | None) -> None:
    print(f"synthetic cache: {cache_root() / 'synthetic'}")
    for item in [*available_sequences(), *discover_sequences(data_root)]:
        cached = ""
        if item.kind == "synthetic":
            cached = "  [cached]" if synthetic_path(item.name).is_dir() else ""
        print(f"  {item.name:28s} {item.description}{cached}")


def _spec_overrides(args: argparse.Namespace) -> dict:
    """Spec fields set on the command line (none: the registered spec as it is)."""
    if args.trajectory is None and (args.calibration_dir is not None or args.trajectory_start != 0.0):
        raise InputError("--calibration-dir and --trajectory-start need --trajectory FILE")
    overrides = {}
    if args.trajectory is not None:
        overrides["trajectory_file"] = str(args.trajectory)
        overrides["trajectory_start_s"] = args.trajectory_start
        if args.calibration_dir is not None:
            overrides["calibration_dir"] = str(args.calibration_dir)
    if args.duration is not None:
        overrides["duration_s"] = args.duration
    if args.resolution_scale is not None:
        overrides["resolution_scale"] = args.resolution_scale
    return overrides


def _generate(names: list[str], out: Path | None, overrides: dict | None = None) -> None:
    unknown = [n for n in names if n not in SYNTHETIC]
    if unknown:
        raise InputError(f"not synthetic sequence(s): {', '.join(unknown)}; known: {', '.join(SYNTHETIC)}")
    if overrides:
        if len(names) != 1:
            raise InputError("--trajectory, --duration and --resolution-scale take exactly one sequence name")
        spec = SYNTHETIC[names[0]]
        if "trajectory_file" in overrides and spec.scene != "street":
            raise InputError(f"--trajectory needs a street sequence; {names[0]} is a {spec.scene} scene")
        spec = replace(spec, **overrides)
        if out is None:
            print(ensure_synthetic_spec(spec, names[0]))
        else:
            print(generate_synthetic_sequence(spec, out, name=names[0]))
        return
    if out is not None:
        if len(names) != 1:
            raise InputError("--out takes exactly one sequence name")
        print(generate_synthetic_sequence(SYNTHETIC[names[0]], out, name=names[0]))
        return
    for name in names:
        print(ensure_synthetic(name))


def sequence_info(seq) -> dict:
    """What ``slam-data info`` prints: cameras, time range, events, ground truth and pose source."""
    t0, t1 = seq.time_range_us
    cameras = {}
    for cam_name, camera in seq.rig.cameras.items():
        source = seq.events[cam_name]
        cameras[cam_name] = {
            "resolution_wh": list(camera.resolution_wh),
            "model": camera.model,
            "K": camera.K.tolist(),
            "distortion": camera.distortion.tolist(),
            "T_left_cam": seq.rig.T_left_cam[cam_name].tolist(),
            "events": int(getattr(source, "num_events", -1)),
            "event_time_range_us": [int(v) for v in source.time_range_us],
        }
    windows = seq.dsi_windows
    return {
        "name": seq.name,
        "protocol": seq.dataset,
        "cameras": cameras,
        "baseline_m": seq.rig.baseline_m,
        "virtual_P": seq.rig.virtual_P.tolist(),
        "time_range_us": [t0, t1],
        "duration_s": (t1 - t0) / 1e6,
        "poses": {"source": seq.pose_source, "count": len(seq.trajectory)},
        "depth_range_m": list(seq.depth_range_m),
        "dsi_windows": {
            "duration_us": windows.duration_us,
            "step_us": windows.step_us,
            "reference": windows.reference,
        },
        "depth_gt_frames": 0 if seq.depth_gt is None else len(seq.depth_gt),
    }


def _info(name: str, data_root: Path | None, poses: Path | None) -> None:
    seq = open_sequence(name, data_root=data_root, poses=poses)
    print(json.dumps(sequence_info(seq), indent=2))


def _main(argv: list[str] | None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "list":
        _list(args.data_root)
    elif args.command == "generate":
        _generate(args.names, args.out, _spec_overrides(args))
    else:
        _info(args.name, args.data_root, args.poses)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_cli(_main, argv)
