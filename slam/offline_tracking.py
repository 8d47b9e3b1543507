"""Offline tracking of a sequence (DERD-Net's downstream experiment): keyframe maps built on GT poses,
the left camera tracked through the range against them, ATE/ARE against the GT trajectory.

Map sources:

* ``"gt"``: ground-truth depth at the sequence's depth-GT times, kept only at pixels where events of a
  short window around the keyframe time fall (the edges the events see);
* ``"argmax"``: the MC-EMVS argmax depth of the protocol's DSI windows on GT poses (the foundation);
* ``"derdnet"``: DERD-Net depth of the same DSIs at the selected pixels (the paper's experiment).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from collections.abc import Sequence as SequenceOf
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from tqdm import tqdm

from core.errors import ConfigError, InputError
from evaluation.trajectory_metrics import TrajectoryErrors, trajectory_errors
from geometry.camera import PinholeCamera, UndistortionTable
from geometry.se3 import exp_se3, inverse, log_se3, transform_points
from geometry.trajectory import Trajectory
from mapping import SemiDenseDepth, argmax_depth, confidence_and_argmax, pixel_filter
from mapping.derdnet import DerdNetCheckpoint, predict_depth, selection_mask
from mapping.derdnet.fast_forward import check_precision
from mapping.dsi import Dsi
from mapping.local_map import Keyframe, LocalMap
from sequences.sequence import Sequence
from slam.observer import NullObserver, SlamObserver, keyframe_view, pose_update
from slam.window_dsi import DsiConfig, DsiVolumes, WindowDsi, WindowDsiBuilder
from tracking.event_image import splat_bilinear, undistort_events
from tracking.tracker import EdgeTracker, TrackerConfig, TrackResult


def tracking_camera(sequence: Sequence) -> PinholeCamera:
    """The undistorted pinhole events are tracked in: the rig's ``virtual_P`` at the left resolution."""
    return PinholeCamera.from_matrix(sequence.rig.virtual_P, sequence.rig.cameras["left"].resolution_wh)


def gt_depth_keyframe(
    sequence: Sequence,
    t_us: int,
    half_window_us: int = 10_000,
    min_votes: float = 0.5,
    table: UndistortionTable | None = None,
) -> Keyframe:
    """A keyframe from ground-truth depth at the map time ``t_us`` (within 1 ms), masked by events.

    Pixels keep their GT depth where the left events of ``[t - half_window, t + half_window)``,
    undistorted into the DSI camera, give at least ``min_votes`` bilinear votes. ``table`` is the left
    camera's undistortion table into ``virtual_P`` (computed when None).
    """
    if sequence.depth_gt is None:
        raise InputError(f"sequence {sequence.name!r} has no ground-truth depth to build maps from")
    found = sequence.depth_gt.nearest(int(t_us), 1000)
    if found is None:
        raise InputError(f"no ground-truth depth within 1 ms of {t_us} µs in {sequence.name!r}")
    t_map, depth = found
    cam = sequence.rig.dsi_camera
    if table is None:
        table = sequence.rig.virtual_undistortion("left")
    events = sequence.events["left"].read(t_map - half_window_us, t_map + half_window_us)
    votes = splat_bilinear(undistort_events(events, table), cam.shape_hw, clamp=None)
    d = np.where(votes >= min_votes, depth, np.nan).astype(np.float32)
    T = sequence.trajectory.interpolate(np.array([t_map]))[0]
    return Keyframe(t_map, SemiDenseDepth(d, votes.astype(np.float32), cam, T))


@dataclass(frozen=True)
class MapNetworks:
    """How keyframe maps run the DERD-Net ensemble.

    Attributes:
        members: use the first N members of the ensemble (None: all). Each member is one forward
            pass, most of a keyframe's mapping time: one member maps twice as fast as the shipped pair,
            for an F_orig mean error 2 % and median error 18 % higher on the synthetic street (the
            "without EL" rows of the depth comparison).
        device: ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``"auto"``.
        precision: ``"float32"`` or ``"bfloat16"`` (see :mod:`mapping.derdnet.fast_forward`).
    """

    members: int | None = None
    device: str = "cpu"
    precision: str = "float32"

    def __post_init__(self) -> None:
        if self.members is not None and (not isinstance(self.members, int) or self.members < 1):
            raise ConfigError(f"map members (--map-members) must be an integer >= 1, got {self.members!r}")
        check_precision(self.precision)

    def select(self, derdnet: SequenceOf[DerdNetCheckpoint]) -> list[DerdNetCheckpoint]:
        """The members to run: the first ``members`` of ``derdnet`` (all when there are fewer)."""
        nets = list(derdnet)
        return nets if self.members is None else nets[: self.members]


def keyframe_depth(
    dsi: Dsi,
    map_source: str,
    filter_name: str,
    dataset: str,
    derdnet: SequenceOf[DerdNetCheckpoint],
    networks: MapNetworks = MapNetworks(),
) -> SemiDenseDepth:
    """Keyframe depth of a DSI: MC-EMVS argmax (``"argmax"``) or DERD-Net at the selected pixels."""
    if map_source == "argmax":
        return argmax_depth(dsi)
    confidence, _ = confidence_and_argmax(dsi.votes)  # one pass over the DSI for selection and depth
    mask = selection_mask(dsi.votes, pixel_filter(filter_name, dataset), confidence=confidence)
    return predict_depth(
        dsi,
        mask,
        networks.select(derdnet),
        confidence=confidence,
        device=networks.device,
        precision=networks.precision,
    )


def tracking_errors(sequence: Sequence, results: list[TrackResult], alignment: str) -> TrajectoryErrors:
    """ATE / ARE of the results' poses against GT interpolated at their own stamps (exact association)."""
    t = np.array([r.t_us for r in results], np.int64)
    estimate = Trajectory(t, np.stack([r.T_world_cam for r in results]))
    return trajectory_errors(estimate, Trajectory(t, sequence.trajectory.interpolate(t)), alignment=alignment)


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """Rotation [°] and translation [m] error of one pose T_world_cam against another."""
    e = log_se3(inverse(T_gt) @ T_est)
    return float(np.rad2deg(np.linalg.norm(e[3:]))), float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


def gt_start(sequence: Sequence, t_us: int) -> tuple[np.ndarray, int, np.ndarray]:
    """GT pose at t_us and the body velocity over the following 10 ms (within the trajectory)."""
    t1 = min(t_us + 10_000, sequence.trajectory.end_us)
    T0, T1 = sequence.trajectory.interpolate(np.array([t_us, t1]))
    v = log_se3(inverse(T0) @ T1) / ((t1 - t_us) * 1e-6) if t1 > t_us else np.zeros(6)
    return T0, t_us, v


@dataclass(frozen=True)
class OfflineTrackingConfig:
    """Offline tracking parameters.

    Attributes:
        map_source: ``"gt"`` (GT depth at event pixels), ``"argmax"`` (MC-EMVS argmax depth of DSIs) or
            ``"derdnet"`` (DERD-Net depth of DSIs; pass the ensemble to :func:`run_offline_tracking`).
        pixel_filter: pixel selection of ``derdnet`` maps (``"orig"`` or ``"denser"``).
        max_keyframes: keyframes in the local map.
        radius_m: radius outlier removal radius of each keyframe cloud (``argmax`` maps only: GT depth
            has no outliers, and a fixed radius would strip the sparse far points).
        grow_px: grow each ``argmax`` / ``derdnet`` keyframe map by this many pixels after the outlier
            removal (see :class:`~mapping.local_map.LocalMap`). Their 1-px edge lines are thinner than the
            edges of a 640x480 event image: without it the tracker declares aligned frames LOST
            (no_alignment, cost ratio about 1) and, not recovering, loses most of the synthetic street
            (74 of 96 frames over 2-5 s with argmax maps, 0 with ``grow_px=1``). ``gt`` maps (event
            pixels of a window) are as wide as the events already.
        tracker: tracker parameters; None takes ``TrackerConfig.for_resolution``.
        t0_us, t1_us: restrict the range (absolute µs); None = the whole sequence.
        use_right: stack right-camera residuals.
        relocalize: (on by default) the tracker's relocaliser (``TrackerConfig.relocalize``, which this
            sets, overriding ``tracker``'s): after ``relocalize_after`` consecutive LOST frames it searches
            pose hypotheses around its prediction against the current local map, without ground
            truth (:mod:`tracking.relocalize`); recoveries are counted in
            ``OfflineTrackingResult.relocalizations``.
        gt_restart: (off by default) when the tracker is LOST at a new keyframe, restart it at the
            keyframe's reference view with its own velocity estimate. In offline mode the keyframe pose
            is a GT pose, so this re-initialises from GT: counted separately in
            ``OfflineTrackingResult.gt_restarts``; report the count with the errors.
        gt_mask_half_window_us: ``gt`` maps keep GT depth where events of ±this window fall.
        dsi: DSI parameters for ``argmax`` (monocular DSIs are cheaper; default stereo as the paper).
        networks: how ``derdnet`` keyframe maps run the ensemble (members, device, precision).
    """

    map_source: Literal["gt", "argmax", "derdnet"] = "gt"
    pixel_filter: Literal["orig", "denser"] = "orig"
    max_keyframes: int = 2
    radius_m: float = 0.3
    grow_px: int = 1
    tracker: TrackerConfig | None = None
    t0_us: int | None = None
    t1_us: int | None = None
    use_right: bool = False
    relocalize: bool = True
    gt_restart: bool = False
    gt_mask_half_window_us: int = 10_000
    dsi: DsiConfig = field(default_factory=DsiConfig)
    networks: MapNetworks = field(default_factory=MapNetworks)

    def __post_init__(self) -> None:
        if self.map_source not in ("gt", "argmax", "derdnet"):
            raise ConfigError(f"map_source must be 'gt', 'argmax' or 'derdnet', got {self.map_source!r}")


class TrackingCounts:
    """LOST frames and real-time factor of a run result with ``results``, ``tracking_s``, ``duration_s``."""

    @property
    def num_lost(self) -> int:
        return sum(not r.ok for r in self.results)

    @property
    def realtime_factor(self) -> float:
        """Tracking time / sequence time (< 1: faster than the sequence plays)."""
        return self.tracking_s / self.duration_s if self.duration_s > 0 else float("inf")


@dataclass
class OfflineTrackingResult(TrackingCounts):
    """Poses and diagnostics of an offline tracking run.

    Attributes:
        results: every TrackResult in time order.
        errors: ATE/ARE (SE(3) alignment) over the OK poses, None when fewer than 3.
        errors_unaligned: the same without alignment (the tracker starts at the GT pose, so this is
            meaningful too, and robust on short, nearly straight paths where the alignment is not).
        errors_all: without alignment over every frame, LOST ones included (their pose is the
            prediction), so dropping frames cannot flatter the figures.
        tracking_s: wall-clock seconds spent in the tracker; mapping_s: building keyframes.
        duration_s: the tracked span of the sequence [s].
        relocalizations: recoveries by the tracker's relocaliser (no ground truth involved).
        gt_restarts: restarts at a keyframe's GT pose (``OfflineTrackingConfig.gt_restart``).
        relocalize_attempts, relocalize_s: relocalisation attempts (successful or not) and the
            wall-clock seconds they took (part of ``tracking_s``).
    """

    results: list[TrackResult]
    errors: TrajectoryErrors | None
    errors_unaligned: TrajectoryErrors | None
    errors_all: TrajectoryErrors | None
    tracking_s: float
    mapping_s: float
    duration_s: float
    relocalizations: int = 0
    gt_restarts: int = 0
    relocalize_attempts: int = 0
    relocalize_s: float = 0.0

    @property
    def t_us(self) -> np.ndarray:
        return np.array([r.t_us for r in self.results], np.int64)

    @property
    def T_world_cam(self) -> np.ndarray:
        return np.stack([r.T_world_cam for r in self.results]) if self.results else np.empty((0, 4, 4))


def run_offline_tracking(
    sequence: Sequence,
    config: OfflineTrackingConfig | None = None,
    derdnet: SequenceOf[DerdNetCheckpoint] = (),
    progress: bool = False,
    observer: SlamObserver | None = None,
    keyframe_mapper: Callable[[WindowDsi], SemiDenseDepth] | None = None,
) -> OfflineTrackingResult:
    """Track the left camera through the sequence against keyframe maps built on GT poses.

    ``derdnet`` is the ensemble whose depth builds the maps when ``config.map_source == "derdnet"``;
    ``observer`` hears about every keyframe, local map and pose (see :mod:`slam.observer`).
    ``keyframe_mapper`` (``"argmax"`` / ``"derdnet"`` maps only) makes each keyframe's depth from its
    window DSIs instead of :func:`keyframe_depth`, e.g. :class:`slam.reprojection.GtPoseWindows`, which
    evaluates the same DSIs for the reprojection experiment's ground-truth-pose rows on the way.

    The tracker starts at the GT pose and velocity (over the next 10 ms) of the first keyframe, as
    ES-PTAM bootstraps from GT; every keyframe is added to the local map when the tracked time
    reaches it.
    """
    config = config or OfflineTrackingConfig()
    observer = observer or NullObserver()
    observer.on_start(
        sequence.name, dict(sequence.rig.cameras), dict(sequence.rig.T_left_cam), sequence.trajectory
    )
    camera = tracking_camera(sequence)
    tcfg = config.tracker or TrackerConfig.for_resolution(camera.resolution_wh, use_right=config.use_right)
    tcfg = replace(tcfg, relocalize=config.relocalize)
    rig = sequence.rig
    left_table = rig.virtual_undistortion("left")
    right = None
    if config.use_right and rig.is_stereo:
        right = (
            rig.virtual_undistortion("right"),
            np.linalg.inv(rig.T_left_cam["right"]),
        )
    tracker = EdgeTracker(camera, left_table, tcfg, right=right)
    s0, s1 = sequence.time_range_us
    t0 = s0 if config.t0_us is None else max(s0, config.t0_us)
    t1 = s1 if config.t1_us is None else min(s1, config.t1_us)
    builder = None
    if config.map_source == "derdnet" and not derdnet:
        raise ConfigError("map_source='derdnet' needs the DERD-Net ensemble (derdnet=...)")
    if config.map_source == "gt":
        if keyframe_mapper is not None:
            raise ConfigError("a keyframe_mapper makes maps from DSIs; map_source='gt' builds none")
        if sequence.depth_gt is None:
            raise InputError(f"sequence {sequence.name!r} has no ground-truth depth; use map_source='argmax'")
        key_times = sequence.depth_gt.t_us[(sequence.depth_gt.t_us >= t0) & (sequence.depth_gt.t_us < t1)]
    else:
        builder = WindowDsiBuilder(sequence, config.dsi)
        key_times = builder.reference_times(t0, t1)
    if len(key_times) == 0:
        raise InputError(f"no keyframe time inside {t0}..{t1} µs of {sequence.name!r}")
    neighbors = 0 if config.map_source == "gt" else 3
    local_map = LocalMap(
        max_keyframes=config.max_keyframes,
        radius_m=config.radius_m,
        min_neighbors=neighbors,
        grow_px=0 if config.map_source == "gt" else config.grow_px,
    )
    results: list[TrackResult] = []
    tracking_s = mapping_s = 0.0
    gt_restarts = 0
    msg = tracker.reset(*gt_start(sequence, int(key_times[0])))
    if msg:
        raise InputError(f"the first GT pose is unusable: {msg}")
    ends = [*key_times[1:].tolist(), t1]
    keyframes = tqdm(
        list(zip(key_times.tolist(), ends, strict=True)),
        desc="mapping + tracking",
        unit="keyframe",
        disable=not progress,
    )
    volumes = DsiVolumes()  # each keyframe's DSIs are done with before the next one is built
    for index, (t_key, t_end) in enumerate(keyframes):
        start = time.perf_counter()
        fused = None
        if builder is None:
            kf = gt_depth_keyframe(sequence, t_key, config.gt_mask_half_window_us, table=left_table)
        else:
            window = builder.build(t_key, keep_cameras=keyframe_mapper is not None, volumes=volumes)
            fused = window.fused
            if keyframe_mapper is not None:
                depth = keyframe_mapper(window)
            else:
                depth = keyframe_depth(
                    fused, config.map_source, config.pixel_filter, sequence.dataset, derdnet, config.networks
                )
            kf = Keyframe(t_key, depth)
        local_map.add_keyframe(kf)
        tracker.set_map(local_map.points)
        if fused is not None:
            observer.on_keyframe(
                keyframe_view(index, t_key, fused, kf.depth, sequence, config.map_source, "gt")
            )
        observer.on_local_map(t_key, local_map.points, local_map.weights)
        if config.gt_restart and results and not results[-1].ok and results[-1].reason != "too_few_events":
            tracker.reset(kf.T_world_rv, t_key, tracker.velocity)
            gt_restarts += 1
        mapping_s += time.perf_counter() - start
        events = sequence.events["left"].read(t_key, t_end)
        n_before = len(results)
        start = time.perf_counter()
        if config.use_right and right is not None:
            n = tcfg.events_per_frame
            for i in range(0, len(events) - n + 1, n):
                frame = events.slice_count(i, i + n)
                ev_r = sequence.events["right"].read(int(frame.t_us[0]), int(frame.t_us[-1]) + 1)
                results.append(tracker.track(frame, ev_r))
        else:
            results.extend(tracker.feed(events))
        tracking_s += time.perf_counter() - start
        for r in results[n_before:]:
            observer.on_pose(pose_update(r))
    ok = [r for r in results if r.ok]
    errors = errors_unaligned = errors_all = None
    if len(results) >= 3:
        errors_all = tracking_errors(sequence, results, "none")
    if len(ok) >= 3:
        errors = tracking_errors(sequence, ok, "se3")
        errors_unaligned = tracking_errors(sequence, ok, "none")
    duration_s = (t1 - int(key_times[0])) * 1e-6
    return OfflineTrackingResult(
        results, errors, errors_unaligned, errors_all, tracking_s, mapping_s, duration_s,
        relocalizations=tracker.relocalizations, gt_restarts=gt_restarts,
        relocalize_attempts=tracker.relocalize_attempts, relocalize_s=tracker.relocalize_time_s,
    )  # fmt: skip


def reprojection_rms_px(
    points_world: np.ndarray, T_a: np.ndarray, T_b: np.ndarray, camera: PinholeCamera
) -> float:
    """RMS pixel distance of points (N, 3) projected from poses T_world_cam ``T_a`` and ``T_b`` (points in
    front of both and inside the image at ``T_b``)."""
    pa = transform_points(inverse(T_a), points_world)
    pb = transform_points(inverse(T_b), points_world)
    keep = (pa[:, 2] > 0.1) & (pb[:, 2] > 0.1)
    ua, ub = camera.project(pa[keep]), camera.project(pb[keep])
    w, h = camera.resolution_wh
    inside = (ub[:, 0] >= 0) & (ub[:, 0] < w) & (ub[:, 1] >= 0) & (ub[:, 1] < h)
    if not inside.any():
        return float("inf")
    return float(np.sqrt(np.mean(np.sum((ua[inside] - ub[inside]) ** 2, axis=1))))


@dataclass(frozen=True)
class BasinResult:
    """Convergence from perturbed starts on one frame.

    Attributes:
        rotation_deg, translation_m: the size of the initial perturbations.
        rot_err_deg, trans_err_m: (trials,) final errors against the GT pose of the frame.
        rot_dev_deg, trans_dev_m: (trials,) distances to the pose tracked from the unperturbed GT
            start (the tracker's own minimum; its error against GT is ``reference_err_deg_m``).
        ok: (trials,) the tracker reported OK.
        reprojection_px: (trials,) RMS distance [px] of the map points projected with the final and
            the GT pose.
        success: (trials,) OK and ``reprojection_px <= max_err_px``.
    """

    rotation_deg: float
    translation_m: float
    rot_err_deg: np.ndarray
    trans_err_m: np.ndarray
    rot_dev_deg: np.ndarray
    trans_dev_m: np.ndarray
    reference_err_deg_m: tuple[float, float]
    reprojection_px: np.ndarray
    ok: np.ndarray
    success: np.ndarray

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.success))


def convergence_basin(
    sequence: Sequence,
    t_key_us: int,
    rotation_deg: float,
    translation_m: float,
    *,
    trials: int = 20,
    seed: int = 0,
    tracker: TrackerConfig | None = None,
    frame_offset_us: int = 0,
    max_err_px: float = 1.0,
) -> BasinResult:
    """Track one frame from GT poses perturbed by ``rotation_deg`` about random axes and
    ``translation_m`` in random directions, against the GT-depth keyframe at ``t_key_us``.

    The frame is the ``events_per_frame`` left events starting ``frame_offset_us`` after the keyframe;
    its GT pose is the one at the frame's median event time. The template is rendered at the
    perturbed pose (as after a bad prediction), so this measures the whole tracker's basin. A trial
    succeeds when the tracker says OK and the map points, projected with the final and with the GT
    pose, lie at most ``max_err_px`` apart (RMS over the map, pixels of the tracking camera): pixel-level
    alignment, whatever the resolution (forward translation moves the image least, so a metric
    threshold would mostly measure its weak observability).
    """
    camera = tracking_camera(sequence)
    cfg = tracker or TrackerConfig.for_resolution(camera.resolution_wh)
    # The perturbation is the whole correction here, so the divergence check (a large correction
    # from the prediction) is off: this measures convergence itself.
    cfg = replace(cfg, max_jump_deg=360.0, max_jump_rel=1e9)
    table = sequence.rig.virtual_undistortion("left")
    kf = gt_depth_keyframe(sequence, t_key_us, table=table)
    local_map = LocalMap(max_keyframes=1, min_neighbors=0)
    local_map.add_keyframe(kf)
    t_start = kf.t_us + frame_offset_us
    events = sequence.events["left"].read(t_start, sequence.time_range_us[1] + 1)
    frame = events.slice_count(0, cfg.events_per_frame)
    t_mid = int(np.median(frame.t_us))
    T_gt = sequence.trajectory.interpolate(np.array([t_mid]))[0]

    def track_from(T_start: np.ndarray) -> TrackResult:
        tr = EdgeTracker(camera, table, cfg)
        tr.set_map(local_map.points)
        tr.reset(T_start, t_mid)
        return tr.track(frame)

    T_ref = track_from(T_gt).T_world_cam
    ref_err = pose_error(T_ref, T_gt)
    rng = np.random.default_rng(seed)
    out, finals = [], []
    for _ in range(trials):
        axis, direction = rng.normal(size=3), rng.normal(size=3)
        rho = direction / np.linalg.norm(direction) * translation_m
        phi = axis / np.linalg.norm(axis) * np.deg2rad(rotation_deg)
        res = track_from(T_gt @ exp_se3(np.concatenate([rho, phi])))
        out.append((*pose_error(res.T_world_cam, T_gt), *pose_error(res.T_world_cam, T_ref), res.ok))
        finals.append(res.T_world_cam)
    rot, trans, rot_dev, trans_dev, ok = (np.array(c) for c in zip(*out, strict=True))
    ok = ok.astype(bool)
    reproj = np.array([reprojection_rms_px(local_map.points, T, T_gt, camera) for T in finals])
    success = ok & (reproj <= max_err_px)
    return BasinResult(
        rotation_deg, translation_m, rot, trans, rot_dev, trans_dev,
        ref_err, reproj, ok, success,
    )  # fmt: skip
