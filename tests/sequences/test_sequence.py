import pickle

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.errors import InputError
from events import EventArray
from geometry import Trajectory, compose, make_pose
from geometry.camera import CameraModel
from sequences.sequence import (
    DEFAULT_DEPTH_RANGE_M,
    DEFAULT_DSI_WINDOWS,
    CameraRig,
    DepthGroundTruth,
    DsiWindows,
    InMemoryEvents,
    Sequence,
)

WH = (64, 48)
K = np.array([[60.0, 0.0, 32.0], [0.0, 60.5, 24.0], [0.0, 0.0, 1.0]])
P = np.array([[58.0, 0.0, 31.5], [0.0, 58.2, 23.5], [0.0, 0.0, 1.0]])
T_LEFT_RIGHT = make_pose(Rotation.from_rotvec([0.01, -0.02, 0.005]).as_matrix(), [0.6, -0.002, 0.01])


def camera(wh=WH):
    return CameraModel(K=K, distortion=[-0.05, 0.02, 0.001, 0.0], model="radtan", resolution_wh=wh)


def stereo_rig():
    return CameraRig({"left": camera(), "right": camera()}, {"left": np.eye(4), "right": T_LEFT_RIGHT}, P)


def events(t_us, wh=WH):
    t_us = np.asarray(t_us, dtype=np.int64)
    n = len(t_us)
    return InMemoryEvents(EventArray(t_us, np.arange(n) % wh[0], np.arange(n) % wh[1], np.ones(n), wh))


def trajectory(t_us):
    """A curved trajectory: rotation about a tilted axis and a helix-like translation."""
    t_us = np.asarray(t_us, dtype=np.int64)
    s = (t_us - t_us[0]) / 1e6
    R = Rotation.from_rotvec(np.outer(s, [0.1, 0.5, -0.2])).as_matrix()
    p = np.stack([np.cos(s), 0.2 * s, 3.0 * s], axis=1)
    return Trajectory(t_us, make_pose(R, p))


def sequence(**overrides):
    kwargs = dict(
        name="toy",
        dataset="dsec",
        rig=stereo_rig(),
        events={"left": events([100, 500, 900]), "right": events([150, 600, 1000])},
        trajectory=trajectory([0, 400, 800]),
        depth_range_m=DEFAULT_DEPTH_RANGE_M["dsec"],
        dsi_windows=DEFAULT_DSI_WINDOWS["dsec"],
    )
    kwargs.update(overrides)
    return Sequence(**kwargs)


# -- DSI windows ----------------------------------------------------------------------------------


def test_dsec_windows_end_at_the_reference_view():
    w = DEFAULT_DSI_WINDOWS["dsec"]
    assert (w.duration_us, w.step_us, w.reference) == (200_000, 100_000, "end")
    assert w.window_at(1_000_000) == (800_000, 1_000_000)
    # Inside [0, 1 s]: the first window starts at 0, so its reference view is at 0.2 s
    np.testing.assert_array_equal(w.reference_times(0, 1_000_000), np.arange(200_000, 1_000_001, 100_000))
    assert w.reference_times(0, 1_000_000).dtype == np.int64
    np.testing.assert_array_equal(w.reference_times(5, 205), [])  # 0.2 µs too short for one window
    np.testing.assert_array_equal(w.reference_times(5, 200_005), [200_005])


def test_an_anchored_grid_keeps_its_reference_times_for_any_range():
    w = DEFAULT_DSI_WINDOWS["dsec"]
    # the grid of a sequence starting at 26 µs: reference views at 200_026 + k * 100_000
    np.testing.assert_array_equal(
        w.reference_times(1_234_567, 1_700_000, anchor_us=26), [1_500_026, 1_600_026]
    )
    np.testing.assert_array_equal(w.reference_times(1_300_026, 1_500_026, anchor_us=26), [1_500_026])
    np.testing.assert_array_equal(w.reference_times(0, 500_000, anchor_us=26), [200_026, 300_026, 400_026])
    np.testing.assert_array_equal(w.reference_times(1_350_000, 1_549_999, anchor_us=26), [])
    # without an anchor the first window starts at the range's start
    np.testing.assert_array_equal(w.reference_times(1_234_567, 1_700_000), [1_434_567, 1_534_567, 1_634_567])


def test_mvsec_windows_are_centred_on_the_reference_view():
    w = DEFAULT_DSI_WINDOWS["mvsec"]
    assert (w.duration_us, w.step_us, w.reference) == (1_000_000, 50_000, "middle")
    assert w.window_at(10_000_000) == (9_500_000, 10_500_000)
    refs = w.reference_times(0, 2_000_000)
    np.testing.assert_array_equal(refs, np.arange(500_000, 1_500_001, 50_000))
    assert len(refs) == 21
    for t in refs:  # every window lies inside the span
        t0, t1 = w.window_at(int(t))
        assert 0 <= t0 and t1 <= 2_000_000 and t1 - t0 == 1_000_000


def test_odd_middle_window_keeps_its_length():
    w = DsiWindows(3, 1, "middle")
    assert w.window_at(10) == (9, 12)
    np.testing.assert_array_equal(w.reference_times(0, 4), [1, 2])


@pytest.mark.parametrize(
    ("duration", "step", "reference", "match"),
    [
        (0, 1, "end", "duration_us must be positive"),
        (10, -1, "end", "step_us must be positive"),
        (0.2, 1, "end", "integer number of µs"),
        (10, 1, "start", "reference must be 'end' or 'middle'"),
    ],
)
def test_bad_windows(duration, step, reference, match):
    with pytest.raises(InputError, match=match):
        DsiWindows(duration, step, reference)


def test_windows_refuse_float_times():
    with pytest.raises(InputError, match="integer number of µs"):
        DEFAULT_DSI_WINDOWS["dsec"].window_at(1.5)


# -- rig ------------------------------------------------------------------------------------------


def test_rig_properties():
    rig = stereo_rig()
    assert rig.is_stereo and rig.camera_names == ("left", "right")
    assert rig.baseline_m == pytest.approx(np.linalg.norm([0.6, -0.002, 0.01]))
    cam = rig.dsi_camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.resolution_wh) == (58.0, 58.0, 31.5, 23.5, WH)
    assert not rig.virtual_P.flags.writeable and not rig.T_left_cam["right"].flags.writeable
    mono = CameraRig({"left": camera()}, {"left": np.eye(4)}, P)
    assert not mono.is_stereo and mono.baseline_m == 0.0 and mono.camera_names == ("left",)


def test_rig_undistortion_into_the_virtual_pinhole_is_computed_once():
    rig = stereo_rig()
    table = rig.virtual_undistortion("right")
    assert rig.virtual_undistortion("right") is table and not table.undistorted_xy.flags.writeable
    fresh = rig.cameras["right"].undistortion_table(rig.virtual_P)
    np.testing.assert_array_equal(table.undistorted_xy, fresh.undistorted_xy)
    np.testing.assert_array_equal(table.P, rig.virtual_P)
    assert rig.virtual_undistortion("left") is not table  # one table per camera
    with pytest.raises(InputError, match="no camera 'middle'"):
        rig.virtual_undistortion("middle")
    back = pickle.loads(pickle.dumps(rig))
    assert back._undistortion == {}  # not pickled
    np.testing.assert_array_equal(back.virtual_undistortion("right").undistorted_xy, table.undistorted_xy)


@pytest.mark.parametrize(
    ("cameras", "extrinsics", "virtual_P", "match"),
    [
        ({"right": 1}, {"right": np.eye(4)}, P, "needs a 'left' camera"),
        ({"left": 1, "middle": 1}, {"left": np.eye(4), "middle": np.eye(4)}, P, "unknown rig camera"),
        ({"left": 1, "right": 1}, {"left": np.eye(4)}, P, "extrinsics .* differ"),
        ({"left": 1, "right": 1}, {"left": np.eye(4), "right": 2 * np.eye(4)}, P, "T_left_right"),
        ({"left": 1}, {"left": T_LEFT_RIGHT}, P, "T_left_left must be the identity"),
        ({"left": 1}, {"left": np.eye(4)}, np.eye(2), "virtual_P must be"),
        ({"left": 1}, {"left": np.eye(4)}, np.diag([-1.0, 1.0, 1.0]), "virtual_P must be"),
        ({"left": 1}, {"left": np.eye(4)}, np.full((3, 3), np.nan), "virtual_P must be"),
    ],
)
def test_bad_rigs(cameras, extrinsics, virtual_P, match):
    cameras = {name: camera() for name in cameras}
    with pytest.raises(InputError, match=match):
        CameraRig(cameras, extrinsics, virtual_P)


# -- sequence -------------------------------------------------------------------------------------


def test_right_trajectory_is_left_times_extrinsic_at_the_knots():
    seq = sequence()
    assert seq.camera_trajectory("left") is seq.trajectory
    right = seq.camera_trajectory("right")
    np.testing.assert_array_equal(right.t_us, seq.trajectory.t_us)
    for T_world_left, T_world_right in zip(seq.trajectory.T_world_body, right.T_world_body, strict=True):
        np.testing.assert_allclose(T_world_right, T_world_left @ T_LEFT_RIGHT, atol=1e-12)
    # The right camera centre sits 0.6 m along the left camera's x axis (plus the small offsets)
    T0 = seq.trajectory.T_world_body[1]
    np.testing.assert_allclose(right.positions[1], T0[:3, 3] + T0[:3, :3] @ T_LEFT_RIGHT[:3, 3], atol=1e-12)
    np.testing.assert_allclose(right.interpolate(400), compose(seq.trajectory.interpolate(400), T_LEFT_RIGHT))
    with pytest.raises(InputError, match="no camera 'center'"):
        seq.camera_trajectory("center")


def test_time_range_is_the_intersection_of_events_and_poses():
    seq = sequence()
    # left events [100, 900], right [150, 1000], poses [0, 800]
    assert seq.time_range_us == (150, 800)
    assert seq.cameras == ("left", "right")
    np.testing.assert_array_equal(
        sequence(dsi_windows=DsiWindows(300, 200, "end")).dsi_reference_times(), [450, 650]
    )
    late = sequence(trajectory=trajectory([5_000, 6_000]), pose_source="late.tum")
    with pytest.raises(InputError, match=r"do not overlap.*late\.tum"):
        _ = late.time_range_us


def test_sequence_validates_its_parts():
    with pytest.raises(InputError, match=r"events for cameras \['left'\] but the rig has"):
        sequence(events={"left": events([1, 2])})
    with pytest.raises(InputError, match=r"right events come from a \(32, 48\) sensor"):
        sequence(events={"left": events([1, 2]), "right": events([1, 2], wh=(32, 48))})
    with pytest.raises(InputError, match="0 < zmin < zmax"):
        sequence(depth_range_m=(50.0, 4.0))
    with pytest.raises(InputError, match="dataset must be one of"):
        sequence(dataset="kitti")
    assert sequence(depth_range_m=[1, 6.5]).depth_range_m == (1.0, 6.5)


def test_in_memory_events_read_half_open_windows():
    source = events([100, 200, 200, 300])
    assert source.time_range_us == (100, 300) and source.sensor_wh == WH
    np.testing.assert_array_equal(source.read(200, 300).t_us, [200, 200])
    assert isinstance(source, InMemoryEvents)
    with pytest.raises(InputError, match="at least one event"):
        InMemoryEvents(EventArray.empty(WH))


def test_close_reaches_sources_and_depth_loader():
    closed = []

    class Closing:
        sensor_wh = WH
        time_range_us = (0, 10)

        def read(self, t0_us, t1_us):
            return EventArray.empty(WH)

        def close(self):
            closed.append("left")

    class Loader:
        def __call__(self, i):
            return np.zeros((48, 64), np.float32)

        def close(self):
            closed.append("depth")

    gt = DepthGroundTruth(np.array([5]), Loader())
    with sequence(
        rig=CameraRig({"left": camera()}, {"left": np.eye(4)}, P),
        events={"left": Closing()},
        trajectory=trajectory([0, 10]),
        depth_gt=gt,
    ) as seq:
        assert seq.time_range_us == (0, 10)
    assert closed == ["left", "depth"]


# -- depth ground truth ---------------------------------------------------------------------------


def test_depth_lookup_by_time_is_lazy_and_within_tolerance():
    loaded = []

    def load(i):
        loaded.append(i)
        return np.full((2, 3), float(i), np.float32)

    gt = DepthGroundTruth(np.array([100, 200, 300]), load)
    assert len(gt) == 3 and loaded == []
    t, depth = gt.nearest(240, max_dt_us=50)
    assert t == 200 and depth[0, 0] == 1.0
    assert gt.nearest(260, 50)[0] == 300
    assert gt.nearest_index(250, 50) == 1  # a tie goes to the earlier map
    assert gt.nearest(351, 50) is None and gt.nearest(350, 50)[0] == 300
    assert loaded == [1, 2, 2]
    assert DepthGroundTruth(np.array([], np.int64), load).nearest(0, 10) is None
    with pytest.raises(InputError, match="increase strictly"):
        DepthGroundTruth(np.array([1, 1]), load)
    with pytest.raises(InputError, match="integer µs"):
        DepthGroundTruth(np.array([1.5]), load)


def test_sequence_pickles():
    seq = sequence()
    back = pickle.loads(pickle.dumps(seq))
    np.testing.assert_array_equal(back.events["left"].read(0, 1000).t_us, [100, 500, 900])
    np.testing.assert_array_equal(back.trajectory.T_world_body, seq.trajectory.T_world_body)
