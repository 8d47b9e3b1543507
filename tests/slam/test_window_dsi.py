"""Window DSIs of a simulated sequence: the DSEC protocol's windows and reference views, and wrong
poses visibly break the depth (the accuracy itself is checked at full resolution in
test_street_depth_accuracy.py)."""

import numpy as np
import pytest

from core.errors import ConfigError
from geometry.trajectory import Trajectory
from mapping import ArgmaxDepthConfig, argmax_depth, pixel_filter
from sequences.dsec.sequence import open_dsec_sequence
from slam.window_dsi import DsiConfig, DsiVolumes, WindowDsiBuilder


def median_relative_error(builder, seq, t_ref):
    window = builder.build(t_ref)
    depth = argmax_depth(window.fused, ArgmaxDepthConfig(pixel_filter=pixel_filter("orig", "dsec")))
    _, gt = seq.depth_gt.nearest(t_ref, 50_000)
    sel = depth.mask & np.isfinite(gt) & (gt < 50)
    return np.median(np.abs(depth.depth_m[sel] - gt[sel]) / gt[sel]), sel.sum(), window


@pytest.fixture(scope="module")
def seq(small_street_root):
    return open_dsec_sequence(small_street_root)


def test_windows_follow_the_dsec_protocol(seq):
    builder = WindowDsiBuilder(seq, DsiConfig(num_planes=60))
    times = builder.reference_times()
    assert len(times) >= 2
    np.testing.assert_array_equal(np.diff(times), 100_000)
    first_event = seq.time_range_us[0]
    assert times[0] == first_event + 200_000  # the first full 0.2 s window, RV at its end
    window = builder.build(int(times[0]))
    assert window.window_us == (int(times[0]) - 200_000, int(times[0]))
    assert set(window.per_camera) == {"left", "right"} and min(window.num_events.values()) > 1000
    np.testing.assert_allclose(window.grid.T_world_rv, seq.trajectory.interpolate(times[0]), atol=1e-12)


def test_wrong_poses_break_the_depth(seq):
    good = WindowDsiBuilder(seq, DsiConfig(num_planes=60))
    t_ref = int(good.reference_times()[1])
    err_good, _, _ = median_relative_error(good, seq, t_ref)
    # Poses that drift sideways (0.8 m over the sequence): the rays no longer meet, depth goes wrong.
    poses = seq.trajectory.T_world_body.copy()
    poses[:, :3, 3] += np.linspace(0, 1.0, len(poses))[:, None] * np.array([0.8, 0.0, 0.0])
    wrong = WindowDsiBuilder(seq, DsiConfig(num_planes=60), trajectory=Trajectory(seq.trajectory.t_us, poses))
    err_wrong, _, _ = median_relative_error(wrong, seq, t_ref)
    assert err_wrong > 2 * err_good


def test_monocular_sequence_cannot_build_stereo(seq):
    from dataclasses import replace

    from sequences.sequence import CameraRig

    rig = CameraRig({"left": seq.rig.cameras["left"]}, {"left": np.eye(4)}, seq.rig.virtual_P)
    mono = replace(seq, rig=rig, events={"left": seq.events["left"]})
    with pytest.raises(ConfigError, match="monocular"):
        WindowDsiBuilder(mono, DsiConfig(cameras="stereo"))


def test_a_build_without_per_camera_dsis_fuses_the_same_volume(seq):
    builder = WindowDsiBuilder(seq, DsiConfig(num_planes=40))
    t_ref = int(builder.reference_times()[0])
    kept = builder.build(t_ref)
    lean = builder.build(t_ref, keep_cameras=False)
    assert lean.per_camera == {} and set(kept.per_camera) == {"left", "right"}
    np.testing.assert_array_equal(lean.fused.votes, kept.fused.votes)
    assert lean.num_events == kept.num_events and lean.fused.votes.max() > 0
    # the kept build's cameras are its own volumes, not overwritten by the fusion
    assert not np.array_equal(kept.per_camera["left"].votes, kept.fused.votes)


def test_builds_into_one_volume_set_equal_fresh_builds(seq):
    builder = WindowDsiBuilder(seq, DsiConfig(num_planes=40))
    t1, t2 = (int(t) for t in builder.reference_times()[:2])
    volumes = DsiVolumes()
    for keep in (True, False):
        first = builder.build(t1, keep_cameras=keep, volumes=volumes)
        np.testing.assert_array_equal(first.fused.votes, builder.build(t1).fused.votes)
        second = builder.build(t2, keep_cameras=keep, volumes=volumes)
        fresh = builder.build(t2)
        np.testing.assert_array_equal(second.fused.votes, fresh.fused.votes)  # overwritten, not accumulated
        for name, dsi in second.per_camera.items():
            np.testing.assert_array_equal(dsi.votes, fresh.per_camera[name].votes)
        assert second.fused.votes is first.fused.votes  # the same memory: the first window is gone
