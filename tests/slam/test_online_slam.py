"""The online loop tells its observer about every keyframe (the GT bootstrap included) and pose."""

from sequences.dsec.sequence import open_dsec_sequence
from slam.observer import NullObserver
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
