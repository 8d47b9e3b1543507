"""Input validation of events and DSI construction: clear errors instead of wrong volumes."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.errors import InputError
from events import EventArray
from geometry.camera import CameraModel, PinholeCamera
from geometry.trajectory import Trajectory, TrajectoryRangeError
from mapping.depth_planes import DepthPlanes
from mapping.dsi import Dsi, DsiGrid, PosedCamera, accumulate_dsi, accumulate_multi_camera

W, H = 40, 30


def camera():
    return PinholeCamera(30.0, 30.0, 19.5, 14.5, (W, H))


def grid(d=6):
    return DsiGrid(camera(), DepthPlanes(1.0, 5.0, d), np.eye(4))


def posed(t0_us=0, t1_us=2_000_000, resolution_wh=(W, H)):
    sensor = CameraModel(camera().K, np.zeros(0), "none", resolution_wh)
    T1 = np.eye(4)
    T1[0, 3] = 0.1
    return PosedCamera(
        sensor.undistortion_table(camera().K), Trajectory(np.array([t0_us, t1_us]), np.stack([np.eye(4), T1]))
    )


def events(n=50, t0_us=100_000, t1_us=1_900_000, sensor_wh=(W, H), seed=0):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(t0_us, t1_us + 1, n))
    t[0], t[-1] = t0_us, t1_us
    return EventArray(
        t, rng.integers(0, sensor_wh[0], n), rng.integers(0, sensor_wh[1], n), np.ones(n), sensor_wh
    )


# --- EventArray -----------------------------------------------------------------------------------


def test_event_outside_the_sensor_is_rejected_with_its_index_and_the_sensor_size():
    x = np.array([1, 5, 40, 3])
    y = np.array([2, 2, 7, 29])
    with pytest.raises(InputError) as info:
        EventArray(np.arange(4), x, y, np.ones(4), (W, H))
    message = str(info.value)
    assert "event 2" in message and "x=40" in message and "y=7" in message and "40x30" in message
    with pytest.raises(InputError, match=r"event 3 .*y=30.* 40x30"):
        EventArray(np.arange(4), [0, 1, 2, 3], [0, 1, 2, 30], np.ones(4), (W, H))


def test_event_on_the_last_row_and_column_is_accepted():
    ev = EventArray(np.arange(2), [39, 0], [0, 29], [1, -1], (W, H))
    assert ev.x.tolist() == [39, 0] and ev.y.tolist() == [0, 29]


def test_unsorted_timestamps_are_rejected_naming_the_index():
    t = np.array([10, 20, 20, 15, 30])
    with pytest.raises(InputError, match=r"t_us\[3\] = 15 < t_us\[2\] = 20"):
        EventArray(t, np.zeros(5), np.zeros(5), np.ones(5), (W, H))


def test_equal_timestamps_are_allowed():
    ev = EventArray(np.array([5, 5, 5]), np.zeros(3), np.zeros(3), np.ones(3), (W, H))
    assert ev.start_us == ev.end_us == 5


@pytest.mark.parametrize("short", ["x", "y", "p"])
def test_mismatched_lengths_are_rejected(short):
    arrays = {"t_us": np.arange(5), "x": np.zeros(5), "y": np.zeros(5), "p": np.ones(5)}
    arrays[short] = arrays[short][:4]
    with pytest.raises(InputError, match=rf"t_us has 5, {short} has 4"):
        EventArray(**arrays, sensor_wh=(W, H))


# --- accumulate_dsi -------------------------------------------------------------------------------


def test_poses_not_covering_the_events_raise_with_both_time_ranges():
    ev = events(t0_us=500_000, t1_us=1_500_000)
    with pytest.raises(TrajectoryRangeError) as info:
        accumulate_dsi(ev, posed(t0_us=1_000_000, t1_us=2_000_000), grid())
    message = str(info.value)
    assert "1.000000-2.000000 s" in message  # the poses
    assert "0.500000-1.500000 s" in message  # the events
    assert isinstance(info.value, InputError)


def test_events_ending_after_the_poses_raise():
    ev = events(t0_us=100_000, t1_us=2_000_001)
    with pytest.raises(TrajectoryRangeError, match=r"0\.100000-2\.000001 s"):
        accumulate_dsi(ev, posed(), grid())


def test_events_exactly_at_the_pose_range_ends_are_accepted():
    ev = events(t0_us=0, t1_us=2_000_000)
    votes = accumulate_dsi(ev, posed(), grid()).votes
    assert votes.sum() > 0


def test_undistortion_table_for_another_sensor_size_is_rejected():
    ev = events(sensor_wh=(W, H))
    with pytest.raises(InputError, match=r"50x30 sensor but the events come from a 40x30 sensor"):
        accumulate_dsi(ev, posed(resolution_wh=(50, 30)), grid())


@pytest.mark.parametrize(
    "out",
    [
        np.zeros((6, H, W + 1), np.float32),
        np.zeros((5, H, W), np.float32),
        np.zeros((6, H, W), np.float64),
        np.zeros((6, H, 2 * W), np.float32)[:, :, ::2],  # right shape, not C-contiguous
    ],
)
def test_bad_out_array_is_rejected(out):
    with pytest.raises(InputError, match="out must be"):
        accumulate_dsi(events(), posed(), grid(), out=out)
    assert not np.any(out)  # nothing was written


@pytest.mark.parametrize("voting", ["trilinear", "Bilinear", ""])
def test_unknown_voting_is_rejected(voting):
    with pytest.raises(InputError, match="voting"):
        accumulate_dsi(events(), posed(), grid(), voting=voting)


@pytest.mark.parametrize("packet_size", [0, -5])
def test_non_positive_packet_size_is_rejected(packet_size):
    with pytest.raises(InputError, match="packet_size"):
        accumulate_dsi(events(), posed(), grid(), packet_size=packet_size)


def test_empty_event_window_gives_zero_dsi_and_a_warning():
    g = grid()
    with pytest.warns(RuntimeWarning, match="empty event window"):
        dsi = accumulate_dsi(EventArray.empty((W, H)), posed(), g)
    assert dsi.votes.shape == g.shape and dsi.votes.dtype == np.float32
    assert not np.any(dsi.votes)


def centre_on_far_plane_camera(rotvec, offset_m=0.0):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[2, 3] = 5.0 - offset_m  # the camera centre lies on the far plane Z = zmax of the RV (= world)
    sensor = CameraModel(camera().K, np.zeros(0), "none", (W, H))
    return PosedCamera(sensor.undistortion_table(camera().K), Trajectory(np.array([0, 10]), np.stack([T, T])))


def test_camera_centre_on_the_far_plane_is_rejected():
    ev = EventArray(np.arange(5), np.arange(5), np.arange(5), np.ones(5), (W, H))
    # 1e-11 m in front of the plane: the homography is still invertible, the guard must fire.
    with pytest.raises(InputError, match="far depth plane; increase zmax_m"):
        accumulate_dsi(ev, centre_on_far_plane_camera([0.0, 0.0, 0.0], offset_m=1e-11), grid())


def test_camera_centre_exactly_on_the_far_plane_without_rotation_is_rejected():
    ev = EventArray(np.arange(5), np.arange(5), np.arange(5), np.ones(5), (W, H))
    with pytest.raises(InputError, match="far depth plane"):
        accumulate_dsi(ev, centre_on_far_plane_camera([0.0, 0.0, 0.0]), grid())


def test_multi_camera_needs_one_event_array_per_camera():
    with pytest.raises(InputError, match="events for 2 cameras but 1 camera"):
        accumulate_multi_camera([events(), events(seed=1)], [posed()], grid())


def test_multi_camera_builds_one_dsi_per_camera():
    g = grid()
    a, b = events(seed=1), events(seed=2)
    dsis = accumulate_multi_camera([a, b], [posed(), posed()], g)
    np.testing.assert_array_equal(dsis[0].votes, accumulate_dsi(a, posed(), g).votes)
    np.testing.assert_array_equal(dsis[1].votes, accumulate_dsi(b, posed(), g).votes)
    assert not np.array_equal(dsis[0].votes, dsis[1].votes)


# --- Dsi ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "votes",
    [
        np.zeros((6, H, W), np.float64),
        np.zeros((6, W, H), np.float32),
        np.zeros((7, H, W), np.float32),
        np.zeros((H, W), np.float32),
    ],
)
def test_dsi_with_wrong_votes_is_rejected(votes):
    with pytest.raises(InputError, match=r"\(D, H, W\) = \(6, 30, 40\)"):
        Dsi(votes, grid())


def test_dsi_grid_rejects_a_non_rigid_reference_pose():
    T = np.eye(4)
    T[0, 0] = 2.0
    with pytest.raises(InputError, match="T_world_rv has a rotation block that is not orthonormal"):
        DsiGrid(camera(), DepthPlanes(1.0, 5.0, 6), T)
