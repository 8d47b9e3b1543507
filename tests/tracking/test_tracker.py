"""The streaming tracker on the analytic segment scene: known motions, stereo, and bad input
(every failure is a LOST status with a reason and a message, never an exception or a NaN pose)."""

import numpy as np
import pytest
from tracking_testlib import CAMERA, events_at, identity_table

from events import EventArray
from geometry.se3 import exp_se3, inverse, log_se3, make_pose
from tracking.align import Stage
from tracking.tracker import EdgeTracker, TrackerConfig, TrackStatus

# No reference margin here: keypoints outside the 160x120 view count with E = 0 and would pull the
# weakly observed forward translation by ~1.5 cm (0.3 px of radial flow) on this small image.
CONFIG = TrackerConfig(
    events_per_frame=3000, max_keypoints=4000, min_keypoints=100, min_events=200, reference_margin=0.0
)


def error(T_a, T_b):
    e = log_se3(inverse(T_b) @ T_a)
    return np.linalg.norm(e[:3]), np.rad2deg(np.linalg.norm(e[3:]))


def make_tracker(points, T0=None, config=CONFIG, **kw):
    tr = EdgeTracker(CAMERA, identity_table(CAMERA), config, **kw)
    tr.set_map(points)
    assert tr.reset(np.eye(4) if T0 is None else T0, 0) == ""
    return tr


def noise_events(n=CONFIG.events_per_frame, seed=5):
    """n uniformly random events over the 160x120 image: no scene explains them."""
    rng = np.random.default_rng(seed)
    return EventArray(
        np.arange(n, dtype=np.int64), rng.integers(0, 160, n).astype(np.uint16),
        rng.integers(0, 120, n).astype(np.uint16), np.ones(n, np.int8), CAMERA.resolution_wh,
    )  # fmt: skip


def assert_finite_lost(result, reason):
    assert result.status is TrackStatus.LOST and result.reason == reason, (result.reason, result.message)
    assert result.message and np.all(np.isfinite(result.T_world_cam))


def test_events_at_the_reference_pose_give_the_reference_pose(scene):
    tr = make_tracker(scene)
    res = tr.track(events_at(scene, np.eye(4)))
    assert res.ok, res.message
    dt, dr = error(res.T_world_cam, np.eye(4))
    assert dt < 0.005 and dr < 0.06  # events sit at rounded pixels (0.06° = 0.15 px)
    assert res.iterations > 0 and res.num_keypoints > 1000 and res.inlier_ratio > 0.8


def test_tracks_a_smooth_motion_frame_by_frame_with_a_constant_velocity_prior(scene):
    rng = np.random.default_rng(0)
    tr = make_tracker(scene)
    v = np.array([0.1, -0.05, 1.0, 0.0, 0.02, 0.0])  # m/s and rad/s, body frame
    worst = 0.0, 0.0
    for k in range(1, 9):
        t = k * 20_000
        T_true = exp_se3(v * t * 1e-6)
        ev = events_at(scene, T_true, t0_us=t - 5_000, duration_us=10_000, noise=300, rng=rng)
        res = tr.track(ev)
        assert res.ok, res.message
        assert res.t_us == int(np.median(ev.t_us))
        worst = max(worst, error(res.T_world_cam, T_true))
    assert worst[0] < 0.01 and worst[1] < 0.1, worst


def test_feed_splits_any_chunks_into_frames_of_n_events(scene):
    tr = make_tracker(scene)
    ev = events_at(scene, np.eye(4), duration_us=30_000)
    ev3 = EventArray(
        np.concatenate([ev.t_us, ev.t_us + 30_000, ev.t_us + 60_000]),
        np.tile(ev.x, 3), np.tile(ev.y, 3), np.tile(ev.p, 3), ev.sensor_wh,
    )  # fmt: skip
    results = []
    for i in range(0, len(ev3), 1234):
        results += tr.feed(ev3.slice_count(i, i + 1234))
    assert len(results) == len(ev3) // CONFIG.events_per_frame
    assert np.all(np.diff([r.t_us for r in results]) > 0) and all(r.ok for r in results)


def test_stereo_residuals_use_the_right_camera_too(scene):
    T_left_right = make_pose(np.eye(3), [0.3, 0.0, 0.0])
    cfg = TrackerConfig(**{**CONFIG.__dict__, "use_right": True})
    tr = make_tracker(scene, config=cfg, right=(identity_table(CAMERA), inverse(T_left_right)))
    T_true = exp_se3(np.array([0.03, 0.0, 0.02, 0.0, 0.005, 0.0]))
    res = tr.track(events_at(scene, T_true), events_at(scene, T_true @ T_left_right))
    assert res.ok, res.message
    dt, dr = error(res.T_world_cam, T_true)
    assert dt < 0.01 and dr < 0.08  # 0.2 px


def test_a_new_map_waits_for_the_next_refresh_unless_the_track_is_lost(scene):
    moved = scene + np.array([0.05, 0.0, 0.0])  # a visibly different map
    cfg = TrackerConfig(**{**CONFIG.__dict__, "events_per_reference": 3 * CONFIG.events_per_frame})
    tr = make_tracker(scene, config=cfg)
    assert tr.track(events_at(scene, np.eye(4))).ok
    first = tr.reference
    tr.set_map(moved)
    assert tr.track(events_at(scene, np.eye(4))).ok
    assert tr.reference is first  # healthy: the old template until the refresh (ES-PTAM)
    tr.track(events_at(scene, np.eye(4)))
    assert tr.track(events_at(scene, np.eye(4))).ok
    assert tr.reference is not first  # 3 frames of events: refreshed, from the new map
    from_new_map = make_tracker(moved, config=cfg)._render(tr.reference.T_world_ref)
    np.testing.assert_array_equal(tr.reference.templates[-1].M, from_new_map.templates[-1].M)
    assert not np.array_equal(first.templates[-1].M, from_new_map.templates[-1].M)

    eager = make_tracker(scene, config=TrackerConfig(**{**cfg.__dict__, "rerender_on_map_update": True}))
    eager.track(events_at(scene, np.eye(4)))
    before = eager.reference
    eager.set_map(moved)
    eager.track(events_at(scene, np.eye(4)))
    assert eager.reference is not before

    lost = make_tracker(scene, config=cfg)
    lost.track(events_at(scene, np.eye(4)))
    old = lost.reference
    assert_finite_lost(lost.track(noise_events()), "low_correlation")
    lost.set_map(moved)
    lost.track(events_at(scene, np.eye(4)))
    assert lost.reference is not old  # a LOST track takes the new map at once


def test_no_map_points_is_lost(scene):
    tr = make_tracker(np.empty((0, 3)))
    assert_finite_lost(tr.track(events_at(scene, np.eye(4))), "no_map_points")


def test_a_map_behind_the_camera_is_lost_not_a_crash(scene):
    tr = make_tracker(scene @ np.diag([1.0, 1.0, -1.0]))  # mirrored behind the camera
    res = tr.track(events_at(scene, np.eye(4)))
    assert_finite_lost(res, "no_map_points")
    assert "no map in view" in res.message


def test_too_few_events_is_lost(scene):
    tr = make_tracker(scene)
    ev = events_at(scene, np.eye(4))
    assert_finite_lost(tr.track(ev.slice_count(0, 50)), "too_few_events")
    assert_finite_lost(tr.track(EventArray.empty(CAMERA.resolution_wh)), "too_few_events")


def test_events_of_another_scene_are_lost(scene):
    tr = make_tracker(scene)
    res = tr.track(noise_events())
    assert_finite_lost(res, "low_correlation")


def test_a_head_on_plane_of_parallel_stripes_is_degenerate():
    y = np.arange(-10.0, 10.0, 0.01)
    stripes = np.concatenate(
        [np.stack([np.full_like(y, x), y, np.full_like(y, 5.0)], 1) for x in (-1.5, -0.5, 0.7, 1.6)]
    )
    tr = make_tracker(stripes)
    res = tr.track(events_at(stripes, np.eye(4)))
    assert_finite_lost(res, "degenerate")
    assert res.condition > CONFIG.max_condition


@pytest.mark.parametrize(
    "pose, words",
    [
        (np.full((4, 4), np.nan), "NaN"),
        (np.diag([1.1, 1.0, 1.0, 1.0]), "orthonormal"),
        (np.eye(3), "4, 4"),
    ],
)
def test_a_bad_initial_pose_is_refused_with_a_message(scene, pose, words):
    tr = EdgeTracker(CAMERA, identity_table(CAMERA), CONFIG)
    tr.set_map(scene)
    msg = tr.reset(pose, 0)
    assert words in msg and not tr.initialized
    assert_finite_lost(tr.track(events_at(scene, np.eye(4))), "not_initialized")


def test_non_finite_map_points_are_dropped(scene):
    pts = np.concatenate([scene, np.full((10, 3), np.nan)])
    tr = make_tracker(pts)
    assert tr.track(events_at(scene, np.eye(4))).ok


def test_a_large_correction_from_the_prediction_is_flagged_diverged(scene):
    tr = make_tracker(scene)  # default max_jump_deg = 2° per frame
    T_true = exp_se3(np.array([0.0, 0.0, 0.0, 0.0, np.deg2rad(3.0), 0.0]))
    res = tr.track(events_at(scene, T_true))
    assert_finite_lost(res, "diverged")
    np.testing.assert_allclose(res.T_world_cam, np.eye(4))  # LOST reports the prediction
    # with a looser check the same frame converges to the truth
    loose = make_tracker(scene, config=TrackerConfig(**{**CONFIG.__dict__, "max_jump_deg": 10.0}))
    res = loose.track(events_at(scene, T_true))
    assert res.ok and error(res.T_world_cam, T_true)[1] < 0.1


@pytest.mark.parametrize(
    ("max_keypoints", "expected"),
    [(20_000, (5000, 5000, 20_000)), (80_000, (20_000, 20_000, 80_000)), (2000, (2000, 2000, 2000))],
)
def test_stages_before_the_finest_keep_a_level_one_share_of_the_keypoints(max_keypoints, expected):
    tr = EdgeTracker(CAMERA, identity_table(CAMERA), TrackerConfig(max_keypoints=max_keypoints))
    stages = (Stage(1, 3.0, 25), Stage(0, 1.5, 25), Stage(0, 1.0, 15))
    assert tr._stage_keypoints(stages) == expected
    assert tr._stage_keypoints(stages[1:]) == expected[1:]  # full resolution, not the finest: a share
    assert tr._stage_keypoints((Stage(0, 1.0, 15),)) == expected[-1:]
