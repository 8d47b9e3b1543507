"""The reprojection experiment: the same events with other poses, depth against GT, relative change."""

import numpy as np
import pytest
import torch
from test_depth_comparison import CONFIG, tiny_checkpoint

from core.errors import ConfigError, InputError
from geometry.trajectory import Trajectory
from mapping import pixel_filter
from mapping.derdnet import predict_depth, selection_mask
from sequences.dsec.sequence import open_dsec_sequence
from slam.depth_comparison import ComparisonWeights, run_depth_comparison
from slam.offline_tracking import MapNetworks, keyframe_depth
from slam.reprojection import GtPoseWindows, depth_by_pose_source
from slam.window_dsi import DsiConfig, WindowDsiBuilder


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


def test_keyframe_windows_serve_the_gt_rows_without_changing_them(street, weights):
    """GtPoseWindows: the keyframe map is the plain DERD-Net keyframe depth, and the gt rows pooled from
    keyframe windows equal a fresh comparison's, windows beyond the table's span left out."""
    same = Trajectory(street.trajectory.t_us, street.trajectory.T_world_body.copy())
    written = []
    gt_windows = GtPoseWindows(
        street,
        weights,
        config=CONFIG,
        cameras="stereo",
        map_filter="orig",
        on_window=lambda *a: written.append(a),
    )
    builder = WindowDsiBuilder(street, gt_windows.dsi_config)
    times = builder.reference_times()[:3]
    for t in times:
        window = builder.build(int(t))
        depth = gt_windows(window)
        plain = keyframe_depth(window.fused, "derdnet", "orig", street.dataset, weights.single)
        np.testing.assert_array_equal(np.isfinite(depth.depth_m), np.isfinite(plain.depth_m))
        np.testing.assert_allclose(depth.depth_m, plain.depth_m, rtol=1e-6, equal_nan=True)
        np.testing.assert_array_equal(depth.confidence, plain.confidence)
        np.testing.assert_array_equal(depth.T_world_rv, plain.T_world_rv)
    assert [w[0] for w in written] == ["gt"] * 3 and gt_windows.evaluator.windows_us == tuple(times)

    fresh = depth_by_pose_source(
        street, {"gt": street.trajectory, "copy": same}, weights, config=CONFIG, max_windows=2
    )
    calls = []
    reused = depth_by_pose_source(
        street, {"gt": street.trajectory, "copy": same}, weights, config=CONFIG, max_windows=2,
        evaluators={"gt": gt_windows.evaluator}, on_window=lambda source, maps: calls.append(source),
    )  # fmt: skip
    assert calls == ["copy", "copy"]  # the gt windows were not built again
    assert reused.comparisons["gt"].windows_us == tuple(times[:2])
    assert reused.metrics["gt"] == fresh.metrics["gt"]  # the third keyframe window is not pooled
    assert reused.metrics["copy"] == fresh.metrics["copy"]


def test_a_keyframe_window_without_ground_truth_still_gets_its_map(street, weights, monkeypatch):
    gt_windows = GtPoseWindows(street, weights, config=CONFIG, cameras="stereo", map_filter="denser")
    monkeypatch.setattr(gt_windows.evaluator, "ground_truth", lambda t_ref_us: None)
    builder = WindowDsiBuilder(street, gt_windows.dsi_config)
    window = builder.build(int(builder.reference_times()[0]))
    depth = gt_windows(window)
    plain = keyframe_depth(window.fused, "derdnet", "denser", street.dataset, weights.single)
    np.testing.assert_allclose(depth.depth_m, plain.depth_m, rtol=1e-6, equal_nan=True)
    assert np.isfinite(depth.depth_m).sum() > 0 and gt_windows.evaluator.windows_us == ()


def test_keyframe_maps_can_run_fewer_ensemble_members(street, weights):
    builder = WindowDsiBuilder(street, DsiConfig(num_planes=CONFIG.num_planes))
    dsi = builder.build(int(builder.reference_times()[0]), keep_cameras=False).fused
    both = keyframe_depth(dsi, "derdnet", "orig", street.dataset, weights.single)
    first = keyframe_depth(dsi, "derdnet", "orig", street.dataset, weights.single, MapNetworks(members=1))
    mask = selection_mask(dsi.votes, pixel_filter("orig", street.dataset))
    alone = predict_depth(dsi, mask, [weights.single[0]])
    np.testing.assert_array_equal(first.depth_m, alone.depth_m)  # the even member alone
    finite = np.isfinite(first.depth_m)
    assert finite.sum() > 100 and np.array_equal(finite, np.isfinite(both.depth_m))
    assert np.abs(first.depth_m[finite] - both.depth_m[finite]).max() > 1e-3  # the odd one mattered
    assert MapNetworks(members=5).select(weights.single) == list(weights.single)
    with pytest.raises(ConfigError, match="--map-members"):
        MapNetworks(members=0)
    with pytest.raises(ConfigError, match="precision"):
        MapNetworks(precision="float16")
