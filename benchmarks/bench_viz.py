"""Rerun logging overhead of RerunObserver at the default decimation, against the loop it watches.

Times (median of ``--repeats``) each hook on DSEC-size data (640 x 480, D = 100): one keyframe
(semi-dense edge maps), one pose (two transforms, four scalars, the growing strip, and every
``pose_image_every_n``-th pose the tracker's two images), one event image, one local map of 50k points.
Also measures the stored bytes of each, and projects them to the reference run of the module docstring of
viz.rerun_observer (30 s, 10 Hz keyframes built twice, 20 event images/s, 100 poses/s, 20 local maps/s).

The loop's step times of the projection are references (``--keyframe-step-s``, ``--pose-step-s``):
a DSEC keyframe costs about 2.7 s on this 2-core machine (stack.md: 0.27 s to vote 2 M events onto the
100 planes, per camera, and about 37k selected pixels at 17k Sub-DSI/s through DERD-Net = 2.2 s), and a
pose at most 10 ms (100 Hz tracking in real time, the tracking target). A slower loop makes the overhead
fraction smaller, so these are the conservative (fast) ends.

Overhead fraction = logging time / loop time for one second of the reference run. Target: <= 10 %.

Measured loop overhead: the real offline loop (:func:`slam.offline_tracking.run_offline_tracking`, argmax
maps) on a small synthetic sequence (``--loop-sequence``, default the registry's ``synthetic_street_tiny``,
generated into the cache on first use), run ``--loop-repeats`` times with a ``NullObserver`` and with a
``RerunObserver`` saving to a temporary .rrd, interleaved (the order alternates between repeats), after one
untimed warm-up of each (numba compilation, first imports). Each timed run covers what ``slam-run`` does
around the loop: creating the observer, the loop, and ``on_finish`` with the tracked estimate, which
flushes and closes the recording. Overhead = (median rerun - median null) / median null; the recording
rate is its bytes per second of the tracked span. This is not the DSEC fraction: a tiny sequence's loop
is fast (a keyframe in tens of ms), while part of the logging cost does not shrink with the image (the DSI
thinning samples about 200k voxels per keyframe, each log call has a fixed cost, the recording's file and
blueprint one per run), and rerun's encoder thread competes with the loop for the cores. Both loops are
noisy on a shared machine: read the per-repeat times printed beside the medians.

The last line is one JSON object.

Usage: python benchmarks/bench_viz.py [--repeats 5] [--keyframe-step-s 2.7] [--pose-step-s 0.01]
           [--loop-sequence synthetic_street_tiny] [--loop-repeats 3] [--loop-time-range T0 T1]

A DSEC-size loop: ``--loop-sequence synthetic_street --loop-time-range 1 2.5`` (640 x 480, 7 s per
run with argmax maps); ``--loop-map-source derdnet`` measures the default pipeline's loop (DERD-Net
keyframe maps, about 1.5 s a keyframe), whose logging share is smaller.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from geometry.camera import CameraModel, dsi_virtual_camera
from geometry.se3 import make_pose
from geometry.so3 import exp_so3
from geometry.trajectory import Trajectory
from mapping.depth_planes import DepthPlanes
from sequences.registry import open_sequence
from slam.depth_comparison import default_weights
from slam.observer import KeyframeView, NullObserver, PoseUpdate
from slam.offline_tracking import OfflineTrackingConfig, run_offline_tracking
from slam.window_dsi import WindowDsiBuilder
from viz.rerun_observer import Decimation, RerunObserver

W, H, D = 640, 480, 100
P = np.array([[560.0, 0.0, 320.0], [0.0, 560.0, 240.0], [0.0, 0.0, 1.0]])
# Reference run per second of sequence (see viz.rerun_observer): keyframes (GT + tracked), poses,
# event images (stereo, 10 Hz) and local maps (one per keyframe)
RATES = {"keyframe": 20.0, "pose": 100.0, "events": 20.0, "local_map": 20.0}
RUN_S = 30.0


def semi_dense_keyframe(index: int, rng) -> KeyframeView:
    mask = np.zeros((H, W), np.uint8)
    for _ in range(150):  # 2 px edge segments, ~12 % of the pixels, as an F_orig selection
        x0, y0 = int(rng.integers(0, W)), int(rng.integers(0, H))
        a, n = rng.uniform(0, np.pi), rng.uniform(40, 200)
        cv2.line(mask, (x0, y0), (int(x0 + n * np.cos(a)), int(y0 + n * np.sin(a))), 1, thickness=2)
    edges = mask.astype(bool)
    lidar = (rng.random((H, W)) < 0.5) & (np.arange(H)[:, None] >= 0.4 * H)
    dsi = rng.gamma(1.0, 1.0, (D, H, W)).astype(np.float32)
    maps = {
        name: np.where(ok, rng.uniform(4.0, 50.0, (H, W)), np.nan).astype(np.float32)
        for name, ok in (("derdnet", edges), ("mcemvs", edges), ("gt", lidar))
    }
    return KeyframeView(
        index=index,
        t_us=1_000_000 + index * 100_000,
        T_world_rv=np.eye(4),
        camera=dsi_virtual_camera(P, (W, H)),
        depths_m=DepthPlanes(4.0, 50.0, D).depths_m,
        dsi=dsi,
        confidence=dsi.max(axis=0),
        selection=edges,
        depth_maps_m=maps,
    )


def timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def loop_once(sequence, config: OfflineTrackingConfig, rrd: Path | None) -> tuple[float, float, int, int]:
    """One offline run as slam-run drives it: (wall seconds, tracked span [s], recording bytes, poses).

    ``rrd`` None runs with a NullObserver; otherwise a RerunObserver saves there.
    """
    start = time.perf_counter()
    observer = NullObserver() if rrd is None else RerunObserver.create("save", path=rrd)
    if rrd is not None and not isinstance(observer, RerunObserver):
        raise RuntimeError(f"the Rerun recorder is not available (see the warning above): {type(observer)}")
    derdnet = default_weights().single if config.map_source == "derdnet" else ()
    result = run_offline_tracking(sequence, config, derdnet=derdnet, observer=observer)
    ok = [r for r in result.results if r.ok]
    estimate = None
    if len(ok) >= 2:
        estimate = Trajectory(np.array([r.t_us for r in ok], np.int64), np.stack([r.T_world_cam for r in ok]))
    observer.on_finish(estimate, {"sequence": sequence.name, "mode": "offline"})
    seconds = time.perf_counter() - start
    size = 0 if rrd is None else rrd.stat().st_size
    return seconds, result.duration_s, size, len(result.results)


def measured_loop(
    name: str, repeats: int, time_range_s: tuple[float, float] | None = None, map_source: str = "argmax"
) -> dict:
    """Median wall time of the offline loop without and with the recorder (module docstring)."""
    sequence = open_sequence(name, progress=False)
    t0, t1 = (None, None) if time_range_s is None else (round(t * 1e6) for t in time_range_s)
    config = OfflineTrackingConfig(map_source=map_source, t0_us=t0, t1_us=t1)
    null_s, rerun_s, rates = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        loop_once(sequence, config, None)  # warm-up: numba compilation
        loop_once(sequence, config, Path(tmp) / "warmup.rrd")  # warm-up: rerun, blueprint, colour map
        for i in range(repeats):
            rrd = Path(tmp) / f"loop{i}.rrd"
            for kind in ("null", "rerun") if i % 2 == 0 else ("rerun", "null"):
                if kind == "null":
                    null_s.append(loop_once(sequence, config, None)[0])
                else:
                    seconds, span_s, size, poses = loop_once(sequence, config, rrd)
                    rerun_s.append(seconds)
                    rates.append(size / span_s)
    w, h = sequence.rig.cameras["left"].resolution_wh
    null, rerun = statistics.median(null_s), statistics.median(rerun_s)
    return {
        "sequence": sequence.name,
        "resolution": f"{w}x{h}",
        "span_s": span_s,
        "keyframes": len(WindowDsiBuilder(sequence, config.dsi).reference_times(config.t0_us, config.t1_us)),
        "poses": poses,
        "null_s": null_s,
        "rerun_s": rerun_s,
        "loop_s_null": null,
        "loop_s_rerun": rerun,
        "overhead": (rerun - null) / null,
        "mb_per_s": statistics.median(rates) / 1e6,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--keyframe-step-s", type=float, default=2.7)
    parser.add_argument("--pose-step-s", type=float, default=0.01)
    parser.add_argument(
        "--loop-sequence",
        default="synthetic_street_tiny",
        help="registered sequence or DSEC-layout folder of the measured loop",
    )
    parser.add_argument("--loop-repeats", type=int, default=3)
    parser.add_argument(
        "--loop-map-source",
        choices=["argmax", "derdnet", "gt"],
        default="argmax",
        help="keyframe maps of the measured loop (derdnet: the default pipeline's, slower keyframes)",
    )
    parser.add_argument(
        "--loop-time-range", nargs=2, type=float, metavar=("T0", "T1"), help="[s] of the loop's sequence"
    )
    args = parser.parse_args()
    if args.repeats < 1 or args.loop_repeats < 1:
        parser.error("--repeats and --loop-repeats must be >= 1")
    os.environ.setdefault("HOME", tempfile.mkdtemp())
    rng = np.random.default_rng(0)
    dec = Decimation()
    cam = CameraModel(P, (), "none", (W, H))
    T_lr = make_pose(np.eye(3), np.array([0.6, 0.0, 0.0]))

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.rrd"
        obs = RerunObserver.create("save", path=path)
        obs.on_start("bench", {"left": cam, "right": cam}, {"right": T_lr}, None)
        obs.rec.flush()
        sizes = {"start": path.stat().st_size}

        def grown(key: str, n: int) -> None:
            obs.rec.flush()
            size = path.stat().st_size
            sizes[key] = (size - sizes["_last"]) / n
            sizes["_last"] = size

        sizes["_last"] = sizes["start"]
        keyframes = [semi_dense_keyframe(k, rng) for k in range(args.repeats)]
        it = iter(keyframes)
        t_kf = timed(lambda: obs.on_keyframe(next(it)), args.repeats)
        grown("keyframe", args.repeats)

        n_poses = 3000  # the reference run's 30 s, so the growing strip costs what it would
        t_pose = 0.0
        for i in range(n_poses):
            # Fresh images each time: repeated arrays compress across rows and would flatter the bytes
            with_images = i % dec.pose_image_every_n == 0
            update = PoseUpdate(
                t_us=2_000_000 + 10_000 * i,
                T_world_cam=make_pose(
                    exp_so3(np.array([0.0, 0.001 * i, 0.0])), np.array([0.05 * i, 0.0, 0.0])
                ),
                status="ok",
                diagnostics={
                    "cost": 0.1 + 1e-4 * i,
                    "inliers": 15000.0 - i,
                    "iterations": 6.0,
                    "ate_so_far_m": 1e-3 * i,
                },
                event_image=rng.random((H, W), dtype=np.float32) if with_images else None,
                residual_image=2 * rng.random((H, W), dtype=np.float32) - 1 if with_images else None,
            )
            t = time.perf_counter()
            obs.on_pose(update)
            t_pose += time.perf_counter() - t
        t_pose /= n_poses  # mean: includes the every-n-th images, strips and column sends
        grown("pose", n_poses)

        t_events = []
        for i in range(args.repeats):
            counts = rng.poisson(0.2, (H, W)).astype(np.float32)
            t = time.perf_counter()
            obs.on_events("left", 3_000_000 + i, np.eye(4), counts)
            t_events.append(time.perf_counter() - t)
        t_events = statistics.median(t_events)
        grown("events", args.repeats)

        t_map = []
        for i in range(args.repeats):
            pts, w = rng.normal(size=(50_000, 3)) * 10, rng.uniform(0, 1, 50_000)
            t = time.perf_counter()
            obs.on_local_map(4_000_000 + i, pts, w)
            t_map.append(time.perf_counter() - t)
        t_map = statistics.median(t_map)
        grown("local_map", args.repeats)
        obs.close()

    log_s = (
        RATES["keyframe"] * t_kf
        + RATES["pose"] * t_pose
        + RATES["events"] * t_events
        + RATES["local_map"] * t_map
    )
    loop_s = RATES["keyframe"] * args.keyframe_step_s + RATES["pose"] * args.pose_step_s
    projected_mb = RUN_S * sum(RATES[key] * sizes[key] for key in RATES) / 1e6
    loop = measured_loop(args.loop_sequence, args.loop_repeats, args.loop_time_range, args.loop_map_source)
    print(
        f"per keyframe {t_kf * 1e3:.1f} ms ({sizes['keyframe'] / 1e3:.0f} kB), "
        f"per pose {t_pose * 1e6:.0f} µs "
        f"({sizes['pose']:.0f} B), per event image {t_events * 1e3:.2f} ms ({sizes['events'] / 1e3:.1f} kB), "
        f"per local map {t_map * 1e3:.2f} ms ({sizes['local_map'] / 1e3:.1f} kB)",
        flush=True,
    )
    print(
        f"measured loop ({loop['sequence']}, {loop['resolution']}, {loop['span_s']:.2f} s tracked, "
        f"{loop['keyframes']} keyframes, {loop['poses']} poses, "
        f"median of {args.loop_repeats}): null {loop['loop_s_null']:.3f} s "
        f"({', '.join(f'{t:.3f}' for t in loop['null_s'])}), rerun {loop['loop_s_rerun']:.3f} s "
        f"({', '.join(f'{t:.3f}' for t in loop['rerun_s'])}), overhead {100 * loop['overhead']:.1f} %, "
        f"recording {loop['mb_per_s']:.2f} MB per s of sequence",
        flush=True,
    )
    summary = {
        "decimation": dec.__dict__,
        "keyframe_log_ms": round(t_kf * 1e3, 2),
        "pose_log_us": round(t_pose * 1e6, 1),
        "events_log_ms": round(t_events * 1e3, 3),
        "local_map_log_ms": round(t_map * 1e3, 3),
        "keyframe_overhead_pct": round(100 * t_kf / args.keyframe_step_s, 2),
        "pose_overhead_pct": round(100 * t_pose / args.pose_step_s, 2),
        "keyframe_step_s_ref": args.keyframe_step_s,
        "pose_step_s_ref": args.pose_step_s,
        "overhead_pct": round(100 * log_s / loop_s, 2),
        "stored_kb_per_keyframe": round(sizes["keyframe"] / 1e3, 1),
        "stored_b_per_pose": round(sizes["pose"], 1),
        "stored_kb_per_event_image": round(sizes["events"] / 1e3, 1),
        "stored_kb_per_local_map": round(sizes["local_map"] / 1e3, 1),
        "projected_mb_30s_dsec": round(projected_mb, 1),
        "loop_sequence": loop["sequence"],
        "loop_repeats": args.loop_repeats,
        "loop_keyframes": loop["keyframes"],
        "loop_poses": loop["poses"],
        "loop_s_null": round(loop["loop_s_null"], 4),
        "loop_s_rerun": round(loop["loop_s_rerun"], 4),
        "loop_overhead_fraction_measured": round(loop["overhead"], 4),
        "recording_mb_per_s_measured": round(loop["mb_per_s"], 3),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
