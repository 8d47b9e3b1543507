"""Relocalisation of a lost tracker against the current local map, without ground truth.

After a few consecutive LOST frames the tracker's constant-velocity prediction (the last good pose
propagated by the last velocity) is no longer trusted. The relocaliser searches a bounded set of pose
hypotheses around it on the current frame:

1. hypotheses ``T_world_cam_h = T_pred · D_h``: the prediction itself, rotations of ±2/4/6° about each
   camera axis, translations along each axis scaled to the median map depth, and a seeded random
   sample of combined perturbations, capped at ``max_hypotheses`` (see :func:`pose_hypotheses`); and
   the first ``last_good_hypotheses`` of them around the last good pose held still, when that is
   distinct from the prediction (a velocity estimated during a loss-causing jerk propagates the
   prediction far away within a few frames);
2. the map is rendered once per centre (prediction, last good pose) into a reference view widened by
   ``margin`` so it covers the views of its hypotheses; each hypothesis is aligned on the coarse
   ``screen_stages`` only (a wide blur on a coarse pyramid level has a wide basin and is cheap);
3. the ``refine`` best distinct screened poses are aligned coarse to fine with the tracker's own
   stages (:func:`tracking.align.align`);
4. the best refined pose is accepted only if it passes the tracker's health checks (inliers,
   correlation, overlap, cost / empty cost), stays within the search region, no distinct candidate
   that passes them too is nearly as good (``ambiguity_ratio``), its cost is clearly below the cost
   of the prediction itself (``max_cost_ratio``), and its agreement with the map is comparable to that
   of the frames tracked before the loss: correlation and overlap at least ``quality_fraction`` of
   their median over the last good frames, and at least ``min_correlation`` / ``min_overlap``. A
   tracked frame has the continuity of the track behind it, a recovery has none: on a whip pan a
   blurred frame aligned 7° off at correlation 0.29 / overlap 0.38 and passed the tracker's own
   checks, where the frames before reached 0.6-0.7 / 0.9. Both figures depend on the map (a GT-depth
   map gives overlaps above 1), hence the relative test.

This module holds the hypothesis set and the candidate selection; :class:`~tracking.tracker.EdgeTracker`
calls them on its own reference and frame (``TrackerConfig.relocalize``).

Time per attempt, measured on 2 shared CPU cores (numba, serial alignment): on a 640x480 frame of
50k events against a GT-depth map of the synthetic street, 0.34-0.41 s with the 32 hypotheses around
the prediction and 0.45-0.56 s when the last good pose adds its 7 (a normally tracked frame took
0.05-0.08 s on the same machine); on a 192x144 frame of 4.5k events 0.11-0.25 s. About 60 % of it is
the screening, 25 % the three refinements, the rest rendering. ``max_hypotheses``,
``last_good_hypotheses``, ``screen_keypoints`` and ``interval`` bound it. Success on that setup
(pose moved by 5° about a random axis and 10 cm in a random direction, one attempt on one frame):
30 of 30 recovered at 640x480 (typically within 0.01° / 3 mm of the pose tracked from GT), 30 of 30
at 192x144 (within 0.3° / 15 cm, the tracker's own scatter there); at 8° / 20 cm 14 of 15 and 27 of
30, the others refused (none accepted at a wrong pose at 640x480, one borderline at 192x144).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from core.errors import ConfigError
from geometry.se3 import inverse, log_se3
from tracking.align import Stage, exp_se3_fast


@dataclass(frozen=True)
class RelocalizerConfig:
    """Parameters of the hypothesis search.

    Attributes:
        rotations_deg: rotation magnitudes of the single-axis hypotheses (± about x, y and z).
        translations_rel: translation magnitudes of the single-axis hypotheses, relative to the median
            depth of the map in view (± along x, y and z).
        random_hypotheses: combined rotation + translation perturbations drawn with ``seed`` (rotation
            up to ``max(rotations_deg)`` about a random axis, translation up to
            ``max(translations_rel)`` x depth in a random direction).
        max_hypotheses: cap on the hypotheses around the prediction (the prediction included); the
            list is ordered prediction, single-axis by magnitude, random, and cut here.
        last_good_hypotheses: the first this many of that list are also tried around the last good
            pose (without the velocity propagation) when it is distinct from the prediction (0: off).
        seed: seed of the random hypotheses (the same set on every attempt).
        screen_stages: coarse stages every hypothesis is aligned on.
        screen_keypoints: keypoints of each screening template (a fixed-seed subset; the screening
            cost grows with it, and a coarse stage needs few).
        refine: the best distinct screened poses aligned with the tracker's own stages.
        margin: the relocalisation reference view is the tracking camera widened by this fraction of its
            size on each side (at least the tracker's ``reference_margin``), so the map a hypothesis sees
            lies inside it.
        max_cost_ratio: accept only a cost below this fraction of the cost at the prediction (finest
            stage, no alignment; the empty cost where the prediction sees no map).
        quality_fraction: the accepted alignment's correlation and overlap must reach this fraction
            of their median over the last ``quality_window`` good frames of the tracker.
        min_correlation, min_overlap: and at least these (stricter than the tracker's
            ``min_correlation`` / ``min_overlap``; the only bound when no frame was tracked yet).
        ambiguity_ratio: reject when another candidate, farther than ``distinct_deg`` /
            ``distinct_rel`` from the best, reaches a cost below best / this ratio (a second, equally
            good alignment, e.g. on repetitive structure).
        distinct_deg, distinct_rel: two poses closer than this rotation [°] and translation [x median
            depth] are the same candidate.
        max_offset_deg, max_offset_rel: the accepted pose must lie within this rotation [°] and
            translation [x median depth] of the prediction (the search region plus the basin around it).
        interval: while lost, attempt every ``interval``-th eligible LOST frame (1: every one).
        velocity: the velocity after a recovery: ``"keep"`` the one the prediction used, ``"zero"``
            restart from rest, ``"auto"`` keep it when the recovered pose lies within the tracker's
            ``max_jump_rel`` / ``max_jump_deg`` of the prediction (the motion model held, e.g. the map
            was out of view), else zero (the prediction was wrong, and with it possibly the velocity).
    """

    rotations_deg: tuple[float, ...] = (2.0, 4.0, 6.0)
    translations_rel: tuple[float, ...] = (0.02,)
    random_hypotheses: int = 8
    max_hypotheses: int = 32
    last_good_hypotheses: int = 7
    seed: int = 0
    screen_stages: tuple[Stage, ...] = (Stage(2, 6.0, 15), Stage(1, 3.0, 15))
    screen_keypoints: int = 2000
    refine: int = 3
    margin: float = 0.3
    max_cost_ratio: float = 0.8
    quality_fraction: float = 0.7
    quality_window: int = 8
    min_correlation: float = 0.25
    min_overlap: float = 0.4
    ambiguity_ratio: float = 0.95
    distinct_deg: float = 1.0
    distinct_rel: float = 0.02
    max_offset_deg: float = 10.0
    max_offset_rel: float = 0.1
    interval: int = 1
    velocity: Literal["auto", "keep", "zero"] = "auto"

    def __post_init__(self) -> None:
        if (
            min(self.max_hypotheses, self.refine, self.interval, self.screen_keypoints, self.quality_window)
            < 1
        ):
            raise ConfigError(
                "max_hypotheses, refine, interval, screen_keypoints and quality_window must be >= 1"
            )
        if not 0 <= self.quality_fraction <= 1:
            raise ConfigError(f"quality_fraction must lie in [0, 1], got {self.quality_fraction}")
        if not self.screen_stages:
            raise ConfigError("the relocaliser needs at least one screening stage")
        if min(self.random_hypotheses, self.last_good_hypotheses, self.margin) < 0:
            raise ConfigError("random_hypotheses, last_good_hypotheses and margin must be >= 0")
        if self.velocity not in ("auto", "keep", "zero"):
            raise ConfigError(f"velocity must be 'auto', 'keep' or 'zero', got {self.velocity!r}")
        if not 0 < self.max_cost_ratio <= 1 or not 0 < self.ambiguity_ratio <= 1:
            raise ConfigError("max_cost_ratio and ambiguity_ratio must lie in (0, 1]")


def pose_hypotheses(config: RelocalizerConfig, median_depth_m: float) -> list[np.ndarray]:
    """Body-frame perturbations ``D_h`` (4, 4) of the prediction, ``T_world_cam_h = T_pred · D_h``.

    The first is the identity (the prediction itself); at most ``config.max_hypotheses``.
    """
    twists = [np.zeros(6)]
    for deg in sorted(config.rotations_deg):
        for axis in range(3):
            for sign in (1.0, -1.0):
                xi = np.zeros(6)
                xi[3 + axis] = sign * np.deg2rad(deg)
                twists.append(xi)
    for rel in sorted(config.translations_rel):
        for axis in range(3):
            for sign in (1.0, -1.0):
                xi = np.zeros(6)
                xi[axis] = sign * rel * median_depth_m
                twists.append(xi)
    rng = np.random.default_rng(config.seed)
    max_rot = np.deg2rad(max(config.rotations_deg, default=0.0))
    max_trans = max(config.translations_rel, default=0.0) * median_depth_m
    for _ in range(config.random_hypotheses):
        axis, direction = rng.normal(size=3), rng.normal(size=3)
        phi = axis / np.linalg.norm(axis) * rng.uniform(0.5, 1.0) * max_rot
        rho = direction / np.linalg.norm(direction) * rng.uniform(0.0, 1.0) * max_trans
        twists.append(np.concatenate([rho, phi]))
    return [exp_se3_fast(xi) for xi in twists[: config.max_hypotheses]]


def pose_distance(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """Translation [m] and rotation [°] of ``T_a⁻¹ T_b``."""
    e = log_se3(inverse(T_a) @ T_b)
    return float(np.linalg.norm(e[:3])), float(np.rad2deg(np.linalg.norm(e[3:])))


def distinct_best(
    poses: list[np.ndarray], costs: list[float], count: int, median_depth_m: float, config: RelocalizerConfig
) -> list[int]:
    """Indices of the ``count`` lowest finite costs, skipping any pose (4, 4) that is the same as a kept
    one (closer than ``distinct_deg`` / ``distinct_rel`` x depth)."""
    order = sorted((i for i, c in enumerate(costs) if np.isfinite(c)), key=lambda i: costs[i])
    kept: list[int] = []
    for i in order:
        if len(kept) == count:
            break
        if all(not same_pose(poses[i], poses[k], median_depth_m, config) for k in kept):
            kept.append(i)
    return kept


def same_pose(T_a: np.ndarray, T_b: np.ndarray, median_depth_m: float, config: RelocalizerConfig) -> bool:
    """The two poses are one candidate (closer than ``distinct_deg`` and ``distinct_rel`` x depth)."""
    dt, dr = pose_distance(T_a, T_b)
    return dr < config.distinct_deg and dt < config.distinct_rel * median_depth_m


def rival(
    poses: list[np.ndarray], costs: list[float], best: int, median_depth_m: float, config: RelocalizerConfig
) -> int | None:
    """A candidate distinct from ``best`` whose cost is within ``ambiguity_ratio`` of its cost, else None."""
    for i, (T, c) in enumerate(zip(poses, costs, strict=True)):
        if i == best or same_pose(T, poses[best], median_depth_m, config):
            continue
        if c * config.ambiguity_ratio < costs[best]:
            return i
    return None
