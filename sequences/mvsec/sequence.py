"""Open an MVSEC recording (``<seq>_data.hdf5``, ``<seq>_gt.hdf5`` and the Kalibr camchain) as a
:class:`~sequences.sequence.Sequence` that follows the MVSEC protocol of MC-EMVS and DERD-Net.

* Events: ``davis/{left,right}/events`` of the data file, read window by window (UNIX time in µs).
  Without ``davis/right/events`` the rig is monocular.
* Rig: the camchain's equidistant cameras; ``T_left_right = inverse(cam1.T_cn_cnm1)``; the DSI pinhole
  is the left ``projection_matrix[:3, :3]`` (R_rect ignored, as MC-EMVS).
* Poses: ``davis/left/pose`` of the GT file (``T_world_leftDAVIS``; no hand-eye needed).
* Depth GT: ``davis/left/depth_image_raw`` undistorted into that pinhole (DERD-Net's
  ``cv2.fisheye.undistortImage(depth, K, D, Knew=P)``), loaded lazily; None if the file has none.
* Protocol: depth 1-6.5 m, 1 s windows every 0.05 s with the reference view mid-window.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from core.errors import InputError
from events import EventArray
from geometry.camera import CameraModel
from sequences.mvsec.calibration import MvsecCalibration, load_mvsec_calibration
from sequences.mvsec.hdf5 import MvsecDataFile, MvsecGroundTruthFile, undistort_depth
from sequences.sequence import (
    DEFAULT_DEPTH_RANGE_M,
    DEFAULT_DSI_WINDOWS,
    CameraRig,
    DepthGroundTruth,
    Sequence,
)

_DEPTH_RAW = "davis/left/depth_image_raw"


class MvsecEvents:
    """EventSource over one camera of an MVSEC ``_data.hdf5``: each :meth:`read` reads only its rows.

    The file stays open between reads; :meth:`close` releases it and the next read reopens it. A
    pickled copy reopens the file on its first read.

    Args:
        path: the ``_data.hdf5`` file.
        camera: ``"left"`` or ``"right"``.
        sensor_wh: (W, H) of the camera (from the calibration).

    Raises:
        InputError: the file or its ``davis/<camera>/events`` is missing or malformed, or it is empty.
    """

    def __init__(self, path: str | os.PathLike, camera: str, sensor_wh: tuple[int, int]) -> None:
        self.path = Path(path)
        self.camera = camera
        self._sensor_wh = (int(sensor_wh[0]), int(sensor_wh[1]))
        self._file: MvsecDataFile | None = MvsecDataFile(self.path, self._sensor_wh)
        try:
            self._num_events = self._file.num_events(camera)
            self._time_range_us = self._file.time_range_us(camera)  # raises for an empty stream
        except BaseException:
            self.close()
            raise

    def __repr__(self) -> str:
        return f"MvsecEvents({str(self.path)!r}, {self.camera!r}, {self._num_events} events)"

    @property
    def sensor_wh(self) -> tuple[int, int]:
        return self._sensor_wh

    @property
    def time_range_us(self) -> tuple[int, int]:
        """UNIX times [µs] of the first and the last event (inclusive)."""
        return self._time_range_us

    @property
    def num_events(self) -> int:
        return self._num_events

    def read(self, t0_us: int, t1_us: int) -> EventArray:
        """Events with ``t0_us <= t < t1_us`` (UNIX µs); int64 ``t_us``, raw uint16 pixels, p = ±1."""
        if self._file is None:
            self._file = MvsecDataFile(self.path, self._sensor_wh)
        return self._file.read_events(self.camera, t0_us, t1_us)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_file"] = None  # h5py handles do not pickle
        return state


class MvsecDepthMaps:
    """Lazy loader of left raw depth image ``i`` undistorted into ``P``: (H, W) float32 Z [m], NaN = no GT.

    Keeps the GT file open between loads; :meth:`close` releases it (the next load reopens it).
    """

    def __init__(self, path: Path, camera: CameraModel, P: np.ndarray, count: int) -> None:
        self.path = Path(path)
        self.camera = camera
        self.P = np.array(P, dtype=np.float64)
        self.count = int(count)
        self._file: MvsecGroundTruthFile | None = None

    def __call__(self, index: int) -> np.ndarray:
        if not 0 <= index < self.count:
            raise InputError(f"{self.path}: depth image {index} requested; there are {self.count}.")
        if self._file is None:
            self._file = MvsecGroundTruthFile(self.path)
        try:
            return undistort_depth(self._file.read_depth(index, "left"), self.camera, self.P)
        except InputError as exc:
            raise InputError(f"{self.path}: '{_DEPTH_RAW}' {index}: {exc}") from exc

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_file"] = None
        return state


def _ground_truth(path: Path, calib: MvsecCalibration):
    """(T_world_left trajectory, depth GT or None) from ``<seq>_gt.hdf5``."""
    with MvsecGroundTruthFile(path) as gt:
        trajectory = gt.trajectory("pose")
        if not gt.has_dataset(_DEPTH_RAW):
            return trajectory, None
        shape = gt.read_depth(0, "left").shape if gt.num_depth_images("left") else calib.left.shape_hw
        if shape != calib.left.shape_hw:
            raise InputError(
                f"{path}: '{_DEPTH_RAW}' images are {shape[1]}x{shape[0]} but the calibration "
                f"{calib.source} is {calib.left.resolution_wh[0]}x{calib.left.resolution_wh[1]} (W x H); "
                "use the camchain of the same scene."
            )
        t_us = gt.depth_timestamps_us("left")
    return trajectory, DepthGroundTruth(t_us, MvsecDepthMaps(path, calib.left, calib.virtual_P, len(t_us)))


def _default_name(data_h5: Path) -> str:
    stem = data_h5.stem
    return stem[: -len("_data")] if stem.endswith("_data") else stem


def open_mvsec_sequence(
    data_h5: str | os.PathLike,
    gt_h5: str | os.PathLike,
    camchain_yaml: str | os.PathLike,
    *,
    name: str | None = None,
) -> Sequence:
    """Open an MVSEC recording as a Sequence (protocol ``"mvsec"``, see the module docstring).

    Args:
        data_h5: ``<seq>_data.hdf5`` (events).
        gt_h5: ``<seq>_gt.hdf5`` (left-DAVIS poses and depth).
        camchain_yaml: ``camchain-imucam-<scene>.yaml`` (Kalibr, from ``<scene>_calib.zip``).
        name: the sequence name; default the data file's name without ``_data``, e.g. ``indoor_flying1``.

    Returns:
        A Sequence whose event sources read windows from the data file on demand (call
        :meth:`Sequence.close`, or use it as a context manager, to release the files).

    Raises:
        InputError: a file is missing or malformed, or the poses do not overlap the events.
    """
    data_h5, gt_h5 = Path(data_h5), Path(gt_h5)
    calib = load_mvsec_calibration(camchain_yaml)
    trajectory, depth_gt = _ground_truth(gt_h5, calib)
    with MvsecDataFile(data_h5, calib.left.resolution_wh) as data:
        cameras = ["left", "right"] if data.has_dataset("davis/right/events") else ["left"]
    models = {"left": calib.left, "right": calib.right}
    extrinsics = {"left": np.eye(4), "right": calib.T_left_right}
    events: dict[str, MvsecEvents] = {}
    try:
        for camera in cameras:
            events[camera] = MvsecEvents(data_h5, camera, models[camera].resolution_wh)
        sequence = Sequence(
            name=name or _default_name(data_h5),
            dataset="mvsec",
            rig=CameraRig(
                cameras={c: models[c] for c in cameras},
                T_left_cam={c: extrinsics[c] for c in cameras},
                virtual_P=calib.virtual_P,
            ),
            events=events,
            trajectory=trajectory,
            depth_range_m=DEFAULT_DEPTH_RANGE_M["mvsec"],
            dsi_windows=DEFAULT_DSI_WINDOWS["mvsec"],
            depth_gt=depth_gt,
            pose_source=f"{gt_h5} (davis/left/pose, T_world_leftDAVIS)",
        )
        _ = sequence.time_range_us  # fail now, naming the GT file, if poses and events never overlap
    except BaseException:
        for source in events.values():
            source.close()
        raise
    return sequence
