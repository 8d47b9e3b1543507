"""Streaming edge-alignment tracker (EVO / ES-PTAM-style, with the fixes of tracking.md §8).

Usage::

    tracker = EdgeTracker(camera, undistortion, TrackerConfig())
    tracker.set_map(points_world)                  # (N, 3) world points, e.g. LocalMap.points
    tracker.reset(T_world_cam, t_us)               # the first pose
    for result in tracker.feed(events):            # any chunks of left events
        result.t_us, result.T_world_cam, result.status, result.cost, result.iterations, ...

State: a reference view ``T_world_ref`` (the template is the map rendered there) and the last
estimate. Each frame of ``events_per_frame`` events gives one pose, stamped at the frame's median
event time (the event image is a blur over the frame; its median time is where a blurred edge sits
on average, whereas ES-PTAM stamps the end of the window). The prediction is constant velocity.
The reference is re-rendered at the latest good pose every ``events_per_reference`` events, when
too few keypoints stay in view, or when the map changed while the track is LOST. A map update on a
healthy track waits for the next of those refreshes, as in ES-PTAM (``rerender_on_map_update``).

Nothing raises on bad data: no map in view, too few events, a degenerate scene, a non-finite or
non-rigid pose all give a ``TrackResult`` with ``status = LOST``, a ``reason`` code and a message;
the reported pose is then the (finite) prediction.

Recovery (``relocalize``, off by default): after ``relocalize_after`` consecutive LOST frames (frames
with too few events do not count), the tracker searches pose hypotheses around its prediction on the
current frame against the current map (:mod:`tracking.relocalize`) and continues from the best one
if it passes the health checks; that frame's result is OK with ``relocalized`` set, and
``EdgeTracker.relocalizations`` counts the recoveries.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field, replace

import numpy as np

from core.errors import ConfigError, InputError
from events.event_array import EventArray
from geometry.camera import PinholeCamera, UndistortionTable
from geometry.se3 import check_rigid, inverse, log_se3
from geometry.so3 import project_to_so3
from tracking.align import AlignConfig, AlignResult, Stage, View, align, exp_se3_fast, stage_cost
from tracking.event_image import blur_normalised, event_votes, undistort_events
from tracking.relocalize import RelocalizerConfig, distinct_best, pose_distance, pose_hypotheses, rival
from tracking.template import Template, build_template, points_in_reference, render_occupancy


class TrackStatus(enum.Enum):
    OK = "ok"
    LOST = "lost"


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker parameters (defaults sized like ES-PTAM's DSEC launch files, per pixel count).

    Attributes:
        events_per_frame: N events per event image (ES-PTAM DSEC: 50k at 640x480).
        events_per_reference: re-render the template after this many events (0: every frame).
        min_visible_fraction: re-render when fewer template keypoints project into the image.
        rerender_on_map_update: re-render at the first frame after every map update. Off by default:
            while the track is OK a new map is used from the next refresh (ES-PTAM's tracker does the
            same), a LOST track takes it at once. Offline on the synthetic street (a keyframe per
            0.1 s, a refresh per 4 frames) that renders 101 templates instead of 133 and tracks 12 %
            faster; the ATE is 0.70 instead of 0.78 cm on ground-truth maps, 1.18 instead of 1.06 cm
            on DERD-Net maps (F_orig: sparser, so a map that is 2-3 frames newer helps more).
        reference_margin: the reference camera is the tracking camera widened by this fraction of
            its size on each side (a wider FOV keeps map points just outside the image; EVO: 80° FOV).
        reference_scale: focal length of the reference camera relative to the tracking camera. Not 1:
            with equal cameras every keypoint samples the event image exactly at a pixel centre when the
            pose equals the reference, where bilinear interpolation does not smooth; that lowers the
            cost there and biases the estimate towards the reference pose (EVO's 80° virtual camera
            avoids it by accident).
        max_keypoints: keypoints of the finest stage (a fixed-seed random subset). A stage at pyramid
            level l keeps a 4^-l share (its event image has 4^l times fewer pixels), and every stage
            before the finest at most a 4^-1 share even at full resolution (it only has to bring the
            pose into the finest stage's basin); at least 5000 (max_keypoints if fewer). At 640x480
            the σ = 1.5 px stage keeps 5000 instead of 20000: offline on the synthetic street that
            is ~30 % fewer keypoint evaluations per frame for an ATE 1.6 % (DERD-Net maps) to 4 %
            (ground-truth maps) higher.
        min_template: keypoint threshold on M.
        align: the alignment (stages, robust loss, LM).
        constant_velocity: predict with the last velocity (else zero velocity, as EVO).
        velocity_window: the velocity is the mean over this many past frames.
        predict_rotation: extrapolate the rotation too (False: translation only).
        prior_sigma_m, prior_sigma_deg: standard deviations of an optional motion-prior term around the
            constant-velocity prediction in the cost (None: off, the default; the prediction still
            initialises every frame). With 0.03 m / 0.5° it did not help on the synthetic street.
        prior_noise: the residual variance that scales the prior into cost units (Λ = noise / σ²).
        min_events: fewer events in a frame -> LOST (too_few_events).
        min_keypoints: fewer template keypoints -> LOST (no_map_points).
        min_inlier_ratio: fewer inliers / residuals -> LOST (low_inliers).
        min_overlap: Σ M·E / Σ M² of the finest stage below this -> LOST (low_overlap): the events no
            longer explain the template (drift, or the map fell out of view).
        min_correlation: correlation of M and E at the keypoints below this -> LOST (low_correlation).
        max_cost_ratio: final cost / cost of an empty event image above this -> LOST (no_alignment).
        max_condition: condition number of the depth-scaled GN matrix above this -> LOST (degenerate).
        max_jump_rel, max_jump_deg: a correction from the prediction larger than this (translation
            relative to the median depth, rotation per frame) -> LOST (diverged). Raise the 2° for
            cameras whose rotation rate changes fast.
        use_right: also stack residuals from the right camera when its events are given.
        refine_passes: re-render the template at the estimate and re-align the finest stage this often
            (0: off; no measurable gain on the synthetic street, and each pass costs a render).
        relocalize: search for the pose again after ``relocalize_after`` consecutive LOST frames
            (reasons other than too_few_events), see :mod:`tracking.relocalize`; off by default.
        relocalize_after: consecutive LOST frames, the current one included, before the first attempt;
            from then on, relocaliser or not, a pose is only OK when its correlation and overlap also
            reach ``relocalizer.quality_fraction`` of the recent good frames' (else LOST, weak_recovery).
        relocalizer: the hypothesis search.
    """

    events_per_frame: int = 50_000
    events_per_reference: int = 200_000
    min_visible_fraction: float = 0.6
    rerender_on_map_update: bool = False
    reference_margin: float = 0.1
    reference_scale: float = 0.8
    max_keypoints: int = 20_000
    min_template: float = 0.01
    align: AlignConfig = field(default_factory=AlignConfig)
    constant_velocity: bool = True
    velocity_window: int = 4
    predict_rotation: bool = True
    prior_sigma_m: float | None = None
    prior_sigma_deg: float | None = None
    prior_noise: float = 0.5
    min_events: int = 500
    min_keypoints: int = 200
    min_inlier_ratio: float = 0.15
    min_overlap: float = 0.3
    min_correlation: float = 0.2
    max_cost_ratio: float = 0.95
    max_condition: float = 1e7
    max_jump_rel: float = 0.1
    max_jump_deg: float = 2.0
    use_right: bool = False
    refine_passes: int = 0
    relocalize: bool = False
    relocalize_after: int = 2
    relocalizer: RelocalizerConfig = field(default_factory=RelocalizerConfig)

    def __post_init__(self) -> None:
        if self.events_per_frame < 1 or self.min_events < 1:
            raise ConfigError("events_per_frame and min_events must be >= 1")
        if self.relocalize_after < 1:
            raise ConfigError(f"relocalize_after must be >= 1, got {self.relocalize_after}")
        if self.events_per_reference < 0 or self.reference_margin < 0:
            raise ConfigError("events_per_reference and reference_margin must be >= 0")

    @classmethod
    def for_resolution(cls, resolution_wh: tuple[int, int], **overrides) -> TrackerConfig:
        """Defaults scaled by pixel count from the 640x480 ones (events and keypoints per frame)."""
        s = resolution_wh[0] * resolution_wh[1] / (640 * 480)
        base = {
            "events_per_frame": max(1000, round(50_000 * s)),
            "events_per_reference": max(4000, round(200_000 * s)),
            "max_keypoints": max(2000, round(20_000 * s)),
            "min_keypoints": max(50, round(200 * s)),
            "min_events": max(100, round(5000 * s)),
        }
        return cls(**{**base, **overrides})


@dataclass(frozen=True)
class TrackResult:
    """One pose update.

    Attributes:
        t_us: stamp (the frame's median event time) [µs].
        T_world_cam: (4, 4) pose of the tracked camera (always finite; the prediction when LOST).
        status: OK or LOST; ``reason`` a code ("" when OK: no_map_points, too_few_events, degenerate,
            low_inliers, low_correlation, low_overlap, no_alignment, diverged, weak_recovery,
            not_initialized, numerical) and ``message``.
        cost, initial_cost, empty_cost: mean robust costs (see tracking.align.AlignResult).
        iterations: LM iterations of all stages.
        num_events, num_keypoints, inliers: counts; ``inlier_ratio`` = inliers / residuals.
        overlap, correlation: agreement of template and events (see tracking.align.AlignResult).
        condition: condition number of the depth-scaled GN matrix.
        reference_refreshed: the template was re-rendered for this frame.
        T_world_pred: (4, 4) the constant-velocity prediction the frame started from.
        time_s: wall-clock seconds spent on the frame (a relocalisation attempt included).
        relocalized: the pose was recovered by the relocaliser on this frame (status OK; ``message``
            says after how many LOST frames and at which cost).
        relocalize_attempted: the relocaliser ran on this frame (when it failed, the status stays LOST
            with the frame's own reason and ``message`` adds why no hypothesis was accepted).
    """

    t_us: int
    T_world_cam: np.ndarray
    status: TrackStatus
    reason: str = ""
    message: str = ""
    cost: float = float("nan")
    initial_cost: float = float("nan")
    empty_cost: float = float("nan")
    iterations: int = 0
    num_events: int = 0
    num_keypoints: int = 0
    inliers: int = 0
    inlier_ratio: float = 0.0
    overlap: float = 0.0
    correlation: float = 0.0
    condition: float = float("inf")
    reference_refreshed: bool = False
    time_s: float = 0.0
    T_world_pred: np.ndarray | None = None
    relocalized: bool = False
    relocalize_attempted: bool = False

    @property
    def ok(self) -> bool:
        return self.status is TrackStatus.OK


def level_camera(camera: PinholeCamera, level: int) -> PinholeCamera:
    """The pinhole of pyramid level ``level`` (2x2 pooling: c_l = (c + 0.5) / 2^l - 0.5)."""
    if level == 0:
        return camera
    s = 1 << level
    w, h = -(-camera.width // s), -(-camera.height // s)
    return PinholeCamera(
        camera.fx / s, camera.fy / s, (camera.cx + 0.5) / s - 0.5, (camera.cy + 0.5) / s - 0.5, (w, h)
    )


def reference_camera(camera: PinholeCamera, margin: float, scale: float = 1.0) -> PinholeCamera:
    """The reference view's pinhole: ``camera``'s field of view widened by ``margin`` x size on each
    side, sampled with focal lengths ``scale`` x ``camera``'s."""
    mx, my = margin * camera.width, margin * camera.height
    w, h = round(scale * (camera.width + 2 * mx)), round(scale * (camera.height + 2 * my))
    return PinholeCamera(
        camera.fx * scale, camera.fy * scale, scale * (camera.cx + mx), scale * (camera.cy + my), (w, h)
    )


def scaled_condition(H: np.ndarray, median_depth_m: float) -> float:
    """Condition number of H after scaling translations by the median depth (unit-free, ξ' = (ρ/Z, φ))."""
    S = np.diag([median_depth_m] * 3 + [1.0] * 3)
    ev = np.linalg.eigvalsh(S @ H @ S)
    if not np.all(np.isfinite(ev)) or ev[-1] <= 0:
        return float("inf")
    return float(ev[-1] / max(ev[0], ev[-1] * 1e-300))


@dataclass
class Reference:
    """The current reference view: pose, templates per stage, diagnostics."""

    T_world_ref: np.ndarray
    templates: list[Template]
    median_depth_m: float
    condition: float
    events_since: int = 0


class EdgeTracker:
    """Streaming tracker of one (left) event camera against a world point map.

    Args:
        camera: the undistorted pinhole the events are undistorted into (the rig's ``P``).
        undistortion: raw sensor pixel -> ``camera`` pixel lookup table of the tracked camera.
        config: parameters.
        right: optional ``(undistortion_right, T_right_left)`` for stereo residuals (``use_right``).
    """

    def __init__(
        self,
        camera: PinholeCamera,
        undistortion: UndistortionTable,
        config: TrackerConfig | None = None,
        right: tuple[UndistortionTable, np.ndarray] | None = None,
    ):
        self.camera = camera
        self.undistortion = undistortion
        self.config = config or TrackerConfig()
        self.right = right
        self.ref_camera = reference_camera(camera, self.config.reference_margin, self.config.reference_scale)
        self.relocalize_camera = reference_camera(
            camera,
            max(self.config.reference_margin, self.config.relocalizer.margin),
            self.config.reference_scale,
        )
        self._points_world = np.empty((0, 3))
        self._map_version = 0
        self._ref_map_version = -1
        self._reference: Reference | None = None
        self._T_world_cam: np.ndarray | None = None
        self._t_us: int | None = None
        self._velocity = np.zeros(6)  # body twist per second of T_world_cam
        self._history: list[tuple[int, np.ndarray]] = []
        self._buffer: list[EventArray] = []
        self._buffered = 0
        self._lost_streak = 0
        self._relocalizations = 0
        self._relocalize_attempts = 0
        self._relocalize_time_s = 0.0
        self._quality: list[tuple[float, float]] = []  # (correlation, overlap) of recent OK frames

    # --- state -------------------------------------------------------------------------------------
    @property
    def initialized(self) -> bool:
        return self._T_world_cam is not None

    @property
    def pose(self) -> np.ndarray | None:
        """The last estimate T_world_cam (4, 4), or None before reset."""
        return None if self._T_world_cam is None else self._T_world_cam.copy()

    @property
    def reference(self) -> Reference | None:
        return self._reference

    @property
    def relocalizations(self) -> int:
        """Recoveries by the relocaliser since construction (resets do not clear it)."""
        return self._relocalizations

    @property
    def relocalize_attempts(self) -> int:
        """Relocalisation attempts since construction, successful or not."""
        return self._relocalize_attempts

    @property
    def relocalize_time_s(self) -> float:
        """Wall-clock seconds spent in relocalisation attempts since construction."""
        return self._relocalize_time_s

    @property
    def lost_streak(self) -> int:
        """Consecutive LOST frames so far (frames with too few events neither count nor break it)."""
        return self._lost_streak

    def set_map(self, points_world: np.ndarray) -> None:
        """Replace the map by points (N, 3) [m, world]; non-finite points are dropped.

        The template is rendered from it at the next reference refresh (at the next frame when the
        track is LOST or ``rerender_on_map_update`` is set).
        """
        p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        self._points_world = p[np.all(np.isfinite(p), axis=1)]
        self._map_version += 1

    @property
    def velocity(self) -> np.ndarray:
        """(6,) current velocity estimate: body twist (rho, phi) per second of T_world_cam."""
        return self._velocity.copy()

    def reset(self, T_world_cam: np.ndarray, t_us: int, velocity: np.ndarray | None = None) -> str:
        """Start (or restart) from pose ``T_world_cam`` at ``t_us`` with ``velocity`` (6,) [body twist per
        second; default zero].

        Returns:
            "" on success, else why the pose was refused (NaN, non-rigid); the tracker then stays
            uninitialised and frames report LOST / not_initialized.
        """
        try:
            T = check_rigid(np.asarray(T_world_cam, dtype=np.float64), "initial pose T_world_cam", atol=1e-5)
            if T.shape != (4, 4):
                raise InputError(f"initial pose must be one (4, 4) matrix, got {T.shape}")
        except (InputError, ValueError) as exc:
            self._T_world_cam = None
            return str(exc)
        v = np.zeros(6) if velocity is None else np.asarray(velocity, dtype=np.float64).reshape(6)
        if not np.all(np.isfinite(v)):
            self._T_world_cam = None
            return f"initial velocity must be finite, got {v.tolist()}"
        T = _renormalised(T)  # check_rigid tolerates 1e-5; the composition chain must not
        self._T_world_cam = T.copy()
        self._t_us = int(t_us)
        self._velocity = v.copy()
        # the velocity window starts with a virtual past pose consistent with the given velocity
        self._history = [(self._t_us - 10_000, T @ exp_se3_fast(-0.01 * v)), (self._t_us, T.copy())]
        self._reference = None
        self._buffer, self._buffered = [], 0
        self._lost_streak = 0
        return ""

    # --- streaming ---------------------------------------------------------------------------------
    def feed(self, events: EventArray) -> list[TrackResult]:
        """Buffer left events and track every complete frame of ``events_per_frame`` events."""
        n = self.config.events_per_frame
        out = []
        if len(events):
            self._buffer.append(events)
            self._buffered += len(events)
        while self._buffered >= n:
            merged = EventArray.concatenate(self._buffer)
            out.append(self.track(merged.slice_count(0, n)))
            rest = merged.slice_count(n, len(merged))
            self._buffer, self._buffered = ([rest] if len(rest) else []), len(rest)
        return out

    def track(self, events: EventArray, events_right: EventArray | None = None) -> TrackResult:
        """Track one frame of left events (and, with ``use_right``, the right events of the same span).

        With ``relocalize``, a LOST frame that completes ``relocalize_after`` consecutive LOST frames
        (or every ``relocalizer.interval``-th one after) is searched again by the relocaliser.
        """
        start = time.perf_counter()
        result, xy = self._track_frame(events, events_right, start)
        if result.ok:
            self._lost_streak = 0
            self._record_quality(result)
            return result
        if result.reason in ("too_few_events", "not_initialized"):
            return result
        self._lost_streak += 1
        cfg = self.config
        extra = self._lost_streak - cfg.relocalize_after
        if not cfg.relocalize or extra < 0 or extra % cfg.relocalizer.interval:
            return result
        result = self._relocalize(result, events, events_right, xy, start)
        if result.ok:
            self._record_quality(result)
        return result

    def _record_quality(self, result: TrackResult) -> None:
        """Keep the correlation and overlap of the last good frames (the relocaliser's yardstick)."""
        self._quality.append((result.correlation, result.overlap))
        del self._quality[: max(0, len(self._quality) - self.config.relocalizer.quality_window)]

    def _track_frame(
        self, events: EventArray, events_right: EventArray | None, start: float
    ) -> tuple[TrackResult, tuple[np.ndarray, np.ndarray | None] | None]:
        """One frame from the prediction; also the undistorted events when they were computed."""
        cfg = self.config
        n_ev = len(events)
        t_us = int(np.median(events.t_us)) if n_ev else (self._t_us or 0)
        if self._T_world_cam is None:
            return TrackResult(
                t_us, np.eye(4), TrackStatus.LOST, "not_initialized",
                "the tracker has no valid pose yet; call reset(T_world_cam, t_us) with a rigid pose",
                num_events=n_ev,
            ), None  # fmt: skip
        T_pred = self._predict(t_us)

        def lost(reason: str, message: str, **kw) -> TrackResult:
            self._t_us = t_us
            self._T_world_cam = T_pred
            return TrackResult(
                t_us, T_pred.copy(), TrackStatus.LOST, reason, message, num_events=n_ev,
                time_s=time.perf_counter() - start, T_world_pred=T_pred.copy(), **kw,
            )  # fmt: skip

        if n_ev < cfg.min_events:
            return lost(
                "too_few_events", f"{n_ev} events in the frame, fewer than min_events={cfg.min_events}"
            ), None
        refreshed = self._maybe_refresh(T_pred)
        ref = self._reference
        if ref is None or ref.templates[-1].num_keypoints < cfg.min_keypoints:
            k = 0 if ref is None else ref.templates[-1].num_keypoints
            return lost(
                "no_map_points",
                f"no map in view: {k} template keypoints (map has {len(self._points_world)} points), fewer "
                f"than min_keypoints={cfg.min_keypoints}",
                num_keypoints=k,
            ), None
        if ref.condition > cfg.max_condition:
            self._reference = None  # retry with a fresh reference next frame
            return lost(
                "degenerate",
                f"degenerate scene: the map constrains the pose badly (condition {ref.condition:.3g} > "
                f"{cfg.max_condition:g}), e.g. one plane seen head-on or parallel edges only",
                num_keypoints=ref.templates[-1].num_keypoints,
                condition=ref.condition,
            ), None
        xy = self._undistort(events, events_right)
        views = self._views(*xy, cfg.align.stages)
        T_cr_pred = inverse(T_pred) @ ref.T_world_ref
        prior = None
        if cfg.prior_sigma_m is not None and cfg.prior_sigma_deg is not None:
            lam_t = cfg.prior_noise / cfg.prior_sigma_m**2
            lam_r = cfg.prior_noise / np.deg2rad(cfg.prior_sigma_deg) ** 2
            prior_lambda = np.diag([lam_t] * 3 + [lam_r] * 3)
            prior = (T_cr_pred, prior_lambda)
        res = align(ref.templates, views, T_cr_pred, cfg.align, ref.median_depth_m, prior)
        last = replace(cfg.align, stages=cfg.align.stages[-1:])
        for _ in range(cfg.refine_passes):
            # Optional (off by default): re-render at the estimate and re-align the finest stage, so the
            # template is linearised where it is used. It gained nothing measurable on the synthetic
            # street once reference_scale removed the pull towards the reference pose.
            if not res.finite:
                break
            T_est = ref.T_world_ref @ inverse(res.T_cr)
            ref = self._render(T_est)
            self._reference, self._ref_map_version = ref, self._map_version
            T_cr_pred = inverse(T_pred) @ T_est
            prior = None if prior is None else (T_cr_pred, prior[1])
            res = align(ref.templates[-1:], views[-1:], np.eye(4), last, ref.median_depth_m, prior)
        ref.events_since += n_ev
        diag = _diagnostics(res, ref, refreshed)
        problem = self._health(res, T_cr_pred, ref)
        if problem is None and self._lost_streak >= cfg.relocalize_after:
            # Coasting on the prediction for this long, a plain alignment can settle on a wrong pose
            # that passes the per-frame checks (4.7 m off at correlation 0.21 after a whip pan): back
            # from a loss, it has to be about as convincing as the frames before it.
            min_corr, min_overlap = self._recovery_bar(floors=False)
            if res.correlation < min_corr or res.overlap < min_overlap:
                problem = (
                    "weak_recovery",
                    f"after {self._lost_streak} lost frames the alignment is weaker than a recovery needs: "
                    f"correlation {res.correlation:.2f} (needs {min_corr:.2f}), overlap {res.overlap:.2f} "
                    f"(needs {min_overlap:.2f})",
                )
        if problem is not None:
            self._reference = None  # re-render at the prediction next time
            return lost(*problem, **diag), xy
        T_new = _renormalised(ref.T_world_ref @ inverse(res.T_cr))
        self._update_velocity(T_new, t_us)
        self._T_world_cam, self._t_us = T_new, t_us
        return TrackResult(
            t_us, T_new.copy(), TrackStatus.OK, num_events=n_ev, time_s=time.perf_counter() - start,
            T_world_pred=T_pred.copy(), **diag,
        ), xy  # fmt: skip

    # --- relocalisation ----------------------------------------------------------------------------
    def _relocalize(
        self,
        lost: TrackResult,
        events: EventArray,
        events_right: EventArray | None,
        xy: tuple[np.ndarray, np.ndarray | None] | None,
        start: float,
    ) -> TrackResult:
        """Search the hypotheses around the frame's prediction (and the last good pose); the recovered
        result, or ``lost`` with the reason of the failure added to its message."""
        cfg, rc = self.config, self.config.relocalizer
        t_attempt = time.perf_counter()
        self._relocalize_attempts += 1
        T_pred = lost.T_world_pred
        streak = self._lost_streak

        def failed(why: str) -> TrackResult:
            self._relocalize_time_s += time.perf_counter() - t_attempt
            return replace(
                lost,
                message=f"{lost.message}; relocalisation failed ({streak} lost frames in a row): {why}",
                relocalize_attempted=True,
                time_s=time.perf_counter() - start,
            )

        stages = (*rc.screen_stages, *cfg.align.stages)
        n_screen = len(rc.screen_stages)
        caps = (
            *(min(cfg.max_keypoints, rc.screen_keypoints) for _ in rc.screen_stages),
            *self._stage_keypoints(cfg.align.stages),
        )
        T_good = self._history[-1][1]
        centres = [("prediction", T_pred, rc.max_hypotheses)]
        # Hypotheses are ranked by their costs: they converge fully (no early stop on a small rejected
        # step, which left enough cost noise to pick the wrong one after a whip pan).
        fine = replace(cfg.align, rejected_step_tol_rad=0.0, rejected_step_tol_rel=0.0)
        screen = replace(fine, stages=rc.screen_stages)
        views = None
        refs: list[Reference] = []
        # screened starts: (pose T_world_cam, cost, reference index, alignment, T_cr of the centre)
        screened: list[tuple[np.ndarray, float, int, AlignResult, np.ndarray]] = []
        skipped = []
        pred_ref: Reference | None = None
        for name, T_centre, count in centres:
            ref = self._render(T_centre, stages, self.relocalize_camera, caps)
            kp = ref.templates[-1].num_keypoints
            if name == "prediction" and rc.last_good_hypotheses:
                # the last good pose becomes a second centre (visited by this loop) when it is distinct
                dt_good, dr_good = pose_distance(T_pred, T_good)
                if kp == 0 or dr_good >= rc.distinct_deg or dt_good >= rc.distinct_rel * ref.median_depth_m:
                    centres.append(("last good pose", T_good, rc.last_good_hypotheses))
            if kp < cfg.min_keypoints or ref.condition > cfg.max_condition:
                skipped.append(f"{kp} map keypoints around the {name} (condition {ref.condition:.3g})")
                continue
            if name == "prediction":
                pred_ref = ref
            if views is None:
                views = self._views(
                    *(xy if xy is not None else self._undistort(events, events_right)), stages
                )
            refs.append(ref)
            z = ref.median_depth_m
            T_cr_centre = inverse(T_centre) @ ref.T_world_ref
            for D in pose_hypotheses(rc, z)[:count]:
                res = align(ref.templates[:n_screen], views[:n_screen], inverse(D) @ T_cr_centre, screen, z)
                if res.finite and np.isfinite(res.cost):
                    T = ref.T_world_ref @ inverse(res.T_cr)
                    screened.append((T, res.cost, len(refs) - 1, res, T_cr_centre))
        if not screened:
            return failed("; ".join(skipped) or "no hypothesis gave a finite alignment")
        z = refs[0].median_depth_m
        picks = distinct_best([c[0] for c in screened], [c[1] for c in screened], rc.refine, z, rc)
        healthy: list[tuple[AlignResult, Reference]] = []
        problems = set()
        for i in picks:
            _, _, k, coarse, T_cr_centre = screened[i]
            ref = refs[k]
            res = align(ref.templates[n_screen:], views[n_screen:], coarse.T_cr, fine, ref.median_depth_m)
            problem = self._health(res, T_cr_centre, ref, (rc.max_offset_rel, rc.max_offset_deg))
            if problem is None:
                healthy.append((res, ref))
            else:
                problems.add(problem[0])
        if not healthy:
            return failed(
                f"none of {len(picks)} refined hypotheses passed the checks ({', '.join(sorted(problems))})"
            )
        healthy.sort(key=lambda c: c[0].cost)
        poses = [_renormalised(ref.T_world_ref @ inverse(res.T_cr)) for res, ref in healthy]
        best, ref = healthy[0]
        # the prediction's own cost; where it sees (almost) no map, nothing there explains the map
        pred_cost, inside = best.empty_cost, 0
        if pred_ref is not None:
            T_cr_pred = inverse(T_pred) @ pred_ref.T_world_ref
            cost, inside = stage_cost(pred_ref.templates[-1], views[-1], T_cr_pred, cfg.align)
            if inside >= cfg.min_keypoints:
                pred_cost = cost
        if not best.cost < rc.max_cost_ratio * pred_cost:
            return failed(
                f"best cost {best.cost:.4f} not below {rc.max_cost_ratio} x the prediction's {pred_cost:.4f}"
            )
        other = rival(poses, [c[0].cost for c in healthy], 0, z, rc)
        if other is not None:
            return failed(
                f"ambiguous: distinct poses with costs {best.cost:.4f} and {healthy[other][0].cost:.4f}"
            )
        min_corr, min_overlap = self._recovery_bar()
        if best.correlation < min_corr or best.overlap < min_overlap:
            return failed(
                f"best candidate too weak for a recovery: correlation {best.correlation:.2f} (needs "
                f"{min_corr:.2f}), overlap {best.overlap:.2f} (needs {min_overlap:.2f})"
            )
        T_new = poses[0]
        dt, dr = pose_distance(T_pred, T_new)
        held = dt <= cfg.max_jump_rel * ref.median_depth_m and dr <= cfg.max_jump_deg
        keep = rc.velocity == "keep" or (rc.velocity == "auto" and held)
        v = self._velocity if keep else np.zeros(6)
        t_us = lost.t_us
        self._velocity = v.copy()
        self._history = [(t_us - 10_000, T_new @ exp_se3_fast(-0.01 * v)), (t_us, T_new.copy())]
        self._T_world_cam, self._t_us = T_new, t_us
        self._reference = None  # the tracker's own reference is rendered at the recovered pose next
        self._lost_streak = 0
        self._relocalizations += 1
        self._relocalize_time_s += time.perf_counter() - t_attempt
        return TrackResult(
            t_us, T_new.copy(), TrackStatus.OK,
            message=(
                f"relocalised on lost frame {streak} in a row, {dr:.2f}° / {dt:.3f} m from the prediction "
                f"(cost {best.cost:.4f}, {pred_cost:.4f} at the prediction; velocity "
                f"{'kept' if keep else 'reset to zero'})"
            ),
            num_events=lost.num_events, time_s=time.perf_counter() - start, T_world_pred=T_pred.copy(),
            relocalized=True, relocalize_attempted=True, **_diagnostics(best, ref, True),
        )  # fmt: skip

    def _recovery_bar(self, floors: bool = True) -> tuple[float, float]:
        """(correlation, overlap) a pose found after a loss must reach: ``quality_fraction`` of the recent
        good frames' median and, with ``floors`` (the relocaliser, which keeps the best of many
        hypotheses), its absolute ``min_correlation`` / ``min_overlap``."""
        rc = self.config.relocalizer
        min_corr, min_overlap = (rc.min_correlation, rc.min_overlap) if floors else (0.0, 0.0)
        if self._quality:
            recent = np.median(np.array(self._quality), axis=0)
            min_corr = max(min_corr, rc.quality_fraction * recent[0])
            min_overlap = max(min_overlap, rc.quality_fraction * recent[1])
        return min_corr, min_overlap

    # --- internals ---------------------------------------------------------------------------------
    def _predict(self, t_us: int) -> np.ndarray:
        T = self._T_world_cam
        if not self.config.constant_velocity or self._t_us is None:
            return _renormalised(T)
        dt = (t_us - self._t_us) * 1e-6
        v = self._velocity.copy()
        if not self.config.predict_rotation:
            v[3:] = 0.0
        return _renormalised(T @ exp_se3_fast(v * dt))

    def _update_velocity(self, T_new: np.ndarray, t_us: int) -> None:
        # Velocity over the last few good poses: a single frame's pose noise (forward motion is weakly
        # observable) divided by one frame's dt would feed large velocity errors back into the prior.
        self._history.append((t_us, T_new.copy()))
        del self._history[: max(0, len(self._history) - self.config.velocity_window - 1)]
        t_old, T_old = self._history[0]
        dt = (t_us - t_old) * 1e-6
        self._velocity = log_se3(inverse(T_old) @ T_new) / dt if dt > 0 else np.zeros(6)

    def _maybe_refresh(self, T_pred: np.ndarray) -> bool:
        cfg = self.config
        ref = self._reference
        need = (
            ref is None
            or (
                self._ref_map_version != self._map_version
                and (cfg.rerender_on_map_update or self._lost_streak > 0)
            )
            or (cfg.events_per_reference == 0)
            or ref.events_since >= cfg.events_per_reference
        )
        if not need:
            tpl = ref.templates[-1]
            T_cr = inverse(T_pred) @ ref.T_world_ref
            p = tpl.points @ T_cr[:3, :3].T + T_cr[:3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = self.camera.fx * p[:, 0] / p[:, 2] + self.camera.cx
                v = self.camera.fy * p[:, 1] / p[:, 2] + self.camera.cy
            vis = (
                (p[:, 2] > 0)
                & (u >= 0)
                & (u <= self.camera.width - 1)
                & (v >= 0)
                & (v <= self.camera.height - 1)
            )
            need = np.mean(vis) < cfg.min_visible_fraction if len(vis) else True
        if need:
            self._reference = self._render(T_pred)
            self._ref_map_version = self._map_version
        return bool(need)

    def _stage_keypoints(self, stages: tuple[Stage, ...]) -> tuple[int, ...]:
        """Keypoints per alignment stage: the share of ``config.max_keypoints`` of the stage's pyramid
        level, at most that of level 1 before the finest stage, at least 5000 (see TrackerConfig)."""
        total, finest = self.config.max_keypoints, len(stages) - 1
        return tuple(
            max(total >> (2 * max(st.level, int(i < finest))), min(total, 5000))
            for i, st in enumerate(stages)
        )

    def _render(
        self,
        T_world_ref: np.ndarray,
        stages: tuple[Stage, ...] | None = None,
        camera: PinholeCamera | None = None,
        max_keypoints: tuple[int, ...] | None = None,
    ) -> Reference:
        """The map rendered at ``T_world_ref`` into ``camera`` (the reference camera), one template per
        stage (default: the alignment's stages), with ``max_keypoints`` per stage (default: the share of
        ``config.max_keypoints`` of its level, at most that of level 1 before the finest stage)."""
        cfg = self.config
        camera = camera or self.ref_camera
        stages = cfg.align.stages if stages is None else stages
        if max_keypoints is None:
            max_keypoints = self._stage_keypoints(stages)
        p_ref = points_in_reference(self._points_world, T_world_ref)
        occ, zbuf, _ = render_occupancy(p_ref, camera)
        templates = [
            build_template(  # σ is given in tracking-camera pixels: the same blur in ray space
                p_ref, camera, st.sigma_px * cfg.reference_scale, min_template=cfg.min_template,
                max_keypoints=k, occupancy=(occ, zbuf),
            )
            for st, k in zip(stages, max_keypoints, strict=True)
        ]  # fmt: skip
        last = templates[-1]
        zmed = float(np.median(last.points[:, 2])) if last.num_keypoints else 1.0
        cond = scaled_condition(last.hessian(), zmed) if last.num_keypoints >= 6 else float("inf")
        return Reference(T_world_ref.copy(), templates, zmed, cond)

    def _undistort(
        self, events: EventArray, events_right: EventArray | None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Left (and, with ``use_right``, right) events in undistorted pixels."""
        xy = undistort_events(events, self.undistortion)
        xy_r = None
        if (
            self.config.use_right
            and self.right is not None
            and events_right is not None
            and len(events_right)
        ):
            xy_r = undistort_events(events_right, self.right[0])
        return xy, xy_r

    def _views(self, xy: np.ndarray, xy_r: np.ndarray | None, stages: tuple[Stage, ...]) -> list[list[View]]:
        shape = self.camera.shape_hw
        votes: dict[tuple[int, int], np.ndarray] = {}  # (camera, level) -> votes, shared by the σ of a level

        def image(cam: int, points: np.ndarray, st: Stage) -> np.ndarray:
            if (cam, st.level) not in votes:
                votes[cam, st.level] = event_votes(points, shape, level=st.level)
            return blur_normalised(votes[cam, st.level], st.sigma_px / (1 << st.level))

        out = []
        for st in stages:
            cam_l = level_camera(self.camera, st.level)
            views = [View(image(0, xy, st), cam_l)]
            if xy_r is not None:
                views.append(View(image(1, xy_r, st), cam_l, self.right[1]))
            out.append(views)
        return out

    def _health(
        self,
        res: AlignResult,
        T_cr_pred: np.ndarray,
        ref: Reference,
        max_jump: tuple[float, float] | None = None,
    ) -> tuple[str, str] | None:
        """None when ``res`` is a healthy alignment, else (reason, message). ``max_jump`` replaces the
        (max_jump_rel, max_jump_deg) bound on the correction from the prediction."""
        cfg = self.config
        jump_rel, jump_deg = (cfg.max_jump_rel, cfg.max_jump_deg) if max_jump is None else max_jump
        if not res.finite or not np.isfinite(res.cost):
            return "numerical", "the alignment produced non-finite values"
        ratio = res.inliers / max(res.num_residuals, 1)
        if ratio < cfg.min_inlier_ratio:
            return "low_inliers", f"inlier ratio {ratio:.2f} < min_inlier_ratio={cfg.min_inlier_ratio}"
        if res.correlation < cfg.min_correlation:
            return (
                "low_correlation",
                f"events and map are uncorrelated at the keypoints ({res.correlation:.2f} < "
                f"min_correlation={cfg.min_correlation})",
            )
        if res.overlap < cfg.min_overlap:
            return "low_overlap", f"template overlap {res.overlap:.2f} < min_overlap={cfg.min_overlap}"
        if res.empty_cost > 0 and res.cost / res.empty_cost > cfg.max_cost_ratio:
            return (
                "no_alignment",
                f"the events do not explain the map: cost ratio {res.cost / res.empty_cost:.2f} > "
                f"{cfg.max_cost_ratio}",
            )
        jump = log_se3(res.T_cr @ inverse(T_cr_pred))
        dt, dr = np.linalg.norm(jump[:3]), np.rad2deg(np.linalg.norm(jump[3:]))
        if dt > jump_rel * ref.median_depth_m or dr > jump_deg:
            return "diverged", f"correction from the prediction too large ({dt:.3f} m, {dr:.2f}°)"
        return None


def _diagnostics(res: AlignResult, ref: Reference, refreshed: bool) -> dict:
    """The TrackResult fields of an alignment against a reference."""
    return {
        "cost": res.cost,
        "initial_cost": res.initial_cost,
        "empty_cost": res.empty_cost,
        "iterations": res.iterations,
        "num_keypoints": ref.templates[-1].num_keypoints,
        "inliers": res.inliers,
        "inlier_ratio": res.inliers / max(res.num_residuals, 1),
        "overlap": res.overlap,
        "correlation": res.correlation,
        "condition": ref.condition,
        "reference_refreshed": refreshed,
    }


def _renormalised(T: np.ndarray) -> np.ndarray:
    """T with its rotation projected back onto SO(3).

    Poses are composed with rigid inverses (transposes) frame after frame: a rotation that is off by
    ε yields about 3ε after the next update, so rounding errors would grow geometrically (to 5 % of
    the rotation within a few seconds) without this.
    """
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = project_to_so3(out[:3, :3])
    return out
