"""Open a sequence in the DSEC layout (real DSEC drives and the toolkit's synthetic sequences) as a
:class:`~sequences.sequence.Sequence`.

Layout of ``<root>`` (only the calibration and the left events are required)::

    calibration/cam_to_cam.yaml        DSEC calibration (cam0 = left, cam3 = right event camera)
    calibration/cam_to_lidar.yaml      optional; needed only for poses from a LiDAR-IMU pose bag
    events/left/events.h5              DSEC events (Blosc/ZSTD, t relative to t_offset)
    events/right/events.h5             optional; without it the rig is monocular
    disparity/event/NNNNNN.png         optional DSEC disparity GT (rectified left view), with
    disparity/timestamps.txt           one µs stamp per PNG (000000.png, 000002.png, ...)
    groundtruth/poses_left.tum         optional default poses: T_world_left, TUM, absolute µs
                                       on the events' clock (t + t_offset)
    groundtruth/depth/timestamps.txt   optional metric depth GT, one µs stamp per map, with
    groundtruth/depth/NNNNNN.npy       (H, W) float maps [m] in the DSI frame, NaN = no GT; the
                                       i-th stamp belongs to the i-th file in numeric name order
    sequence.yaml                      optional: name, protocol (dsec | mvsec),
                                       depth_range_m: [zmin, zmax], virtual_P: 3x3,
                                       dsi_windows: {duration_us, step_us, reference};
                                       any other key goes to Sequence.metadata

The DSI frame is the undistorted, unrectified left camera with the rig's DSI pinhole
``dsi_virtual_camera(virtual_P, (W, H))``; ``virtual_P`` defaults to the DSEC choice
``cv2.getOptimalNewCameraMatrix(K0, D0, (W, H), 0)``. Depth GT comes from ``groundtruth/depth`` when
present, otherwise from the disparity PNGs (MC-EMVS' DSEC evaluation protocol); both are loaded
lazily, one map per lookup. All times are absolute int64 µs on the events' clock.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from core.errors import InputError
from events import EventArray
from geometry.camera import PinholeCamera
from geometry.trajectory import Trajectory
from sequences.dsec.calibration import DsecCalibration, load_dsec_calibration
from sequences.dsec.disparity import (
    disparity_png_name,
    disparity_to_depth_unrectified,
    read_disparity_png,
    read_disparity_timestamps,
)
from sequences.dsec.events import DsecEventFile
from sequences.dsec.poses import left_camera_trajectory, read_pose_bag
from sequences.sequence import (
    DEFAULT_DEPTH_RANGE_M,
    DEFAULT_DSI_WINDOWS,
    PROTOCOLS,
    CameraRig,
    DepthGroundTruth,
    DsiWindows,
    Sequence,
)
from sequences.tum import read_tum

LAYOUT = """<root>/calibration/cam_to_cam.yaml   (+ cam_to_lidar.yaml for pose bags)
<root>/events/left/events.h5          (+ events/right/events.h5 for stereo)
<root>/disparity/event/NNNNNN.png + disparity/timestamps.txt      (optional)
<root>/groundtruth/poses_left.tum                                 (optional)
<root>/groundtruth/depth/timestamps.txt + groundtruth/depth/NNNNNN.npy   (optional)
<root>/sequence.yaml                                              (optional)"""

POSES_TUM = Path("groundtruth") / "poses_left.tum"
_SEQUENCE_YAML = "sequence.yaml"
_WINDOW_KEYS = ("duration_us", "step_us", "reference")
_NPY_NAME = re.compile(r"\d+\.npy")


# -- events -------------------------------------------------------------------------------------


class DsecEvents:
    """EventSource over one camera's DSEC ``events.h5``: each :meth:`read` decompresses only its window.

    The file stays open between reads; :meth:`close` releases it and the next read reopens it. A
    pickled copy (e.g. in a worker process) reopens the file on its first read.

    Args:
        path: the ``events.h5`` file.
        sensor_wh: (W, H) of the camera (from the calibration; not stored in the file).

    Raises:
        InputError: the file is missing, unreadable or not in the DSEC layout (see
            :class:`~sequences.dsec.events.DsecEventFile`), or it holds no events.
    """

    def __init__(self, path: str | os.PathLike, sensor_wh: tuple[int, int]) -> None:
        self.path = Path(path)
        self._sensor_wh = (int(sensor_wh[0]), int(sensor_wh[1]))
        self._file: DsecEventFile | None = DsecEventFile(self.path, self._sensor_wh)
        if self._file.num_events == 0:
            self._file.close()
            raise InputError(f"{self.path} holds no events; a sequence needs events in every camera file.")
        self._num_events = self._file.num_events
        self._t_offset_us = self._file.t_offset_us
        self._time_range_us = self._file.time_range_us

    def __repr__(self) -> str:
        return f"DsecEvents({str(self.path)!r}, {self._num_events} events)"

    @property
    def sensor_wh(self) -> tuple[int, int]:
        return self._sensor_wh

    @property
    def time_range_us(self) -> tuple[int, int]:
        """Absolute times [µs] of the first and the last event (inclusive)."""
        return self._time_range_us

    @property
    def num_events(self) -> int:
        return self._num_events

    @property
    def t_offset_us(self) -> int:
        """The file's ``/t_offset`` [µs]."""
        return self._t_offset_us

    def read(self, t0_us: int, t1_us: int) -> EventArray:
        """Events with ``t0_us <= t < t1_us`` (absolute µs); int64 ``t_us``, raw uint16 pixels, p = ±1."""
        if self._file is None:
            self._file = DsecEventFile(self.path, self._sensor_wh)
        return self._file.read(t0_us, t1_us)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_file"] = None  # h5py handles do not pickle; reopen on the first read
        return state


# -- depth ground truth -----------------------------------------------------------------------------


class NpyDepthMaps:
    """Lazy loader of ``groundtruth/depth/NNNNNN.npy``: map ``i`` as (H, W) float32 Z [m], NaN = no GT.

    Values that are not finite and positive (NaN, 0, negative, inf) are no ground truth.
    """

    def __init__(self, files: list[Path], shape_hw: tuple[int, int]) -> None:
        self.files = list(files)
        self.shape_hw = tuple(shape_hw)

    def __call__(self, index: int) -> np.ndarray:
        if not 0 <= index < len(self.files):
            raise InputError(
                f"depth map {index} requested; there are {len(self.files)} (0..{len(self.files) - 1})."
            )
        path = self.files[index]
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            raise InputError(f"Cannot read the depth map {path} ({exc}); write it with numpy.save.") from exc
        if depth.shape != self.shape_hw or not np.issubdtype(depth.dtype, np.floating):
            raise InputError(
                f"{path} holds a {depth.dtype} array of shape {depth.shape}; expected (H, W) = "
                f"{self.shape_hw} float metres in the DSI frame (the undistorted left camera)."
            )
        depth = depth.astype(np.float32)
        depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
        return depth


class DisparityDepthMaps:
    """Lazy loader of DSEC disparity PNG ``i`` as depth (H, W) float32 Z [m] in ``camera`` (NaN = no GT).

    Converts with :func:`~sequences.dsec.disparity.disparity_to_depth_unrectified` (MC-EMVS' protocol).
    """

    def __init__(self, event_dir: Path, count: int, calib: DsecCalibration, camera: PinholeCamera) -> None:
        self.event_dir = Path(event_dir)
        self.count = int(count)
        self.calib = calib
        self.camera = camera

    def __call__(self, index: int) -> np.ndarray:
        if not 0 <= index < self.count:
            raise InputError(
                f"disparity frame {index} requested; there are {self.count} (0..{self.count - 1})."
            )
        path = self.event_dir / disparity_png_name(index)
        disparity = read_disparity_png(path)
        try:
            return disparity_to_depth_unrectified(disparity, self.calib, self.camera)
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from exc


def _require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise InputError(f"{what} not found: {path}. The DSEC sequence layout is:\n{LAYOUT}")
    return path


def _npy_depth(folder: Path, shape_hw: tuple[int, int]) -> DepthGroundTruth:
    stamps_path = _require_file(folder / "timestamps.txt", "Depth ground-truth timestamps")
    t_us = read_disparity_timestamps(stamps_path)
    files = sorted((p for p in folder.iterdir() if _NPY_NAME.fullmatch(p.name)), key=lambda p: int(p.stem))
    if len(files) != len(t_us):
        raise InputError(
            f"{folder} holds {len(files)} depth maps NNNNNN.npy but {stamps_path} lists {len(t_us)} stamps; "
            "write one map per stamp (the i-th stamp belongs to the i-th file in numeric order)."
        )
    return DepthGroundTruth(t_us, NpyDepthMaps(files, shape_hw))


def _disparity_depth(folder: Path, calib: DsecCalibration, camera: PinholeCamera) -> DepthGroundTruth:
    stamps_path = _require_file(folder / "timestamps.txt", "Disparity timestamps")
    event_dir = folder / "event"
    if not event_dir.is_dir():
        raise InputError(
            f"{event_dir} is missing but {stamps_path} exists; unzip <seq>_disparity_event.zip there "
            f"(or remove {folder}). The DSEC sequence layout is:\n{LAYOUT}"
        )
    t_us = read_disparity_timestamps(stamps_path)
    missing = [i for i in range(len(t_us)) if not (event_dir / disparity_png_name(i)).is_file()]
    if missing:
        raise InputError(
            f"{event_dir} lacks {len(missing)} of the {len(t_us)} disparity PNGs listed in {stamps_path}, "
            f"first {disparity_png_name(missing[0])}; DSEC numbers them 000000.png, 000002.png, ..."
        )
    return DepthGroundTruth(t_us, DisparityDepthMaps(event_dir, len(t_us), calib, camera))


def _depth_ground_truth(root: Path, calib: DsecCalibration, camera: PinholeCamera) -> DepthGroundTruth | None:
    """Depth GT from groundtruth/depth (preferred), else from disparity/, else None."""
    if (root / "groundtruth" / "depth").is_dir():
        return _npy_depth(root / "groundtruth" / "depth", camera.shape_hw)
    if (root / "disparity").is_dir():
        return _disparity_depth(root / "disparity", calib, camera)
    return None


# -- poses ----------------------------------------------------------------------------------------


def _poses_help(root: Path) -> str:
    return (
        f"Give the poses of the left event camera: put a TUM file of T_world_left (absolute µs on the "
        f"events' clock, t + t_offset) at {root / POSES_TUM}, or pass poses= (on the command line "
        "--poses FILE) a TUM file, a DSEC LiDAR-IMU odometry pose bag (.bag; needs "
        f"{root / 'calibration' / 'cam_to_lidar.yaml'} for the hand-eye), or a Trajectory."
    )


def _load_poses(
    root: Path, poses: str | os.PathLike | Trajectory | None, calib: DsecCalibration
) -> tuple[Trajectory, str]:
    """T_world_left and a description of where it came from."""
    if isinstance(poses, Trajectory):
        return poses, "trajectory given by the caller"
    if poses is None:
        path = root / POSES_TUM
        if not path.is_file():
            raise InputError(f"No poses for the DSEC sequence {root}: {path} not found. {_poses_help(root)}")
    else:
        try:
            path = Path(poses)
        except TypeError as exc:
            raise InputError(
                f"poses must be a file path or a Trajectory, got {poses!r}. {_poses_help(root)}"
            ) from exc
        if not path.is_file():
            raise InputError(f"Pose file not found: {path}. {_poses_help(root)}")
    if path.suffix.lower() == ".bag":
        if calib.T_lidar_camRect1 is None:
            raise InputError(
                f"{path} is a LiDAR-IMU pose bag (T_world_lidar); turning it into left-camera poses needs "
                f"the hand-eye in {root / 'calibration' / 'cam_to_lidar.yaml'}, which is missing. Copy "
                "cam_to_lidar.yaml from <seq>_calibration.zip (or DSEC's lidar_imu.zip), or pass a TUM file "
                "of left-camera poses instead."
            )
        trajectory = left_camera_trajectory(read_pose_bag(path), calib)
        return trajectory, f"{path} (LiDAR-IMU odometry bag, hand-eye T_lidar_cam0 from cam_to_lidar.yaml)"
    return read_tum(path), f"{path} (TUM, T_world_left)"


# -- sequence.yaml --------------------------------------------------------------------------------


@dataclass
class SequenceConfig:
    """The optional ``sequence.yaml`` of a DSEC-layout folder, with protocol defaults filled in.

    Attributes:
        name: sequence name, or None (then the folder name).
        protocol: ``"dsec"`` (default) or ``"mvsec"``.
        depth_range_m: (zmin, zmax) [m]; default 4-50 (dsec) or 1-6.5 (mvsec).
        dsi_windows: standard DSI windows; default 0.2 s / 0.1 s / end (dsec), 1 s / 0.05 s / middle (mvsec).
        virtual_P: (3, 3) DSI pinhole override [px], or None (the calibration's optimal new camera matrix).
        metadata: every other key of the file.
    """

    name: str | None = None
    protocol: str = "dsec"
    depth_range_m: tuple[float, float] = DEFAULT_DEPTH_RANGE_M["dsec"]
    dsi_windows: DsiWindows = DEFAULT_DSI_WINDOWS["dsec"]
    virtual_P: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)


def _int_us(value: Any, path: Path, key: str) -> int:
    # bool is an int in Python; `true` for a duration is a typo, not 1 µs
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise InputError(f"{path}: '{key}' must be a positive integer number of µs, got {value!r}.")
    return value


def _windows(value: Any, path: Path, protocol: str) -> DsiWindows:
    if not isinstance(value, dict):
        raise InputError(
            f"{path}: 'dsi_windows' must be a mapping with keys {list(_WINDOW_KEYS)}, got {value!r}."
        )
    unknown = sorted(set(value) - set(_WINDOW_KEYS))
    if unknown:
        raise InputError(f"{path}: unknown key(s) {unknown} in 'dsi_windows'; allowed: {list(_WINDOW_KEYS)}.")
    default = DEFAULT_DSI_WINDOWS[protocol]
    duration = _int_us(value.get("duration_us", default.duration_us), path, "dsi_windows.duration_us")
    step = _int_us(value.get("step_us", default.step_us), path, "dsi_windows.step_us")
    reference = value.get("reference", default.reference)
    if reference not in ("end", "middle"):
        raise InputError(f"{path}: 'dsi_windows.reference' must be 'end' or 'middle', got {reference!r}.")
    return DsiWindows(duration, step, reference)


def _depth_range(value: Any, path: Path) -> tuple[float, float]:
    ok = isinstance(value, list | tuple) and len(value) == 2
    ok = ok and all(isinstance(z, int | float) and not isinstance(z, bool) for z in value)
    if not ok or not (np.all(np.isfinite(value)) and 0 < value[0] < value[1]):
        raise InputError(
            f"{path}: 'depth_range_m' must be [zmin, zmax] in metres with 0 < zmin < zmax, got {value!r}."
        )
    return float(value[0]), float(value[1])


def _virtual_P(value: Any, path: Path) -> np.ndarray:
    try:
        P = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        P = np.empty(0)
    if (
        P.shape != (3, 3)
        or not np.all(np.isfinite(P))
        or P[0, 0] <= 0
        or P[1, 1] <= 0
        or not np.allclose(P[2], [0, 0, 1])
    ):
        raise InputError(
            f"{path}: 'virtual_P' must be a 3x3 pinhole [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with "
            f"fx, fy > 0, got {value!r}."
        )
    return P


def read_sequence_yaml(path: str | os.PathLike) -> SequenceConfig:
    """Read a ``sequence.yaml``; an absent file gives the DSEC defaults.

    Raises:
        InputError: the file is not yaml or not a mapping, or a known key has a bad value (the
            message names the file and the key).
    """
    path = Path(path)
    if not path.exists():
        return SequenceConfig()
    try:
        tree = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise InputError(f"Cannot parse {path} as yaml: {exc}") from exc
    tree = {} if tree is None else tree  # an empty file means "all defaults"
    if not isinstance(tree, dict):
        raise InputError(
            f"{path} must be a yaml mapping (keys name, protocol, depth_range_m, ...), got {tree!r}."
        )
    tree = dict(tree)
    protocol = tree.pop("protocol", "dsec")
    if protocol not in PROTOCOLS:
        raise InputError(f"{path}: 'protocol' must be one of {list(PROTOCOLS)}, got {protocol!r}.")
    name = tree.pop("name", None)
    if name is not None and (not isinstance(name, str) or not name.strip()):
        raise InputError(f"{path}: 'name' must be a non-empty string, got {name!r}.")
    depth_range = DEFAULT_DEPTH_RANGE_M[protocol]
    if "depth_range_m" in tree:
        depth_range = _depth_range(tree.pop("depth_range_m"), path)
    windows = DEFAULT_DSI_WINDOWS[protocol]
    if "dsi_windows" in tree:
        windows = _windows(tree.pop("dsi_windows"), path, protocol)
    virtual_P = _virtual_P(tree.pop("virtual_P"), path) if "virtual_P" in tree else None
    return SequenceConfig(name, protocol, depth_range, windows, virtual_P, tree)


# -- the reader -----------------------------------------------------------------------------------


def open_dsec_sequence(
    root: str | os.PathLike,
    *,
    poses: str | os.PathLike | Trajectory | None = None,
    name: str | None = None,
) -> Sequence:
    """Open a folder in the DSEC layout (module docstring) as a Sequence.

    Args:
        root: the sequence folder.
        poses: left-camera poses: a TUM file of ``T_world_left``, a DSEC LiDAR-IMU odometry bag
            (``.bag``; chained with the hand-eye of ``calibration/cam_to_lidar.yaml``), or a
            Trajectory of ``T_world_left``; all on the events' absolute µs clock. Default
            ``<root>/groundtruth/poses_left.tum``.
        name: the sequence name; default ``sequence.yaml``'s ``name``, else the folder name.

    Returns:
        A Sequence whose event sources read windows from the files on demand (call
        :meth:`Sequence.close`, or use it as a context manager, to release them).

    Raises:
        InputError: a required file is missing, a file is invalid, there are no poses, or the poses
            do not overlap the events; the message names the file and what to do.
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"DSEC sequence folder not found: {root}. Expected the layout:\n{LAYOUT}")
    config = read_sequence_yaml(root / _SEQUENCE_YAML)
    cam_to_cam = _require_file(root / "calibration" / "cam_to_cam.yaml", "DSEC calibration")
    calib = load_dsec_calibration(cam_to_cam)
    virtual_P = calib.virtual_P if config.virtual_P is None else config.virtual_P
    trajectory, pose_source = _load_poses(root, poses, calib)

    paths = {"left": _require_file(root / "events" / "left" / "events.h5", "Left event file")}
    if (root / "events" / "right" / "events.h5").is_file():
        paths["right"] = root / "events" / "right" / "events.h5"
    models = {"left": calib.left, "right": calib.right}
    extrinsics = {"left": np.eye(4), "right": calib.T_left_right}
    events: dict[str, DsecEvents] = {}
    try:
        for camera, path in paths.items():
            events[camera] = DsecEvents(path, models[camera].resolution_wh)
        rig = CameraRig(
            cameras={c: models[c] for c in paths},
            T_left_cam={c: extrinsics[c] for c in paths},
            virtual_P=virtual_P,
        )
        sequence = Sequence(
            name=name or config.name or root.name,
            dataset=config.protocol,
            rig=rig,
            events=events,
            trajectory=trajectory,
            depth_range_m=config.depth_range_m,
            dsi_windows=config.dsi_windows,
            depth_gt=_depth_ground_truth(root, calib, rig.dsi_camera),
            pose_source=pose_source,
            metadata=config.metadata,
        )
        _ = sequence.time_range_us  # fail now, naming the pose file, if poses and events never overlap
    except BaseException:
        for source in events.values():
            source.close()
        raise
    return sequence
