"""DSEC readers: calibration, LiDAR-IMU poses, ``events.h5`` and disparity ground truth.

Expected layout of one sequence (as unzipped from the DSEC downloads)::

    <seq>/calibration/cam_to_cam.yaml, cam_to_lidar.yaml
    <seq>/events/{left,right}/events.h5
    <seq>/disparity/event/000000.png, 000002.png, ...; <seq>/disparity/timestamps.txt

plus ``<drive>-odometry/pose.bag`` (LiDAR-IMU odometry from tub-rip/dvs_mcemvs) for poses.
:func:`open_dsec_sequence` opens such a folder (and the toolkit's synthetic sequences, written in the
same layout with an extra ``groundtruth/`` folder) as a :class:`~sequences.sequence.Sequence`.
"""

from sequences.dsec.calibration import DsecCalibration, load_dsec_calibration
from sequences.dsec.disparity import (
    depth_to_disparity_rectified,
    disparity_png_name,
    disparity_to_depth_unrectified,
    nearest_disparity_index,
    read_disparity_png,
    read_disparity_timestamps,
    write_disparity_png,
)
from sequences.dsec.events import DsecEventFile, DsecEventWriter, write_dsec_events
from sequences.dsec.poses import left_camera_trajectory, read_pose_bag, right_camera_trajectory, stamp_to_us
from sequences.dsec.sequence import DsecEvents, open_dsec_sequence, read_sequence_yaml

__all__ = [
    "DsecCalibration",
    "DsecEventFile",
    "DsecEventWriter",
    "DsecEvents",
    "depth_to_disparity_rectified",
    "disparity_png_name",
    "disparity_to_depth_unrectified",
    "left_camera_trajectory",
    "load_dsec_calibration",
    "nearest_disparity_index",
    "open_dsec_sequence",
    "read_disparity_png",
    "read_disparity_timestamps",
    "read_pose_bag",
    "read_sequence_yaml",
    "right_camera_trajectory",
    "stamp_to_us",
    "write_disparity_png",
    "write_dsec_events",
]
