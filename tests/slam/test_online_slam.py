"""The online loop tells its observer about every keyframe (the GT bootstrap included) and pose, and
recovers from a whip pan with the relocaliser (never from ground truth)."""

import numpy as np

from sequences.dsec.sequence import open_dsec_sequence
from slam.observer import NullObserver
from slam.offline_tracking import pose_error
from slam.online_slam import OnlineConfig, run_online


class Recorder(NullObserver):
    def __init__(self):
        self.keyframes, self.poses, self.maps = [], 0, 0

    def on_keyframe(self, keyframe):
        self.keyframes.append((keyframe.index, keyframe.pose_source))

    def on_pose(self, update):
        self.poses += 1

    def on_local_map(self, t_us, points_world, weights):
        self.maps += 1


def test_observer_hears_the_bootstrap_and_tracked_keyframes(small_street_long_root):
    recorder = Recorder()
    result = run_online(
        open_dsec_sequence(small_street_long_root), OnlineConfig(map_source="argmax"), observer=recorder
    )
    assert recorder.keyframes[0] == (0, "gt")
    assert [k for k, _ in recorder.keyframes] == list(range(len(result.keyframe_times_us)))
    assert all(source == "tracked" for _, source in recorder.keyframes[1:])
    assert recorder.poses == len(result.results) and recorder.maps == len(result.keyframe_times_us)


def test_the_online_loop_recovers_from_a_whip_pan_without_ground_truth(small_street_whip_pan_root):
    seq = open_dsec_sequence(small_street_whip_pan_root)
    pan_us = 1_450_000  # the camera yaws by 5° within 3 ms (tests/slam/conftest.py)
    result = run_online(seq, OnlineConfig(map_source="argmax"))
    assert result.relocalizations >= 1 and result.gt_restarts == 0
    assert result.relocalize_attempts >= result.relocalizations
    after = [r for r in result.results if r.t_us > pan_us]
    assert sum(r.ok for r in after) >= len(after) // 2
    # the online map drifts by about 1-2° before the pan already; lost, the tail would be 20-180° off
    last = after[-5:]
    errors = [pose_error(r.T_world_cam, seq.trajectory.interpolate(np.array([r.t_us]))[0]) for r in last]
    assert max(deg for deg, _ in errors) < 3.0, errors
    off = run_online(seq, OnlineConfig(map_source="argmax", relocalize=False))
    assert off.relocalizations == 0 and off.relocalize_attempts == 0
    assert sum(r.ok for r in off.results if r.t_us > pan_us) < sum(r.ok for r in after)
