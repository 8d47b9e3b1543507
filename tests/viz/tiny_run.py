"""A tiny synthetic run (3 keyframes, 20 poses, known answers) to drive RerunObserver, and an .rrd reader."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from geometry.camera import CameraModel, dsi_virtual_camera
from geometry.se3 import make_pose
from geometry.so3 import exp_so3
from geometry.trajectory import Trajectory
from slam.observer import KeyframeView, PoseUpdate

W, H, D = 64, 48, 12
K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])
T_LEFT_RIGHT = make_pose(np.eye(3), np.array([0.5, 0.0, 0.0]))
T0_US = 1_700_000_123_456  # a large sequence clock: the µs must survive the timeline round trip
N_POSES = 20
KEYFRAME_POSES = (0, 7, 14)
DEPTHS_M = 1.0 / np.linspace(1.0 / 10.0, 1.0 / 1.0, D, endpoint=False)  # plane 0 farthest (10 m)


def pose_times_us() -> np.ndarray:
    return T0_US + 50_000 * np.arange(N_POSES, dtype=np.int64)


def gt_poses() -> np.ndarray:
    """(N, 4, 4) T_world_cam: a camera driving along +x while yawing about the world z axis."""
    i = np.arange(N_POSES)
    R = exp_so3(np.stack([0.01 * i, 0.0 * i, 0.05 * i], axis=1))
    t = np.stack([0.1 * i, 0.02 * i, 1.0 + 0.0 * i], axis=1)
    return make_pose(R, t)


def estimated_poses() -> np.ndarray:
    """GT with a known drift of 1 cm per pose along y, so estimate and GT differ."""
    T = gt_poses().copy()
    T[:, 1, 3] += 0.01 * np.arange(N_POSES)
    return T


def block_depth(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A (H, W) depth map constant on 2x2 blocks, with NaN holes, and its 2x2-pooled answer (NaN -> 0).

    Block (0, 0) holds one valid pixel among three NaN, which the nearest-depth pooling must keep.
    """
    rng = np.random.default_rng(seed)
    small = rng.uniform(1.0, 10.0, (H // 2, W // 2)).astype(np.float32)
    small[rng.random(small.shape) < 0.3] = np.nan
    full = np.kron(small, np.ones((2, 2), np.float32))
    full[0:2, 0:2] = np.nan
    full[1, 1] = 3.25
    expected = np.nan_to_num(small, nan=0.0)
    expected[0, 0] = 3.25
    return full, expected


@dataclass
class TinyRun:
    path: object
    t_us: np.ndarray
    T_est: np.ndarray
    T_gt: np.ndarray
    keyframes: list
    expected_depth: dict


def make_keyframe(index: int, t_us: int, T_world_rv: np.ndarray, pose_source: str = "gt"):
    camera = dsi_virtual_camera(K, (W, H))
    rng = np.random.default_rng(index)
    dsi = rng.uniform(0.0, 1.0, (D, H, W)).astype(np.float32)
    dsi[3, 10, 20] = 50.0  # one dominant voxel: the densest point the DSI cloud must contain
    depth_maps, expected = {}, {}
    for j, name in enumerate(("derdnet", "mcemvs", "gt")):
        depth_maps[name], expected[name] = block_depth(10 * index + j)
    kf = KeyframeView(
        index=index,
        t_us=int(t_us),
        T_world_rv=T_world_rv,
        camera=camera,
        depths_m=DEPTHS_M,
        dsi=dsi,
        confidence=dsi.max(axis=0),
        selection=np.isfinite(depth_maps["derdnet"]),
        depth_maps_m=depth_maps,
        pose_source=pose_source,
    )
    return kf, expected


def run_tiny(observer) -> TinyRun:
    """Drive ``observer`` through the tiny run in the loop's order: start, keyframes and poses, finish."""
    t_us, T_gt, T_est = pose_times_us(), gt_poses(), estimated_poses()
    cam = CameraModel(K, (), "none", (W, H))
    observer.on_start("tiny", {"left": cam, "right": cam}, {"right": T_LEFT_RIGHT}, Trajectory(t_us, T_gt))
    keyframes, expected = [], {}
    rng = np.random.default_rng(5)
    for i in range(N_POSES):
        if i in KEYFRAME_POSES:
            k = KEYFRAME_POSES.index(i)
            kf, exp = make_keyframe(k, t_us[i], T_gt[i])
            keyframes.append(kf)
            expected[k] = exp
            observer.on_keyframe(kf)
            pts = rng.normal(size=(300, 3))
            observer.on_local_map(int(t_us[i]), pts, rng.uniform(0.0, 1.0, 300))
            for name in ("left", "right"):
                T = T_gt[i] if name == "left" else T_gt[i] @ T_LEFT_RIGHT
                observer.on_events(name, int(t_us[i]), T, rng.poisson(0.3, (H, W)).astype(np.float32))
        observer.on_pose(
            PoseUpdate(
                t_us=int(t_us[i]),
                T_world_cam=T_est[i],
                status="ok" if i != 11 else "lost",
                diagnostics={
                    "cost": 0.1 + 0.01 * i,
                    "inliers": 1000.0 - i,
                    "iterations": 5.0,
                    "ate_so_far_m": 0.01 * i,
                },
                event_image=rng.uniform(0.0, 1.0, (H, W)).astype(np.float32),
                residual_image=rng.uniform(-1.0, 1.0, (H, W)).astype(np.float32),
            )
        )
    observer.on_finish(Trajectory(t_us, T_est), {"tracking": {"ate_rmse_m": 0.05}})
    return TinyRun(None, t_us, T_est, T_gt, keyframes, expected)


def read_rrd(path) -> dict[str, list]:
    """Record batches (pyarrow) of the recording in ``path``, per entity path, via rerun's own reader."""
    from rerun.chunk import RrdReader

    store = RrdReader(str(path)).stream().collect()
    out = defaultdict(list)
    for chunk in store.stream():
        out[chunk.entity_path].append(chunk.to_record_batch())
    return dict(out)


def column(batches: list, name: str, timeline: str = "sensor_time") -> tuple[np.ndarray, list]:
    """(times as int64 ns, values) of one component column over an entity's chunks, sorted by time."""
    times, values = [], []
    for rb in batches:
        if name not in rb.schema.names:
            continue
        t = rb.column(timeline).cast("int64").to_numpy() if timeline in rb.schema.names else None
        v = rb.column(name).to_pylist()
        for j, value in enumerate(v):
            if value is None:
                continue
            times.append(-1 if t is None else int(t[j]))
            values.append(value)
    order = np.argsort(times, kind="stable")
    return np.asarray(times, dtype=np.int64)[order], [values[j] for j in order]
