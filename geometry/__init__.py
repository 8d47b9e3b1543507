"""Rigid-body geometry: SO(3)/SE(3) maps, quaternion conversion and timestamped trajectories."""

from geometry.quaternion import (
    pose_to_tum,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_rotation,
    quat_xyzw_to_wxyz,
    rotation_to_quat_xyzw,
    tum_to_pose,
)
from geometry.se3 import check_rigid, compose, exp_se3, inverse, log_se3, make_pose, transform_points
from geometry.so3 import (
    exp_so3,
    hat,
    left_jacobian_inv_so3,
    left_jacobian_so3,
    log_so3,
    project_to_so3,
    vee,
)
from geometry.trajectory import Trajectory, TrajectoryRangeError, format_time_range_s

__all__ = [
    "Trajectory",
    "TrajectoryRangeError",
    "check_rigid",
    "compose",
    "exp_se3",
    "exp_so3",
    "format_time_range_s",
    "hat",
    "inverse",
    "left_jacobian_inv_so3",
    "left_jacobian_so3",
    "log_se3",
    "log_so3",
    "make_pose",
    "pose_to_tum",
    "project_to_so3",
    "quat_wxyz_to_xyzw",
    "quat_xyzw_to_rotation",
    "quat_xyzw_to_wxyz",
    "rotation_to_quat_xyzw",
    "transform_points",
    "tum_to_pose",
    "vee",
]
