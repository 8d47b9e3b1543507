"""Tracking speed and accuracy.

1. **Pose updates per second** at DSEC size: a 640x480 pinhole, a map of random 3D edge segments
   (2-40 m), frames of ``--events`` events (default 50k: the segments' projections at the frame's
   pose plus 10 % noise events) and ``--keypoints`` template keypoints (default 20k), the camera
   moving 7 m/s forward between frames. Median over the frames after a warm-up that compiles.
   The same frames again with full LM convergence (``rejected_step_tol_* = 0``): the early stop's gain.
2. **Real-time factor** of offline tracking through a simulated street drive (default 10 s at half
   DSEC resolution, maps from GT depth; ``--map-source argmax`` for the foundation's argmax depth):
   tracking wall time / sequence time, with ATE / ARE (SE(3)-aligned and raw) against GT.
3. **Convergence basin** on that drive: 2 / 4 / 6° with 5 / 10 / 15 cm at ``--basin-keyframes``
   keyframes x ``--trials``; success = OK and the map reprojecting within 1 px RMS of GT (always on
   GT-depth keyframes, whatever ``--map-source``).

The last line is one JSON object (``pose_updates_per_s``, ``realtime_factor``, ``basin_success_2deg_5cm``
and the rest). Usage::

    python benchmarks/bench_tracking.py [--duration 10] [--scale 0.5] [--sequence-root DIR]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from events import EventArray
from geometry.camera import PinholeCamera, UndistortionTable
from geometry.se3 import exp_se3, inverse, transform_points
from sequences.dsec.sequence import open_dsec_sequence
from sequences.registry import cache_root, spec_key
from sequences.synthetic.generate import SyntheticSequenceSpec, generate_synthetic_sequence
from slam.offline_tracking import OfflineTrackingConfig, convergence_basin, run_offline_tracking
from tracking.align import AlignConfig
from tracking.tracker import EdgeTracker, TrackerConfig


def segment_scene(rng: np.random.Generator, n: int = 400) -> np.ndarray:
    pts = []
    for _ in range(n):
        z = rng.uniform(2.0, 40.0)
        c = np.array([rng.uniform(-0.7, 0.7) * z, rng.uniform(-0.5, 0.5) * z, z])
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        s = np.arange(-1.0, 1.0, 0.004 * z)
        pts.append(c + s[:, None] * d)
    return np.concatenate(pts)


def dsec_size_frames(rng, cam, points, n_frames, n_events):
    """Frames of exactly n_events raw-pixel events (90 % edges, 10 % noise) along a forward drive."""
    w, h = cam.resolution_wh
    frames, poses = [], []
    for k in range(n_frames):
        t = k * 30_000
        T = exp_se3(np.array([0.0, 0.0, 7.0 * t * 1e-6, 0.0, 0.0, 0.0]))
        p = transform_points(inverse(T), points)
        p = p[p[:, 2] > 0.5]
        uv = np.rint(cam.project(p))
        uv = uv[(uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)]
        n_edge = int(0.9 * n_events)
        uv = uv[rng.choice(len(uv), n_edge, replace=len(uv) < n_edge)]
        noise = np.stack([rng.integers(0, w, n_events - n_edge), rng.integers(0, h, n_events - n_edge)], 1)
        uv = np.concatenate([uv, noise])[rng.permutation(n_events)]
        ts = t - 15_000 + np.sort(rng.integers(0, 30_000, n_events)).astype(np.int64)
        frames.append(
            EventArray(
                ts, uv[:, 0].astype(np.uint16), uv[:, 1].astype(np.uint16), np.ones(n_events, np.int8), (w, h)
            )
        )
        poses.append(T)
    return frames, poses


def bench_pose_updates(
    n_events: int, n_keypoints: int, n_frames: int = 12, align: AlignConfig | None = None
) -> dict:
    rng = np.random.default_rng(0)
    cam = PinholeCamera(553.0, 553.0, 319.5, 239.5, (640, 480))
    v, u = np.mgrid[0:480, 0:640].astype(np.float32)
    table = UndistortionTable(np.stack([u, v], axis=-1), cam.K)
    points = segment_scene(rng)
    frames, poses = dsec_size_frames(rng, cam, points, n_frames + 2, n_events)
    cfg = TrackerConfig(
        events_per_frame=n_events, max_keypoints=n_keypoints, events_per_reference=200_000,
        align=align or AlignConfig(),
    )  # fmt: skip
    tracker = EdgeTracker(cam, table, cfg)
    tracker.set_map(points)
    tracker.reset(poses[0], int(np.median(frames[0].t_us)), np.array([0, 0, 7.0, 0, 0, 0]))
    times, errs, kps, its, ok = [], [], [], [], 0
    for k, frame in enumerate(frames[1:]):
        start = time.perf_counter()
        res = tracker.track(frame)
        dt = time.perf_counter() - start
        if k >= 2:  # the first frames compile and render
            times.append(dt)
            kps.append(res.num_keypoints)
            its.append(res.iterations)
            ok += res.ok
            errs.append(np.linalg.norm(res.T_world_cam[:3, 3] - poses[k + 1][:3, 3]))
    med = statistics.median(times)
    return {
        "frame_ms_median": 1e3 * med,
        "pose_updates_per_s": 1.0 / med,
        "keypoints_median": statistics.median(kps),
        "iterations_median": statistics.median(its),
        "frames_ok": f"{ok}/{len(times)}",
        "trans_err_median_m": float(np.median(errs)),
    }


def street_root(args) -> Path:
    if args.sequence_root:
        return Path(args.sequence_root)
    spec = SyntheticSequenceSpec(
        "street", "dsec_zurich_city_04", "dsec", args.duration, seed=0, resolution_scale=args.scale,
        gt_max_depth_m=100.0,
    )  # fmt: skip
    root = cache_root() / "synthetic" / f"bench_tracking-{spec_key(spec)}"
    if not root.is_dir():
        print(
            f"generating {args.duration:g} s street at scale {args.scale:g} into {root} (once)...", flush=True
        )
        generate_synthetic_sequence(spec, root, progress=False)
    return root


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--events", type=int, default=50_000)
    ap.add_argument("--keypoints", type=int, default=20_000)
    ap.add_argument("--duration", type=float, default=10.0, help="street drive length [s]")
    ap.add_argument("--scale", type=float, default=0.5, help="resolution scale of the drive (1 = 640x480)")
    ap.add_argument("--sequence-root", help="use this generated sequence instead")
    ap.add_argument("--map-source", choices=["gt", "argmax"], default="gt")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--basin-keyframes", type=int, default=5)
    args = ap.parse_args()

    speed = bench_pose_updates(args.events, args.keypoints)
    print(
        f"DSEC-size frames (640x480, {args.events} events, {speed['keypoints_median']:.0f} keypoints): "
        f"{speed['frame_ms_median']:.1f} ms/frame = {speed['pose_updates_per_s']:.1f} pose updates/s, "
        f"{speed['iterations_median']:.0f} iterations, {speed['frames_ok']} OK, "
        f"median error {100 * speed['trans_err_median_m']:.2f} cm"
    )

    full = bench_pose_updates(
        args.events, args.keypoints, align=AlignConfig(rejected_step_tol_rad=0.0, rejected_step_tol_rel=0.0)
    )
    print(
        f"  the same frames converged fully (no early stop on a small rejected step): "
        f"{full['frame_ms_median']:.1f} ms/frame, {full['iterations_median']:.0f} iterations, median error "
        f"{100 * full['trans_err_median_m']:.2f} cm; early stop speed-up "
        f"{full['frame_ms_median'] / speed['frame_ms_median']:.2f}x"
    )

    seq = open_dsec_sequence(street_root(args))
    res = run_offline_tracking(seq, OfflineTrackingConfig(map_source=args.map_source))
    w, h = seq.rig.cameras["left"].resolution_wh
    print(
        f"offline tracking {res.duration_s:.1f} s street ({w}x{h}, {args.map_source} maps): "
        f"{len(res.results)} frames, {res.num_lost} lost, {res.relocalizations} relocalisations, "
        f"tracking {res.tracking_s:.1f} s (real-time factor {res.realtime_factor:.2f}), mapping "
        f"{res.mapping_s:.1f} s; ATE {100 * res.errors.ate_m.rmse:.1f} cm / ARE "
        f"{res.errors.are_deg.rmse:.2f}° (SE(3)), raw {100 * res.errors_unaligned.ate_m.rmse:.1f} cm / "
        f"{res.errors_unaligned.are_deg.rmse:.2f}°; raw over all frames incl. LOST "
        f"{100 * res.errors_all.ate_m.rmse:.1f} cm / {res.errors_all.are_deg.rmse:.2f}°"
    )

    keys = seq.depth_gt.t_us[1:-1]
    keys = keys[np.linspace(0, len(keys) - 1, args.basin_keyframes).astype(int)]
    table = {}
    print("basin (success = OK and map reprojection <= 1 px RMS):")
    for rot, trans in ((2, 0.05), (4, 0.10), (6, 0.15)):
        rs = [
            convergence_basin(seq, int(t), rot, trans, trials=args.trials, seed=i) for i, t in enumerate(keys)
        ]
        rate = float(np.mean(np.concatenate([r.success for r in rs])))
        reproj = float(np.median(np.concatenate([r.reprojection_px for r in rs])))
        table[f"{rot}deg_{round(trans * 100)}cm"] = rate
        print(
            f"  {rot}° / {trans * 100:.0f} cm: {100 * rate:.0f} % ({len(keys)} keyframes x {args.trials}), "
            f"median reprojection {reproj:.2f} px"
        )
    out = {
        "pose_updates_per_s": round(speed["pose_updates_per_s"], 2),
        "frame_ms_median": round(speed["frame_ms_median"], 2),
        "frame_ms_median_full_convergence": round(full["frame_ms_median"], 2),
        "keypoints": speed["keypoints_median"],
        "realtime_factor": round(res.realtime_factor, 3),
        "street_resolution": f"{w}x{h}",
        "street_duration_s": round(res.duration_s, 2),
        "map_source": args.map_source,
        "frames": len(res.results),
        "lost": res.num_lost,
        "relocalizations": res.relocalizations,
        "ate_rmse_m_se3": round(res.errors.ate_m.rmse, 4),
        "are_rmse_deg_se3": round(res.errors.are_deg.rmse, 3),
        "ate_rmse_m_raw": round(res.errors_unaligned.ate_m.rmse, 4),
        "are_rmse_deg_raw": round(res.errors_unaligned.are_deg.rmse, 3),
        "ate_rmse_m_all_frames": round(res.errors_all.ate_m.rmse, 4),
        "are_rmse_deg_all_frames": round(res.errors_all.are_deg.rmse, 3),
        "basin_success_2deg_5cm": table["2deg_5cm"],
        "basin_success_4deg_10cm": table["4deg_10cm"],
        "basin_success_6deg_15cm": table["6deg_15cm"],
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
