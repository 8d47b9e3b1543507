"""MVSEC readers: the Kalibr camchain calibration and the ``_data.hdf5`` / ``_gt.hdf5`` files.

Expected files of one scene (from the MVSEC downloads)::

    <scene>_calib/camchain-imucam-<scene>.yaml      e.g. indoor_flying_calib.zip
    <seq>_data.hdf5, <seq>_gt.hdf5                  e.g. indoor_flying1_data.hdf5

:func:`open_mvsec_sequence` opens the three as a :class:`~sequences.sequence.Sequence`.
"""

from sequences.mvsec.calibration import MvsecCalibration, load_mvsec_calibration
from sequences.mvsec.hdf5 import (
    MVSEC_SENSOR_WH,
    MvsecDataFile,
    MvsecGroundTruthFile,
    seconds_to_us,
    undistort_depth,
)
from sequences.mvsec.sequence import MvsecEvents, open_mvsec_sequence

__all__ = [
    "MVSEC_SENSOR_WH",
    "MvsecCalibration",
    "MvsecDataFile",
    "MvsecEvents",
    "MvsecGroundTruthFile",
    "load_mvsec_calibration",
    "open_mvsec_sequence",
    "seconds_to_us",
    "undistort_depth",
]
