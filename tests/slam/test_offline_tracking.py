"""Offline tracking on the simulated street (192x144): the convergence basin, tracking a sequence
against keyframe maps built from GT depth (and from the argmax depth of DSIs), loss when the map is
out of view, recovery from a whip pan by the relocaliser (and, separately, by a GT restart)."""

import numpy as np
import pytest

from core.errors import ConfigError
from geometry.se3 import make_pose
from geometry.so3 import exp_so3
from sequences.dsec.sequence import open_dsec_sequence
from slam.offline_tracking import (
    OfflineTrackingConfig,
    convergence_basin,
    gt_depth_keyframe,
    pose_error,
    run_offline_tracking,
    tracking_camera,
)
from slam.window_dsi import DsiConfig
from tracking.tracker import EdgeTracker, TrackerConfig, TrackStatus


@pytest.fixture(scope="module")
def seq(small_street_root):
    return open_dsec_sequence(small_street_root)


def test_convergence_basin_for_2_degrees_and_5_cm(seq):
    # Success: OK and the map reprojects within 1 px RMS of its GT reprojection (192x144). 20 random
    # perturbations at each of the keyframes 1.2, 1.3, 1.4 s. (At 1.1 s, the first 100 ms of this
    # seed, only about half converge to 1 px: the basin there is narrower; see the benchmark table.)
    times = seq.depth_gt.t_us[2:5]
    results = [convergence_basin(seq, int(t), 2.0, 0.05, trials=20, seed=i) for i, t in enumerate(times)]
    success = np.concatenate([r.success for r in results])
    assert success.mean() >= 0.9, [r.success_rate for r in results]
    assert all(r.ok.all() for r in results)
    assert np.median(np.concatenate([r.reprojection_px for r in results])) < 0.7


def test_tracking_against_gt_depth_keyframes_stays_under_the_ate_bound(seq):
    result = run_offline_tracking(seq)
    assert len(result.results) >= 8 and result.num_lost == 0
    assert np.all(np.diff(result.t_us) > 0) and np.all(np.isfinite(result.T_world_cam))
    # 0.35 s of driving at 7 m/s starting from the GT pose: no alignment needed (and a 2.5 m straight
    # path would not constrain the roll of an SE(3) alignment anyway).
    err = result.errors_unaligned
    assert err.ate_m.rmse < 0.10 and err.are_deg.rmse < 0.5, (err.ate_m.rmse, err.are_deg.rmse)
    assert result.realtime_factor > 0 and result.mapping_s > 0


def test_tracking_against_argmax_depth_maps_of_monocular_dsis(seq):
    cfg = OfflineTrackingConfig(map_source="argmax", dsi=DsiConfig(num_planes=50, cameras="left"))
    result = run_offline_tracking(seq, cfg)
    assert len(result.results) >= 5 and sum(r.ok for r in result.results) >= len(result.results) - 1
    assert result.errors_unaligned.ate_m.rmse < 0.25


def test_a_map_out_of_view_is_flagged_lost(seq):
    cam = tracking_camera(seq)
    table = seq.rig.cameras["left"].undistortion_table(seq.rig.virtual_P)
    t = int(seq.depth_gt.t_us[1])
    kf = gt_depth_keyframe(seq, t, table=table)
    tracker = EdgeTracker(cam, table, TrackerConfig.for_resolution(cam.resolution_wh))
    tracker.set_map(kf.depth.points_world())
    turned = kf.T_world_rv @ make_pose(exp_so3(np.array([0.0, np.pi, 0.0])), np.zeros(3))  # looking back
    assert tracker.reset(turned, t) == ""
    frame = seq.events["left"].read(t, t + 30_000)
    res = tracker.track(frame)
    assert (
        res.status is TrackStatus.LOST and res.reason == "no_map_points" and "no map in view" in res.message
    )
    assert np.all(np.isfinite(res.T_world_cam))


WHIP_PAN_US = 1_450_000  # the camera yaws by 5° within 3 ms (tests/slam/conftest.py)


def errors_after(result, seq, t_us):
    """(rotation °, translation m) errors against GT of the frames after ``t_us``."""
    return [
        pose_error(r.T_world_cam, seq.trajectory.interpolate(np.array([r.t_us]))[0])
        for r in result.results
        if r.t_us > t_us
    ]


def test_the_relocaliser_recovers_from_a_whip_pan_and_is_counted(small_street_whip_pan_root):
    seq = open_dsec_sequence(small_street_whip_pan_root)
    result = run_offline_tracking(seq)  # the relocaliser is on by default
    assert result.relocalizations >= 1 and result.gt_restarts == 0
    assert result.relocalize_attempts >= result.relocalizations
    assert 0 < result.relocalize_s < result.tracking_s
    recovered = [r for r in result.results if r.relocalized]
    assert len(recovered) == result.relocalizations and recovered[0].t_us > WHIP_PAN_US
    # recovered within a few frames of the pan, then tracked to the end at the accuracy of before
    lost_after = [r for r in result.results if r.t_us > WHIP_PAN_US and not r.ok]
    assert len(lost_after) <= 3, [r.reason for r in lost_after]
    tail = errors_after(result, seq, recovered[0].t_us - 1)
    assert max(deg for deg, _ in tail) < 0.5 and max(m for _, m in tail) < 0.1, tail
    assert np.all(np.isfinite(result.T_world_cam))


def test_without_recovery_the_whip_pan_loses_the_track(small_street_whip_pan_root):
    seq = open_dsec_sequence(small_street_whip_pan_root)
    result = run_offline_tracking(seq, OfflineTrackingConfig(relocalize=False))
    assert result.relocalizations == 0 and result.relocalize_attempts == 0 and result.gt_restarts == 0
    after = [r for r in result.results if r.t_us > WHIP_PAN_US + 10_000]
    assert len(after) >= 10 and not any(r.ok for r in after)


def test_the_gt_restart_is_counted_apart_from_recoveries(small_street_whip_pan_root):
    seq = open_dsec_sequence(small_street_whip_pan_root)
    result = run_offline_tracking(seq, OfflineTrackingConfig(relocalize=False, gt_restart=True))
    # restarted at the GT pose of each keyframe it reaches lost (with the velocity of the pan, it can
    # lose the track again before the next one)
    assert result.gt_restarts >= 1 and result.relocalizations == 0 and result.relocalize_attempts == 0


def test_bad_configuration_is_refused():
    with pytest.raises(ConfigError):
        OfflineTrackingConfig(map_source="lidar")
