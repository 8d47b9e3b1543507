"""DSIs of a sequence's standard windows: events of each camera in the window, the reference view at
the protocol's position, per-camera DSIs and their fusion (the glue between sequences and mapping).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from core.errors import ConfigError, InputError
from geometry.trajectory import Trajectory, format_time_range_s
from mapping import DepthPlanes, Dsi, DsiGrid, PosedCamera, accumulate_dsi, fuse, reference_view_pose
from mapping.fusion import FusionMethod
from sequences.sequence import Sequence


@dataclass(frozen=True)
class DsiConfig:
    """How window DSIs are built (defaults: the paper's D = 100, bilinear votes, harmonic fusion).

    Attributes:
        num_planes: D.
        depth_range_m: (zmin, zmax); None takes the sequence protocol's range.
        voting: ``"bilinear"`` or ``"nearest"``.
        fusion: how the cameras' DSIs are fused (harmonic mean by default).
        cameras: ``"stereo"`` (left and right) or ``"left"`` (monocular).
    """

    num_planes: int = 100
    depth_range_m: tuple[float, float] | None = None
    voting: Literal["bilinear", "nearest"] = "bilinear"
    fusion: FusionMethod = "harmonic"
    cameras: Literal["stereo", "left"] = "stereo"

    def __post_init__(self) -> None:
        if self.cameras not in ("stereo", "left"):
            raise ConfigError(f"cameras must be 'stereo' or 'left', got {self.cameras!r}")


@dataclass(frozen=True, eq=False)
class WindowDsi:
    """The DSIs of one window.

    Attributes:
        t_ref_us: time of the reference view.
        window_us: [start, end) of the events.
        per_camera: each camera's DSI, all on the same grid (empty when the build did not keep them).
        fused: the fused DSI (the left DSI itself when monocular).
        num_events: events per camera.
        timings_s: ``{"dsi": ..., "fusion": ...}`` wall-clock seconds.
    """

    t_ref_us: int
    window_us: tuple[int, int]
    per_camera: dict[str, Dsi]
    fused: Dsi
    num_events: dict[str, int]
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def grid(self) -> DsiGrid:
        return self.fused.grid


class DsiVolumes:
    """A set of volumes that successive window builds write their DSIs into, instead of fresh ones.

    A fresh 640x480x100 float32 volume costs a first touch of 123 MB (page faults) at every build,
    about a quarter of a stereo window's build time in a busy process; a reused one nothing (the votes
    are written over it, ``accumulate_dsi(..., overwrite=True)``).
    The price: a window built into the set is valid only until the next build into it, so only callers
    that are done with a window (its depth made, its observers told) before the next build share one.
    """

    def __init__(self) -> None:
        self._volumes: dict[str, np.ndarray] = {}

    def empty(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """The volume ``name`` of this shape (float32, C-contiguous), contents undefined."""
        volume = self._volumes.get(name)
        if volume is None or volume.shape != shape:
            volume = self._volumes[name] = np.empty(shape, np.float32)
        return volume


class WindowDsiBuilder:
    """Builds window DSIs of one sequence with one pose source (ground truth or tracked poses).

    Args:
        sequence: the sequence (events, rig, protocol).
        config: DSI parameters.
        trajectory: ``T_world_left`` to build with; default the sequence's own poses.
    """

    def __init__(
        self, sequence: Sequence, config: DsiConfig | None = None, trajectory: Trajectory | None = None
    ):
        self.sequence = sequence
        self.config = config or DsiConfig()
        if self.config.cameras == "stereo" and not sequence.rig.is_stereo:
            raise ConfigError(f"{sequence.name} has no right camera; use cameras='left' (monocular)")
        zmin, zmax = self.config.depth_range_m or sequence.depth_range_m
        self.planes = DepthPlanes(zmin, zmax, self.config.num_planes)
        self.trajectory = trajectory if trajectory is not None else sequence.trajectory
        rig = sequence.rig
        names = ["left", "right"] if self.config.cameras == "stereo" else ["left"]
        self._cameras = {}
        for name in names:
            table = rig.virtual_undistortion(name)
            trajectory_cam = (
                self.trajectory if name == "left" else self.trajectory.right_multiply(rig.T_left_cam[name])
            )
            self._cameras[name] = PosedCamera(table, trajectory_cam)
        self.dsi_camera = rig.dsi_camera

    def reference_times(self, t0_us: int | None = None, t1_us: int | None = None) -> np.ndarray:
        """Reference times of the protocol's windows that lie inside the events, the poses and
        ``[t0_us, t1_us]``, on the sequence's one grid (``Sequence.window_grid_origin_us``): a range
        or a pose source that starts later selects windows of the grid, never shifted ones, so their
        reference views stay where the ground truth and the other pose sources have theirs."""
        s0, s1 = self.sequence.time_range_us
        s0, s1 = max(s0, self.trajectory.start_us), min(s1, self.trajectory.end_us)
        t0 = s0 if t0_us is None else max(s0, t0_us)
        t1 = s1 if t1_us is None else min(s1, t1_us)
        return self.sequence.dsi_windows.reference_times(
            t0, t1, anchor_us=self.sequence.window_grid_origin_us
        )

    def build(self, t_ref_us: int, keep_cameras: bool = True, volumes: DsiVolumes | None = None) -> WindowDsi:
        """The DSIs of the window whose reference view is at ``t_ref_us``.

        ``keep_cameras=False`` fuses stereo DSIs over the left one and returns no per-camera DSIs (for
        callers that only use the fused one: it spares a third volume). ``volumes``: build into this
        set (the window is then valid only until the next build into it); None: fresh volumes.
        """
        t_ref_us = int(t_ref_us)
        w0, w1 = self.sequence.dsi_windows.window_at(t_ref_us)
        if not self.trajectory.covers(w0, w1):
            raise InputError(
                f"the poses cover {self.trajectory.time_range_s} but the window at {t_ref_us / 1e6:.6f} s "
                f"needs {format_time_range_s(w0, w1)}"
            )
        grid = DsiGrid(self.dsi_camera, self.planes, reference_view_pose(self.trajectory, t_ref_us))
        t_start = time.perf_counter()
        per_camera, counts = {}, {}
        for name, posed in self._cameras.items():
            events = self.sequence.events[name].read(w0, w1)
            counts[name] = len(events)
            out = None if volumes is None else volumes.empty(name, grid.shape)
            per_camera[name] = accumulate_dsi(
                events, posed, grid, voting=self.config.voting, out=out, overwrite=True
            )
        t_dsi = time.perf_counter() - t_start
        if len(per_camera) == 1:
            fused = per_camera["left"]
        else:
            cameras = [d.votes for d in per_camera.values()]
            if not keep_cameras:
                fused_out = cameras[0]
            else:
                fused_out = None if volumes is None else volumes.empty("fused", grid.shape)
            fused = Dsi(fuse(cameras, self.config.fusion, out=fused_out), grid)
        if not keep_cameras:
            per_camera = {}
        t_fusion = time.perf_counter() - t_start - t_dsi
        return WindowDsi(t_ref_us, (w0, w1), per_camera, fused, counts, {"dsi": t_dsi, "fusion": t_fusion})
