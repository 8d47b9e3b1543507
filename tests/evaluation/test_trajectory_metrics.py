"""ATE / ARE: association, alignment and the published ES-PTAM figures."""

from pathlib import Path

import numpy as np
import pytest
from evo.core import sync
from evo.core.metrics import PoseRelation
from evo.main_ape import ape

from core.errors import InputError
from evaluation.trajectory_metrics import (
    _evo_trajectory,
    associate,
    read_evaluation_window,
    trajectory_errors,
)
from geometry.se3 import exp_se3, make_pose
from geometry.trajectory import Trajectory
from sequences.tum import read_tum

REFERENCE = Path(__file__).resolve().parents[2].parent / "shared" / "reference"


def test_association_is_greedy_closest_first_and_one_to_one():
    est = np.array([100, 1_000, 1_012, 5_000, 40_000])
    gt = np.array([0, 1_010, 4_990, 60_000])
    i_est, i_gt = associate(est, gt, max_diff_us=20)
    # 1012 is closer to 1010 than 1000 is, so it wins; 1000 then has nothing left; 100 and 40000 none.
    assert i_est.tolist() == [2, 3] and i_gt.tolist() == [1, 2]
    i_est, i_gt = associate(est, gt, max_diff_us=101)
    assert i_est.tolist() == [0, 2, 3] and i_gt.tolist() == [0, 1, 2]


def curved_trajectory(n=300):
    """100 Hz, 6 m forward with a lateral weave and a slow turn."""
    t = np.arange(n, dtype=np.int64) * 10_000
    twists = [np.r_[0.02 * i, 0.3 * np.sin(i / 30), 0.0, 0.0, 0.004 * i, 0.0] for i in range(n)]
    return Trajectory(t, np.stack([exp_se3(xi) for xi in twists]))


def test_exact_copy_in_another_frame_has_zero_error_after_alignment():
    gt = curved_trajectory()
    T = make_pose(exp_se3(np.r_[0, 0, 0, 0.3, -0.2, 1.0])[:3, :3], [5.0, -2.0, 1.0])
    est = gt.left_multiply(T)
    res = trajectory_errors(est, gt, alignment="se3")
    assert res.ate_m.rmse < 1e-9 and res.are_deg.rmse < 1e-6 and res.ate_m.num_samples == 300
    np.testing.assert_allclose(res.T_gt_est, np.linalg.inv(T), atol=1e-9)
    unaligned = trajectory_errors(est, gt, alignment="none")
    assert unaligned.ate_m.rmse > 1.0


def test_sim3_recovers_the_scale_of_a_monocular_estimate():
    gt = curved_trajectory()
    poses = gt.T_world_body.copy()
    poses[:, :3, 3] *= 0.5
    est = Trajectory(gt.t_us, poses)
    assert trajectory_errors(est, gt, alignment="sim3").ate_m.rmse < 1e-9
    assert trajectory_errors(est, gt, alignment="sim3").scale == pytest.approx(2.0)
    assert trajectory_errors(est, gt, alignment="se3").ate_m.rmse > 0.05


def test_matches_evo_on_a_noisy_estimate():
    rng = np.random.default_rng(2)
    gt = curved_trajectory()
    sigma = [0.02, 0.02, 0.02, 0.01, 0.01, 0.01]
    noisy = np.stack([T @ exp_se3(rng.normal(0, sigma)) for T in gt.T_world_body])
    est = Trajectory(gt.t_us + 3_000, noisy)  # 3 ms later: pairs within 20 ms, as rpg and evo both match
    res = trajectory_errors(est, gt, alignment="se3")
    ref, e = sync.associate_trajectories(_evo_trajectory(gt), _evo_trajectory(est), max_diff=0.02)
    evo_ate = ape(ref, e, PoseRelation.translation_part, align=True).stats["rmse"]
    ref, e = sync.associate_trajectories(_evo_trajectory(gt), _evo_trajectory(est), max_diff=0.02)
    evo_are = ape(ref, e, PoseRelation.rotation_angle_deg, align=True).stats["rmse"]
    assert res.ate_m.rmse == pytest.approx(evo_ate, rel=1e-9)
    assert res.are_deg.rmse == pytest.approx(evo_are, rel=1e-9)


def test_no_overlap_is_a_clear_error():
    gt = curved_trajectory()
    est = Trajectory(gt.t_us + 10_000_000, gt.T_world_body)
    with pytest.raises(InputError, match="same clock"):
        trajectory_errors(est, gt)


def test_reproduces_es_ptam_zurich_city_04a():
    folder = REFERENCE / "dsec" / "es-ptam"
    if not folder.is_dir():
        pytest.skip(f"ES-PTAM reference results not found at {folder}")
    gt = read_tum(folder / "zurich_city_04_stamped_groundtruth_left_event_camera.txt")
    est = read_tum(folder / "zurich_city_04_a" / "stamped_traj_estimate.txt")
    window = read_evaluation_window(folder / "zurich_city_04_a" / "start_end_time.yaml")
    res = trajectory_errors(est, gt, alignment="se3", window_us=window)
    assert res.ate_m.num_samples == 328
    assert res.ate_m.rmse == pytest.approx(1.3162457253309026, abs=1e-4)
    assert res.are_deg.rmse == pytest.approx(3.16959844455202, abs=1e-3)
    assert res.ate_m.max == pytest.approx(3.303987585564946, abs=1e-4)


def test_reproduces_es_ptam_mvsec_indoor_flying1_sim3():
    folder = REFERENCE / "mvsec" / "es-ptam" / "indoor_flying1"
    if not folder.is_dir():
        pytest.skip(f"ES-PTAM MVSEC reference results not found at {folder}")
    gt = read_tum(folder / "stamped_groundtruth.txt")
    est = read_tum(folder / "stamped_traj_estimate.txt")
    res = trajectory_errors(est, gt, alignment="sim3")
    assert res.ate_m.rmse == pytest.approx(0.1095, abs=5e-4)


def test_report_figures_are_written(tmp_path):
    import cv2

    from evaluation.trajectory_plots import plot_errors_over_time, plot_top_view

    gt = curved_trajectory()
    rng = np.random.default_rng(5)
    noisy = np.stack([T @ exp_se3(rng.normal(0, 0.01, 6)) for T in gt.T_world_body])
    res = trajectory_errors(Trajectory(gt.t_us, noisy), gt)
    for path in (
        plot_top_view(gt, res, tmp_path / "top.png"),
        plot_errors_over_time(res, tmp_path / "err.png"),
    ):
        image = cv2.imread(str(path))
        assert image is not None and image.shape[0] > 300 and image.std() > 10  # a drawn figure, not blank


def test_alignment_conditioning_flags_a_straight_path():
    t = np.arange(50, dtype=np.int64) * 10_000
    straight = np.tile(np.eye(4), (50, 1, 1))
    straight[:, 0, 3] = 0.1 * np.arange(50)
    with pytest.raises(InputError, match="lie on a line"):
        trajectory_errors(Trajectory(t, straight), Trajectory(t, straight), alignment="se3")
    straight[:, 1, 3] = 1e-4 * np.sin(np.arange(50))  # 0.1 mm of sway on a 5 m drive
    errors = trajectory_errors(Trajectory(t, straight), Trajectory(t, straight), alignment="se3")
    assert errors.alignment_conditioning < 1e-3 and errors.poorly_conditioned
    curve = straight.copy()
    curve[:, 1, 3] = 0.02 * np.arange(50) ** 1.5  # a bend: sigma_2 / sigma_1 well above the threshold
    errors = trajectory_errors(Trajectory(t, curve), Trajectory(t, curve), alignment="se3")
    assert errors.alignment_conditioning > 0.05 and not errors.poorly_conditioned
    unaligned = trajectory_errors(Trajectory(t, straight), Trajectory(t, straight), alignment="none")
    assert not unaligned.poorly_conditioned  # nothing was aligned
