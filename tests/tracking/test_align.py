"""IC-LK alignment with known answers on the analytic segment scene."""

import numpy as np
import pytest
from tracking_testlib import CAMERA

from geometry.se3 import exp_se3, inverse, log_se3
from tracking.align import AlignConfig, Stage, View, _Problem, align, exp_se3_fast
from tracking.event_image import blur_normalised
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
