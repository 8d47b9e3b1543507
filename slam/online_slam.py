"""Online tracking and mapping (ES-PTAM-like): maps are built only from the tracker's own poses.

The run bootstraps as ES-PTAM does: the first keyframe's DSI is built with ground-truth poses over its
window (the only poses there are before tracking starts) and the tracker starts at the ground-truth
pose and velocity there. From then on each protocol window ends at a candidate keyframe time; a
keyframe is made when the camera has moved far enough relative to the scene depth (baseline / median
depth of the last keyframe above ``keyframe_baseline_ratio``) or the local map covers too little of
the current view, and its DSI is built along the tracked trajectory (DSEC's reference view at the
window end only needs past poses).
"""

from __future__ import annotations

import time
from collections.abc import Sequence as SequenceOf
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from tqdm import tqdm

from core.errors import ConfigError, InputError, SlamError
from evaluation.trajectory_metrics import TrajectoryErrors
from geometry.trajectory import Trajectory
from mapping import SemiDenseDepth
from mapping.derdnet import DerdNetCheckpoint
from mapping.dsi import Dsi
from mapping.local_map import Keyframe, LocalMap
from sequences.sequence import Sequence
from slam.observer import NullObserver, SlamObserver, keyframe_view, pose_update
from slam.offline_tracking import TrackingCounts, gt_start, keyframe_depth, tracking_camera, tracking_errors
from slam.window_dsi import DsiConfig, WindowDsiBuilder
from tracking.tracker import EdgeTracker, TrackerConfig, TrackResult


@dataclass(frozen=True)
class OnlineConfig:
    """Parameters of the online run.

    Attributes:
        map_source: keyframe depth from ``"derdnet"`` (needs the ensemble) or ``"argmax"``.
        pixel_filter: pixel selection of DERD-Net maps.
        keyframe_baseline_ratio: distance moved since the last keyframe / its median depth that
            triggers a new keyframe.
        min_coverage: a new keyframe also when the local map covers less of the view than this.
        max_keyframes: keyframes kept in the local map.
        radius_m: radius outlier removal of each keyframe cloud.
        grow_px: pixels each keyframe's depth map is grown by after outlier removal (DSI edge maps are
            one pixel wide; event edges at full resolution are several, see OfflineTrackingConfig).
        t0_us, t1_us: restrict the range (absolute µs); None = the whole sequence.
        dsi: DSI parameters.
        tracker: tracker parameters; None takes ``TrackerConfig.for_resolution``.
        relocalize: (on by default) the tracker's relocaliser (``TrackerConfig.relocalize``, which this
            sets, overriding ``tracker``'s): after a few consecutive LOST frames the tracker searches
            pose hypotheses around its prediction against the current local map
            (:mod:`tracking.relocalize`); no keyframe is made while the track is lost, so mapping
            resumes once it recovers. Online runs never restart from ground truth.
    """

    map_source: Literal["derdnet", "argmax"] = "derdnet"
    pixel_filter: Literal["orig", "denser"] = "orig"
    keyframe_baseline_ratio: float = 0.05
    min_coverage: float = 0.3
    max_keyframes: int = 2
    radius_m: float = 0.3
    grow_px: int = 1
    t0_us: int | None = None
    t1_us: int | None = None
    dsi: DsiConfig = field(default_factory=DsiConfig)
    tracker: TrackerConfig | None = None
    relocalize: bool = True

    def __post_init__(self) -> None:
        if self.map_source not in ("derdnet", "argmax"):
            raise ConfigError(f"online map_source must be 'derdnet' or 'argmax', got {self.map_source!r}")
        if not self.keyframe_baseline_ratio > 0 or not 0 <= self.min_coverage <= 1:
            raise ConfigError("keyframe_baseline_ratio must be > 0 and min_coverage in [0, 1]")


@dataclass
class OnlineResult(TrackingCounts):
    """Poses, keyframes and errors of an online run.

    Attributes:
        results: every TrackResult in time order.
        keyframe_times_us: reference times of the keyframes (the first one from GT poses).
        errors: ATE/ARE (SE(3) alignment) of the OK poses against GT, None when fewer than 3.
        errors_unaligned: the same without alignment (the run starts at the GT pose).
        tracking_s, mapping_s: wall-clock seconds in the tracker and in building keyframes.
        duration_s: the tracked span [s].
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
    tcfg = config.tracker or TrackerConfig.for_resolution(camera.resolution_wh)
    tracker = EdgeTracker(
        camera,
        rig.cameras["left"].undistortion_table(rig.virtual_P),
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
        return keyframe_depth(dsi, config.map_source, config.pixel_filter, sequence.dataset, derdnet)

    # Bootstrap: the first window's DSI on GT poses, the tracker at the GT pose there.
    start = time.perf_counter()
    t_first = int(candidates[0])
    first_dsi = gt_builder.build(t_first).fused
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
    tracking_s = 0.0
    previous = t_first
    for t_ref in tqdm(candidates[1:].tolist(), desc="online SLAM", unit="window", disable=not progress):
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
        if not frames or not frames[-1].ok:
            continue  # map only from a healthy track
        pose = frames[-1].T_world_cam
        moved = float(np.linalg.norm(pose[:3, 3] - last_kf_pose[:3, 3]))
        needs_keyframe = moved / max(last_kf_depth, 1e-3) > config.keyframe_baseline_ratio
        needs_keyframe |= local_map.coverage(pose, camera) < config.min_coverage
        # The keyframe's window ends at the newest tracked pose, so every event in it has a tracked pose.
        tracked = Trajectory(np.array(knots_t, np.int64), np.stack(knots_T))
        t_key = tracked.end_us
        w_start, _ = sequence.dsi_windows.window_at(t_key)
        if not needs_keyframe or not tracked.covers(w_start, t_key):
            continue
        start = time.perf_counter()
        builder = WindowDsiBuilder(sequence, config.dsi, trajectory=tracked)
        dsi = builder.build(t_key).fused
        depth = _depth(dsi)
        local_map.add_keyframe(Keyframe(t_key, depth))
        tracker.set_map(local_map.points)
        mapping_s += time.perf_counter() - start
        observer.on_keyframe(
            keyframe_view(len(keyframes), t_key, dsi, depth, sequence, config.map_source, "tracked")
        )
        observer.on_local_map(t_key, local_map.points, local_map.weights)
        keyframes.append(t_key)
        last_kf_pose = knots_T[-1]
        last_kf_depth = (
            float(np.nanmedian(depth.depth_m)) if np.isfinite(depth.depth_m).any() else last_kf_depth
        )

    ok = [r for r in results if r.ok]
    if not results:
        raise SlamError(f"{sequence.name}: the tracker produced no pose")
    errors = errors_unaligned = None
    if len(ok) >= 3:
        errors, errors_unaligned = tracking_errors(sequence, ok, "se3"), tracking_errors(sequence, ok, "none")
    return OnlineResult(
        results, keyframes, errors, errors_unaligned, tracking_s, mapping_s, (previous - t_first) * 1e-6,
        relocalizations=tracker.relocalizations, relocalize_attempts=tracker.relocalize_attempts,
        relocalize_s=tracker.relocalize_time_s,
    )  # fmt: skip
