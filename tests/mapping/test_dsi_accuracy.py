"""End-to-end accuracy of the DSI + argmax pipeline on a scene of known geometry."""

import cv2
import numpy as np
import pytest

from geometry.camera import dsi_virtual_camera
from mapping import (
    ArgmaxDepthConfig,
    DepthPlanes,
    Dsi,
    DsiGrid,
    PosedCamera,
    accumulate_dsi,
    argmax_depth,
    fuse,
    pixel_filter,
    reference_view_pose,
)
from sequences.point_scene import render_depth, two_plane_sequence


@pytest.fixture(scope="module")
def scene():
    seq = two_plane_sequence(seed=0)
    P = seq.camera_left.optimal_new_camera_matrix()
    grid = DsiGrid(
        dsi_virtual_camera(P, seq.camera_left.resolution_wh),
        DepthPlanes(2.0, 12.0, 50),
        reference_view_pose(seq.trajectory_left, 500_000),
    )
    left = accumulate_dsi(
        seq.events_left, PosedCamera(seq.camera_left.undistortion_table(P), seq.trajectory_left), grid
    )
    right = accumulate_dsi(
        seq.events_right, PosedCamera(seq.camera_right.undistortion_table(P), seq.trajectory_right), grid
    )
    gt = render_depth(seq.patches, grid.camera, grid.T_world_rv)
    # Pixels within 2 px of a depth edge have no single true depth; judge the interior.
    interior = cv2.erode(np.isfinite(gt).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    return {
        "grid": grid,
        "mono": left,
        "stereo": Dsi(fuse([left.votes, right.votes]), grid),
        "gt": gt,
        "interior": interior,
    }


@pytest.mark.parametrize("modality", ["mono", "stereo"])
def test_argmax_depth_within_one_plane_spacing(scene, modality):
    config = ArgmaxDepthConfig(pixel_filter=pixel_filter("orig", "mvsec"), median_size=5)
    depth = argmax_depth(scene[modality], config)
    gt = scene["gt"]
    assert depth.num_points > 2000, "the selection should find the textured patches"
    assert np.mean(np.isfinite(gt[depth.mask])) > 0.98, "selected pixels lie on the patches"
    judged = depth.mask & scene["interior"]
    error = np.abs(depth.depth_m[judged] - gt[judged])
    spacing = scene["grid"].planes.spacing_at(gt[judged])
    assert np.mean(error <= spacing) >= 0.95
    for lo, hi in [(2.5, 3.5), (3.5, 7.0)]:  # both the fronto-parallel and the slanted patch
        on_patch = (gt[judged] >= lo) & (gt[judged] < hi)
        assert on_patch.sum() > 500
        assert np.mean(error[on_patch] <= spacing[on_patch]) >= 0.93
