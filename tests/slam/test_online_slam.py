"""The online loop tells its observer about every keyframe (the GT bootstrap included) and pose, and
recovers from a whip pan with the relocaliser (never from ground truth)."""

from dataclasses import replace

import numpy as np
import pytest

from core.errors import ConfigError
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


class SlowMapping(Recorder):
    """Records when each keyframe enters the map, in tracked frames (the sequence's time, not the clock's)."""

    def __init__(self):
        super().__init__()
        self.entered_after_poses = []

    def on_keyframe(self, keyframe):
        super().on_keyframe(keyframe)
        self.entered_after_poses.append(self.poses)


def test_parallel_mapping_gives_the_sequential_poses_and_enters_maps_at_the_latency(small_street_long_root):
    seq = open_dsec_sequence(small_street_long_root)
    config = OnlineConfig(map_source="argmax", map_latency_windows=1)
    sequential, parallel = SlowMapping(), SlowMapping()
    a = run_online(seq, config, observer=sequential)
    b = run_online(seq, replace(config, parallel_mapping=True), observer=parallel)
    assert len(a.keyframe_times_us) >= 3 and a.keyframe_times_us == b.keyframe_times_us
    np.testing.assert_array_equal([r.T_world_cam for r in a.results], [r.T_world_cam for r in b.results])
    assert sequential.entered_after_poses == parallel.entered_after_poses
    # a keyframe made at once enters right after its own (newest) pose; with a latency of one window
    # the tracker first tracks the next 0.1 s of events against the old map
    now = SlowMapping()
    immediate = run_online(seq, replace(config, map_latency_windows=0), observer=now)
    for run, observer, lag in ((immediate, now, (0, 0)), (a, parallel, (50_000, 150_000))):
        for t_key, seen in zip(run.keyframe_times_us[1:], observer.entered_after_poses[1:], strict=True):
            if seen == len(run.results):
                continue  # made in the last windows: it enters after the loop, no lag to check
            assert lag[0] <= run.results[seen - 1].t_us - t_key <= lag[1], (t_key, run.results[seen - 1].t_us)
    assert (
        b.wall_s > 0
        and b.bootstrap_s > 0
        and b.loop_realtime_factor == pytest.approx(b.wall_s / b.duration_s)
    )


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"map_latency_windows": -1}, "map_latency_windows"),
        ({"parallel_mapping": True}, "map_latency_windows >= 1"),
    ],
)
def test_bad_mapping_schedules_are_refused(options, message):
    with pytest.raises(ConfigError, match=message):
        OnlineConfig(**options)


def test_without_a_thread_safe_numba_layer_mapping_runs_sequentially(
    small_street_long_root, monkeypatch, caplog
):
    import slam.online_slam as online

    seq = open_dsec_sequence(small_street_long_root)
    config = OnlineConfig(map_source="argmax", map_latency_windows=1, parallel_mapping=True, t1_us=1_400_000)
    parallel = run_online(seq, config)
    monkeypatch.setattr(online, "numba_runs_in_two_threads", lambda: False)
    with caplog.at_level("WARNING", logger="slam.online_slam"):
        fallback = run_online(seq, config)
    assert "mapping sequentially" in caplog.text
    np.testing.assert_array_equal(
        [r.T_world_cam for r in parallel.results], [r.T_world_cam for r in fallback.results]
    )
