"""DSI construction and fusion speed: 2 M events voted onto D = 100 planes, bilinear, all cores.

For each resolution it times (median of ``--repeats`` runs taken in turns, after one warm-up that
compiles):

* ``accumulate_dsi``: the whole build (poses, homographies, undistortion + warp, voting);
* the voting kernel alone, and a *limit kernel* in the same run that only scatters the same number
  of precomputed bilinear votes (base index + weights already known) with the same plane-major
  layout, so ``ratio_vs_limit`` says how close the voting gets to the cost of its unavoidable stores;
* a naive NumPy build (per packet and plane, ``np.add.at``) on a subset, scaled to the full count.

Then it times harmonic-mean fusion of two 346x260x100 DSIs and measures the peak memory a build
adds on top of its inputs (as a multiple of the DSI size). The last line is one JSON object.

Usage: python benchmarks/bench_dsi.py [--events 2000000] [--planes 100] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import tracemalloc

import numba
import numpy as np

from events import EventArray
from geometry.camera import CameraModel, dsi_virtual_camera
from geometry.se3 import make_pose
from geometry.trajectory import Trajectory
from mapping import DepthPlanes, DsiGrid, PosedCamera, accumulate_dsi
from mapping.dsi import transfer_to_reference_plane
from mapping.fusion import fuse_two
from mapping.voting_kernels import vote_bilinear

NAIVE_PACKETS = 40  # the NumPy reference runs on this many packets of 1024 events


def make_case(width: int, height: int, num_events: int, planes: int, seed: int = 0):
    """Uniform random events over 1 s from a camera sliding 0.5 m sideways, DSI at the middle pose."""
    rng = np.random.default_rng(seed)
    f = 0.9 * width
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])
    camera = CameraModel(K, np.array([-0.1, 0.02, 0.0005, -0.0003]), "radtan", (width, height))
    P = camera.optimal_new_camera_matrix()
    t_us = np.sort(rng.integers(0, 1_000_000, num_events)).astype(np.int64)
    events = EventArray(
        t_us,
        rng.integers(0, width, num_events).astype(np.uint16),
        rng.integers(0, height, num_events).astype(np.uint16),
        rng.choice(np.array([-1, 1], np.int8), num_events),
        (width, height),
    )
    knots = np.array([0, 1_000_000], np.int64)
    poses = np.stack([make_pose(np.eye(3), [x, 0.0, 0.0]) for x in (-0.25, 0.25)])
    trajectory = Trajectory(knots, poses)
    grid = DsiGrid(
        dsi_virtual_camera(P, (width, height)),
        DepthPlanes(1.0, 6.5, planes),
        trajectory.interpolate(np.array([500_000]))[0],
    )
    return events, PosedCamera(camera.undistortion_table(P), trajectory), grid


@numba.njit(parallel=True, cache=True)
def limit_kernel(base: np.ndarray, wx: np.ndarray, wy: np.ndarray, width: int, votes: np.ndarray) -> None:
    """Scatter precomputed bilinear votes (plane k reuses the indices of plane k % len(base))."""
    num_planes, height, _ = votes.shape
    stride = width + 1
    one = np.float32(1.0)
    for k in numba.prange(num_planes):
        padded = np.zeros((height + 2) * stride, np.float32)
        b, ax, ay = base[k % base.shape[0]], wx[k % base.shape[0]], wy[k % base.shape[0]]
        for j in range(b.shape[0]):
            i = b[j]
            dx = ax[j]
            dy = ay[j]
            padded[i] += (one - dx) * (one - dy)
            padded[i + 1] += dx * (one - dy)
            padded[i + stride] += (one - dx) * dy
            padded[i + stride + 1] += dx * dy
        plane = votes[k]
        for r in range(height):
            for c in range(width):
                plane[r, c] += padded[r * stride + c]


def precomputed_votes(transfer, shape, planes_kept: int = 4):
    """Base indices and weights of the real votes of a few planes, misses sent to the padding voxel."""
    _, height, width = shape
    stride = width + 1
    per_packet = np.diff(transfer.packet_starts)
    bases, wxs, wys = [], [], []
    for k in np.linspace(0, shape[0] - 1, planes_kept).astype(int):
        a = np.repeat(transfer.scale[:, k], per_packet)
        fx = a * transfer.x0 + np.repeat(transfer.shift_x[:, k], per_packet)
        fy = a * transfer.y0 + np.repeat(transfer.shift_y[:, k], per_packet)
        inside = (fx >= 0) & (fy >= 0) & (fx < width - 1) & (fy < height - 1)
        ix = np.clip(fx, 0, width - 1).astype(np.int32)
        iy = np.clip(fy, 0, height - 1).astype(np.int32)
        bases.append(np.where(inside, iy * stride + ix, height * stride).astype(np.int32))
        wxs.append((fx - ix).astype(np.float32))
        wys.append((fy - iy).astype(np.float32))
    return (
        np.stack(bases),
        np.stack(wxs),
        np.stack(wys),
        int(np.mean([(b != height * stride).sum() for b in bases])),
    )


def naive_numpy_votes(transfer, shape, num_packets: int) -> np.ndarray:
    """Vectorised over events, looped over packets and planes, ``np.add.at`` for the scatter."""
    votes = np.zeros(shape, np.float32)
    _, height, width = shape
    for p in range(num_packets):
        sl = slice(transfer.packet_starts[p], transfer.packet_starts[p + 1])
        for k in range(shape[0]):
            fx = transfer.scale[p, k] * transfer.x0[sl] + transfer.shift_x[p, k]
            fy = transfer.scale[p, k] * transfer.y0[sl] + transfer.shift_y[p, k]
            ok = (fx >= 0) & (fy >= 0) & (fx < width - 1) & (fy < height - 1)
            fx, fy = fx[ok], fy[ok]
            ix, iy = fx.astype(np.int64), fy.astype(np.int64)
            dx, dy = fx - ix, fy - iy
            plane = votes[k]
            np.add.at(plane, (iy, ix), (1 - dx) * (1 - dy))
            np.add.at(plane, (iy, ix + 1), dx * (1 - dy))
            np.add.at(plane, (iy + 1, ix), (1 - dx) * dy)
            np.add.at(plane, (iy + 1, ix + 1), dx * dy)
    return votes


def median_ms(fn, repeats: int) -> float:
    return interleaved_median_ms({"fn": fn}, repeats)["fn"]


def interleaved_median_ms(fns: dict, repeats: int) -> dict[str, float]:
    """Median wall time [ms] of each function, run in turns so that machine noise hits all alike."""
    for fn in fns.values():
        fn()  # warm-up (JIT compilation, first-touch page faults)
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: 1e3 * statistics.median(t) for name, t in times.items()}


def peak_extra_memory_ratio(events, camera, grid) -> float:
    """Peak memory a build allocates (the DSI included), as a multiple of the DSI size.

    NumPy reports its allocations to tracemalloc; the numba kernels allocate only per-thread
    scratch planes (a few MB), which this does not see.
    """
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        dsi = accumulate_dsi(events, camera, grid)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return (peak - before) / dsi.votes.nbytes


def bench_resolution(width, height, num_events, planes, repeats) -> dict:
    events, camera, grid = make_case(width, height, num_events, planes)
    shape = grid.shape
    transfer = transfer_to_reference_plane(events, camera, grid)
    kernel_args = (transfer.x0, transfer.y0, transfer.packet_starts, transfer.scale)
    kernel_args += (transfer.shift_x, transfer.shift_y)
    base, wx, wy, hits_per_plane = precomputed_votes(transfer, shape)
    medians = interleaved_median_ms(
        {
            "build": lambda: accumulate_dsi(events, camera, grid),
            "vote": lambda: vote_bilinear(*kernel_args, np.zeros(shape, np.float32)),
            "limit": lambda: limit_kernel(base, wx, wy, width, np.zeros(shape, np.float32)),
        },
        repeats,
    )
    full_ms, vote_ms, limit_ms = medians["build"], medians["vote"], medians["limit"]
    memory_ratio = peak_extra_memory_ratio(events, camera, grid)

    naive_events = int(transfer.packet_starts[NAIVE_PACKETS])
    t0 = time.perf_counter()
    naive = naive_numpy_votes(transfer, shape, NAIVE_PACKETS)
    naive_ms = 1e3 * (time.perf_counter() - t0) * num_events / naive_events
    subset = transfer_to_reference_plane(events.slice_count(0, naive_events), camera, grid)
    check = np.zeros(shape, np.float32)
    vote_bilinear(
        subset.x0, subset.y0, subset.packet_starts, subset.scale, subset.shift_x, subset.shift_y, check
    )
    max_diff = float(np.abs(check - naive).max())

    pairs = num_events * planes
    result = {
        "resolution": f"{width}x{height}",
        "dsi_ms": full_ms,
        "vote_ms": vote_ms,
        "limit_ms": limit_ms,
        "naive_numpy_ms": naive_ms,
        "events_per_s": num_events / (full_ms / 1e3),
        "ns_per_event_plane": full_ms * 1e6 / pairs,
        "in_bounds_votes_per_plane": hits_per_plane,
        "ratio_vs_limit": full_ms / limit_ms,
        "vote_ratio_vs_limit": vote_ms / limit_ms,
        "speedup_vs_naive": naive_ms / full_ms,
        "naive_max_abs_diff": max_diff,
        "peak_extra_memory_x_dsi": memory_ratio,
    }
    print(
        f"{width}x{height}: build {full_ms:.1f} ms ({result['events_per_s'] / 1e6:.2f} M events/s, "
        f"{result['ns_per_event_plane']:.2f} ns per event-plane), voting {vote_ms:.1f} ms, "
        f"limit kernel {limit_ms:.1f} ms -> build/limit {result['ratio_vs_limit']:.2f}x, "
        f"voting/limit {result['vote_ratio_vs_limit']:.2f}x; naive NumPy {naive_ms:.0f} ms "
        f"(extrapolated from {naive_events} events) -> {result['speedup_vs_naive']:.0f}x faster, "
        f"max |diff| {max_diff:.2g}; peak extra memory {memory_ratio:.2f}x the DSI",
        flush=True,
    )
    return result


def bench_fusion(repeats: int) -> float:
    rng = np.random.default_rng(1)
    u = rng.random((100, 260, 346), dtype=np.float32)
    v = rng.random((100, 260, 346), dtype=np.float32)
    fusion_ms = median_ms(lambda: fuse_two(u, v, "harmonic"), repeats)
    print(f"harmonic fusion of two 346x260x100 DSIs: {fusion_ms:.1f} ms", flush=True)
    return fusion_ms


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--events", type=int, default=2_000_000)
    parser.add_argument("--planes", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(
        f"numba threads: {numba.get_num_threads()} (cores: {os.cpu_count()}), layer "
        f"{numba.threading_layer() if numba.config.THREADING_LAYER != 'default' else 'default'}; "
        f"{args.events} events, D = {args.planes}, bilinear; medians of {args.repeats}",
        flush=True,
    )
    results = {
        (w, h): bench_resolution(w, h, args.events, args.planes, args.repeats)
        for w, h in ((346, 260), (640, 480))
    }
    fusion_ms = bench_fusion(args.repeats)
    small, large = results[(346, 260)], results[(640, 480)]
    summary = {
        "events": args.events,
        "planes": args.planes,
        "threads": numba.get_num_threads(),
        "dsi_ms_346x260": round(small["dsi_ms"], 2),
        "dsi_ms_640x480": round(large["dsi_ms"], 2),
        "vote_ms_346x260": round(small["vote_ms"], 2),
        "limit_ms_346x260": round(small["limit_ms"], 2),
        "ratio_vs_limit_346x260": round(small["ratio_vs_limit"], 3),
        "ratio_vs_limit_640x480": round(large["ratio_vs_limit"], 3),
        "speedup_vs_naive_346x260": round(small["speedup_vs_naive"], 1),
        "ns_per_event_plane_346x260": round(small["ns_per_event_plane"], 3),
        "fusion_ms_346x260": round(fusion_ms, 2),
        "peak_extra_memory_x_dsi_346x260": small["peak_extra_memory_x_dsi"],
        "peak_extra_memory_x_dsi_640x480": large["peak_extra_memory_x_dsi"],
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
