"""The one sequence type the rest of the toolkit consumes, whatever the dataset.

A :class:`Sequence` bundles a stereo (or monocular) event-camera rig, per-camera event sources that
read time windows on demand, the left camera's trajectory, ground-truth depth in the DSI frame
looked up by time, and the dataset's standard DSI windows. Readers (DSEC, MVSEC, synthetic) build
it; nothing above this layer knows a file layout.

All times are absolute int64 µs on the clock of the sequence's events (DSEC: ``t + t_offset`` of
``events.h5``; MVSEC: UNIX time).
"""

from __future__ import annotations

import operator
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

import numpy as np

from core.errors import InputError
from events import EventArray
from geometry.camera import CameraModel, PinholeCamera, UndistortionTable, dsi_virtual_camera
from geometry.se3 import check_rigid
from geometry.trajectory import Trajectory, format_time_range_s

CameraName = Literal["left", "right"]
CAMERA_NAMES: tuple[str, ...] = ("left", "right")
PROTOCOLS: tuple[str, ...] = ("dsec", "mvsec")


def _read_only(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.flags.writeable = False
    return a


def _as_us(value: int, name: str) -> int:
    """An integer number of µs (numpy integers too); floats are refused, they would hide unit errors."""
    try:
        return operator.index(value)
    except TypeError as exc:
        raise InputError(
            f"{name} must be an integer number of µs, got {value!r}; convert seconds with round(t_s * 1e6)."
        ) from exc


@runtime_checkable
class EventSource(Protocol):
    """Events of one camera, read window by window."""

    @property
    def sensor_wh(self) -> tuple[int, int]: ...

    @property
    def time_range_us(self) -> tuple[int, int]:
        """First and last event time [µs] (inclusive)."""
        ...

    def read(self, t0_us: int, t1_us: int) -> EventArray:
        """Events with t0_us <= t < t1_us."""
        ...


@dataclass(frozen=True, eq=False)
class InMemoryEvents:
    """An EventSource over an EventArray already in memory (must hold at least one event)."""

    events: EventArray

    def __post_init__(self) -> None:
        if not len(self.events):
            raise InputError("InMemoryEvents needs at least one event: an empty stream has no time range.")

    @property
    def sensor_wh(self) -> tuple[int, int]:
        return self.events.sensor_wh

    @property
    def time_range_us(self) -> tuple[int, int]:
        return self.events.start_us, self.events.end_us

    @property
    def num_events(self) -> int:
        return len(self.events)

    def read(self, t0_us: int, t1_us: int) -> EventArray:
        return self.events.slice_time(t0_us, t1_us)


@dataclass(frozen=True, eq=False)
class CameraRig:
    """Event cameras and the pinhole that DSIs of this rig use.

    Attributes:
        cameras: sensor models by name (``"left"`` always; ``"right"`` for stereo).
        T_left_cam: (4, 4) pose of each camera in the left camera frame (``p_left = T_left_cam @ p_cam``;
            the identity for ``"left"``). Stored as read-only float64 copies.
        virtual_P: (3, 3) undistorted pinhole [px] shared by all cameras (DSEC: optimal new camera
            matrix of the left camera; MVSEC: the calibration's projection matrix).

    Raises:
        InputError: no ``"left"`` camera, an unknown camera name, cameras and extrinsics that name
            different cameras, a non-rigid extrinsic, a left extrinsic other than the identity, or a
            ``virtual_P`` that is not a finite pinhole matrix with positive focal lengths.
    """

    cameras: dict[str, CameraModel]
    T_left_cam: dict[str, np.ndarray]
    virtual_P: np.ndarray

    def __post_init__(self) -> None:
        if "left" not in self.cameras:
            raise InputError(f"a camera rig needs a 'left' camera, got {sorted(self.cameras)}")
        unknown = sorted(set(self.cameras) - set(CAMERA_NAMES))
        if unknown:
            raise InputError(f"unknown rig camera name(s) {unknown}; cameras are named {list(CAMERA_NAMES)}")
        if set(self.cameras) != set(self.T_left_cam):
            raise InputError(
                f"rig cameras {sorted(self.cameras)} and extrinsics {sorted(self.T_left_cam)} differ"
            )
        extrinsics = {}
        for name in self.cameras:
            extrinsics[name] = _read_only(check_rigid(self.T_left_cam[name], name=f"T_left_{name}"))
            if extrinsics[name].shape != (4, 4):
                raise InputError(f"T_left_{name} must be one (4, 4) pose, got shape {extrinsics[name].shape}")
        if not np.allclose(extrinsics["left"], np.eye(4), atol=1e-12):
            raise InputError(
                "T_left_left must be the identity: extrinsics are poses in the left camera frame"
            )
        P = np.asarray(self.virtual_P, dtype=np.float64)
        if (
            P.shape != (3, 3)
            or not np.all(np.isfinite(P))
            or P[0, 0] <= 0
            or P[1, 1] <= 0
            or not np.allclose(P[2], [0.0, 0.0, 1.0])
        ):
            raise InputError(
                "virtual_P must be a finite 3x3 pinhole [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with "
                f"fx, fy > 0, got {np.asarray(self.virtual_P).tolist()}"
            )
        object.__setattr__(self, "T_left_cam", extrinsics)
        object.__setattr__(self, "virtual_P", _read_only(P))
        object.__setattr__(self, "_undistortion", {})

    def virtual_undistortion(self, name: str) -> UndistortionTable:
        """Camera ``name``'s raw pixels undistorted into ``virtual_P`` (read-only, computed once per
        camera: ~30 ms at 640x480, and every window DSI builder and tracker needs it)."""
        if name not in self.cameras:
            raise InputError(f"the rig has no camera {name!r}; it has {sorted(self.cameras)}")
        if name not in self._undistortion:
            self._undistortion[name] = self.cameras[name].undistortion_table(self.virtual_P)
        return self._undistortion[name]

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_undistortion": {}}  # tables are recomputed, not pickled

    @property
    def is_stereo(self) -> bool:
        return "right" in self.cameras

    @property
    def camera_names(self) -> tuple[str, ...]:
        """Rig cameras in the canonical order (``left`` first)."""
        return tuple(name for name in CAMERA_NAMES if name in self.cameras)

    @property
    def dsi_camera(self) -> PinholeCamera:
        """The DSI's virtual camera at the left sensor's resolution (fx = fy = P[0, 0])."""
        return dsi_virtual_camera(self.virtual_P, self.cameras["left"].resolution_wh)

    @property
    def baseline_m(self) -> float:
        """Distance between the left and right camera centres [m]; 0 for a monocular rig."""
        return float(np.linalg.norm(self.T_left_cam["right"][:3, 3])) if self.is_stereo else 0.0


@dataclass(frozen=True)
class DsiWindows:
    """A dataset's standard DSI windows: ``duration_us`` long, every ``step_us``.

    Attributes:
        duration_us: window length [µs] (DSEC 200_000, MVSEC 1_000_000).
        step_us: spacing of consecutive reference times [µs] (DSEC 100_000, MVSEC 50_000).
        reference: where the reference view sits: ``"end"`` (DSEC, MC-EMVS' forward_looking) or
            ``"middle"`` (MVSEC).

    Raises:
        InputError: a non-integer or non-positive duration or step, or an unknown reference.
    """

    duration_us: int
    step_us: int
    reference: Literal["end", "middle"]

    def __post_init__(self) -> None:
        for name in ("duration_us", "step_us"):
            value = _as_us(getattr(self, name), name)
            if value <= 0:
                raise InputError(f"DSI windows: {name} must be positive, got {value}")
            object.__setattr__(self, name, value)
        if self.reference not in ("end", "middle"):
            raise InputError(f"DSI windows: reference must be 'end' or 'middle', got {self.reference!r}")

    @property
    def _lead_tail_us(self) -> tuple[int, int]:
        """How far the window reaches before and after its reference time."""
        if self.reference == "end":
            return self.duration_us, 0
        half = self.duration_us // 2
        return half, self.duration_us - half

    def window_at(self, t_us: int) -> tuple[int, int]:
        """The half-open event window ``[start, end)`` [µs] whose reference view is at ``t_us``.

        ``"end"``: ``[t - duration, t)``; ``"middle"``: ``[t - duration // 2, t - duration // 2 + duration)``.
        """
        t_us = _as_us(t_us, "t_us")
        lead, tail = self._lead_tail_us
        return t_us - lead, t_us + tail

    def reference_times(self, t0_us: int, t1_us: int, anchor_us: int | None = None) -> np.ndarray:
        """(K,) int64 reference times [µs] of the windows that lie inside ``[t0_us, t1_us]``.

        The windows follow every ``step_us`` as long as their (half-open) end does not pass ``t1_us``.
        The first one starts at ``t0_us``, or, with ``anchor_us``, the grid is the one whose first
        window starts at ``anchor_us`` (a sequence's own grid: the same reference times whatever
        range is asked for) and its first window inside the range comes first. Empty when not even
        one window fits.
        """
        t0_us, t1_us = _as_us(t0_us, "t0_us"), _as_us(t1_us, "t1_us")
        lead, tail = self._lead_tail_us
        first, last = t0_us + lead, t1_us - tail
        if anchor_us is not None:
            grid0 = _as_us(anchor_us, "anchor_us") + lead
            first = grid0 + max(0, -((grid0 - first) // self.step_us)) * self.step_us
        if last < first:
            return np.empty(0, np.int64)
        return np.arange(first, last + 1, self.step_us, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class DepthGroundTruth:
    """Metric depth maps in the DSI frame (undistorted, unrectified left camera), looked up by time.

    Attributes:
        t_us: (M,) strictly increasing int64 times [µs] of the depth maps (a read-only copy).
        load: loads map ``i`` (0 <= i < M) as (H, W) float32 Z [m], NaN where there is no ground truth.
            Readers pass a lazy loader, so only the maps asked for are read.
    """

    t_us: np.ndarray
    load: Callable[[int], np.ndarray]

    def __post_init__(self) -> None:
        t = np.asarray(self.t_us)
        if t.ndim != 1 or (t.size and not np.issubdtype(t.dtype, np.integer)):
            raise InputError(
                f"depth ground-truth times must be a 1-D integer µs array, got {t.dtype} {t.shape}"
            )
        t = t.astype(np.int64)
        if np.any(np.diff(t) <= 0):
            raise InputError("depth ground-truth times must increase strictly")
        t.flags.writeable = False
        object.__setattr__(self, "t_us", t)

    def __len__(self) -> int:
        return int(self.t_us.size)

    def nearest_index(self, t_us: int, max_dt_us: int) -> int | None:
        """Index of the map nearest to ``t_us`` if ``|dt| <= max_dt_us``, else None (ties: the earlier)."""
        t_us = _as_us(t_us, "t_us")
        if len(self) == 0:
            return None
        i = int(np.argmin(np.abs(self.t_us - t_us)))
        return i if abs(int(self.t_us[i]) - t_us) <= max_dt_us else None

    def nearest(self, t_us: int, max_dt_us: int) -> tuple[int, np.ndarray] | None:
        """``(time [µs], depth (H, W) float32 [m])`` of the map nearest to t_us (within max_dt_us) or None."""
        i = self.nearest_index(t_us, max_dt_us)
        return None if i is None else (int(self.t_us[i]), self.load(i))


@dataclass(frozen=True, eq=False)
class Sequence:
    """A stereo event sequence with poses and (optionally) ground-truth depth.

    Attributes:
        name: registry name, e.g. ``"synthetic_street"`` or ``"zurich_city_04a"``.
        dataset: ``"dsec"`` or ``"mvsec"``-like protocol this sequence follows (also for synthetic data).
        rig: cameras, extrinsics and the DSI pinhole.
        events: an EventSource per rig camera.
        trajectory: T_world_left at int64 µs knots.
        depth_range_m: (zmin, zmax) [m] of the protocol's DSIs (DSEC 4-50, MVSEC 1-6.5).
        dsi_windows: the protocol's standard windows.
        depth_gt: ground-truth depth in the DSI frame, when the sequence has it.
        pose_source: where the trajectory came from (for reports).
        metadata: free-form extras (e.g. the unknown keys of a ``sequence.yaml``).

    Use as a context manager (or call :meth:`close`) to close event files that readers keep open.
    """

    name: str
    dataset: Literal["dsec", "mvsec"]
    rig: CameraRig
    events: dict[str, EventSource]
    trajectory: Trajectory
    depth_range_m: tuple[float, float]
    dsi_windows: DsiWindows
    depth_gt: DepthGroundTruth | None = None
    pose_source: str = ""
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.dataset not in PROTOCOLS:
            raise InputError(f"dataset must be one of {list(PROTOCOLS)}, got {self.dataset!r}")
        if set(self.events) != set(self.rig.cameras):
            raise InputError(
                f"events for cameras {sorted(self.events)} but the rig has {sorted(self.rig.cameras)}"
            )
        for name, source in self.events.items():
            if tuple(source.sensor_wh) != self.rig.cameras[name].resolution_wh:
                raise InputError(
                    f"{name} events come from a {tuple(source.sensor_wh)} sensor but the camera is "
                    f"{self.rig.cameras[name].resolution_wh}"
                )
        try:
            zmin, zmax = (float(z) for z in self.depth_range_m)
        except (TypeError, ValueError) as exc:
            raise InputError(
                f"depth_range_m must be two numbers (zmin, zmax), got {self.depth_range_m!r}"
            ) from exc
        if not (np.isfinite(zmin) and np.isfinite(zmax) and 0 < zmin < zmax):
            raise InputError(f"depth_range_m must satisfy 0 < zmin < zmax, got ({zmin}, {zmax})")
        object.__setattr__(self, "depth_range_m", (zmin, zmax))

    @property
    def cameras(self) -> tuple[str, ...]:
        """Names of the rig cameras, ``("left",)`` or ``("left", "right")``."""
        return self.rig.camera_names

    def camera_trajectory(self, camera: str) -> Trajectory:
        """T_world_cam of a rig camera: ``T_world_left · T_left_cam`` applied to the knots, as MC-EMVS.

        Raises:
            InputError: ``camera`` is not a camera of the rig.
        """
        if camera not in self.rig.cameras:
            raise InputError(
                f"the sequence {self.name!r} has no camera {camera!r}; it has {list(self.cameras)}"
            )
        if camera == "left":
            return self.trajectory
        return self.trajectory.right_multiply(self.rig.T_left_cam[camera])

    @property
    def window_grid_origin_us(self) -> int:
        """Where the DSI window grid starts [µs]: once every camera's events have begun. It does not
        depend on the poses, so every pose source's windows share the ground truth's reference times."""
        return max(int(source.time_range_us[0]) for source in self.events.values())

    @property
    def time_range_us(self) -> tuple[int, int]:
        """The closed span [µs] where events of every camera and poses are all available.

        Raises:
            InputError: the event streams and the trajectory do not overlap (e.g. poses on another clock).
        """
        ranges = {f"{name} events": tuple(s.time_range_us) for name, s in self.events.items()}
        ranges["poses"] = (self.trajectory.start_us, self.trajectory.end_us)
        start = max(int(r[0]) for r in ranges.values())
        end = min(int(r[1]) for r in ranges.values())
        if end < start:
            spans = "; ".join(f"{what} {format_time_range_s(*r)}" for what, r in ranges.items())
            raise InputError(
                f"sequence {self.name!r}: events and poses do not overlap in time ({spans}; poses from "
                f"{self.pose_source or 'an unnamed source'}). Poses must be absolute µs on the events' clock."
            )
        return start, end

    def dsi_reference_times(self) -> np.ndarray:
        """(K,) int64 µs: reference times of all standard DSI windows inside :attr:`time_range_us`."""
        return self.dsi_windows.reference_times(*self.time_range_us)

    def close(self) -> None:
        """Close the files that event sources and the depth loader keep open (those without ``close``
        are left alone). Readers reopen a closed file on the next read."""
        holders = [*self.events.values(), self.depth_gt.load if self.depth_gt is not None else None]
        for holder in holders:
            close = getattr(holder, "close", None)
            if callable(close):
                close()

    def __enter__(self) -> Sequence:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


# The benchmark protocols (MC-EMVS and DERD-Net on DSEC and MVSEC): depth range [m] and standard windows
DEFAULT_DEPTH_RANGE_M: dict[str, tuple[float, float]] = {"dsec": (4.0, 50.0), "mvsec": (1.0, 6.5)}
DEFAULT_DSI_WINDOWS: dict[str, DsiWindows] = {
    "dsec": DsiWindows(duration_us=200_000, step_us=100_000, reference="end"),
    "mvsec": DsiWindows(duration_us=1_000_000, step_us=50_000, reference="middle"),
}
