"""DERD-Net training samples from a simulated street: Sub-DSIs and targets are exactly what the window's
DSI and the ground truth give at the selected pixels, with the DSI index kept."""

import numpy as np
import pytest
import torch

from core.errors import ConfigError, InputError
from mapping import pixel_filter
from mapping.derdnet import NEIGHBOUR_OFFSETS, extract_sub_dsis, selected_pixels, selection_mask
from sequences.dsec.sequence import open_dsec_sequence
from slam import training_data
from slam.training_data import (
    SequenceSelection,
    TrainingDataConfig,
    build_training_samples,
    sequence_samples,
    window_samples,
)
from slam.window_dsi import WindowDsiBuilder

torch.set_num_threads(1)

D = 40  # fewer planes than the paper's 100 keep the DSIs quick; nothing here depends on D


@pytest.fixture(scope="module")
def seq(small_street_root):
    return open_dsec_sequence(small_street_root)


@pytest.fixture(scope="module")
def stereo(seq):
    config = TrainingDataConfig(num_planes=D)
    samples, report = sequence_samples(seq, config, progress=False)
    return config, samples, report


def window_and_gt(seq, config, index):
    builder = WindowDsiBuilder(seq, config.dsi_config())
    t_ref = int(builder.reference_times()[index])
    _, gt = seq.depth_gt.nearest(t_ref, seq.dsi_windows.step_us // 2)
    return builder.build(t_ref), gt


def test_samples_are_the_sub_dsis_and_gt_depth_of_the_selected_pixels(seq, stereo):
    config, samples, report = stereo
    assert report["windows"] == report["windows_used"] == 3 and report["windows_without_gt"] == []
    np.testing.assert_array_equal(np.unique(samples.dsi_index), [0, 1, 2])
    assert samples.sequences == (seq.name,) and samples.outputs == 1
    assert (samples.num_planes, samples.radius, samples.zmin_m, samples.zmax_m) == (D, 3, 4.0, 50.0)
    index = 1
    window, gt = window_and_gt(seq, config, index)
    mine = samples.dsi_index == index
    rows, cols = samples.rows[mine], samples.cols[mine]
    # every selected pixel with ground truth, and only those
    mask = selection_mask(window.fused.votes, pixel_filter("orig", "dsec"))
    all_rows, all_cols = selected_pixels(mask, 3)
    has_gt = np.isfinite(gt[all_rows, all_cols])
    assert 0 < has_gt.sum() < has_gt.size  # the sky has no ground truth
    np.testing.assert_array_equal(rows, all_rows[has_gt])
    np.testing.assert_array_equal(cols, all_cols[has_gt])
    np.testing.assert_array_equal(samples.sub_dsis[mine], extract_sub_dsis(window.fused.votes, rows, cols, 3))
    np.testing.assert_array_equal(samples.targets_m[mine, 0], gt[rows, cols])


def test_multipixel_targets_are_the_3x3_ground_truth_in_neighbour_order(seq):
    config = TrainingDataConfig(num_planes=D, multipixel=True, filter="denser")
    window, gt = window_and_gt(seq, config, 0)
    samples = window_samples(window, gt, "dsec", config, dsi_index=0, name=seq.name)
    assert samples.outputs == 9 and len(samples) > 100
    for k, (dr, dc) in enumerate(NEIGHBOUR_OFFSETS):
        np.testing.assert_array_equal(samples.targets_m[:, k], gt[samples.rows + dr, samples.cols + dc])
    assert np.isfinite(samples.targets_m[:, 4]).all()  # the centre always has ground truth
    assert np.isnan(samples.targets_m).any()  # neighbours on the sky's border do not


def test_monocular_samples_come_from_the_left_dsi(seq):
    config = TrainingDataConfig(num_planes=D, monocular=True)
    window, gt = window_and_gt(seq, config, 2)
    assert set(window.per_camera) == {"left"}
    samples = window_samples(window, gt, "dsec", config, dsi_index=2, name=seq.name)
    left = window.per_camera["left"].votes
    np.testing.assert_array_equal(samples.sub_dsis, extract_sub_dsis(left, samples.rows, samples.cols, 3))
    np.testing.assert_array_equal(samples.dsi_index, 2)


def test_pixel_subset_is_seeded_and_bounded(seq, stereo):
    _, full, _ = stereo
    config = TrainingDataConfig(num_planes=D, max_samples_per_dsi=50, sample_seed=7)
    window, gt = window_and_gt(seq, config, 0)
    a = window_samples(window, gt, "dsec", config, dsi_index=0, name=seq.name)
    b = window_samples(window, gt, "dsec", config, dsi_index=0, name=seq.name)
    assert len(a) == 50
    np.testing.assert_array_equal(a.rows, b.rows)
    np.testing.assert_array_equal(a.cols, b.cols)
    on_full = set(zip(full.rows[full.dsi_index == 0], full.cols[full.dsi_index == 0], strict=True))
    assert set(zip(a.rows, a.cols, strict=True)) <= on_full


def test_dsi_range_and_cache(seq, small_street_root, tmp_path, monkeypatch):
    config = TrainingDataConfig(num_planes=D)
    selection = SequenceSelection(str(small_street_root), dsi_range=(1, None))
    samples, reports = build_training_samples([selection], config, cache_dir=tmp_path, progress=False)
    np.testing.assert_array_equal(np.unique(samples.dsi_index), [1, 2])
    cached = list(tmp_path.glob("*.npz"))
    assert len(cached) == 1 and reports[seq.name]["cache"] == str(cached[0])

    def no_rebuild(*args, **kwargs):
        raise AssertionError("the cache must be used")

    monkeypatch.setattr(training_data, "sequence_samples", no_rebuild)
    again, _ = build_training_samples([selection], config, cache_dir=tmp_path, progress=False)
    for name in ("sub_dsis", "targets_m", "dsi_index", "sequence_index", "rows", "cols"):
        np.testing.assert_array_equal(getattr(again, name), getattr(samples, name))
    assert (again.sequences, again.zmin_m, again.spacing) == (
        samples.sequences,
        samples.zmin_m,
        samples.spacing,
    )


def test_bad_selections_and_missing_ground_truth(seq):
    with pytest.raises(InputError, match="dsi_range"):
        sequence_samples(
            seq, TrainingDataConfig(num_planes=D), SequenceSelection(seq.name, (2, 9)), progress=False
        )
    with pytest.raises(ConfigError, match="dsi_range"):
        SequenceSelection("x", (3, 1))
    with pytest.raises(ConfigError, match="filter"):
        TrainingDataConfig(filter="dense")
    from dataclasses import replace

    with pytest.raises(InputError, match="no ground-truth depth"):
        sequence_samples(replace(seq, depth_gt=None), TrainingDataConfig(num_planes=D), progress=False)
