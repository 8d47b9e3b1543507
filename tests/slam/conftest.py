import dataclasses

import numpy as np
import pytest
import torch
from test_depth_comparison import tiny_checkpoint

from geometry.se3 import make_pose
from geometry.so3 import exp_so3
from geometry.trajectory import Trajectory
from sequences.dsec.sequence import open_dsec_sequence
from sequences.synthetic.generate import (
    SyntheticSequenceSpec,
    generate_synthetic_sequence,
    scene_and_trajectory,
)
from sequences.tum import write_tum

# The end-to-end check runs at the real DSEC resolution (640x480), 0.45 s.
FULL_STREET = SyntheticSequenceSpec(
    "street", "dsec_zurich_city_04", "dsec", 0.45, seed=0, resolution_scale=1.0, gt_max_depth_m=100.0
)


@pytest.fixture(scope="session")
def full_street_root(tmp_path_factory):
    return generate_synthetic_sequence(
        FULL_STREET, tmp_path_factory.mktemp("sequences") / "full_street", progress=False
    )


def whip_pan_spec(base: SyntheticSequenceSpec, root):
    """``base``'s drive with the camera yawed by 5° within 3 ms at 1.45 s (a whip pan between the
    GT-depth keyframes of 1.4 and 1.5 s), as a recorded path written under ``root``."""
    _, trajectory = scene_and_trajectory(base)
    t = np.arange(trajectory.start_us, trajectory.end_us + 1, 1000)
    s = np.clip((t - 1_450_000) / 3000.0, 0.0, 1.0)
    s = s * s * (3.0 - 2.0 * s)
    yaw = [make_pose(exp_so3(np.array([0.0, np.deg2rad(5.0) * a, 0.0])), np.zeros(3)) for a in s]
    path = root / "whip_pan.tum"
    write_tum(path, Trajectory(t, trajectory.interpolate(t) @ np.stack(yaw)))
    return dataclasses.replace(base, trajectory_file=str(path))


@pytest.fixture(scope="session")
def small_street_whip_pan_root(small_street_long_spec, tmp_path_factory):
    root = tmp_path_factory.mktemp("sequences")
    spec = whip_pan_spec(small_street_long_spec, root)
    return generate_synthetic_sequence(spec, root / "small_street_whip_pan", progress=False)


@pytest.fixture(scope="session")
def reprojection_inputs(small_street_root, tmp_path_factory):
    """A GT estimate of the small street wobbled 5 cm along x, and a tiny two-member ensemble."""
    torch.set_num_threads(1)
    d = tmp_path_factory.mktemp("run_inputs")
    gt = open_dsec_sequence(small_street_root).trajectory
    poses = gt.T_world_body.copy()
    poses[:, 0, 3] += 0.05 * np.sin(np.arange(len(poses)) / 7.0)  # 5 cm of wobble along x
    write_tum(d / "estimate.tum", Trajectory(gt.t_us, poses))
    tiny_checkpoint(d / "even.pth", 1, 0)
    tiny_checkpoint(d / "odd.pth", 1, 1)
    return d
