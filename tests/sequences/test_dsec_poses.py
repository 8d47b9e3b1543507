from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_typestore

from core.errors import InputError
from events import EventArray
from geometry import TrajectoryRangeError, log_so3, rotation_to_quat_xyzw
from geometry.trajectory import format_us_as_s
from sequences.dsec import (
    DsecEventFile,
    left_camera_trajectory,
    load_dsec_calibration,
    read_pose_bag,
    right_camera_trajectory,
    write_dsec_events,
)
from sequences.dsec.poses import stamp_to_us
from sequences.tum import read_tum

REFERENCE = Path(__file__).resolve().parents[2] / ".." / "shared" / "reference" / "dsec"
BAG = REFERENCE / "zurich_city_04" / "lidar_imu_odometry_pose.bag"
GT = REFERENCE / "es-ptam" / "zurich_city_04_stamped_groundtruth_left_event_camera.txt"


def require(*paths):
    for path in paths:
        if not path.is_file():
            pytest.skip(f"DSEC reference file {path} is not available")


@pytest.fixture(scope="module")
def lidar_trajectory():
    require(BAG)
    return read_pose_bag(BAG)


def test_real_bag_covers_zurich_city_04(lidar_trajectory):
    assert len(lidar_trajectory) == 6205
    assert lidar_trajectory.start_us == 36339513459
    assert lidar_trajectory.end_us // 1000 == 36965248
    dt = np.diff(lidar_trajectory.t_us)
    assert 100_000 < dt.min() and dt.max() < 101_000  # 9.9 Hz


@pytest.fixture(scope="module")
def calib():
    require(
        REFERENCE / "zurich_city_04" / "cam_to_cam.yaml", REFERENCE / "zurich_city_04" / "cam_to_lidar.yaml"
    )
    return load_dsec_calibration(
        REFERENCE / "zurich_city_04" / "cam_to_cam.yaml", REFERENCE / "zurich_city_04" / "cam_to_lidar.yaml"
    )


def test_hand_eye_chain_reproduces_es_ptam_left_camera_groundtruth(lidar_trajectory, calib):
    require(GT)
    cam = left_camera_trajectory(lidar_trajectory, calib)
    gt = read_tum(GT)
    # Bag stamps (DSEC clock, s) -> int64 µs give GT's printed stamps exactly, pose for pose
    assert len(gt) == len(cam) == 6205
    np.testing.assert_array_equal(cam.t_us, gt.t_us)
    assert np.abs(cam.positions - gt.positions).max() < 1e-5
    # GT prints quaternions with 6 decimals: each component is within half a step (5e-7, plus 1e-7 of
    # ES-PTAM's own arithmetic) of ours ...
    q = rotation_to_quat_xyzw(cam.T_world_body[:, :3, :3])
    q_gt = np.loadtxt(GT, usecols=(4, 5, 6, 7))
    q *= np.sign(np.sum(q * q_gt, axis=1))[:, None]  # q and -q are one rotation
    assert np.abs(q - q_gt).max() < 6e-7
    # ... so the rotations agree to 2 |dq| <= 2 * (4 * (5e-7)^2)^0.5 = 2e-6 rad; 1e-6 rad is finer than
    # the file resolves (measured: median 9.6e-7, max 2.0e-6 rad)
    R_err = np.swapaxes(cam.T_world_body[:, :3, :3], 1, 2) @ gt.T_world_body[:, :3, :3]
    angle = np.linalg.norm(log_so3(R_err), axis=1)
    assert angle.max() < 2.5e-6
    np.testing.assert_allclose(cam.T_world_body[0], lidar_trajectory.T_world_body[0] @ calib.T_lidar_left)


def test_right_camera_follows_the_stereo_extrinsic(lidar_trajectory, calib):
    left = left_camera_trajectory(lidar_trajectory, calib)
    right = right_camera_trajectory(lidar_trajectory, calib)
    np.testing.assert_array_equal(right.t_us, left.t_us)
    # T_left_right = T_left_world T_world_right at every knot, and the right camera is 0.6 m to the right
    T_lr = np.linalg.inv(left.T_world_body) @ right.T_world_body
    np.testing.assert_allclose(T_lr, np.broadcast_to(calib.T_left_right, T_lr.shape), atol=1e-9)
    offset = left.T_world_body[:, :3, 0]  # the left camera's x axis in the world
    np.testing.assert_allclose(right.positions - left.positions, 0.599 * offset, atol=0.015)


def test_the_chain_is_lidar_pose_times_hand_eye(lidar_trajectory, calib):
    # T_world_cam0 = T_world_lidar · T_lidar_camRect1 · R_rect1 · T_10, spelled out at one knot
    T_rect1 = np.eye(4)
    T_rect1[:3, :3] = calib.R_rect1
    expected = lidar_trajectory.T_world_body[100] @ calib.T_lidar_camRect1 @ T_rect1 @ calib.T_10
    np.testing.assert_allclose(
        left_camera_trajectory(lidar_trajectory, calib).T_world_body[100], expected, atol=1e-12
    )


def test_stamps_round_to_the_nearest_microsecond():
    assert stamp_to_us(36339, 715178999) == 36339715179
    assert stamp_to_us(36339, 715178499) == 36339715178
    assert stamp_to_us(5, 999999500) == 6_000_000


def _write_bag(path, topic="/pose", point_only=False, stamps_ns=(1_000_000_000, 1_100_000_000)):
    """A small ROS1 bag of PoseStamped (or, with point_only, PointStamped) messages."""
    store = get_typestore(Stores.ROS1_NOETIC)
    types = store.types
    msgtype = "geometry_msgs/msg/PointStamped" if point_only else "geometry_msgs/msg/PoseStamped"
    with Writer(path) as writer:
        conn = writer.add_connection(topic, msgtype, typestore=store)
        for i, ns in enumerate(stamps_ns):
            stamp = types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
            header = types["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id=str(i))
            point = types["geometry_msgs/msg/Point"](x=float(i), y=0.0, z=0.0)
            if point_only:
                msg = types[msgtype](header=header, point=point)
            else:
                q = types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
                msg = types[msgtype](
                    header=header, pose=types["geometry_msgs/msg/Pose"](position=point, orientation=q)
                )
            # Bag (receive) time always increases; the header stamps are what the reader uses
            writer.write(conn, 10**9 * (i + 1), store.serialize_ros1(msg, msgtype))
    return path


def test_synthetic_bag_reads_back(tmp_path):
    traj = read_pose_bag(_write_bag(tmp_path / "p.bag"))
    np.testing.assert_array_equal(traj.t_us, [1_000_000, 1_100_000])
    np.testing.assert_allclose(traj.positions, [[0, 0, 0], [1, 0, 0]])


def test_missing_topic_lists_the_bag_topics(tmp_path):
    path = _write_bag(tmp_path / "p.bag", topic="/odometry/pose")
    with pytest.raises(
        InputError,
        match=r"p\.bag has no topic '/pose'; its topics are: /odometry/pose \(geometry_msgs/msg/PoseStamped",
    ):
        read_pose_bag(path)


def test_real_bag_missing_topic_lists_pose():
    require(BAG)
    with pytest.raises(InputError, match=r"no topic '/tf'.*/pose \(geometry_msgs/msg/PoseStamped\)"):
        read_pose_bag(BAG, topic="/tf")


def test_wrong_type_and_unsorted_stamps(tmp_path):
    with pytest.raises(InputError, match=r"holds \['geometry_msgs/msg/PointStamped'\]"):
        read_pose_bag(_write_bag(tmp_path / "a.bag", point_only=True))
    path = _write_bag(tmp_path / "b.bag", stamps_ns=(2_000_000_000, 1_000_000_000))
    with pytest.raises(InputError, match=r"b\.bag: message 1 .* strictly increasing"):
        read_pose_bag(path)


def test_missing_file_and_not_a_bag(tmp_path):
    with pytest.raises(InputError, match=r"Pose bag not found: .*nope\.bag"):
        read_pose_bag(tmp_path / "nope.bag")
    bad = tmp_path / "bad.bag"
    bad.write_text("not a bag\n")
    with pytest.raises(InputError, match=r"Cannot read .*bad\.bag as a ROS bag"):
        read_pose_bag(bad)


def test_truncated_real_bag_names_the_file(tmp_path):
    require(BAG)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(BAG.read_bytes()[:400_000])
    with pytest.raises(InputError, match=r"Cannot read .*cut\.bag as a ROS bag"):
        read_pose_bag(cut)


def test_poses_not_covering_the_events_name_both_ranges(tmp_path):
    """Events of a DSEC events.h5 at 2.0-2.3 s, poses from a bag at 1.0-1.1 s: interpolating the poses
    at the events' times fails with both time ranges in the message."""
    rng = np.random.default_rng(0)
    t_us = np.sort(rng.integers(2_000_000, 2_300_000, 1000))
    events = EventArray(
        t_us, rng.integers(0, 640, 1000), rng.integers(0, 480, 1000), np.ones(1000), (640, 480)
    )
    write_dsec_events(tmp_path / "events.h5", events, t_offset_us=1_990_000)
    poses = read_pose_bag(_write_bag(tmp_path / "p.bag"))
    with DsecEventFile(tmp_path / "events.h5") as f:
        t0, t1 = f.time_range_us
    assert not poses.covers(t0, t1)
    with pytest.raises(
        TrajectoryRangeError,
        match=rf"Requested times \[{format_us_as_s(t0)} s, {format_us_as_s(t1)} s\] are outside the "
        r"trajectory's time range \[1\.000000 s, 1\.100000 s\]",
    ):
        poses.interpolate(np.array([t0, t1]))
