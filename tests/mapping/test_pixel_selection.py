"""Pixel selection shared by MC-EMVS and DERD-Net: confidence, 8-bit scaling, adaptive threshold."""

import math

import cv2
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from core.errors import ConfigError, InputError
from mapping.pixel_selection import (
    PIXEL_FILTERS,
    PixelFilter,
    adaptive_threshold_mask,
    border_mask,
    confidence_and_argmax,
    confidence_to_u8,
    pixel_filter,
)

# --- confidence_and_argmax ------------------------------------------------------------------------


def test_confidence_and_argmax_with_explicit_ties():
    votes = np.zeros((4, 2, 3), np.float32)
    votes[:, 0, 0] = [1, 5, 5, 2]  # tie between planes 1 and 2 -> 1
    votes[:, 0, 1] = [3, 3, 3, 3]  # all equal -> 0
    votes[:, 0, 2] = [0, 0, 0, 7]  # peak on the last plane
    votes[:, 1, 0] = [0, 0, 0, 0]  # empty ray -> 0
    votes[:, 1, 1] = [2, 1, 4, 4]  # tie between planes 2 and 3 -> 2
    votes[:, 1, 2] = [9, 0, 9, 0]  # tie between planes 0 and 2 -> 0
    conf, index = confidence_and_argmax(votes)
    np.testing.assert_array_equal(conf, [[5, 3, 7], [0, 4, 9]])
    np.testing.assert_array_equal(index, [[1, 0, 3], [0, 2, 0]])
    assert conf.dtype == np.float32 and index.dtype == np.int16


def test_confidence_and_argmax_against_a_loop_on_random_integer_votes():
    rng = np.random.default_rng(0)
    votes = rng.integers(0, 4, size=(7, 9, 11)).astype(np.float32)  # many ties
    conf, index = confidence_and_argmax(votes)
    for y in range(9):
        for x in range(11):
            ray = votes[:, y, x].tolist()
            best = max(ray)
            assert conf[y, x] == best
            assert index[y, x] == ray.index(best)  # first occurrence


def test_all_zero_dsi_gives_zero_confidence_and_index():
    conf, index = confidence_and_argmax(np.zeros((5, 3, 4), np.float32))
    assert not conf.any() and not index.any()


@pytest.mark.parametrize("votes", [np.zeros((5, 3, 4)), np.zeros((3, 4), np.float32)])
def test_confidence_and_argmax_rejects_bad_volumes(votes):
    with pytest.raises(InputError, match=r"\(D, H, W\) float32"):
        confidence_and_argmax(votes)


# --- confidence_to_u8 -----------------------------------------------------------------------------


def test_confidence_to_u8_per_map_scaling():
    conf = np.array([[0, 1, 2], [3, 4, 8]], np.float32)
    # 255 c / 8: 0, 31.875, 63.75, 95.625, 127.5, 255 -> round half to even
    np.testing.assert_array_equal(confidence_to_u8(conf), [[0, 32, 64], [96, 128, 255]])


def test_confidence_to_u8_pinned_max_confidence_and_half_to_even():
    # Brief example: max c = 10 pinned to 20 -> 10 * 255 / 20 = 127.5 -> 128.
    conf = np.array([[0.0, 10.0]], np.float32)
    np.testing.assert_array_equal(confidence_to_u8(conf, max_confidence=20.0), [[0, 128]])
    # Pinned to 510: every value scales by exactly 0.5, so .5 cases are exact.
    conf = np.array([[0, 1, 3, 5, 253, 255, 300]], np.float32)
    expected = [[0, 0, 2, 2, 126, 128, 150]]  # 0.5 -> 0, 1.5 -> 2, 2.5 -> 2, 126.5 -> 126, 127.5 -> 128
    np.testing.assert_array_equal(confidence_to_u8(conf, max_confidence=510.0), expected)
    assert [int(np.around(x)) for x in (0.5, 1.5, 2.5, 126.5, 127.5)] == [0, 2, 2, 126, 128]


def test_confidence_to_u8_pin_below_the_map_maximum_is_ignored():
    conf = np.array([[2.0, 4.0]], np.float32)
    np.testing.assert_array_equal(confidence_to_u8(conf, max_confidence=1.0), [[128, 255]])


def test_confidence_to_u8_zero_map_is_zero():
    out = confidence_to_u8(np.zeros((3, 4), np.float32))
    assert out.dtype == np.uint8 and out.shape == (3, 4) and not out.any()
    assert not confidence_to_u8(np.zeros((3, 4), np.float32), max_confidence=0.0).any()


def test_confidence_to_u8_rejects_negative_pin():
    with pytest.raises(ConfigError, match="max_confidence"):
        confidence_to_u8(np.ones((2, 2), np.float32), max_confidence=-1.0)


# --- presets --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "dataset", "block", "c"),
    [
        ("orig", "mvsec", 5, -14),
        ("orig", "dsec", 5, -4),
        ("denser", "mvsec", 9, -10),
        ("denser", "dsec", 9, -2),
    ],
)
def test_presets(name, dataset, block, c):
    f = pixel_filter(name, dataset)
    assert (f.block_size, f.c) == (block, c)
    assert f.name == ("F_orig" if name == "orig" else "F_denser")


def test_unknown_preset_raises():
    with pytest.raises(ConfigError, match="no pixel filter preset"):
        pixel_filter("dense", "mvsec")
    with pytest.raises(ConfigError, match="no pixel filter preset"):
        pixel_filter("orig", "kitti")


@pytest.mark.parametrize("block", [0, 1, 2, 4, 8, -3])
def test_invalid_block_size_raises(block):
    with pytest.raises(ConfigError, match="block_size"):
        PixelFilter(block, -5)


# --- adaptive threshold ---------------------------------------------------------------------------


def smooth_plus_peaks(seed, shape=(48, 64)):
    rng = np.random.default_rng(seed)
    smooth = gaussian_filter(rng.normal(size=shape), 3.0)
    smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min()) * 120
    img = smooth.copy()
    peaks = rng.random(shape) < 0.06
    img[peaks] += rng.uniform(5, 135, peaks.sum())
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def gaussian_kernel_1d(block):
    """The documented Gaussian of getGaussianKernel(block, sigma <= 0): [1, 4, 6, 4, 1] / 16 for 5,
    sigma = 0.3 ((block - 1) / 2 - 1) + 0.8 (1.7 for 9) otherwise."""
    if block == 5:
        return np.array([1, 4, 6, 4, 1], np.float64) / 16
    sigma = 0.3 * ((block - 1) * 0.5 - 1) + 0.8
    i = np.arange(block) - (block - 1) / 2
    k = np.exp(-(i * i) / (2 * sigma * sigma))
    return k / k.sum()


def numpy_adaptive_threshold(c8, block, c):
    """keep iff c8 - round(GaussianBlur(c8)) > -ceil(C), with replicated borders.

    Returns the mask and the unrounded Gaussian mean.
    """
    k = gaussian_kernel_1d(block)
    r = block // 2
    padded = np.pad(c8.astype(np.float64), r, mode="edge")
    h, w = c8.shape
    rows = sum(k[i] * padded[:, i : i + w] for i in range(block))
    blurred = sum(k[i] * rows[i : i + h, :] for i in range(block))
    mean = np.clip(np.rint(blurred), 0, 255)
    return c8.astype(np.int64) - mean > -math.ceil(c), blurred


@pytest.mark.parametrize("key", sorted(PIXEL_FILTERS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_adaptive_threshold_is_opencv_and_the_documented_rule(key, seed):
    f = PIXEL_FILTERS[key]
    c8 = smooth_plus_peaks(seed)
    mask = adaptive_threshold_mask(c8, f)
    assert mask.dtype == bool and mask.shape == c8.shape
    direct = cv2.adaptiveThreshold(
        c8, 255, cv2.ADAPTIVE_THRESH_GAUSSIAN_C, cv2.THRESH_BINARY, f.block_size, f.c
    )
    np.testing.assert_array_equal(mask, direct > 0)
    reference, blurred = numpy_adaptive_threshold(c8, f.block_size, f.c)
    # OpenCV's own (fixed-point-derived) kernel differs slightly from the ideal Gaussian for 9x9, so a
    # few pixels whose mean lies near a rounding boundary (x.5) may flip; none may flip elsewhere.
    mismatch = mask != reference
    assert np.count_nonzero(mismatch) <= 5
    distance_to_half = np.abs(blurred - np.floor(blurred) - 0.5)
    assert np.all(distance_to_half[mismatch] < 0.3)
    if f.block_size == 5:  # [1, 4, 6, 4, 1] / 16 is exact in binary: no mismatch at all
        assert not mismatch.any()
    # The selection is neither empty nor everything.
    assert 20 < mask.sum() < 0.5 * mask.size


def test_adaptive_threshold_fractional_c_uses_its_ceiling():
    c8 = smooth_plus_peaks(7)
    # C = -4.5 keeps c8 - mean > -ceil(-4.5) = 4, i.e. the same as C = -4.
    np.testing.assert_array_equal(
        adaptive_threshold_mask(c8, PixelFilter(5, -4.5)), adaptive_threshold_mask(c8, PixelFilter(5, -4))
    )
    assert not np.array_equal(
        adaptive_threshold_mask(c8, PixelFilter(5, -5)), adaptive_threshold_mask(c8, PixelFilter(5, -4))
    )


def test_adaptive_threshold_single_peak_by_hand():
    c8 = np.zeros((9, 9), np.uint8)
    c8[4, 4] = 100
    # 5x5 kernel: the mean at the peak is 100 * (6/16)^2 = 14.06 -> 14; 100 - 14 = 86.
    mask = adaptive_threshold_mask(c8, PixelFilter(5, -85))
    expected = np.zeros((9, 9), bool)
    expected[4, 4] = True
    np.testing.assert_array_equal(mask, expected)
    assert not adaptive_threshold_mask(c8, PixelFilter(5, -86)).any()


def test_adaptive_threshold_rejects_non_u8():
    with pytest.raises(InputError, match="uint8"):
        adaptive_threshold_mask(np.zeros((4, 4), np.float32), PixelFilter(5, -4))


def test_border_mask():
    mask = border_mask((6, 8), 2)
    expected = np.zeros((6, 8), bool)
    expected[2:4, 2:6] = True
    np.testing.assert_array_equal(mask, expected)
    assert not border_mask((6, 8), 3).any()
    assert border_mask((6, 8), 0).all()
