"""IC-LK alignment with known answers on the analytic segment scene."""

import numpy as np
import pytest
from tracking_testlib import CAMERA

from geometry.se3 import exp_se3, inverse, log_se3
from tracking.align import AlignConfig, Stage, View, _Problem, align, exp_se3_fast
from tracking.event_image import blur_normalised, splat_bilinear
from tracking.robust import robust_loss, robust_weights
from tracking.template import build_template, points_in_reference, render_occupancy

STAGES = (Stage(0, 3.0, 20), Stage(0, 1.5, 20), Stage(0, 1.0, 20))


def rendered_views(points_cam, stages=STAGES):
    """Event images that are exactly the template rendering of the points in the current camera."""
    occ, _, _ = render_occupancy(points_cam, CAMERA)
    return [[View(blur_normalised(occ, st.sigma_px), CAMERA)] for st in stages]


def templates(points_ref, stages=STAGES):
    occ = render_occupancy(points_ref, CAMERA)[:2]
    return [build_template(points_ref, CAMERA, st.sigma_px, occupancy=occ) for st in stages]


def errors(T_a, T_b):
    e = log_se3(T_a @ inverse(T_b))
    return np.linalg.norm(e[:3]), np.rad2deg(np.linalg.norm(e[3:]))


def test_events_rendered_at_the_reference_pose_give_the_identity(scene):
    res = align(templates(scene), rendered_views(scene), np.eye(4), AlignConfig(stages=STAGES), 6.0)
    np.testing.assert_allclose(res.T_cr, np.eye(4), atol=1e-9)
    assert res.cost < 1e-12 and res.overlap == pytest.approx(1.0)
    assert res.finite and res.converged


def test_one_ic_step_removes_most_of_a_small_motion(scene):
    T_true = exp_se3(np.array([0.02, -0.01, 0.03, 0.002, -0.003, 0.001]))
    cfg = AlignConfig(stages=(Stage(0, 3.0, 1),), robust="none", residual_gate=None, lambda_init=1e-9)
    res = align(
        templates(scene, cfg.stages),
        rendered_views(points_in_reference(scene, inverse(T_true)), cfg.stages),
        np.eye(4),
        cfg,
        6.0,
    )
    before = np.linalg.norm(log_se3(T_true))
    after = np.linalg.norm(log_se3(res.T_cr @ inverse(T_true)))
    assert after < 0.1 * before


@pytest.mark.parametrize("robust", ["huber", "tukey", "none"])
def test_coarse_to_fine_recovers_a_2_degree_5_cm_offset(scene, robust):
    rng = np.random.default_rng(1)
    cfg = AlignConfig(stages=STAGES, robust=robust)
    T_true = exp_se3(np.array([0.04, 0.01, -0.03, 0.0, 0.0, 0.0]) + np.r_[0, 0, 0, rng.normal(size=3) * 0.02])
    views = rendered_views(points_in_reference(scene, inverse(T_true)))
    res = align(templates(scene), views, np.eye(4), cfg, 6.0)
    dt, dr = errors(res.T_cr, T_true)
    assert dt < 0.01 and dr < 0.1, (dt, dr)  # ~0.25 px at f = 140 px


def test_the_numba_cost_equals_the_robust_loss_of_the_residuals(scene):
    cfg = AlignConfig(stages=STAGES[1:2], robust="huber", robust_scale=0.3, residual_gate=0.9)
    t = templates(scene, cfg.stages)[0]
    T = exp_se3(np.array([0.01, 0, 0, 0, 0.004, 0]))
    view = rendered_views(points_in_reference(scene, inverse(T)), cfg.stages)[0]
    ev = _Problem(t, view, cfg).evaluate(np.eye(4))
    from tracking.align import sample_warped

    e, _ = sample_warped(t.points, np.eye(4), CAMERA, view[0].image)
    r = e - t.values
    assert ev.cost == pytest.approx(np.mean(robust_loss(r, "huber", 0.3, 0.9)), rel=1e-9)
    w = robust_weights(r, "huber", 0.3, 0.9)
    np.testing.assert_allclose(ev.g, (t.jacobians * w[:, None]).T @ r, rtol=1e-9, atol=1e-12)
    J = t.jacobians.reshape(-1, 6)
    np.testing.assert_allclose(ev.H, (J * w[:, None]).T @ J, rtol=1e-9, atol=1e-12)
    # the residual kernel assumes finite inputs (fastmath): a non-finite pose costs inf, not garbage
    T_bad = np.eye(4)
    T_bad[1, 3] = np.nan
    bad = _Problem(t, view, cfg).evaluate(T_bad)
    assert bad.cost == np.inf and bad.inside == 0 and not np.any(bad.H)
    res = align([t], [view], T_bad, cfg, 6.0)
    assert not res.finite


def test_robust_losses_are_continuous_and_weights_bounded():
    r = np.linspace(-2, 2, 401)
    for kind in ("huber", "tukey"):
        rho = robust_loss(r, kind, 0.5, gate=0.95)
        assert np.all(np.abs(np.diff(rho)) < 0.02)
        w = robust_weights(r, kind, 0.5, gate=0.95)
        assert np.all((w >= 0) & (w <= 1)) and np.all(w[r >= 0.95] == 0)


def test_fast_exp_matches_geometry_exp():
    rng = np.random.default_rng(0)
    for xi in [np.zeros(6), rng.normal(size=6) * 1e-8, rng.normal(size=6), rng.normal(size=6) * 0.1]:
        np.testing.assert_allclose(exp_se3_fast(xi), exp_se3(xi), atol=1e-12)


def test_fast_log_and_inverse_match_geometry():
    from tracking.align import inverse_fast, log_se3_fast

    rng = np.random.default_rng(2)
    for xi in [np.zeros(6), rng.normal(size=6) * 1e-9, rng.normal(size=6) * 0.3, rng.normal(size=6)]:
        T = exp_se3(xi)
        np.testing.assert_allclose(log_se3_fast(T), log_se3(T), atol=1e-9)
        np.testing.assert_allclose(inverse_fast(T), inverse(T), atol=1e-12)


def test_the_compiled_solver_matches_numpy_and_refuses_singular_systems():
    from tracking.align import _solve

    rng = np.random.default_rng(3)
    for _ in range(5):
        A, b, x = rng.normal(size=(6, 6)), rng.normal(size=6), np.empty(6)
        assert _solve(A, b, x)
        np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-9, atol=1e-12)
    A[:, 2] = 0.0
    assert not _solve(A, b, x)
    A = np.eye(6)
    A[0, 0] = np.nan
    assert not _solve(A, b, x)


def test_a_strong_motion_prior_holds_the_pose_and_a_weak_one_leaves_it_to_the_events(scene):
    T_true = exp_se3(np.array([0.03, 0.0, 0.02, 0.0, 0.004, 0.0]))
    views = rendered_views(points_in_reference(scene, inverse(T_true)))
    T_prior = exp_se3(np.array([0.0, 0.02, 0.0, 0.003, 0.0, 0.0]))
    cfg = AlignConfig(stages=STAGES)
    held = align(templates(scene), views, np.eye(4), cfg, 6.0, prior=(T_prior, 1e12 * np.eye(6)))
    assert max(errors(held.T_cr, T_prior)) < 1e-4  # m, °
    free = align(templates(scene), views, np.eye(4), cfg, 6.0, prior=(T_prior, 1e-9 * np.eye(6)))
    dt, dr = errors(free.T_cr, T_true)
    assert dt < 0.01 and dr < 0.1, (dt, dr)


def test_a_small_rejected_step_ends_a_stage_without_moving_the_minimum(scene):
    """On the rough cost of a real event image (half the edge points, jittered 0.3 px, noise events), the
    early stop saves evaluations (26 -> 15) and lands where full convergence does."""
    rng = np.random.default_rng(4)
    T_true = exp_se3(np.array([0.02, -0.01, 0.02, 0.001, 0.002, -0.001]))
    uv = CAMERA.project(points_in_reference(scene, inverse(T_true)))
    n = len(uv) // 2
    uv = uv[rng.choice(len(uv), n)] + rng.normal(scale=0.3, size=(n, 2))
    h, w = CAMERA.shape_hw
    noise = np.c_[rng.uniform(0, w, 300), rng.uniform(0, h, 300)]
    votes = splat_bilinear(np.r_[uv, noise].astype(np.float32), (h, w))
    views = [[View(blur_normalised(votes, st.sigma_px), CAMERA)] for st in STAGES]
    off = AlignConfig(stages=STAGES, rejected_step_tol_rad=0.0, rejected_step_tol_rel=0.0)
    full = align(templates(scene), views, np.eye(4), off, 6.0)
    early = align(templates(scene), views, np.eye(4), AlignConfig(stages=STAGES), 6.0)
    assert early.iterations < 0.7 * full.iterations, (early.iterations, full.iterations)
    dt, dr = errors(early.T_cr, full.T_cr)
    assert dt < 1e-4 and dr < 1e-3, (dt, dr)
    dt, dr = errors(early.T_cr, T_true)
    assert dt < 0.005 and dr < 0.05, (dt, dr)
