"""The per-keyframe byte budget behind the 500 MB estimate of viz.rerun_observer, on DSEC-size keyframes."""

from __future__ import annotations

import cv2
import numpy as np

from geometry.camera import CameraModel, dsi_virtual_camera
from mapping.depth_planes import DepthPlanes
from slam.observer import KeyframeView
from viz.rerun_observer import KEYFRAME_BUDGET_BYTES, RerunObserver

W, H, D = 640, 480, 100  # DSEC
P = np.array([[560.0, 0.0, 320.0], [0.0, 560.0, 240.0], [0.0, 0.0, 1.0]])


def edge_mask(rng, n_segments: int = 150) -> np.ndarray:
    """Semi-dense pixels as DSEC's F_orig selection gives them: 2 px wide edge segments, ~12 % of pixels."""
    mask = np.zeros((H, W), np.uint8)
    for _ in range(n_segments):
        x0, y0 = rng.integers(0, W), rng.integers(0, H)
        angle, length = rng.uniform(0, np.pi), rng.uniform(40, 200)
        x1, y1 = int(x0 + length * np.cos(angle)), int(y0 + length * np.sin(angle))
        cv2.line(mask, (int(x0), int(y0)), (x1, y1), 1, thickness=2)
    return mask.astype(bool)


def dsec_keyframe(index: int, rng, dense: bool = False) -> KeyframeView:
    """A DSEC-size keyframe: a noisy 100 x 480 x 640 DSI and depth maps with uniform random float32 depths.

    Semi-dense (default): DERD-Net and MC-EMVS on the same edge pixels, GT (LiDAR disparity) on half of
    the pixels of the lower 60 % of the image, where the LiDAR sees. Dense: every map valid everywhere.
    """
    depths = DepthPlanes(4.0, 50.0, D).depths_m
    dsi = rng.gamma(1.0, 1.0, (D, H, W)).astype(np.float32)
    if dense:
        valid = {name: np.ones((H, W), bool) for name in ("derdnet", "mcemvs", "gt")}
    else:
        edges = edge_mask(rng)
        lidar = (rng.random((H, W)) < 0.5) & (np.arange(H)[:, None] >= 0.4 * H)
        valid = {"derdnet": edges, "mcemvs": edges, "gt": lidar}
    maps = {}
    for name, ok in valid.items():
        maps[name] = np.where(ok, rng.uniform(4.0, 50.0, (H, W)), np.nan).astype(np.float32)
    return KeyframeView(
        index=index,
        t_us=index * 100_000,
        T_world_rv=np.eye(4),
        camera=dsi_virtual_camera(P, (W, H)),
        depths_m=depths,
        dsi=dsi,
        confidence=dsi.max(axis=0),
        selection=valid["derdnet"],
        depth_maps_m=maps,
    )


def stored_bytes_per_keyframe(tmp_path, dense: bool, n: int = 2) -> float:
    rng = np.random.default_rng(0)
    cam = CameraModel(P, (), "none", (W, H))
    sizes = []
    for count in (0, n):
        path = tmp_path / f"kf{count}.rrd"
        obs = RerunObserver.create("save", path=path)
        obs.on_start("budget", {"left": cam}, {}, None)
        for k in range(count):
            obs.on_keyframe(dsec_keyframe(k, rng, dense))
        obs.close()
        sizes.append(path.stat().st_size)
    return (sizes[1] - sizes[0]) / n


def test_semi_dense_keyframe_fits_the_budget(tmp_path):
    per_kf = stored_bytes_per_keyframe(tmp_path, dense=False)
    print(f"stored bytes per DSEC-size semi-dense keyframe: {per_kf:.0f}")
    assert per_kf <= KEYFRAME_BUDGET_BYTES


def test_dense_keyframe_matches_the_raw_arithmetic(tmp_path):
    """Fully dense maps barely compress: the docstring's raw 1,171 kB per keyframe (3 f32 + 2 u8 images
    at 320 x 240, 6,000 points) is then what is stored, which is why the budget assumes semi-dense maps."""
    per_kf = stored_bytes_per_keyframe(tmp_path, dense=True)
    print(f"stored bytes per DSEC-size dense keyframe: {per_kf:.0f}")
    assert 0.8 * 1_171_200 <= per_kf <= 1.05 * 1_171_200
