"""Sub-DSI extraction for DERD-Net: gather, near-first flip, per-Sub-DSI max normalisation, border."""

import numba
import numpy as np
import pytest
import torch

from core.errors import InputError
from mapping.derdnet import (
    confidence_and_sub_dsis,
    extract_sub_dsis,
    gather_sub_dsis,
    normalise_by_max,
    selected_pixels,
    selection_mask,
)
from mapping.pixel_selection import PixelFilter, border_mask, confidence_and_argmax

torch.set_num_threads(1)


def loop_sub_dsis(votes, rows, cols, r, *, flip, normalise):
    """The plain definition: slice, optionally reverse the planes, divide by the max when > 0."""
    out = []
    for row, col in zip(rows, cols, strict=True):
        sub = votes[:, row - r : row + r + 1, col - r : col + r + 1].copy()
        if flip:
            sub = sub[::-1].copy()
        if normalise and sub.max() > 0:
            sub = sub / sub.max()
        out.append(sub)
    return np.array(out, np.float32).reshape(len(rows), votes.shape[0], 2 * r + 1, 2 * r + 1)


@pytest.mark.parametrize("radius", [2, 3, 4])
def test_extraction_matches_a_plain_loop(radius):
    rng = np.random.default_rng(radius)
    votes = (rng.random((13, 20, 24)) * 9).astype(np.float32)
    votes[:, 8:, 10:] = 0.0  # a region of empty Sub-DSIs: the zero-max guard
    rows = rng.integers(radius, 20 - radius, 40)
    cols = rng.integers(radius, 24 - radius, 40)
    rows[:3], cols[:3] = [radius, 19 - radius, 15], [radius, 23 - radius, 18]  # both extremes, one empty
    got = extract_sub_dsis(votes, rows, cols, radius)
    assert got.shape == (40, 13, 2 * radius + 1, 2 * radius + 1) and got.dtype == np.float32
    assert got.flags.c_contiguous
    np.testing.assert_array_equal(got, loop_sub_dsis(votes, rows, cols, radius, flip=True, normalise=True))
    raw = gather_sub_dsis(votes, rows, cols, radius)
    np.testing.assert_array_equal(raw, loop_sub_dsis(votes, rows, cols, radius, flip=False, normalise=False))
    assert not np.any(np.isnan(got)) and np.all(got[2] == 0)


def test_depth_axis_is_flipped_to_near_first():
    # our plane k (0 = farthest) holds k + 1; near-first index d = D-1-k holds D - d
    num_planes = 10
    votes = np.broadcast_to(np.arange(1, num_planes + 1, dtype=np.float32)[:, None, None], (10, 9, 9)).copy()
    sub = extract_sub_dsis(votes, np.array([4]), np.array([4]), 3)
    np.testing.assert_allclose(sub[0, :, 3, 3], (num_planes - np.arange(num_planes)) / num_planes)
    assert sub[0, 0, 0, 0] == 1.0  # the nearest plane (our last) comes first


def test_each_sub_dsi_is_divided_by_its_own_maximum():
    votes = np.zeros((4, 9, 12), np.float32)
    votes[1, 4, 3] = 8.0  # Sub-DSI around (4, 3) peaks at 8
    votes[2, 4, 8] = 0.5  # Sub-DSI around (4, 8) peaks at 0.5 (its window misses the 8)
    votes[0, 5, 8] = 0.25
    sub = extract_sub_dsis(votes, np.array([4, 4]), np.array([3, 8]), 3)
    assert sub[0].max() == 1.0 and sub[1].max() == 1.0
    assert sub[1, 3, 4, 3] == 0.5  # 0.25 / 0.5, on our plane 0 = near-first index 3
    # scale invariance: the network sees the same input for a DSI with 10x the events
    np.testing.assert_allclose(
        extract_sub_dsis(votes * 10, np.array([4]), np.array([3]), 3), sub[:1], rtol=1e-6
    )


def test_normalise_by_max_known_values_and_zero_guard():
    x = np.array([[[2.0, 4.0]], [[0.0, 0.0]], [[0.0, 3.0]]], np.float32)
    np.testing.assert_array_equal(normalise_by_max(x), [[[0.5, 1.0]], [[0.0, 0.0]], [[0.0, 1.0]]])
    assert normalise_by_max(np.zeros((0, 5, 3, 3), np.float32)).shape == (0, 5, 3, 3)


def test_selected_pixels_drop_the_border_in_row_major_order():
    mask = np.ones((9, 10), bool)
    rows, cols = selected_pixels(mask, 3)
    assert rows.dtype == np.int64
    np.testing.assert_array_equal(rows, np.repeat([3, 4, 5], 4))
    np.testing.assert_array_equal(cols, np.tile([3, 4, 5, 6], 3))
    assert selected_pixels(np.zeros((9, 10), bool), 3)[0].size == 0
    assert selected_pixels(mask, 5)[0].size == 0  # no interior left
    random_mask = np.random.default_rng(3).random((30, 41)) < 0.3
    for radius in (0, 1, 4):
        expected = np.nonzero(random_mask & border_mask(random_mask.shape, radius))
        got = selected_pixels(random_mask.astype(np.uint8), radius)
        np.testing.assert_array_equal(got[0], expected[0])
        np.testing.assert_array_equal(got[1], expected[1])


def test_selection_mask_keeps_a_bright_interior_pixel_and_drops_border_ones():
    votes = np.zeros((5, 12, 14), np.float32)
    votes[2, 6, 7] = 50.0  # interior peak
    votes[2, 1, 2] = 50.0  # as bright, but inside the 3-px border
    mask = selection_mask(votes, PixelFilter(5, -4))
    assert mask.shape == (12, 14)
    assert mask[6, 7] and not mask[1, 2]
    assert mask.sum() == 1


def test_centres_too_close_to_the_border_raise():
    votes = np.zeros((3, 10, 10), np.float32)
    with pytest.raises(InputError, match="at least 3 px inside"):
        extract_sub_dsis(votes, np.array([2]), np.array([5]), 3)
    with pytest.raises(InputError, match="at least 3 px inside"):
        extract_sub_dsis(votes, np.array([5]), np.array([7]), 3)
    with pytest.raises(InputError, match="same length"):
        extract_sub_dsis(votes, np.array([5, 5]), np.array([5]), 3)
    with pytest.raises(InputError, match=r"\(D, H, W\)"):
        extract_sub_dsis(votes[0], np.array([5]), np.array([5]), 3)


@pytest.mark.parametrize("radius", [2, 3, 4])
@pytest.mark.parametrize("threads", [1, 2])
def test_one_pass_confidence_and_sub_dsis_equal_the_two_passes(radius, threads):
    rng = np.random.default_rng(10 + radius)
    votes = (rng.random((17, 30, 26)) ** 3 * 9).astype(np.float32)
    votes[:, 12:, 14:] = 0.0  # empty Sub-DSIs: the zero-max guard
    rows = rng.integers(radius, 30 - radius, 60)  # unsorted, with repeats
    cols = rng.integers(radius, 26 - radius, 60)
    rows[:3], cols[:3] = [radius, 29 - radius, 20], [radius, 25 - radius, 20]
    expected_conf = confidence_and_argmax(votes)[0]
    expected = extract_sub_dsis(votes, rows, cols, radius)
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        for r, c in ((rows, cols), (np.sort(rows), cols[np.argsort(rows, kind="stable")])):
            conf, sub = confidence_and_sub_dsis(votes, r, c, radius)
            np.testing.assert_array_equal(conf, expected_conf)
            np.testing.assert_array_equal(sub, extract_sub_dsis(votes, r, c, radius))
            again_conf, again = confidence_and_sub_dsis(votes, r, c, radius, confidence=conf)
            assert again_conf is conf
            np.testing.assert_array_equal(again, sub)
    finally:
        numba.set_num_threads(old)
    assert sub.shape == expected.shape and sub.dtype == np.float32
    assert np.all(confidence_and_sub_dsis(votes, rows[:2], cols[:2], radius)[1][1] == 0)  # empty one
    conf, none = confidence_and_sub_dsis(votes, rows[:0], cols[:0], radius)
    assert none.shape == (0, 17, 2 * radius + 1, 2 * radius + 1)
    np.testing.assert_array_equal(conf, expected_conf)


def test_one_pass_rejects_a_confidence_map_of_another_dsi():
    votes = np.ones((3, 10, 10), np.float32)
    with pytest.raises(InputError, match="confidence must be the DSI's"):
        confidence_and_sub_dsis(
            votes, np.array([5]), np.array([5]), 3, confidence=np.ones((9, 10), np.float32)
        )
    with pytest.raises(InputError, match="at least 3 px inside"):
        confidence_and_sub_dsis(votes, np.array([2]), np.array([5]), 3)
