"""Event images: bilinear votes, saturation, the line-normalised blur, pyramid coordinates."""

import numpy as np
import pytest

from tracking.event_image import blur_normalised, event_image, level_coordinates, splat_bilinear


def test_bilinear_votes_keep_the_mass_and_split_by_distance():
    img = splat_bilinear(np.array([[2.25, 3.5]], np.float32), (6, 6), clamp=None)
    assert img.sum() == pytest.approx(1.0)
    assert img[3, 2] == pytest.approx(0.75 * 0.5) and img[4, 3] == pytest.approx(0.25 * 0.5)
    # outside or NaN events vote nowhere
    out = splat_bilinear(np.array([[-3.0, 1.0], [np.nan, 2.0], [10.0, 1.0]], np.float32), (6, 6), clamp=None)
    assert out.sum() == 0.0


def test_votes_saturate_at_the_clamp():
    xy = np.repeat(np.array([[1.0, 1.0]], np.float32), 10, axis=0)
    assert splat_bilinear(xy, (3, 3)).max() == pytest.approx(1.0)
    assert splat_bilinear(xy, (3, 3), clamp=None).max() == pytest.approx(10.0)


@pytest.mark.parametrize("sigma", [1.0, 1.5, 3.0])
def test_a_one_pixel_line_becomes_a_ridge_of_height_one_whatever_sigma(sigma):
    img = np.zeros((60, 60), np.float32)
    img[:, 30] = 1.0
    out = blur_normalised(img, sigma)
    assert out[30, 30] == pytest.approx(1.0, abs=0.01)
    assert out[30, 30 + int(3.5 * sigma)] < 0.02


def test_pyramid_levels_keep_pixel_centres_at_integers():
    xy = np.array([[0.5, 1.5], [3.5, 5.5]], np.float32)  # the centres of 2x2 blocks at level 0
    np.testing.assert_allclose(level_coordinates(xy, 1), [[0.0, 0.5], [1.5, 2.5]])
    e = event_image(np.array([[10.0, 6.0]], np.float32), (15, 21), 1.0, level=1)
    assert e.shape == (8, 11)
