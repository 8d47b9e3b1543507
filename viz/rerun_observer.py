"""A :class:`slam.observer.SlamObserver` that writes the run into a Rerun recording (rerun-sdk 0.41).

Entity tree (it mirrors the frame tree; every ``Transform3D`` is ``T_parent_child``, Rerun's default
``ParentFromChild``, so poses are logged as they are stored)::

    world                                   ViewCoordinates of the GT world (static, default RIGHT_HAND_Z_UP)
    world/cam_<name>                        Transform3D T_world_cam, Pinhole (RDF = OpenCV axes)
    world/cam_<name>/events                 Image: the mapping window's event image
    world/cam_left/tracker_events           Image: the event image the tracker aligned
    world/cam_left/residual                 Image: tracker residuals, 128 = 0
    world/keyframes/<pose source>           Transform3D T_world_rv of the current keyframe (gt | tracked)
    world/keyframes/<pose source>/dsi       Points3D: DSI voxels above the density threshold, RV frame
    world/keyframes/<pose source>/image     Pinhole of the DSI virtual camera
        .../image/confidence                Image: max density over depth
        .../image/selection                 SegmentationImage: 1 = pixel received a depth
        .../image/depth/<method>            DepthImage float32 [m], meter = 1, 0 = no depth
    world/local_map                         Points3D in world coordinates
    world/trajectory/gt                     LineStrips3D (static, the whole GT)
    world/trajectory/estimate               LineStrips3D, growing with the tracked poses
    plots/<diagnostic>                      Scalars (cost, inliers, iterations, ate_so_far_m, ...)
    log/tracker                             TextLog of poses whose status is not "ok"
    report                                  TextDocument: the run's report.json (static, at the end)

Timelines: ``sensor_time`` (a duration, ``t_us`` of the sequence clock, exact to the µs: the sequence
clock is not an epoch, so it is not a timestamp) for everything, and ``keyframe`` (the index) for keyframe
data only. A keyframe is one entity per pose source, overwritten over time rather than a new entity
``world/keyframes/<k>`` per keyframe: Rerun shows the latest value at the scrubbed time, so the 3D view
and the fixed depth-comparison views always show the keyframe in effect, instead of 300 DSI clouds piled
up in 3D and a layout that would need one view per keyframe. Reprojection runs build each keyframe twice
(GT and tracked poses); the two live side by side, so both can be compared at the same time.

Decimation and the 500 MB budget (:class:`Decimation` defaults). Reference run: 30 s of DSEC
(640 x 480, D = 100) in ``reprojection`` mode, the most data the loop produces: 10 Hz keyframes built
twice (K = 600 keyframe logs), stereo event images at 10 Hz (E = 600), one local map per keyframe
(M = 600), and the tracker at about 100 Hz (P = 3000 poses; ES-PTAM's 50k-event frames).

All images are pooled 2 x 2 (320 x 240 = 76,800 px); points cost 16 B (3 float32 + RGBA8). "raw" is the
bytes before compression; Rerun LZ4-compresses each chunk, and "stored" is what the file grows by, measured
by ``tests/viz/test_budget.py`` (keyframes) and ``benchmarks/bench_viz.py`` (the rest) on DSEC-size data:
DERD-Net / MC-EMVS depth on 2 px edge segments covering ~12 % of the pixels (an F_orig selection), GT
depth on half of the lower 60 % of the image (LiDAR), uniform random depths and noise images, which is the
hard case for LZ4::

                              raw                                 stored (measured)   ceiling
    one keyframe
      3 DepthImage f32        3 x 307.2 kB = 921.6 kB
      confidence u8           76.8 kB
      selection u8            76.8 kB
      DSI points              <= 6,000 x 16 B = 96 kB
      total                   1,171 kB                            490-510 kB          550 kB (*)
    K = 600 keyframes         703 MB                              294-306 MB          330 MB
    event images u8           E x 76.8 kB = 46 MB                 E x 42 kB = 25 MB   46 MB
    tracker images u8         P / 20 x 2 x 76.8 kB = 23 MB        } P x 8.3 kB        23 MB
    poses (2 transforms,      P x ~0.5 kB = 1.5 MB, strip         } = 25 MB           5 MB
      4 scalars, strip)         P / 20 x mean 1,500 pts x 12 B = 2.7 MB
    local maps                M x 5,000 x 16 B = 48 MB            M x 76 kB = 45 MB   48 MB
    total                                                         ~390 MB             452 MB (<= 500 MB)

    (*) KEYFRAME_BUDGET_BYTES, asserted by tests/viz/test_budget.py.

Raw, the keyframes alone would be 703 MB: the budget holds because semi-dense depth maps are mostly
zeros, which LZ4 removes. Fully dense depth maps are stored at about their raw size (1.08 MB per keyframe,
tested); for such runs raise ``image_downscale`` to 4 (a quarter of the image bytes).

rerun-sdk missing, or no viewer to spawn or connect to: :meth:`RerunObserver.create` logs why and
returns a :class:`~slam.observer.NullObserver`, so the loop runs and writes its reports anyway.
"""

from __future__ import annotations

import json
import logging
import math
import os
import socket
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Literal
from urllib.parse import urlparse

import numpy as np

from core.errors import ConfigError
from geometry.camera import CameraModel, PinholeCamera, dsi_virtual_camera
from geometry.quaternion import rotation_to_quat_xyzw
from geometry.trajectory import Trajectory
from slam.observer import KeyframeView, NullObserver, PoseUpdate

log = logging.getLogger(__name__)

# Measured stored bytes of one DSEC-size keyframe at the default decimation stay below this
# (tests/viz/test_budget.py); 600 keyframes at this size are the 270 MB of the module docstring.
KEYFRAME_BUDGET_BYTES = 550_000

_RERUN_REQUIREMENT = "rerun-sdk>=0.41,<0.42"
_DEFAULT_PORT = 9876
_GT_MAX_POINTS = 50_000  # a static strip; more points than this add bytes, not shape


@dataclass(frozen=True)
class Decimation:
    """What the recording keeps (defaults: a 30 s DSEC run stays under 500 MB; see the module docstring).

    Attributes:
        image_downscale: every image is pooled ``s x s`` (events, residuals, confidence: mean / max;
            depth: nearest valid depth; selection: any), and its Pinhole scaled to match.
        dsi_threshold_rel: DSI voxels below this fraction of the DSI's maximum are never drawn.
        dsi_max_points: at most this many DSI voxels per keyframe (the densest, then thinned evenly).
        local_map_max_points: the local map is thinned evenly to this many points.
        events_every_n: log every n-th mapping event image per camera.
        pose_image_every_n: log the tracker's event and residual images of every n-th pose.
        trajectory_every_n: re-log the growing estimated trajectory every n-th pose (it is re-sent whole
            each time, so its bytes grow with the square of the run length over n).
        pose_batch: camera transforms and scalars are sent as columns of this many poses (one call
            instead of six per pose; a live viewer lags by as many poses).
    """

    image_downscale: int = 2
    dsi_threshold_rel: float = 0.2
    dsi_max_points: int = 6000
    local_map_max_points: int = 5000
    events_every_n: int = 1
    pose_image_every_n: int = 20
    trajectory_every_n: int = 20
    pose_batch: int = 20

    def __post_init__(self) -> None:
        for name in (
            "image_downscale",
            "dsi_max_points",
            "local_map_max_points",
            "events_every_n",
            "pose_image_every_n",
            "trajectory_every_n",
            "pose_batch",
        ):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"Decimation.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.dsi_threshold_rel < 1.0:
            raise ConfigError(f"Decimation.dsi_threshold_rel must be in [0, 1), got {self.dsi_threshold_rel}")


# ---------------------------------------------------------------------------------------------------
# Pure helpers (no rerun): image pooling, scaled cameras, colours, DSI thinning


def pool(image: np.ndarray, s: int, how: Literal["mean", "max", "nearest_depth"]) -> np.ndarray:
    """``s x s`` block pooling of an (H, W) image to (ceil(H/s), ceil(W/s)).

    ``nearest_depth`` keeps the smallest finite value of a block (NaN where a block has none), so sparse
    depth maps keep their points and edges keep the foreground. Partial border blocks are padded with
    NaN for depth, 0 otherwise.
    """
    image = np.asarray(image)
    if s == 1:
        return image
    h, w = image.shape
    H, W = -(-h // s) * s, -(-w // s) * s
    if (H, W) != (h, w):
        fill = np.nan if how == "nearest_depth" else 0
        padded = np.full((H, W), fill, dtype=np.result_type(image.dtype, type(fill)))
        padded[:h, :w] = image
        image = padded
    # s*s strided slices, one pass over the image (a reshape + reduce over two axes is ~10x slower)
    parts = [image[i::s, j::s] for i in range(s) for j in range(s)]
    if how == "mean":
        out = parts[0].astype(np.float32)
        for part in parts[1:]:
            out += part
        return out / np.float32(s * s)
    op = np.maximum if how == "max" else np.fmin
    out = parts[0].copy()
    for part in parts[1:]:
        op(out, part, out=out)
    return out


def scaled_pinhole(camera: PinholeCamera, s: int) -> tuple[np.ndarray, tuple[int, int]]:
    """K (3, 3) and resolution (W, H) of ``camera``'s image pooled ``s x s`` (c' = (c + 0.5)/s - 0.5)."""
    w, h = camera.resolution_wh
    K = np.array(
        [
            [camera.fx / s, 0.0, (camera.cx + 0.5) / s - 0.5],
            [0.0, camera.fy / s, (camera.cy + 0.5) / s - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )
    return K, (-(-w // s), -(-h // s))


def to_uint8(image: np.ndarray) -> np.ndarray:
    """A display image (H, W) uint8 of an event/count image: 0 -> 0, the 99th percentile of |x| -> 255.

    Images with negative values (polarity sums) map 0 to 128 instead. Per-image scaling: event counts
    depend on the window, so a fixed scale would leave most images black or saturated.
    """
    x = np.nan_to_num(np.asarray(image, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    # A quarter of the pixels estimates the percentile well and costs a quarter of the partition
    sample = x[::2, ::2] if x.ndim == 2 and x.size > 20_000 else x
    nonzero = np.abs(sample[sample != 0])
    scale = float(np.percentile(nonzero, 99)) if nonzero.size else 1.0
    scale = scale if scale > 0 else 1.0
    if x.min() < 0:
        return (128.0 + 127.0 * np.clip(x / scale, -1.0, 1.0)).round().astype(np.uint8)
    return (255.0 * np.clip(x / scale, 0.0, 1.0)).round().astype(np.uint8)


_TURBO: np.ndarray | None = None


def turbo_colors(values01: np.ndarray) -> np.ndarray:
    """RGB uint8 (N, 3) of values in [0, 1] (clipped) on the turbo map the viewer uses for DepthImage."""
    global _TURBO
    if _TURBO is None:
        import matplotlib  # lazy: only a recording with points needs it

        _TURBO = (np.asarray(matplotlib.colormaps["turbo"](np.linspace(0.0, 1.0, 256)))[:, :3] * 255).astype(
            np.uint8
        )
    idx = np.clip(np.nan_to_num(np.asarray(values01, dtype=np.float64) * 255.0), 0, 255).astype(np.intp)
    return _TURBO[idx]


def dsi_points(
    dsi: np.ndarray,
    depths_m: np.ndarray,
    camera: PinholeCamera,
    threshold_rel: float,
    max_points: int,
    dsi_max: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The densest DSI voxels as points in the reference-view frame.

    A voxel ``(k, y, x)`` is drawn when its density is at least ``threshold_rel * max(dsi)`` and among
    about the ``max_points`` densest (a threshold from a strided sample of the volume, so no full sort of
    the D*H*W voxels); the survivors are thinned evenly to ``max_points``.

    Args:
        dsi: (D, H, W) float32 densities, plane 0 the farthest.
        depths_m: (D,) plane depths [m].
        camera: the DSI's virtual pinhole (W, H).
        dsi_max: ``max(dsi)`` when known (the confidence map's maximum), to save a pass over the volume.
    Returns:
        points (N, 3) float32 [m] in the RV frame (OpenCV axes) and their depths (N,) float32 [m].
    """
    dsi = np.asarray(dsi)
    top = (float(dsi.max()) if dsi.size else 0.0) if dsi_max is None else float(dsi_max)
    if top <= 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
    flat = dsi.reshape(-1)
    sample = flat[:: max(1, flat.size // 200_000)]
    # Keep about twice max_points before thinning, so the thinning is even rather than the cut ragged
    keep_fraction = min(1.0, 2.0 * max_points / flat.size)
    threshold = max(threshold_rel * top, float(np.quantile(sample, 1.0 - keep_fraction)))
    idx = np.flatnonzero(flat >= threshold) if threshold > 0 else np.flatnonzero(flat > 0)
    if idx.size > max_points:
        idx = idx[:: -(-idx.size // max_points)]
    _, H, W = dsi.shape
    k, rem = np.divmod(idx, H * W)
    y, x = np.divmod(rem, W)
    z = np.asarray(depths_m, dtype=np.float64)[k]
    pts = np.stack([(x - camera.cx) / camera.fx * z, (y - camera.cy) / camera.fy * z, z], axis=1)
    return pts.astype(np.float32), z.astype(np.float32)


def thin(n: int, max_n: int) -> slice:
    """An even stride that keeps at most ``max_n`` of ``n`` items."""
    return slice(None, None, max(1, -(-n // max_n)))


# ---------------------------------------------------------------------------------------------------
# rerun import and sinks


def _import_rerun():
    """rerun, or ImportError with what to install (missing package or another minor version)."""
    try:
        import rerun
    except ImportError as exc:
        raise ImportError(
            f"rerun-sdk is not installed ({exc}); install it with pip install '{_RERUN_REQUIREMENT}'"
        ) from None
    major_minor = tuple(int(p) for p in rerun.__version__.split(".")[:2])
    if major_minor != (0, 41):
        raise ImportError(
            f"rerun-sdk {rerun.__version__} is installed but this toolkit needs {_RERUN_REQUIREMENT} "
            "(API names changed between minor versions)"
        )
    return rerun


def _reachable(host: str, port: int, timeout_s: float = 1.0) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def grpc_url(addr: str | None) -> str:
    """A viewer URL from ``host:port``, a bare port or a full ``rerun+http://host:port/proxy`` URL."""
    if not addr:
        return f"rerun+http://127.0.0.1:{_DEFAULT_PORT}/proxy"
    if "://" in addr:
        return addr
    host, _, port = addr.rpartition(":")
    return f"rerun+http://{host or '127.0.0.1'}:{int(port or _DEFAULT_PORT)}/proxy"


def _headless() -> bool:
    return sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    )


# ---------------------------------------------------------------------------------------------------


class RerunObserver(NullObserver):
    """Writes every hook of the SLAM loop to a Rerun recording stream (entity tree: module docstring).

    Build it with :meth:`create`; the constructor takes an already connected ``rerun.RecordingStream``.
    Hooks may come from several threads (a lock serialises them). :meth:`on_finish` flushes and closes
    the stream.

    Args:
        recording: the stream (file, viewer or memory sink).
        decimation: what to keep (:class:`Decimation`).
        world_coordinates: a ``rerun.ViewCoordinates`` name for the GT world (``RIGHT_HAND_Z_UP`` for the
            synthetic street and DSEC's gravity-aligned odometry; ``RIGHT_HAND_Y_DOWN`` for a world that
            is the first camera).
        camera_poses: ``"tracker"``: camera transforms follow the pose updates (the left camera, the
            others through their extrinsics); ``"events"``: they follow ``on_events`` (runs without
            tracking). One source only, so a GT and an estimated pose never alternate on one entity.
        depth_range_m: shared colour range of every depth image and DSI point; default the first
            keyframe's plane depths (zmin, zmax).
        residual_range: residual mapped to 0 / 255 in the residual image (event images are in [0, 1]).
        frustum_m: drawn frustum depth [m].
    """

    def __init__(
        self,
        recording,
        *,
        decimation: Decimation | None = None,
        world_coordinates: str = "RIGHT_HAND_Z_UP",
        camera_poses: Literal["tracker", "events"] = "tracker",
        depth_range_m: tuple[float, float] | None = None,
        residual_range: float = 1.0,
        frustum_m: float = 1.0,
    ) -> None:
        self._rr = _import_rerun()
        if not hasattr(self._rr.ViewCoordinates, world_coordinates):
            raise ConfigError(f"unknown rerun ViewCoordinates {world_coordinates!r} (e.g. RIGHT_HAND_Z_UP)")
        if camera_poses not in ("tracker", "events"):
            raise ConfigError(f"camera_poses must be 'tracker' or 'events', got {camera_poses!r}")
        self.rec = recording
        self.decimation = decimation or Decimation()
        self.world_coordinates = world_coordinates
        self.camera_poses = camera_poses
        self.depth_range_m = (
            None if depth_range_m is None else (float(depth_range_m[0]), float(depth_range_m[1]))
        )
        self.residual_range = float(residual_range)
        self.frustum_m = float(frustum_m)
        self._lock = threading.Lock()
        self._tracked = "left"
        self._T_left_cam: dict[str, np.ndarray] = {"left": np.eye(4)}
        self._camera_hw: dict[str, tuple[int, int]] = {}
        self._n_events: dict[str, int] = {}
        self._n_poses = 0
        self._last_pose_t_us = -(2**63)
        self._estimate: list[np.ndarray] = []
        # Poses waiting to be sent as columns (Decimation.pose_batch)
        self._pose_t_us: list[int] = []
        self._pose_T: list[np.ndarray] = []
        self._diagnostics: dict[str, tuple[list[int], list[float]]] = {}
        self._cams_from_dsi = False
        self._closed = False
        self._log_world()

    # ----------------------------------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        mode: Literal["save", "spawn", "connect"] = "save",
        path: str | Path | None = None,
        addr: str | None = None,
        app_id: str = "derd-slam",
        decimation: Decimation | None = None,
        **kwargs,
    ) -> RerunObserver | NullObserver:
        """An observer writing to ``path`` (save), a new viewer (spawn) or a running one (connect, ``addr``).

        Never raises for an unavailable sink: without rerun-sdk, a display or a listening viewer it logs
        a warning saying why and what to do, and returns a :class:`NullObserver`. Bad arguments (unknown
        mode, save without a path) raise :class:`core.errors.ConfigError`.
        """
        if mode not in ("save", "spawn", "connect"):
            raise ConfigError(f"rerun mode must be 'save', 'spawn' or 'connect', got {mode!r}")
        if mode == "save" and path is None:
            raise ConfigError("rerun mode 'save' needs a path to the .rrd file")
        try:
            rr = _import_rerun()
        except ImportError as exc:
            return _fallback(f"{exc}")
        from viz.blueprint import make_blueprint

        blueprint = make_blueprint()
        rec = rr.RecordingStream(app_id)
        # Wall-clock timelines would only add bytes and a timeline that means nothing when scrubbing
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        try:
            if mode == "save":
                path = Path(path)
                path.parent.mkdir(parents=True, exist_ok=True)
                rec.save(path, default_blueprint=blueprint)
                where = str(path)
            elif mode == "spawn":
                if _headless():
                    raise RuntimeError("no display (neither DISPLAY nor WAYLAND_DISPLAY is set)")
                port = _DEFAULT_PORT if addr is None else int(str(addr).rpartition(":")[2])
                rec.spawn(port=port, default_blueprint=blueprint)
                # spawn() only warns when the viewer dies at start (e.g. no GPU/display); check it listens
                if not _reachable("127.0.0.1", port, timeout_s=2.0):
                    raise RuntimeError(f"the spawned viewer is not listening on port {port}")
                where = f"a new viewer on port {port}"
            else:
                url = grpc_url(addr)
                parsed = urlparse(url.replace("rerun+", "", 1))
                if not _reachable(parsed.hostname or "127.0.0.1", parsed.port or _DEFAULT_PORT):
                    raise RuntimeError(f"no viewer listens at {url} (start one with `rerun`)")
                rec.connect_grpc(url, default_blueprint=blueprint)
                where = url
            observer = cls(rec, decimation=decimation, **kwargs)
        except ConfigError:
            rec.disconnect()
            raise
        except (RuntimeError, OSError) as exc:
            rec.disconnect()
            return _fallback(f"cannot {mode} the Rerun recording: {exc}")
        log.info("Rerun recording: %s", where)
        return observer

    # ----------------------------------------------------------------------------------------------
    def _set_time(self, t_us: int) -> None:
        self.rec.set_time("sensor_time", duration=np.timedelta64(int(t_us), "us"))

    def _log_world(self) -> None:
        rr = self._rr
        self.rec.log("world", getattr(rr.ViewCoordinates, self.world_coordinates), static=True)
        series = {
            "cost": ("robust cost", [230, 120, 30]),
            "inliers": ("inliers", [40, 160, 40]),
            "iterations": ("iterations", [60, 110, 220]),
            "ate_so_far_m": ("ATE so far [m]", [220, 40, 40]),
        }
        for key, (label, color) in series.items():
            self.rec.log(f"plots/{key}", rr.SeriesLines(names=label, colors=color, widths=1.5), static=True)

    def _log_pinhole(self, path: str, camera: PinholeCamera) -> None:
        rr = self._rr
        K, wh = scaled_pinhole(camera, self.decimation.image_downscale)
        self.rec.log(
            path,
            rr.Pinhole(
                image_from_camera=K,
                resolution=list(wh),
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=self.frustum_m,
            ),
            static=True,
        )

    def _log_transform(self, path: str, T: np.ndarray) -> None:
        T = np.asarray(T, dtype=np.float64)
        q_xyzw = rotation_to_quat_xyzw(T[:3, :3])
        self.rec.log(
            path, self._rr.Transform3D(translation=T[:3, 3], quaternion=self._rr.Quaternion(xyzw=q_xyzw))
        )

    def _fit(self, image: np.ndarray, full_hw: tuple[int, int] | None, how: str) -> np.ndarray:
        """Pool an image of the camera's full size; resize anything else to the pooled size."""
        s = self.decimation.image_downscale
        image = np.asarray(image)
        if full_hw is None or image.shape == full_hw:
            return pool(image, s, how)
        import cv2

        out_hw = (-(-full_hw[0] // s), -(-full_hw[1] // s))
        interp = cv2.INTER_NEAREST if how == "nearest_depth" else cv2.INTER_AREA
        src = image.astype(np.float32) if image.dtype == bool else image
        return cv2.resize(src, (out_hw[1], out_hw[0]), interpolation=interp)

    # ---------------------------------------------------------------------------------------- hooks
    def on_start(
        self,
        name: str,
        cameras: dict[str, CameraModel],
        T_left_cam: dict[str, np.ndarray],
        gt: Trajectory | None,
    ) -> None:
        """Static data: the camera pinholes, the extrinsics and the whole GT trajectory (N, 3) [m]."""
        rr = self._rr
        with self._lock:
            self.rec.send_recording_name(name)
            names = list(cameras)
            self._tracked = "left" if "left" in cameras else names[0]
            self._T_left_cam = {c: np.asarray(T, dtype=np.float64) for c, T in T_left_cam.items()}
            self._T_left_cam.setdefault(self._tracked, np.eye(4))
            from viz.blueprint import make_blueprint

            self.rec.send_blueprint(make_blueprint(cameras=names, tracked_camera=self._tracked))
            # Events are undistorted into one pinhole shared by the rig (CONVENTIONS): the tracked
            # camera's optimal new matrix, as for DSEC; the first keyframe's DSI camera replaces it.
            rig_P = cameras[self._tracked].optimal_new_camera_matrix()
            for cam, model in cameras.items():
                pin = dsi_virtual_camera(rig_P, model.resolution_wh)
                self._camera_hw[cam] = pin.shape_hw
                self._log_pinhole(f"world/cam_{cam}", pin)
            if gt is not None:
                pos = gt.positions[thin(len(gt), _GT_MAX_POINTS)].astype(np.float32)
                self.rec.log(
                    "world/trajectory/gt",
                    rr.LineStrips3D([pos], colors=[[40, 200, 40]], radii=rr.Radius.ui_points(1.5)),
                    static=True,
                )

    def on_events(self, camera: str, t_us: int, T_world_cam: np.ndarray, event_image: np.ndarray) -> None:
        """The window's event image (H, W) under ``world/cam_<camera>``, every ``events_every_n``-th."""
        with self._lock:
            if self._closed:  # the stream is gone after on_finish; late hooks are ignored
                return
            n = self._n_events.get(camera, 0)
            self._n_events[camera] = n + 1
            self._set_time(t_us)
            if self.camera_poses == "events":
                self._log_transform(f"world/cam_{camera}", T_world_cam)
            if n % self.decimation.events_every_n == 0:
                img = to_uint8(self._fit(event_image, self._camera_hw.get(camera), "mean"))
                self.rec.log(f"world/cam_{camera}/events", self._rr.Image(img))

    def on_pose(self, update: PoseUpdate) -> None:
        """Camera transforms, diagnostics as scalars, the growing estimate and (decimated) images."""
        rr = self._rr
        dec = self.decimation
        with self._lock:
            if self._closed:  # the stream is gone after on_finish; late hooks are ignored
                return
            T_world_left = np.asarray(update.T_world_cam, dtype=np.float64)
            n = self._n_poses
            self._last_pose_t_us = max(self._last_pose_t_us, int(update.t_us))
            self._pose_t_us.append(int(update.t_us))
            self._pose_T.append(T_world_left)
            for key, value in update.diagnostics.items():
                if value is not None and math.isfinite(float(value)):
                    self._diagnostics.setdefault(key, ([], []))
                    self._diagnostics[key][0].append(int(update.t_us))
                    self._diagnostics[key][1].append(float(value))
            self._estimate.append(T_world_left[:3, 3].astype(np.float32))
            self._set_time(update.t_us)
            if update.status != "ok":
                self.rec.log("log/tracker", rr.TextLog(f"pose status {update.status}", level="WARN"))
            if n % dec.trajectory_every_n == 0:
                self._log_estimate(np.asarray(self._estimate))
            if n % dec.pose_image_every_n == 0:
                cam = f"world/cam_{self._tracked}"
                hw = self._camera_hw.get(self._tracked)
                if update.event_image is not None:
                    img = to_uint8(self._fit(update.event_image, hw, "mean"))
                    self.rec.log(f"{cam}/tracker_events", rr.Image(img))
                if update.residual_image is not None:
                    r = np.nan_to_num(self._fit(update.residual_image, hw, "mean"), nan=0.0)
                    u8 = (127.5 + 127.5 * np.clip(r / self.residual_range, -1.0, 1.0)).astype(np.uint8)
                    self.rec.log(f"{cam}/residual", rr.Image(u8))
            self._n_poses += 1
            if len(self._pose_t_us) >= dec.pose_batch:
                self._send_poses()

    def _send_poses(self) -> None:
        """Send the buffered poses as columns: transforms of every camera, one column per diagnostic."""
        rr = self._rr
        if self._pose_t_us:
            index = [rr.TimeColumn("sensor_time", duration=np.asarray(self._pose_t_us, "timedelta64[us]"))]
            if self.camera_poses == "tracker":
                T_left = np.stack(self._pose_T)
                for cam, T_left_cam in self._T_left_cam.items():
                    T = T_left @ T_left_cam
                    columns = rr.Transform3D.columns(
                        translation=T[:, :3, 3], quaternion=rotation_to_quat_xyzw(T[:, :3, :3])
                    )
                    self.rec.send_columns(f"world/cam_{cam}", indexes=index, columns=columns)
        for key, (t_us, values) in self._diagnostics.items():
            if t_us:
                self.rec.send_columns(
                    f"plots/{key}",
                    indexes=[rr.TimeColumn("sensor_time", duration=np.asarray(t_us, "timedelta64[us]"))],
                    columns=rr.Scalars.columns(scalars=np.asarray(values)),
                )
        self._pose_t_us, self._pose_T = [], []
        self._diagnostics = {}

    def _log_estimate(self, positions: np.ndarray) -> None:
        rr = self._rr
        self.rec.log(
            "world/trajectory/estimate",
            rr.LineStrips3D([positions], colors=[[230, 60, 200]], radii=rr.Radius.ui_points(1.5)),
        )

    def on_keyframe(self, keyframe: KeyframeView) -> None:
        """The reference view, its thinned DSI, confidence, selection and depth maps (module docstring)."""
        rr = self._rr
        dec = self.decimation
        kf = keyframe
        base = f"world/keyframes/{kf.pose_source}"
        with self._lock:
            if self._closed:  # the stream is gone after on_finish; late hooks are ignored
                return
            if self.depth_range_m is None:
                self.depth_range_m = (float(np.min(kf.depths_m)), float(np.max(kf.depths_m)))
            zmin, zmax = self.depth_range_m
            self._set_time(kf.t_us)
            self.rec.set_time("keyframe", sequence=int(kf.index))
            try:
                self._log_transform(base, kf.T_world_rv)
                self._log_pinhole(f"{base}/image", kf.camera)
                if not self._cams_from_dsi:
                    # The DSI camera is the exact pinhole the events were undistorted into
                    self._cams_from_dsi = True
                    for cam, hw in self._camera_hw.items():
                        if hw == kf.camera.shape_hw:
                            self._log_pinhole(f"world/cam_{cam}", kf.camera)

                # confidence is the max over depth, so its max is the DSI's: one pass over the volume less
                dsi_max = float(np.nanmax(kf.confidence)) if kf.confidence.size else 0.0
                pts, z = dsi_points(
                    kf.dsi, kf.depths_m, kf.camera, dec.dsi_threshold_rel, dec.dsi_max_points, dsi_max=dsi_max
                )
                colors = turbo_colors((z - zmin) / max(zmax - zmin, 1e-9))
                self.rec.log(f"{base}/dsi", rr.Points3D(pts, colors=colors, radii=rr.Radius.ui_points(2.0)))

                conf = pool(np.nan_to_num(kf.confidence, nan=0.0), dec.image_downscale, "max")
                top = float(conf.max()) if conf.size else 0.0
                conf_u8 = (255.0 * conf / top).astype(np.uint8) if top > 0 else np.zeros(conf.shape, np.uint8)
                self.rec.log(f"{base}/image/confidence", rr.Image(conf_u8))
                sel = pool(np.asarray(kf.selection, dtype=np.uint8), dec.image_downscale, "max")
                self.rec.log(f"{base}/image/selection", rr.SegmentationImage(sel, opacity=0.5))
                for method, depth in kf.depth_maps_m.items():
                    d = pool(np.asarray(depth, dtype=np.float32), dec.image_downscale, "nearest_depth")
                    # 0 is "no depth" for DepthImage; NaN would be drawn as garbage
                    d = np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32, copy=False)
                    self.rec.log(
                        f"{base}/image/depth/{method}",
                        rr.DepthImage(d, meter=1.0, colormap="turbo", depth_range=[zmin, zmax]),
                    )
            finally:
                # Only keyframe data is indexed by keyframe; later poses must not inherit this index
                self.rec.disable_timeline("keyframe")

    def on_local_map(self, t_us: int, points_world: np.ndarray, weights: np.ndarray) -> None:
        """The local map (N, 3) [m] in world coordinates, thinned, coloured by weight (turbo, 0..max)."""
        rr = self._rr
        with self._lock:
            if self._closed:  # the stream is gone after on_finish; late hooks are ignored
                return
            pts = np.asarray(points_world, dtype=np.float32).reshape(-1, 3)
            w = np.asarray(weights, dtype=np.float32).reshape(-1)
            keep = thin(len(pts), self.decimation.local_map_max_points)
            pts, w = pts[keep], w[keep]
            top = float(w.max()) if w.size and w.max() > 0 else 1.0
            self._set_time(t_us)
            self.rec.log(
                "world/local_map",
                rr.Points3D(pts, colors=turbo_colors(w / top), radii=rr.Radius.ui_points(1.5)),
            )

    def on_finish(self, estimate: Trajectory | None, report: dict) -> None:
        """The final estimate, the report as a static document; then close the stream.

        The estimate is logged at its end time, or at the last pose when later (LOST frames after the
        estimate's end), so that the end of the timeline shows it rather than the growing strip.
        """
        rr = self._rr
        with self._lock:
            if self._closed:
                return
            if estimate is not None and len(estimate):
                self._set_time(max(int(estimate.end_us), self._last_pose_t_us))
                self._log_estimate(estimate.positions.astype(np.float32))
            if report:
                text = "```json\n" + json.dumps(report, indent=2, default=str) + "\n```"
                self.rec.log("report", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
            self._close()

    def close(self) -> None:
        """Flush and close the stream (idempotent; :meth:`on_finish` does it too)."""
        with self._lock:
            self._close()

    def _close(self) -> None:
        if not self._closed:
            self._send_poses()
            self.rec.flush()
            self.rec.disconnect()
            self._closed = True


def _fallback(reason: str) -> NullObserver:
    log.warning(
        "Rerun visualisation is off: %s. The run continues without a recording "
        "(to keep one, record to a file, e.g. slam-run --rerun-save FILE.rrd, and open it with slam-view).",
        reason,
    )
    return NullObserver()
