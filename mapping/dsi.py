"""Disparity Space Images: back-projection of events into ray densities, as EMVS / MC-EMVS.

A DSI is a float32 volume ``(D, H, W)`` attached to a reference view (RV) with pose ``T_world_rv``
and a virtual pinhole camera; voxel ``(k, y, x)`` is the point ``Z_k Kv^-1 [x, y, 1]`` in the RV frame,
plane 0 being the farthest (:mod:`mapping.depth_planes`). Each event's ray is followed through every
plane and adds one (bilinear) vote per plane.

Construction (EMVS IJCV 2018, Eqs. 8, 11, 15): events come in packets of 1024 that share the pose at
the packet's middle event. Per packet one homography maps undistorted event pixels onto the far plane
Z0; every other plane follows by a homothety about the epipole, i.e. two multiply-adds per event and
plane.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np

from core.errors import InputError
from events import EventArray
from geometry.camera import PinholeCamera, UndistortionTable
from geometry.se3 import check_rigid, compose, inverse
from geometry.trajectory import Trajectory, TrajectoryRangeError
from mapping import voting_kernels
from mapping.depth_planes import DepthPlanes

Voting = Literal["bilinear", "nearest"]

PACKET_SIZE = 1024


@dataclass(frozen=True, eq=False)
class DsiGrid:
    """Where a DSI lives: reference view pose, virtual camera and depth planes.

    Attributes:
        camera: the virtual pinhole of the RV (its resolution gives H, W).
        planes: the D depth planes (plane 0 = farthest).
        T_world_rv: (4, 4) pose of the reference view.
    """

    camera: PinholeCamera
    planes: DepthPlanes
    T_world_rv: np.ndarray

    def __post_init__(self) -> None:
        T = np.array(check_rigid(self.T_world_rv, name="T_world_rv"), dtype=np.float64)
        T.flags.writeable = False
        object.__setattr__(self, "T_world_rv", T)

    @property
    def shape(self) -> tuple[int, int, int]:
        """(D, H, W)."""
        return (self.planes.num_planes, *self.camera.shape_hw)


@dataclass(frozen=True, eq=False)
class Dsi:
    """A DSI volume and its grid.

    Attributes:
        votes: (D, H, W) float32 ray densities (vote counts, fractional with bilinear voting).
        grid: the reference view, camera and planes the votes refer to.
    """

    votes: np.ndarray
    grid: DsiGrid

    def __post_init__(self) -> None:
        v = np.asarray(self.votes)
        if v.dtype != np.float32 or v.shape != self.grid.shape:
            raise InputError(
                f"DSI votes must be float32 of shape (D, H, W) = {self.grid.shape} to match the grid, "
                f"got {v.dtype} {v.shape}"
            )
        object.__setattr__(self, "votes", v)


@dataclass(frozen=True, eq=False)
class PosedCamera:
    """One event camera as the DSI builder needs it.

    Attributes:
        undistortion: raw pixel -> undistorted pixel of the pinhole ``undistortion.P``.
        trajectory: poses ``T_world_cam`` of this camera (for a rig camera i, the body trajectory
            right-multiplied by ``T_body_cam_i`` before interpolation, as MC-EMVS does).
    """

    undistortion: UndistortionTable
    trajectory: Trajectory


def reference_view_pose(trajectory: Trajectory, t_us: int, offset_x_m: float = 0.0) -> np.ndarray:
    """``T_world_rv`` at time t_us, optionally shifted along the camera's x axis (e.g. mid-baseline)."""
    T = trajectory.interpolate(np.int64(t_us))
    shift = np.eye(4)
    shift[0, 3] = offset_x_m
    return compose(T, shift)


def _packet_starts(num_events: int, packet_size: int) -> np.ndarray:
    return np.append(np.arange(0, num_events, packet_size, dtype=np.int64), np.int64(num_events))


def _packet_geometry(
    T_world_ev: np.ndarray, grid: DsiGrid, K_ev: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per packet: the homography to plane Z0 and the per-plane homothety coefficients.

    Args:
        T_world_ev: (P, 4, 4) event camera pose of each packet.
        grid: the DSI grid.
        K_ev: (3, 3) intrinsics of the undistorted event pixels.

    Returns:
        homographies (P, 3, 3) float64 (undistorted event px -> virtual px on Z0) and scale, shift_x,
        shift_y (P, D) float32 with ``X_k = scale * x0 + shift_x``.
    """
    cam = grid.camera
    z = grid.planes.depths_m
    z0 = z[0]
    T_ev_rv = compose(inverse(T_world_ev), grid.T_world_rv)
    R, t = T_ev_rv[:, :3, :3], T_ev_rv[:, :3, 3]
    C = -np.einsum("pji,pj->pi", R, t)  # event camera centre in the RV frame
    cx, cy, cz = C[:, 0:1], C[:, 1:2], C[:, 2:3]
    denom = z[None, :] * (z0 - cz)
    if np.any(np.abs(denom) < 1e-9):
        raise InputError("an event camera centre lies on the far depth plane; increase zmax_m")
    # Plane-induced homography RV -> event camera through Z = z0 (normal e3), in pixels.
    H_inv = z0 * R
    H_inv[:, :, 2] += t
    Kv_inv = np.linalg.inv(cam.K)
    homographies = np.linalg.inv(K_ev @ H_inv @ Kv_inv)
    scale = z0 * (z[None, :] - cz) / denom
    shift_x = (z0 - z[None, :]) * (cam.fx * cx + cam.cx * cz) / denom
    shift_y = (z0 - z[None, :]) * (cam.fy * cy + cam.cy * cz) / denom
    return homographies, scale.astype(np.float32), shift_x.astype(np.float32), shift_y.astype(np.float32)


def _check_pose_coverage(events: EventArray, trajectory: Trajectory) -> None:
    if not trajectory.covers(events.start_us, events.end_us):
        raise TrajectoryRangeError(
            f"the poses cover {trajectory.start_us * 1e-6:.6f}-{trajectory.end_us * 1e-6:.6f} s but the "
            f"events span {events.start_us * 1e-6:.6f}-{events.end_us * 1e-6:.6f} s; trim the event "
            "window or provide poses over the whole window"
        )


@dataclass(frozen=True, eq=False)
class PlaneTransfer:
    """Events mapped onto the DSI's far plane Z0, with each packet's per-plane homothety.

    Event e of packet p lands on plane k at ``X = scale[p, k] * x0[e] + shift_x[p, k]`` (same for Y).

    Attributes:
        x0, y0: (N,) float32 event positions on plane Z0 [virtual px].
        packet_starts: (P + 1,) int64 first event of each packet, then N.
        scale, shift_x, shift_y: (P, D) float32.
    """

    x0: np.ndarray
    y0: np.ndarray
    packet_starts: np.ndarray
    scale: np.ndarray
    shift_x: np.ndarray
    shift_y: np.ndarray


@contextmanager
def _numba_threads(num_threads: int | None) -> Iterator[None]:
    previous = numba.get_num_threads()
    if num_threads is not None:
        numba.set_num_threads(max(1, min(num_threads, numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(previous)


def transfer_to_reference_plane(
    events: EventArray,
    camera: PosedCamera,
    grid: DsiGrid,
    packet_size: int = PACKET_SIZE,
    num_threads: int | None = None,
) -> PlaneTransfer:
    """Pose each packet at its middle event and map its undistorted events onto plane Z0.

    The first half of :func:`accumulate_dsi`, exposed for benchmarks and diagnostics; the events
    must be non-empty and covered by the camera's trajectory.
    """
    _check_pose_coverage(events, camera.trajectory)
    table = camera.undistortion.undistorted_xy
    starts = _packet_starts(len(events), packet_size)
    mid = starts[:-1] + (starts[1:] - starts[:-1]) // 2
    T_world_ev = camera.trajectory.interpolate(events.t_us[mid])
    homographies, scale, shift_x, shift_y = _packet_geometry(T_world_ev, grid, camera.undistortion.P)
    x0 = np.empty(len(events), np.float32)
    y0 = np.empty(len(events), np.float32)
    with _numba_threads(num_threads):
        voting_kernels.warp_to_reference_plane(
            events.x,
            events.y,
            np.ascontiguousarray(table[..., 0]).ravel(),
            np.ascontiguousarray(table[..., 1]).ravel(),
            events.sensor_wh[0],
            starts,
            homographies,
            x0,
            y0,
        )
    return PlaneTransfer(x0, y0, starts, scale, shift_x, shift_y)


def accumulate_dsi(
    events: EventArray,
    camera: PosedCamera,
    grid: DsiGrid,
    *,
    voting: Voting = "bilinear",
    packet_size: int = PACKET_SIZE,
    out: np.ndarray | None = None,
    overwrite: bool = False,
    num_threads: int | None = None,
) -> Dsi:
    """Back-project one camera's events into the DSI of ``grid``.

    Args:
        events: time-sorted events of this camera; the trajectory must cover their whole time span.
        camera: undistortion table and poses of this camera.
        grid: reference view, virtual camera and planes.
        voting: ``"bilinear"`` (EMVS) or ``"nearest"``.
        packet_size: events sharing one pose; the last packet may be shorter (it is posed at its own
            middle event, whereas the reference implementation drops it).
        out: optional (D, H, W) float32 volume to add the votes to (e.g. to reuse memory); a fresh
            volume is made otherwise.
        overwrite: replace ``out``'s contents by the votes instead of adding to them (a reused volume
            then needs no zeroing: the same DSI, two passes over the volume fewer).
        num_threads: numba threads (None keeps numba's current setting).

    Returns:
        The DSI; an empty event window gives an all-zero DSI and a warning.
    """
    if voting not in ("bilinear", "nearest"):
        raise InputError(f"voting must be 'bilinear' or 'nearest', got {voting!r}")
    if packet_size < 1:
        raise InputError(f"packet_size must be >= 1, got {packet_size}")
    table = camera.undistortion.undistorted_xy
    if table.shape[:2] != (events.sensor_wh[1], events.sensor_wh[0]):
        raise InputError(
            f"the undistortion table is for a {table.shape[1]}x{table.shape[0]} sensor but the events "
            f"come from a {events.sensor_wh[0]}x{events.sensor_wh[1]} sensor"
        )
    if out is None:
        votes, overwrite = np.empty(grid.shape, dtype=np.float32), True  # written once, never read first
    else:
        if out.dtype != np.float32 or out.shape != grid.shape or not out.flags.c_contiguous:
            raise InputError(
                f"out must be a C-contiguous float32 array of shape {grid.shape}, got {out.shape}"
            )
        votes = out
    if len(events) == 0:
        warnings.warn("empty event window: the DSI has no votes", RuntimeWarning, stacklevel=2)
        if overwrite:
            votes.fill(0.0)
        return Dsi(votes, grid)

    transfer = transfer_to_reference_plane(events, camera, grid, packet_size, num_threads)
    kernel = voting_kernels.vote_bilinear if voting == "bilinear" else voting_kernels.vote_nearest
    with _numba_threads(num_threads):
        kernel(
            transfer.x0,
            transfer.y0,
            transfer.packet_starts,
            transfer.scale,
            transfer.shift_x,
            transfer.shift_y,
            votes,
            overwrite,
        )
    return Dsi(votes, grid)


def accumulate_multi_camera(
    events_per_camera: Sequence[EventArray],
    cameras: Sequence[PosedCamera],
    grid: DsiGrid,
    **kwargs,
) -> list[Dsi]:
    """One DSI per camera, all in the same reference view and grid (fuse them with mapping.fusion)."""
    if len(events_per_camera) != len(cameras):
        raise InputError(
            f"got events for {len(events_per_camera)} cameras but {len(cameras)} camera model(s)"
        )
    pairs = zip(events_per_camera, cameras, strict=True)
    return [accumulate_dsi(ev, cam, grid, **kwargs) for ev, cam in pairs]
