"""Online tracking and mapping (ES-PTAM-like): maps are built only from the tracker's own poses.

The run bootstraps as ES-PTAM does: the first keyframe's DSI is built with ground-truth poses over its
window (the only poses there are before tracking starts) and the tracker starts at the ground-truth
pose and velocity there. From then on each protocol window ends at a candidate keyframe time; a
keyframe is made when the camera has moved far enough relative to the scene depth (baseline / median
depth of the last keyframe above ``keyframe_baseline_ratio``) or the local map covers too little of
the current view, and its DSI is built along the tracked trajectory (DSEC's reference view at the
window end only needs past poses).

Mapping can run beside tracking, as ES-PTAM's mapping thread does: with ``parallel_mapping`` one
mapping worker builds the keyframe (DSI and depth) while the tracker goes on against the old map.
The new keyframe enters the local map at a fixed point of the SEQUENCE time, ``map_latency_windows``
windows after the keyframe time (the tracker waits there when the mapper is late), so a run's poses
never depend on how fast the machine is, and parallel and sequential mapping give the same poses.
The numba kernels of both sides release the GIL, so the two threads use two cores.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable
from collections.abc import Sequence as SequenceOf
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import Literal

import numba
import numpy as np
from tqdm import tqdm

from core.errors import ConfigError, InputError, SlamError
from evaluation.trajectory_metrics import TrajectoryErrors
from geometry.trajectory import Trajectory
from mapping import SemiDenseDepth
from mapping.derdnet import DerdNetCheckpoint
from mapping.derdnet.workers import one_torch_thread_executor
from mapping.dsi import Dsi
from mapping.local_map import Keyframe, LocalMap
from sequences.sequence import Sequence
from slam.observer import NullObserver, SlamObserver, keyframe_view, pose_update
from slam.offline_tracking import (
    MapNetworks,
    TrackingCounts,
    gt_start,
    keyframe_depth,
    tracking_camera,
    tracking_errors,
)
from slam.window_dsi import DsiConfig, DsiVolumes, WindowDsiBuilder
from tracking.tracker import EdgeTracker, TrackerConfig, TrackResult

log = logging.getLogger(__name__)


def numba_runs_in_two_threads() -> bool:
    """False with numba's ``workqueue`` threading layer (no OpenMP / TBB), whose parallel kernels must
    not run from two Python threads at once; call it after some parallel kernel has run."""
    try:
        return numba.threading_layer() != "workqueue"
    except ValueError:  # no parallel kernel ran yet: nothing known, nothing to protect
        return True


@dataclass(frozen=True)
class OnlineConfig:
    """Parameters of the online run.

    Attributes:
        map_source: keyframe depth from ``"derdnet"`` (needs the ensemble) or ``"argmax"``.
        pixel_filter: pixel selection of DERD-Net maps.
        keyframe_baseline_ratio: distance moved since the last keyframe / its median depth that
            triggers a new keyframe.
        min_coverage: a new keyframe also when the local map covers less of the current view than this
            fraction of what it covered from the last keyframe's own pose (coverage: pixels within 7 px
            of a projected map point, :meth:`~mapping.local_map.LocalMap.coverage`). Relative, because a
            semi-dense street map covers a third of the image at best: an absolute threshold would make
            every window a keyframe.
        max_keyframes: keyframes kept in the local map.
        radius_m: radius outlier removal of each keyframe cloud.
        grow_px: pixels each keyframe's depth map is grown by after outlier removal (DSI edge maps are
            one pixel wide; event edges at full resolution are several, see OfflineTrackingConfig).
        t0_us, t1_us: restrict the range (absolute µs); None = the whole sequence.
        dsi: DSI parameters.
        tracker: tracker parameters; None takes ``TrackerConfig.for_resolution`` with
            ``rerender_on_map_update`` (each new keyframe map is used at once).
        relocalize: (on by default) the tracker's relocaliser (``TrackerConfig.relocalize``, which this
            sets, overriding ``tracker``'s): after a few consecutive LOST frames the tracker searches
            pose hypotheses around its prediction against the current local map
            (:mod:`tracking.relocalize`); no keyframe is made while the track is lost, so mapping
            resumes once it recovers. Online runs never restart from ground truth.
        map_latency_windows: candidate windows (``dsi_windows.step_us`` each) between a keyframe's
            time and its entry into the local map; 0 = at once (the tracker waits for every map).
            No new keyframe starts while one is being made.
        parallel_mapping: build keyframes in a mapping thread while tracking goes on (needs
            ``map_latency_windows >= 1``; the same poses as without, in less wall-clock time).
        networks: how ``derdnet`` keyframe maps run the ensemble (members, device, precision).
    """

    map_source: Literal["derdnet", "argmax"] = "derdnet"
    pixel_filter: Literal["orig", "denser"] = "orig"
    keyframe_baseline_ratio: float = 0.05
    min_coverage: float = 0.7
    max_keyframes: int = 2
    radius_m: float = 0.3
    grow_px: int = 1
    t0_us: int | None = None
    t1_us: int | None = None
    dsi: DsiConfig = field(default_factory=DsiConfig)
    tracker: TrackerConfig | None = None
    relocalize: bool = True
    map_latency_windows: int = 0
    parallel_mapping: bool = False
    networks: MapNetworks = field(default_factory=MapNetworks)

    def __post_init__(self) -> None:
        if self.map_source not in ("derdnet", "argmax"):
            raise ConfigError(f"online map_source must be 'derdnet' or 'argmax', got {self.map_source!r}")
        if not self.keyframe_baseline_ratio > 0 or not 0 <= self.min_coverage <= 1:
            raise ConfigError("keyframe_baseline_ratio must be > 0 and min_coverage in [0, 1]")
        if not isinstance(self.map_latency_windows, int) or self.map_latency_windows < 0:
            raise ConfigError(
                f"map_latency_windows must be an integer >= 0, got {self.map_latency_windows!r}"
            )
        if self.parallel_mapping and self.map_latency_windows < 1:
            raise ConfigError(
                "parallel_mapping needs map_latency_windows >= 1: with 0 the tracker waits for every map"
            )


@dataclass
class OnlineResult(TrackingCounts):
    """Poses, keyframes and errors of an online run.

    Attributes:
        results: every TrackResult in time order.
        keyframe_times_us: reference times of the keyframes (the first one from GT poses).
        errors: ATE/ARE (SE(3) alignment) of the OK poses against GT, None when fewer than 3.
        errors_unaligned: the same without alignment (the run starts at the GT pose).
        tracking_s, mapping_s: wall-clock seconds in the tracker and in building keyframes (the
            mapping thread's own time when mapping runs in parallel).
        duration_s: the tracked span [s].
        wall_s: wall-clock seconds of the loop over the tracked span (tracking, mapping, waits), from
            the end of the bootstrap: the rate at which the loop runs through the sequence.
        mapping_wait_s: seconds the tracker waited for a late keyframe (parallel mapping).
        bootstrap_s: wall-clock seconds of the bootstrap (the first keyframe on GT poses, before
            tracking starts; in a fresh process it also pays the one-off start-up of numba's threads
            and the first network call).
        relocalizations: recoveries by the tracker's relocaliser.
        gt_restarts: always 0 (online runs never restart from ground truth; the field matches
            ``OfflineTrackingResult``).
        relocalize_attempts, relocalize_s: relocalisation attempts (successful or not) and their
            wall-clock seconds (part of ``tracking_s``).
    """

    results: list[TrackResult]
    keyframe_times_us: list[int]
    errors: TrajectoryErrors | None
    errors_unaligned: TrajectoryErrors | None
    tracking_s: float
    mapping_s: float
    duration_s: float
    relocalizations: int = 0
    gt_restarts: int = 0
    relocalize_attempts: int = 0
    relocalize_s: float = 0.0
    wall_s: float = 0.0
    mapping_wait_s: float = 0.0
    bootstrap_s: float = 0.0

    @property
    def loop_realtime_factor(self) -> float:
        """Wall-clock time of the loop after the bootstrap / tracked sequence time."""
        return self.wall_s / self.duration_s if self.duration_s > 0 else float("inf")


@dataclass
class _PendingKeyframe:
    """A keyframe being made: (DSI, depth, seconds) once ``future`` is done; it enters the map at
    candidate window ``insert_at``."""

    t_us: int
    future: Future
    insert_at: int


def _done(job: Callable[[], tuple]) -> Future:
    future: Future = Future()
    future.set_result(job())
    return future


def run_online(
    sequence: Sequence,
    config: OnlineConfig | None = None,
    derdnet: SequenceOf[DerdNetCheckpoint] = (),
    progress: bool = False,
    observer: SlamObserver | None = None,
) -> OnlineResult:
    """Track and map through the sequence using only the tracker's poses after the bootstrap.

    ``observer`` hears about every keyframe, local map and pose (see :mod:`slam.observer`).
    """
    config = config or OnlineConfig()
    observer = observer or NullObserver()
    observer.on_start(
        sequence.name, dict(sequence.rig.cameras), dict(sequence.rig.T_left_cam), sequence.trajectory
    )
    if config.map_source == "derdnet" and not derdnet:
        raise ConfigError("map_source='derdnet' needs the DERD-Net ensemble (derdnet=...)")
    camera = tracking_camera(sequence)
    rig = sequence.rig
    # Online maps come seldom (one per mapping job) and late (map_latency_windows after their time):
    # each is rendered at once, not at the next refresh, which costs a render per keyframe only.
    tcfg = config.tracker or TrackerConfig.for_resolution(camera.resolution_wh, rerender_on_map_update=True)
    tracker = EdgeTracker(
        camera,
        rig.virtual_undistortion("left"),
        replace(tcfg, relocalize=config.relocalize),
    )
    gt_builder = WindowDsiBuilder(sequence, config.dsi)
    s0, s1 = sequence.time_range_us
    t0 = s0 if config.t0_us is None else max(s0, config.t0_us)
    t1 = s1 if config.t1_us is None else min(s1, config.t1_us)
    candidates = gt_builder.reference_times(t0, t1)
    if len(candidates) < 2:
        raise InputError(f"{sequence.name}: fewer than two DSI windows in {t0}..{t1} µs; nothing to track")
    local_map = LocalMap(
        max_keyframes=config.max_keyframes, radius_m=config.radius_m, min_neighbors=3, grow_px=config.grow_px
    )

    def _depth(dsi: Dsi) -> SemiDenseDepth:
        return keyframe_depth(
            dsi, config.map_source, config.pixel_filter, sequence.dataset, derdnet, config.networks
        )

    # Bootstrap: the first window's DSI on GT poses, the tracker at the GT pose there.
    start = time.perf_counter()
    t_first = int(candidates[0])
    volumes = DsiVolumes()  # one keyframe at a time, done with before the next one starts
    first_dsi = gt_builder.build(t_first, keep_cameras=False, volumes=volumes).fused
    first = Keyframe(t_first, _depth(first_dsi))
    local_map.add_keyframe(first)
    tracker.set_map(local_map.points)
    observer.on_keyframe(keyframe_view(0, t_first, first_dsi, first.depth, sequence, config.map_source, "gt"))
    observer.on_local_map(t_first, local_map.points, local_map.weights)
    mapping_s = time.perf_counter() - start
    message = tracker.reset(*gt_start(sequence, t_first))
    if message:
        raise InputError(f"the first GT pose is unusable: {message}")
    w0, _ = sequence.dsi_windows.window_at(t_first)
    knots_t = [int(t) for t in sequence.trajectory.t_us if w0 <= t < t_first]
    knots_T = list(sequence.trajectory.interpolate(np.array(knots_t, np.int64))) if knots_t else []
    knots_t.append(t_first)
    knots_T.append(sequence.trajectory.interpolate(np.array([t_first]))[0])

    results: list[TrackResult] = []
    keyframes = [t_first]
    last_kf_pose, last_kf_depth = knots_T[-1], float(np.nanmedian(first.depth.depth_m))
    tracking_s = mapping_wait_s = 0.0
    previous = t_first
    pending: _PendingKeyframe | None = None
    map_coverage = local_map.coverage(first.depth.T_world_rv, camera)  # from the last keyframe's pose
    loop_start = time.perf_counter()
    bootstrap_s = loop_start - start

    def build_keyframe(tracked: Trajectory, t_key: int) -> tuple[Dsi, SemiDenseDepth, float]:
        begin = time.perf_counter()
        builder = WindowDsiBuilder(sequence, config.dsi, trajectory=tracked)
        dsi = builder.build(t_key, keep_cameras=False, volumes=volumes).fused
        return dsi, _depth(dsi), time.perf_counter() - begin

    def insert(job: _PendingKeyframe) -> float:
        """Add a finished keyframe to the map; returns the seconds waited for it."""
        nonlocal mapping_s, last_kf_depth, map_coverage
        begin = time.perf_counter()
        dsi, depth, seconds = job.future.result()
        waited = time.perf_counter() - begin
        mapping_s += seconds
        local_map.add_keyframe(Keyframe(job.t_us, depth))
        tracker.set_map(local_map.points)
        observer.on_keyframe(
            keyframe_view(len(keyframes), job.t_us, dsi, depth, sequence, config.map_source, "tracked")
        )
        observer.on_local_map(job.t_us, local_map.points, local_map.weights)
        keyframes.append(job.t_us)
        map_coverage = local_map.coverage(depth.T_world_rv, camera)
        if np.isfinite(depth.depth_m).any():
            last_kf_depth = float(np.nanmedian(depth.depth_m))
        return waited

    parallel = config.parallel_mapping and numba_runs_in_two_threads()
    if config.parallel_mapping and not parallel:
        log.warning(
            "numba's workqueue threading layer cannot map in parallel: mapping sequentially (same poses)"
        )
    # the mapping thread runs DERD-Net's forward on one worker: with two, mapping and the whole loop ran
    # slower (benchmarks/bench_online.py); its numba kernels keep their threads
    mapper = one_torch_thread_executor(1, "mapping") if parallel else None
    try:
        windows = candidates[1:].tolist()
        for index, t_ref in enumerate(tqdm(windows, desc="online SLAM", unit="window", disable=not progress)):
            if pending is not None and index >= pending.insert_at:
                mapping_wait_s += insert(pending)
                pending = None
            start = time.perf_counter()
            frames = tracker.feed(sequence.events["left"].read(previous, t_ref))
            tracking_s += time.perf_counter() - start
            previous = t_ref
            results.extend(frames)
            for r in frames:
                observer.on_pose(pose_update(r))
            for r in frames:
                if r.ok and r.t_us > knots_t[-1]:
                    knots_t.append(r.t_us)
                    knots_T.append(r.T_world_cam)
            if pending is not None or not frames or not frames[-1].ok:
                continue  # one keyframe at a time, and only from a healthy track
            pose = frames[-1].T_world_cam
            moved = float(np.linalg.norm(pose[:3, 3] - last_kf_pose[:3, 3]))
            needs_keyframe = moved / max(last_kf_depth, 1e-3) > config.keyframe_baseline_ratio
            needs_keyframe |= local_map.coverage(pose, camera) < config.min_coverage * map_coverage
            # The keyframe's window ends at the newest tracked pose, so every event in it has a tracked pose.
            tracked = Trajectory(np.array(knots_t, np.int64), np.stack(knots_T))
            t_key = tracked.end_us
            w_start, _ = sequence.dsi_windows.window_at(t_key)
            if not needs_keyframe or not tracked.covers(w_start, t_key):
                continue
            job = functools.partial(build_keyframe, tracked, t_key)
            future = mapper.submit(job) if mapper is not None else _done(job)
            pending = _PendingKeyframe(t_key, future, index + 1 + config.map_latency_windows)
            last_kf_pose = knots_T[-1]
            if config.map_latency_windows == 0:
                insert(pending)
                pending = None
        if pending is not None:  # made before the end: it belongs to the map, though nothing tracks on it
            mapping_wait_s += insert(pending)
    finally:
        if mapper is not None:
            mapper.shutdown(wait=True, cancel_futures=True)

    ok = [r for r in results if r.ok]
    if not results:
        raise SlamError(f"{sequence.name}: the tracker produced no pose")
    errors = errors_unaligned = None
    if len(ok) >= 3:
        errors, errors_unaligned = tracking_errors(sequence, ok, "se3"), tracking_errors(sequence, ok, "none")
    return OnlineResult(
        results, keyframes, errors, errors_unaligned, tracking_s, mapping_s, (previous - t_first) * 1e-6,
        relocalizations=tracker.relocalizations, relocalize_attempts=tracker.relocalize_attempts,
        relocalize_s=tracker.relocalize_time_s, wall_s=time.perf_counter() - loop_start,
        mapping_wait_s=mapping_wait_s, bootstrap_s=bootstrap_s,
    )  # fmt: skip
