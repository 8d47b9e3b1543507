"""Throughput of the synthetic event simulator (ESIM over the street scene, DSEC camera preset).

Runs, in one process:

1. ``render``: ms per full 640x480 render (log intensity + depth) of the street scene;
2. ``sim_640``: 1 s (``--seconds``) of the street drive with the DSEC zurich_city_04 left camera
   (640x480, radtan): renders/s, events/s (per wall second), the event rate of the scene (per simulated
   second) and the real-time factor (simulated seconds per wall second);
3. ``sim_320``: the same at 320x240 (intrinsics halved); ``--compare-full`` adds ``sim_640_full``, 640x480
   with ``per_tile_renders=False`` (every tile at every render time, the classic ESIM step);
4. ``naive``: a brute-force pure-NumPy ray caster (every ray against every primitive, depth only) of the
   same frame at 80x60, against the numba depth render of that frame, measured here; both must agree.

The last line is a JSON object with the key figures, including ``sim_s_per_10s_street`` (the wall
time extrapolated for 10 s of stereo ``synthetic_street`` at 640x480, i.e. 2 cameras x 10 s).

Usage: ``python benchmarks/bench_sim.py [--seconds 1.0] [--quick]``
"""

from __future__ import annotations

import argparse
import importlib
import json
import time

import numpy as np

from geometry.camera import CameraModel
from sequences.synthetic import (
    EventSimConfig,
    EventSimResult,
    EventSimulator,
    load_camera_preset,
    pixel_rays,
    prepare_rays,
    render,
    simulate,
    street_scene,
    street_trajectory,
)
from sequences.synthetic.scene import KIND_BOX, KIND_RECT

_render_mod = importlib.import_module("sequences.synthetic.render")


def scaled(camera: CameraModel, factor: float) -> CameraModel:
    """The camera with its image scaled by ``factor`` (same field of view and distortion)."""
    K = camera.K.copy()
    K[:2] *= factor
    K[:2, 2] = (camera.K[:2, 2] + 0.5) * factor - 0.5  # pixel centres stay pixel centres
    w, h = camera.resolution_wh
    return CameraModel(K, camera.distortion, camera.model, (round(w * factor), round(h * factor)))


def naive_depth(scene, rays_cam: np.ndarray, T_world_cam: np.ndarray, near: float = 0.01) -> np.ndarray:
    """Depth Z (H, W) of the nearest hit, every ray against every primitive, plain NumPy (reference)."""
    h, w = rays_cam.shape[:2]
    d_cam = rays_cam.reshape(-1, 3).astype(np.float64)
    d_w = d_cam @ T_world_cam[:3, :3].T
    origin = T_world_cam[:3, 3]
    tmin = near / d_cam[:, 2]
    best = np.full(d_cam.shape[0], np.inf)
    for p in range(len(scene)):
        R = scene.R_world_prim[p]
        o = R.T @ (origin - scene.centre[p])
        d = d_w @ R  # (N, 3) local directions
        hu, hv, hw = scene.half[p]
        with np.errstate(divide="ignore", invalid="ignore"):
            if scene.kind[p] == KIND_RECT:
                t = -o[2] / d[:, 2]
                ok = (np.abs(o[0] + t * d[:, 0]) <= hu) & (np.abs(o[1] + t * d[:, 1]) <= hv)
            elif scene.kind[p] == KIND_BOX:
                inv = 1.0 / d
                t1 = (-scene.half[p] - o) * inv
                t2 = (scene.half[p] - o) * inv
                t = np.nanmax(np.minimum(t1, t2), axis=1)
                ok = t <= np.nanmin(np.maximum(t1, t2), axis=1)
            else:
                a = d[:, 0] ** 2 + d[:, 1] ** 2
                b = o[0] * d[:, 0] + o[1] * d[:, 1]
                c = o[0] ** 2 + o[1] ** 2 - hu * hu
                t_side = (-b - np.sqrt(b * b - a * c)) / a
                side_ok = np.abs(o[2] + t_side * d[:, 2]) <= hw
                cap = np.sign(o[2]) * hw
                t_cap = (cap - o[2]) / d[:, 2]
                cap_ok = (np.abs(o[2]) > hw) & (
                    (o[0] + t_cap * d[:, 0]) ** 2 + (o[1] + t_cap * d[:, 1]) ** 2 <= hu * hu
                )
                t = np.fmin(
                    np.where(side_ok & (t_side > tmin), t_side, np.inf), np.where(cap_ok, t_cap, np.inf)
                )
                ok = np.isfinite(t)
            hit = ok & (t > tmin) & (t < best)
        best[hit] = t[hit]
    return (best * d_cam[:, 2]).reshape(h, w)


def bench_render(scene, camera, pose, repeats: int) -> float:
    rays = prepare_rays(pixel_rays(camera))
    render(scene, rays, pose)  # compile / load the cache
    return best_of(lambda: render(scene, rays, pose), repeats) * 1e3


def best_of(fn, repeats: int) -> float:
    """The shortest of ``repeats`` wall times [s] (robust against other jobs on shared cores)."""
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def bench_sim(scene, camera, trajectory, seconds: float, label: str, per_tile: bool = True) -> dict:
    cfg = EventSimConfig(seed=0, per_tile_renders=per_tile)
    simulate(scene, camera, trajectory, 0, 2_000, cfg)  # warm-up (numba cache, first-call costs)
    t = time.perf_counter()
    cpu = time.process_time()
    sim = EventSimulator(scene, camera, cfg)  # what simulate() runs, keeping the tile statistics
    sim.reset(trajectory, 0)
    events = sim.advance(trajectory, round(seconds * 1e6))
    wall = time.perf_counter() - t
    cpu = time.process_time() - cpu
    res = EventSimResult(
        events, np.asarray(sim.render_times_us, np.int64), np.asarray(sim.interval_flows_px, np.float64)
    )
    n_render = len(res.render_times_us)
    n_tiles = sim.rays.tile_bounds.shape[0] * sim.rays.tile_bounds.shape[1]
    out = {
        "resolution": f"{camera.resolution_wh[0]}x{camera.resolution_wh[1]}",
        "sim_seconds": seconds,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),  # all threads; less sensitive than wall_s to other jobs on the cores
        "renders": n_render,
        "renders_per_s": round(n_render / wall, 1),
        "mean_render_interval_us": round(float(np.mean(np.diff(res.render_times_us))), 1),
        "events": len(res.events),
        "events_per_wall_s": round(len(res.events) / wall),
        "scene_event_rate_per_sim_s": round(len(res.events) / seconds),
        "real_time_factor": round(seconds / wall, 4),
        "max_interval_flow_px": round(float(res.max_flow_px.max()), 3),
        "per_tile_renders": per_tile,
        "tiles_per_render": round(sim.tiles_rendered / (n_render * n_tiles), 3),
    }
    print(f"[{label}] " + ", ".join(f"{k} {v}" for k, v in out.items()), flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated seconds per case (default 1)")
    ap.add_argument("--quick", action="store_true", help="0.1 s per case (smoke run)")
    ap.add_argument(
        "--compare-full",
        action="store_true",
        help="also run 640x480 with per_tile_renders=False (whole-image renders, the old ESIM step)",
    )
    args = ap.parse_args()
    seconds = 0.1 if args.quick else args.seconds

    rig = load_camera_preset("dsec_zurich_city_04")
    scene = street_scene(seed=0)
    traj = street_trajectory(max(seconds, 0.01) + 0.01, seed=0)
    pose = traj.interpolate(0)
    print(f"scene: {scene}; trajectory {traj}; camera DSEC zurich_city_04 left (640x480 radtan)", flush=True)

    ms_640 = bench_render(scene, rig.left, pose, 10)
    print(f"[render] {ms_640:.1f} ms per 640x480 render (log intensity + depth, best of 10)", flush=True)

    small = scaled(rig.left, 0.125)  # 80x60
    rays_small = pixel_rays(small)
    prepared = prepare_rays(rays_small)
    ref = naive_depth(scene, rays_small, pose)
    fast = _render_mod.render_depth(scene, prepared, pose)
    t_naive = best_of(lambda: naive_depth(scene, rays_small, pose), 3)
    t_fast = best_of(lambda: _render_mod.render_depth(scene, prepared, pose), 20)
    both = np.isfinite(ref) & np.isfinite(fast)
    agree = float(np.mean(np.isclose(ref, fast, rtol=1e-4) | (np.isinf(ref) & np.isinf(fast))))
    ratio = t_naive / t_fast
    print(
        f"[naive] 80x60 depth (best of 3 / 20): NumPy brute force {t_naive * 1e3:.1f} ms, numba tiles "
        f"{t_fast * 1e3:.2f} ms "
        f"-> {ratio:.0f}x; {agree * 100:.2f} % of pixels agree ({both.sum()} hits)",
        flush=True,
    )

    r640 = bench_sim(scene, rig.left, traj, seconds, "sim_640")
    r320 = bench_sim(scene, scaled(rig.left, 0.5), traj, seconds, "sim_320")
    full = (
        bench_sim(scene, rig.left, traj, seconds, "sim_640_full", per_tile=False)
        if args.compare_full
        else None
    )
    sim_s_per_10s = 2 * 10.0 / r640["real_time_factor"]
    print(f"[extrapolated] 10 s stereo street at 640x480: {sim_s_per_10s:.0f} s wall", flush=True)
    summary = {
        "ms_per_render_640x480": round(ms_640, 2),
        "renders_per_s_640": r640["renders_per_s"],
        "events_per_s_640": r640["events_per_wall_s"],
        "scene_events_per_sim_s_640": r640["scene_event_rate_per_sim_s"],
        "real_time_factor_640": r640["real_time_factor"],
        "real_time_factor_320": r320["real_time_factor"],
        "events_per_s_320": r320["events_per_wall_s"],
        "naive_numpy_over_numba_depth_80x60": round(ratio, 1),
        "naive_agreement": round(agree, 4),
        "tiles_per_render_640": r640["tiles_per_render"],
        "sim_s_per_10s_street": round(sim_s_per_10s, 1),
        "sim_seconds": seconds,
    }
    if full is not None:
        summary["real_time_factor_640_full_renders"] = full["real_time_factor"]
        summary["events_per_sim_s_640_full_renders"] = full["scene_event_rate_per_sim_s"]
        summary["sim_s_per_10s_street_full_renders"] = round(2 * 10.0 / full["real_time_factor"], 1)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
