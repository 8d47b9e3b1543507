"""The relocaliser on the analytic segment scene: a pose knocked 5° / 10 cm off is recovered without
ground truth, and nothing is accepted when the map is absent, out of view or unrelated to the events."""

import time
from dataclasses import replace

import numpy as np
import pytest
from tracking_testlib import CAMERA, events_at, identity_table, segment_points

from core.errors import ConfigError
from events import EventArray
from geometry.se3 import exp_se3, inverse, log_se3
from tracking.relocalize import RelocalizerConfig, pose_hypotheses
from tracking.tracker import EdgeTracker, TrackerConfig, TrackStatus

CONFIG = TrackerConfig(
    events_per_frame=3000, max_keypoints=4000, min_keypoints=100, min_events=200, reference_margin=0.0
)
RELOC = replace(CONFIG, relocalize=True)
VELOCITY = np.array([0.1, -0.05, 1.0, 0.0, 0.02, 0.0])  # m/s and rad/s, body frame
FRAME_US = 20_000


def error(T_a, T_b):
    e = log_se3(inverse(T_b) @ T_a)
    return np.linalg.norm(e[:3]), np.rad2deg(np.linalg.norm(e[3:]))


def make_tracker(points, config=RELOC, T0=None):
    tr = EdgeTracker(CAMERA, identity_table(CAMERA), config)
    tr.set_map(points)
    assert tr.reset(np.eye(4) if T0 is None else T0, 0) == ""
    return tr


def knocked_off_run(scene, config, perturbation, frames=10, knock_at=3, seed=0):
    """Track a smooth motion; before frame ``knock_at`` the tracker's pose is moved by ``perturbation``
    (its velocity kept). Returns the results and the true poses."""
    rng = np.random.default_rng(seed)
    tr = make_tracker(scene, config)
    results, truth = [], []
    for k in range(1, frames + 1):
        t = k * FRAME_US
        T_true = exp_se3(VELOCITY * t * 1e-6)
        if k == knock_at:
            assert tr.reset(tr.pose @ perturbation, (k - 1) * FRAME_US, tr.velocity) == ""
        ev = events_at(scene, T_true, t0_us=t - 5_000, duration_us=10_000, noise=300, rng=rng)
        results.append(tr.track(ev))
        truth.append(T_true)
    return tr, results, truth


def perturbation(rng, deg, metres):
    axis, direction = rng.normal(size=3), rng.normal(size=3)
    rho = direction / np.linalg.norm(direction) * metres
    return exp_se3(np.concatenate([rho, axis / np.linalg.norm(axis) * np.deg2rad(deg)]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_pose_knocked_5_degrees_and_10_cm_off_is_recovered(scene, seed):
    P = perturbation(np.random.default_rng(seed), 5.0, 0.10)
    tr, results, truth = knocked_off_run(scene, RELOC, P, seed=seed)
    assert all(r.ok for r in results[:2])
    knocked = results[2]
    assert not knocked.ok and knocked.reason == "diverged" and not knocked.relocalize_attempted
    # the attempt comes after relocalize_after = 2 consecutive LOST frames, at the latest one later
    recovered = [k for k, r in enumerate(results) if r.relocalized]
    assert len(recovered) == 1 and recovered[0] <= 2 + CONFIG.relocalize_after, [r.reason for r in results]
    assert tr.relocalizations == 1 and tr.relocalize_attempts >= 1 and tr.relocalize_time_s > 0
    r = results[recovered[0]]
    assert r.ok and r.relocalize_attempted and "relocalised on lost frame" in r.message
    # the recovered pose and every later one sit at the truth (0.06° is 0.15 px at f = 140 px)
    for r, T in zip(results[recovered[0] :], truth[recovered[0] :], strict=True):
        assert r.ok, r.message
        dt, dr = error(r.T_world_cam, T)
        assert dt < 0.015 and dr < 0.12, (dt, dr)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_without_the_relocaliser_the_knocked_off_tracker_stays_lost(scene, seed):
    P = perturbation(np.random.default_rng(seed), 5.0, 0.10)
    tr, results, truth = knocked_off_run(scene, CONFIG, P, seed=seed)
    assert all(not r.ok for r in results[2:]) and tr.relocalize_attempts == 0
    assert all(error(r.T_world_cam, T)[1] > 4.0 for r, T in zip(results[2:], truth[2:], strict=True))
    assert all(np.all(np.isfinite(r.T_world_cam)) for r in results)


def test_the_velocity_is_reset_after_a_recovery_far_from_the_prediction(scene):
    P = perturbation(np.random.default_rng(0), 5.0, 0.10)
    _, results, _ = knocked_off_run(scene, RELOC, P, frames=5)
    k = next(k for k, r in enumerate(results) if r.relocalized)
    assert "velocity reset to zero" in results[k].message
    keep = replace(RELOC, relocalizer=RelocalizerConfig(velocity="keep"))
    _, results, _ = knocked_off_run(scene, keep, P, frames=5)
    assert "velocity kept" in next(r for r in results if r.relocalized).message


def assert_lost_finite(result, reason):
    assert result.status is TrackStatus.LOST and result.reason == reason, (result.reason, result.message)
    assert not result.relocalized and np.all(np.isfinite(result.T_world_cam))


def noise_events(rng, n=3000):
    return EventArray(
        np.arange(n, dtype=np.int64), rng.integers(0, CAMERA.width, n).astype(np.uint16),
        rng.integers(0, CAMERA.height, n).astype(np.uint16), np.ones(n, np.int8), CAMERA.resolution_wh,
    )  # fmt: skip


@pytest.mark.parametrize("points", [np.empty((0, 3)), None], ids=["no map", "map behind the camera"])
def test_no_map_in_view_is_never_relocalised(scene, points):
    points = scene @ np.diag([1.0, 1.0, -1.0]) if points is None else points
    tr = make_tracker(points, replace(RELOC, relocalize_after=1))
    for k in range(3):
        start = time.perf_counter()
        res = tr.track(events_at(scene, np.eye(4), t0_us=k * FRAME_US))
        assert time.perf_counter() - start < 2.0
        assert_lost_finite(res, "no_map_points")
        assert res.relocalize_attempted and "relocalisation failed" in res.message
    assert tr.relocalizations == 0 and tr.relocalize_attempts == 3


def test_events_unrelated_to_the_map_are_never_relocalised(scene):
    tr = make_tracker(scene, replace(RELOC, relocalize_after=1))
    rng = np.random.default_rng(7)
    other = segment_points(np.random.default_rng(11))  # another scene of the same kind
    for k, ev in enumerate([noise_events(rng), events_at(other, np.eye(4)), events_at(other, np.eye(4))]):
        start = time.perf_counter()
        res = tr.track(ev)
        # bounded: 32 + 7 hypotheses screened and 3 refined (about 0.15 s here)
        assert time.perf_counter() - start < 3.0
        assert res.relocalize_attempted, k
        assert_lost_finite(res, "low_correlation")
    assert tr.relocalizations == 0 and tr.relocalize_attempts == 3


def test_attempts_start_after_relocalize_after_lost_frames_and_skip_frames_without_events(scene):
    cfg = replace(RELOC, relocalize_after=3)
    tr = make_tracker(scene, cfg)
    rng = np.random.default_rng(3)
    few = events_at(scene, np.eye(4)).slice_count(0, 50)
    attempted = []
    for ev in [noise_events(rng), few, noise_events(rng), few, noise_events(rng), noise_events(rng)]:
        res = tr.track(ev)
        attempted.append(res.relocalize_attempted)
    # frames with too few events neither count nor break the streak
    assert attempted == [False, False, False, False, True, True]
    assert tr.lost_streak == 4
    # a reset starts a new streak
    tr.reset(np.eye(4), 0)
    assert tr.lost_streak == 0 and not tr.track(noise_events(rng)).relocalize_attempted


def test_the_relocaliser_is_off_by_default(scene):
    tr = make_tracker(scene, CONFIG)
    rng = np.random.default_rng(0)
    for _ in range(4):
        assert not tr.track(noise_events(rng)).relocalize_attempted
    assert tr.relocalize_attempts == 0


def test_hypotheses_start_at_the_prediction_and_are_capped():
    cfg = RelocalizerConfig()
    hyps = pose_hypotheses(cfg, 10.0)
    assert len(hyps) == cfg.max_hypotheses
    np.testing.assert_allclose(hyps[0], np.eye(4))
    twists = np.array([log_se3(T) for T in hyps])
    deg = np.rad2deg(np.linalg.norm(twists[:, 3:], axis=1))
    metres = np.linalg.norm(twists[:, :3], axis=1)
    assert deg.max() <= max(cfg.rotations_deg) + 1e-9 and metres.max() <= 0.02 * 10.0 + 1e-9
    np.testing.assert_allclose(sorted(set(np.round(deg[1:19], 6))), [2.0, 4.0, 6.0])
    # the same seeded set every time, and the cap holds
    np.testing.assert_array_equal(np.stack(hyps), np.stack(pose_hypotheses(cfg, 10.0)))
    assert len(pose_hypotheses(replace(cfg, max_hypotheses=5), 10.0)) == 5


@pytest.mark.parametrize(
    "kw",
    [{"max_hypotheses": 0}, {"refine": 0}, {"interval": 0}, {"screen_stages": ()},
     {"max_cost_ratio": 1.5}, {"velocity": "fast"}, {"quality_fraction": 2.0}],
)  # fmt: skip
def test_bad_relocaliser_settings_are_refused(kw):
    with pytest.raises(ConfigError):
        RelocalizerConfig(**kw)


def test_relocalize_after_must_be_positive():
    with pytest.raises(ConfigError):
        TrackerConfig(relocalize_after=0)
