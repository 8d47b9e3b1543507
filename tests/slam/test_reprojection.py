"""The reprojection experiment: the same events with other poses, depth against GT, relative change."""

import pytest
import torch
from test_depth_comparison import CONFIG, tiny_checkpoint

from core.errors import InputError
from geometry.trajectory import Trajectory
from sequences.dsec.sequence import open_dsec_sequence
from slam.depth_comparison import ComparisonWeights, run_depth_comparison
from slam.reprojection import depth_by_pose_source


@pytest.fixture(scope="module")
def street(small_street_root):
    torch.set_num_threads(1)
    return open_dsec_sequence(small_street_root)


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    d = tmp_path_factory.mktemp("w")
    return ComparisonWeights(single=(tiny_checkpoint(d / "e.pth", 1, 0), tiny_checkpoint(d / "o.pth", 1, 1)))


def drifting(trajectory, metres_per_s):
    poses = trajectory.T_world_body.copy()
    seconds = (trajectory.t_us - trajectory.t_us[0]) / 1e6
    poses[:, 0, 3] += metres_per_s * seconds
    return Trajectory(trajectory.t_us, poses)


def test_gt_source_equals_the_plain_comparison_and_bad_poses_cost_depth(street, weights):
    noisy = drifting(street.trajectory, 2.0)
    result = depth_by_pose_source(
        street, {"gt": street.trajectory, "tracked": noisy}, weights, config=CONFIG, max_windows=2
    )
    plain = run_depth_comparison(street, weights, config=CONFIG, max_windows=2, camera_setups=("stereo",))
    assert result.metrics["gt"]["mcemvs"]["orig"] == plain.metrics[("stereo", "argmax", "orig")]
    assert result.metrics["gt"]["derdnet"]["denser"] == plain.metrics[("stereo", "derdnet", "denser")]
    # 2 m/s of drift along x bends every ray: argmax depth clearly degrades
    change = result.relative_change("tracked")
    assert change["mcemvs"]["orig"]["median_ae_m"] > 0.5
    report = result.to_dict()
    assert set(report) == {"gt", "tracked", "relative_change"}
    assert set(report["gt"]) == {"mcemvs", "derdnet"} and set(report["gt"]["mcemvs"]) == {"orig", "denser"}
    assert report["relative_change"]["tracked"]["derdnet"]["orig"]["n_points"] == pytest.approx(
        report["tracked"]["derdnet"]["orig"]["n_points"] / report["gt"]["derdnet"]["orig"]["n_points"] - 1
    )


def test_identical_poses_change_nothing(street, weights):
    same = Trajectory(street.trajectory.t_us, street.trajectory.T_world_body.copy())
    result = depth_by_pose_source(
        street, {"gt": street.trajectory, "copy": same}, weights, config=CONFIG, max_windows=1
    )
    for method in ("mcemvs", "derdnet"):
        for values in result.relative_change("copy")[method].values():
            assert all(v == 0.0 for v in values.values())


def test_poses_on_another_clock_are_refused(street, weights):
    shifted = Trajectory(street.trajectory.t_us + 100_000_000, street.trajectory.T_world_body)
    with pytest.raises(InputError, match="sequence clock"):
        depth_by_pose_source(street, {"gt": street.trajectory, "est": shifted}, weights, config=CONFIG)
