"""MVSEC hdf5 files: ``<seq>_data.hdf5`` (events) and ``<seq>_gt.hdf5`` (depth, poses).

Layout (the MVSEC release):

* ``<seq>_data.hdf5``: ``davis/{left,right}/events`` (N, 4) float64 rows ``[x, y, t, p]`` with raw
  (distorted) pixel column x and row y, t in UNIX seconds and p in {-1, +1}, sorted by t.
* ``<seq>_gt.hdf5``: ``davis/{left,right}/depth_image_raw`` and ``depth_image_rect`` (D, 260, 346)
  float32 [m], NaN where there is no depth, with ``..._ts`` (D,) float64 s; ``davis/left/pose`` and
  ``davis/left/odometry`` (N, 4, 4) float64 ``T_world_leftDAVIS`` with ``pose_ts`` / ``odometry_ts``.

Times are converted to int64 µs by rounding ``t * 1e6`` to the nearest integer: float64 resolves UNIX
seconds to 0.24 µs, so a stamp that was a whole µs comes back exactly.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import h5py
import numpy as np

from core.errors import InputError
from events.event_array import EventArray
from geometry.camera import CameraModel
from geometry.trajectory import Trajectory

MVSEC_SENSOR_WH = (346, 260)
_CAMERAS = ("left", "right")


def seconds_to_us(t_s: np.ndarray) -> np.ndarray:
    """float64 seconds (any shape) -> int64 µs, rounded to the nearest µs."""
    return np.round(np.asarray(t_s, dtype=np.float64) * 1e6).astype(np.int64)


class _Hdf5File:
    """An open hdf5 file whose errors name the file and the dataset."""

    _kind = ""
    _expected = ""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            what = "is a folder" if self.path.is_dir() else "not found"
            raise InputError(f"MVSEC {self._kind} file {what}: {self.path}. Expected {self._expected}.")
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as exc:
            raise InputError(
                f"Cannot open {self.path} as HDF5 ({exc}); it is truncated, corrupt or not an MVSEC "
                f"{self._kind} file ({self._expected}). Download it again."
            ) from exc

    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def has_dataset(self, name: str) -> bool:
        """Whether the file holds a dataset ``name`` (e.g. ``davis/right/events``); shape not checked."""
        if not self._file.id.valid:
            raise InputError(f"{self.path} has been closed; read inside its `with` block.")
        return isinstance(self._file.get(name), h5py.Dataset)

    def _dataset(self, name: str, ndim: int, trailing: tuple[int, ...] = ()) -> h5py.Dataset:
        if not self._file.id.valid:
            raise InputError(f"{self.path} has been closed; read inside its `with` block.")
        dset = self._file.get(name)
        if not isinstance(dset, h5py.Dataset):
            have = []
            self._file.visititems(lambda n, obj: have.append(n) if isinstance(obj, h5py.Dataset) else None)
            raise InputError(
                f"{self.path} has no dataset '{name}' (it has: {', '.join(sorted(have)) or 'none'}). "
                f"Expected {self._expected}."
            )
        if dset.ndim != ndim or (trailing and dset.shape[-len(trailing) :] != trailing):
            want = f"{ndim}-D" + (f" with trailing shape {trailing}" if trailing else "")
            raise InputError(f"{self.path}: '{name}' has shape {dset.shape}; expected {want}.")
        return dset

    def _read(self, dset: h5py.Dataset, index) -> np.ndarray:
        try:
            return np.asarray(dset[index])
        except OSError as exc:
            raise InputError(
                f"{self.path}: reading '{dset.name}' failed ({exc}); the file is truncated or corrupt. "
                "Download it again."
            ) from exc

    def _timestamps_us(self, name: str, count: int) -> np.ndarray:
        ts = self._read(self._dataset(name, 1), ())
        if ts.shape != (count,):
            raise InputError(
                f"{self.path}: '{name}' has {ts.size} stamps for {count} entries; expected one each."
            )
        if not np.all(np.isfinite(ts)):
            raise InputError(f"{self.path}: '{name}' holds NaN or infinite stamps.")
        return seconds_to_us(ts)


def _camera_name(camera: str) -> str:
    if camera not in _CAMERAS:
        raise InputError(f"camera must be 'left' or 'right', got {camera!r}.")
    return camera


class MvsecDataFile(_Hdf5File):
    """An open ``<seq>_data.hdf5`` that reads event time windows without loading a whole stream.

    Use as a context manager: ``with MvsecDataFile(path) as f: ev = f.read_events("left", t0_us, t1_us)``.

    Args:
        path: the ``_data.hdf5`` file.
        sensor_wh: (W, H) of the DAVIS 346, not stored in the file.
    """

    _kind = "data"
    _expected = "<seq>_data.hdf5 with davis/{left,right}/events (N, 4) float64 [x, y, t_s, p]"

    def __init__(self, path: str | os.PathLike, sensor_wh: tuple[int, int] = MVSEC_SENSOR_WH) -> None:
        super().__init__(path)
        self.sensor_wh = (int(sensor_wh[0]), int(sensor_wh[1]))

    def _events(self, camera: str) -> h5py.Dataset:
        return self._dataset(f"davis/{_camera_name(camera)}/events", 2, (4,))

    def num_events(self, camera: str = "left") -> int:
        return int(self._events(camera).shape[0])

    def _t_us(self, dset: h5py.Dataset, i: int) -> int:
        t = float(self._read(dset, (i, 2)))
        if not np.isfinite(t):
            raise InputError(f"{self.path}: '{dset.name}' row {i} has the time {t}.")
        return int(seconds_to_us(t))

    def time_range_us(self, camera: str = "left") -> tuple[int, int]:
        """Times [µs] of the first and the last event of ``camera`` (both inclusive)."""
        dset = self._events(camera)
        if not dset.shape[0]:
            raise InputError(f"{self.path}: '{dset.name}' holds no events, so it has no time range.")
        return self._t_us(dset, 0), self._t_us(dset, dset.shape[0] - 1)

    def _first_at_or_after(self, dset: h5py.Dataset, t_us: int) -> int:
        """Binary search on the sorted time column, one row per probe (O(log N) reads)."""
        lo, hi = 0, int(dset.shape[0])
        while lo < hi:
            mid = (lo + hi) // 2
            if self._t_us(dset, mid) < t_us:
                lo = mid + 1
            else:
                hi = mid
        return lo

    def read_events(self, camera: str, t0_us: int, t1_us: int) -> EventArray:
        """Events of ``camera`` with ``t0_us <= t < t1_us`` (UNIX time in µs).

        Only the rows of the window are read. Returns an EventArray with int64 ``t_us``, uint16
        raw pixels and polarity ±1 (empty if the window holds no events).

        Raises:
            InputError: the dataset is missing or malformed, the rows are not sorted by time, or a
                value is not a pixel inside ``sensor_wh`` / a polarity of ±1.
        """
        t0_us, t1_us = int(t0_us), int(t1_us)
        if t1_us < t0_us:
            raise InputError(
                f"read_events({t0_us}, {t1_us}): the window end lies before its start; swap them."
            )
        dset = self._events(camera)
        i0 = self._first_at_or_after(dset, t0_us)
        i1 = self._first_at_or_after(dset, t1_us)
        rows = self._read(dset, slice(i0, max(i0, i1)))
        if not np.all(np.isfinite(rows)):
            raise InputError(f"{self.path}: '{dset.name}' rows {i0}..{i1} hold NaN or infinite values.")
        p = rows[:, 3]
        if not np.all(np.abs(p) == 1):
            raise InputError(
                f"{self.path}: '{dset.name}' column 3 (p) must be -1 or +1, found {sorted(set(p))[:5]}."
            )
        try:
            return EventArray(seconds_to_us(rows[:, 2]), rows[:, 0], rows[:, 1], p, self.sensor_wh)
        except InputError as exc:
            raise InputError(
                f"{self.path}: '{dset.name}' rows {i0}..{i1}: {exc} (sensor_wh = {self.sensor_wh})."
            ) from exc


class MvsecGroundTruthFile(_Hdf5File):
    """An open ``<seq>_gt.hdf5``: depth images and poses of the left DAVIS.

    Use as a context manager: ``with MvsecGroundTruthFile(path) as gt: traj = gt.trajectory()``.
    """

    _kind = "ground-truth"
    _expected = "<seq>_gt.hdf5 with davis/{left,right}/depth_image_{raw,rect}[_ts] and davis/left/pose[_ts]"

    def _depth(self, camera: str, rectified: bool) -> h5py.Dataset:
        kind = "rect" if rectified else "raw"
        return self._dataset(f"davis/{_camera_name(camera)}/depth_image_{kind}", 3)

    def num_depth_images(self, camera: str = "left", rectified: bool = False) -> int:
        return int(self._depth(camera, rectified).shape[0])

    def depth_timestamps_us(self, camera: str = "left", rectified: bool = False) -> np.ndarray:
        """(D,) int64 µs (UNIX time) of the depth images (20 Hz in MVSEC)."""
        dset = self._depth(camera, rectified)
        return self._timestamps_us(dset.name.lstrip("/") + "_ts", dset.shape[0])

    def read_depth(self, index: int, camera: str = "left", rectified: bool = False) -> np.ndarray:
        """Depth image ``index``: (H, W) float32 Z [m], in the raw (distorted) image unless ``rectified``.

        Pixels without depth (NaN in MVSEC; 0, negative or infinite values too) are NaN.
        """
        dset = self._depth(camera, rectified)
        n = dset.shape[0]
        if not -n <= index < n:
            raise InputError(
                f"{self.path}: depth image {index} requested, '{dset.name}' holds {n} (0..{n - 1})."
            )
        depth = self._read(dset, index).astype(np.float32)
        depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
        return depth

    def trajectory(self, source: str = "pose") -> Trajectory:
        """Left-DAVIS poses ``T_world_leftDAVIS`` as a Trajectory (µs, UNIX time).

        Args:
            source: ``"pose"`` (``davis/left/pose``: motion capture indoors, Cartographer outdoors) or
                ``"odometry"`` (``davis/left/odometry``, LOAM, drifts).

        Raises:
            InputError: the datasets are missing or malformed, stamps do not increase, or a pose
                is not rigid.
        """
        if source not in ("pose", "odometry"):
            raise InputError(f"source must be 'pose' or 'odometry', got {source!r}.")
        dset = self._dataset(f"davis/left/{source}", 3, (4, 4))
        poses = self._read(dset, ())
        t_us = self._timestamps_us(f"davis/left/{source}_ts", poses.shape[0])
        try:
            return Trajectory(t_us, poses)
        except InputError as exc:
            raise InputError(f"{self.path}: '{dset.name}': {exc}") from exc


def undistort_depth(depth_raw: np.ndarray, camera: CameraModel, P: np.ndarray) -> np.ndarray:
    """Resample a raw-image depth map into the undistorted pinhole ``P`` (R = identity).

    DERD-Net's MVSEC ground truth: ``cv2.fisheye.undistortImage(depth_image_raw, K, D, Knew=P)``,
    i.e. bilinear interpolation of the raw depth at each undistorted pixel's distorted position. Here
    invalid pixels are NaN, so an output pixel whose four raw neighbours include an invalid one
    is NaN (never a blend with 0), as are pixels that map outside the raw image.

    Args:
        depth_raw: (H, W) depth Z [m] in the raw image of ``camera``, NaN (or <= 0) where unknown.
        camera: the sensor model (equidistant for MVSEC; radtan also works).
        P: (3, 3) or (3, 4) pinhole of the output, normally ``MvsecCalibration.virtual_P``.

    Returns:
        (H, W) float32 depth Z [m] in the undistorted camera (the same Z: undistortion only moves
        pixels, it does not rotate the frame); NaN where unknown.
    """
    depth = np.asarray(depth_raw, dtype=np.float32)
    if depth.shape != camera.shape_hw:
        raise InputError(
            f"depth_raw has shape {depth.shape}, but the camera is {camera.resolution_wh[0]}x"
            f"{camera.resolution_wh[1]} (W x H); pass an (H, W) image."
        )
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float32)
    P33 = np.asarray(P, dtype=np.float64)[:3, :3]
    size = camera.resolution_wh
    if camera.model == "equidistant":
        map_x, map_y = cv2.fisheye.initUndistortRectifyMap(
            camera.K, camera.distortion, np.eye(3), P33, size, cv2.CV_32FC1
        )
    else:
        dist = camera.distortion if camera.model == "radtan" else None
        map_x, map_y = cv2.initUndistortRectifyMap(camera.K, dist, np.eye(3), P33, size, cv2.CV_32FC1)
    return cv2.remap(
        depth, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan")
    )
