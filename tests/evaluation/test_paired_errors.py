"""Paired errors: two depth maps compared on exactly the pixels both estimated (evaluation.paired_errors)."""

import math

import numpy as np
import pytest

from core.errors import InputError
from evaluation.paired_errors import PairedError, paired_error, pool_paired_errors

NAN = np.nan


def test_only_pixels_with_both_estimates_and_valid_gt_count():
    gt = np.array([[10.0, 20.0, 30.0], [40.0, NAN, 0.0]])
    estimate = np.array([[11.0, NAN, 27.0], [44.0, 5.0, 5.0]])
    reference = np.array([[13.0, 25.0, NAN], [30.0, 5.0, 5.0]])
    # both finite with GT > 0: (0, 0) and (1, 0); (1, 1) has NaN GT, (1, 2) GT 0
    p = paired_error(estimate, reference, gt)
    assert p.n_points == 2
    assert p.mae_m == pytest.approx((1.0 + 4.0) / 2)
    assert p.reference_mae_m == pytest.approx((3.0 + 10.0) / 2)
    assert p.ratio == pytest.approx(2.5 / 6.5)
    assert p.to_dict() == {
        "n_points": 2,
        "mae_m": 2.5,
        "reference_mae_m": 6.5,
        "ratio": pytest.approx(2.5 / 6.5),
    }


def test_pooling_weights_windows_by_their_pixels():
    a = paired_error(np.array([1.0, 2.0, 3.0]), np.array([2.0, 2.0, 2.0]), np.array([1.0, 1.0, 1.0]))
    b = paired_error(np.array([5.0]), np.array([9.0]), np.array([4.0]))
    pooled = pool_paired_errors([a, b, PairedError(0, math.nan, math.nan)])
    # as if the four pixels were one set: errors 0, 1, 2, 1 against 1, 1, 1, 5
    assert pooled.n_points == 4
    assert pooled.mae_m == pytest.approx(1.0)
    assert pooled.reference_mae_m == pytest.approx(2.0)
    assert pooled.ratio == pytest.approx(0.5)


def test_no_common_pixel_gives_nan_not_a_crash():
    p = paired_error(np.array([1.0, NAN]), np.array([NAN, 2.0]), np.array([1.0, 2.0]))
    assert p.n_points == 0 and math.isnan(p.mae_m) and math.isnan(p.ratio)
    assert p.to_dict() == {"n_points": 0, "mae_m": None, "reference_mae_m": None, "ratio": None}
    assert pool_paired_errors([]).n_points == 0


def test_maps_of_different_shapes_are_refused():
    with pytest.raises(InputError, match=r"one shape.*reference \(2, 2\)"):
        paired_error(np.ones((2, 3)), np.ones((2, 2)), np.ones((2, 3)))
