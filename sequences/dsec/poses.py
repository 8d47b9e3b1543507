"""DSEC camera poses from the LiDAR-IMU odometry bags (``<drive>-odometry/pose.bag``).

DSEC has no official pose ground truth. MC-EMVS, ES-PTAM and the event-based SLAM survey use
LiDAR-IMU odometry distributed as a ROS1 bag with one ``geometry_msgs/PoseStamped`` topic ``/pose``
holding ``T_world_lidar``; ``header.stamp`` is on the DSEC clock (``(t + t_offset) / 1e6`` s of
``events.h5``). The left event camera's poses follow from the hand-eye chain
``T_world_cam0 = T_world_lidar · T_lidar_cam0``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError

from core.errors import InputError
from geometry.quaternion import quat_xyzw_to_rotation
from geometry.se3 import make_pose
from geometry.trajectory import Trajectory, format_us_as_s
from sequences.dsec.calibration import DsecCalibration

_POSE_STAMPED = "geometry_msgs/msg/PoseStamped"


def stamp_to_us(sec: int, nanosec: int) -> int:
    """A ROS time as int64 µs, rounded to the nearest µs.

    The bags' nanoseconds are microsecond stamps that went through a float (e.g. ``715178999`` ns
    for 715179 µs), so rounding, not truncation, recovers the DSEC clock.
    """
    return int(sec) * 1_000_000 + (int(nanosec) + 500) // 1000


def _open_error(path: Path, exc: Exception) -> InputError:
    return InputError(
        f"Cannot read {path} as a ROS bag ({exc}). Expected the DSEC LiDAR-IMU odometry bag "
        "(<drive>-odometry/pose.bag from tub-rip/dvs_mcemvs), a ROS1 .bag file."
    )


def _read_messages(reader: AnyReader, path: Path, topic: str) -> tuple[list[int], list[list[float]]]:
    """Stamps [µs] and rows ``tx ty tz qx qy qz qw`` of every message on ``topic``."""
    connections = [c for c in reader.connections if c.topic == topic]
    if not connections:
        have = ", ".join(f"{name} ({info.msgtype})" for name, info in sorted(reader.topics.items()))
        raise InputError(
            f"{path} has no topic {topic!r}; its topics are: {have or 'none'}. Pass one of them as topic."
        )
    wrong = {c.msgtype for c in connections} - {_POSE_STAMPED}
    if wrong:
        raise InputError(f"{path}: topic {topic!r} holds {sorted(wrong)}, not {_POSE_STAMPED}.")
    t_us, rows = [], []
    for connection, _, raw in reader.messages(connections=connections):
        msg = reader.deserialize(raw, connection.msgtype)
        p, q = msg.pose.position, msg.pose.orientation
        t_us.append(stamp_to_us(msg.header.stamp.sec, msg.header.stamp.nanosec))
        rows.append([p.x, p.y, p.z, q.x, q.y, q.z, q.w])
    return t_us, rows


def _require_increasing(t_us: np.ndarray, path: Path, topic: str) -> None:
    bad = np.flatnonzero(np.diff(t_us) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise InputError(
            f"{path}: message {i} on {topic!r} has header.stamp {format_us_as_s(t_us[i])} s, not after "
            f"message {i - 1} ({format_us_as_s(t_us[i - 1])} s); poses must have strictly increasing stamps."
        )


def read_pose_bag(path: str | os.PathLike, topic: str = "/pose") -> Trajectory:
    """Read ``T_world_lidar`` from a DSEC LiDAR-IMU odometry bag.

    Args:
        path: ROS1 bag, e.g. ``lidar_imu_odometry_pose.bag``.
        topic: ``geometry_msgs/PoseStamped`` topic.

    Returns:
        Trajectory of ``T_world_lidar`` (N, 4, 4) [m] at ``header.stamp`` as int64 µs on the DSEC clock.

    Raises:
        InputError: the file is missing or not a bag, the topic is absent (the message lists the
            bag's topics) or of another type, it has no messages, or stamps are not increasing.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(
            f"Pose bag not found: {path}. Expected the DSEC LiDAR-IMU odometry bag "
            "(<drive>-odometry/pose.bag from tub-rip/dvs_mcemvs)."
        )
    try:
        with AnyReader([path]) as reader:
            t_us, rows = _read_messages(reader, path, topic)
    except InputError:
        raise
    except (AnyReaderError, OSError, ValueError) as exc:  # not a bag, truncated, or undecodable
        raise _open_error(path, exc) from exc
    if not t_us:
        raise InputError(f"{path}: topic {topic!r} has no messages.")
    t = np.array(t_us, dtype=np.int64)
    _require_increasing(t, path, topic)
    data = np.array(rows, dtype=np.float64)
    try:
        poses = make_pose(quat_xyzw_to_rotation(data[:, 3:]), data[:, :3])
        return Trajectory(t, poses)
    except InputError as exc:
        raise InputError(f"{path}: invalid pose on {topic!r}: {exc}") from exc


def left_camera_trajectory(T_world_lidar: Trajectory, calib: DsecCalibration) -> Trajectory:
    """Left event camera (cam0) poses ``T_world_cam0 = T_world_lidar · T_lidar_cam0`` at the same knots.

    ``T_lidar_cam0 = T_lidar_camRect1 · R_rect1 · T_10`` (:attr:`DsecCalibration.T_lidar_left`). The
    hand-eye is applied to the knots before any interpolation, as MC-EMVS does.

    Raises:
        InputError: ``calib`` was loaded without cam_to_lidar.yaml.
    """
    return T_world_lidar.right_multiply(calib.T_lidar_left)


def right_camera_trajectory(T_world_lidar: Trajectory, calib: DsecCalibration) -> Trajectory:
    """Right event camera (cam3) poses ``T_world_cam3 = T_world_cam0 · T_30⁻¹`` at the same knots.

    Raises:
        InputError: ``calib`` was loaded without cam_to_lidar.yaml.
    """
    return T_world_lidar.right_multiply(calib.T_lidar_right)
