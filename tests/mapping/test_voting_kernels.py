"""The two-pass voting kernels against a plain Python transcription of EMVS' voting rules.

The reference loops use np.float32 scalars, so they perform the same float32 operations in the same
order as EMVS; the kernels must agree bit for bit, including events that fall off every border.
"""

import numpy as np
import pytest

from mapping.voting_kernels import vote_bilinear, vote_nearest

W, H, D = 23, 17, 4


def reference_votes(x0, y0, starts, scale, shift_x, shift_y, voting):
    votes = np.zeros((D, H, W), np.float32)
    one, half = np.float32(1.0), np.float32(0.5)
    for p in range(len(starts) - 1):
        for k in range(D):
            for e in range(starts[p], starts[p + 1]):
                fx = scale[p, k] * x0[e] + shift_x[p, k]
                fy = scale[p, k] * y0[e] + shift_y[p, k]
                if voting == "nearest":
                    fx, fy = fx + half, fy + half
                if fx < 0 or fy < 0:
                    continue
                ix, iy = int(fx), int(fy)
                if voting == "nearest":
                    if ix < W and iy < H:
                        votes[k, iy, ix] += one
                    continue
                if ix + 1 < W and iy + 1 < H:
                    dx, dy = fx - np.float32(ix), fy - np.float32(iy)
                    votes[k, iy, ix] += (one - dx) * (one - dy)
                    votes[k, iy, ix + 1] += dx * (one - dy)
                    votes[k, iy + 1, ix] += (one - dx) * dy
                    votes[k, iy + 1, ix + 1] += dx * dy
    return votes


@pytest.fixture
def transfer():
    rng = np.random.default_rng(3)
    n = 700
    # Positions well beyond every border, plus exact integers on the last row/column.
    x0 = rng.uniform(-4, W + 4, n).astype(np.float32)
    y0 = rng.uniform(-4, H + 4, n).astype(np.float32)
    x0[:20] = W - 1
    y0[20:40] = H - 1
    x0[40:60] = 0.0
    starts = np.array([0, 256, 300, 555, n], np.int64)  # uneven packets, as the last one may be
    num_packets = len(starts) - 1
    scale = rng.uniform(0.8, 1.2, (num_packets, D)).astype(np.float32)
    scale[:, 0] = 1.0
    shift_x = rng.uniform(-2, 2, (num_packets, D)).astype(np.float32)
    shift_y = rng.uniform(-2, 2, (num_packets, D)).astype(np.float32)
    shift_x[:, 0] = shift_y[:, 0] = 0.0
    return x0, y0, starts, scale, shift_x, shift_y


@pytest.mark.parametrize(("voting", "kernel"), [("bilinear", vote_bilinear), ("nearest", vote_nearest)])
def test_kernel_is_bit_identical_to_reference(transfer, voting, kernel):
    expected = reference_votes(*transfer, voting)
    votes = np.zeros((D, H, W), np.float32)
    kernel(*transfer, votes)
    np.testing.assert_array_equal(votes, expected)
    assert expected.sum() > 100  # the case is not vacuous


def test_bilinear_last_row_and_column_get_only_inner_weight(transfer):
    _, _, _, scale, shift_x, shift_y = transfer
    # One event exactly on the last column of plane 0 (identity transfer): floor(X) + 1 == W, no vote.
    votes = np.zeros((D, H, W), np.float32)
    one_event = (np.float32([W - 1]), np.float32([5.0]), np.array([0, 1], np.int64))
    vote_bilinear(*one_event, scale[:1], shift_x[:1], shift_y[:1], votes)
    assert votes[0].sum() == 0.0
    # Just inside: all weight on the last two columns of row 5.
    vote_bilinear(
        np.float32([W - 1.5]), np.float32([5.0]), one_event[2], scale[:1], shift_x[:1], shift_y[:1], votes
    )
    np.testing.assert_allclose(votes[0, 5, W - 2 :], [0.5, 0.5])
    assert votes[0].sum() == pytest.approx(1.0)


def test_votes_are_added_to_existing_content(transfer):
    fresh = np.zeros((D, H, W), np.float32)
    vote_bilinear(*transfer, fresh)
    votes = np.full((D, H, W), 2.0, np.float32)
    vote_bilinear(*transfer, votes)
    np.testing.assert_allclose(votes, fresh + 2.0, rtol=1e-6)


@pytest.mark.parametrize(("voting", "kernel"), [("bilinear", vote_bilinear), ("nearest", vote_nearest)])
def test_overwrite_replaces_any_content_bit_identically(transfer, voting, kernel):
    expected = reference_votes(*transfer, voting)
    votes = np.full((D, H, W), np.nan, np.float32)  # whatever a reused volume held
    kernel(*transfer, votes, True)
    np.testing.assert_array_equal(votes, expected)
