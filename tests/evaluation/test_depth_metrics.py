"""Depth metrics against hand-computed values, the reference's quirks, and a torch re-implementation.

Expected numbers are worked out by hand in the comments. The 1e-11 the reference adds to both depths
shifts results by ~1e-11 relative, hence ``rel=1e-9`` throughout.
"""

import json
import math

import numpy as np
import pytest

from core.errors import InputError
from evaluation import (
    DSEC_BAD_PIX,
    MVSEC_BAD_PIX,
    DepthMetrics,
    StereoConstants,
    compute_depth_metrics,
    format_metrics_table,
)

REL = 1e-9
# b·f = 100 px·m makes the disparity error e = 100·|1/ẑ − 1/z| easy to do by hand.
UNIT_RIG = StereoConstants(baseline_m=1.0, focal_px=100.0, name="unit")


def approx(value):
    return pytest.approx(value, rel=REL, abs=1e-12)


def test_constants_match_reference():
    assert MVSEC_BAD_PIX == StereoConstants(0.09988137641750752, 226.38018519795807, "mvsec")
    assert DSEC_BAD_PIX == StereoConstants(0.6, 557.2412109375, "dsec")


def test_mae_and_lower_median_on_even_length():
    # errors |ẑ − z| = [1, 2, 3, 4]: mean 10/4 = 2.5; lower median 2 (np.median would give 2.5).
    m = compute_depth_metrics([11.0, 12.0, 13.0, 14.0], [10.0, 10.0, 10.0, 10.0], UNIT_RIG)
    assert m.mae_m == approx(2.5)
    assert m.median_ae_m == approx(2.0)
    assert m.median_ae_m != approx(float(np.median([1.0, 2.0, 3.0, 4.0])))


def test_median_on_odd_length_and_unsorted_input():
    # errors [4, 1, 2] -> sorted [1, 2, 4] -> median 2.
    m = compute_depth_metrics([14.0, 11.0, 12.0], [10.0, 10.0, 10.0], UNIT_RIG)
    assert m.median_ae_m == approx(2.0)
    assert m.mae_m == approx(7.0 / 3.0)


def test_aerr_rel_divides_by_estimate():
    # z = [1, 2], ẑ = [2, 4]: |ẑ − z| = [1, 2].
    # by the estimate: (1/2 + 2/4) / 2 = 0.5 -> 50 %;  by the GT it would be (1/1 + 2/2) / 2 = 1 -> 100 %.
    m = compute_depth_metrics([2.0, 4.0], [1.0, 2.0], UNIT_RIG)
    assert m.aerr_rel_pct == approx(50.0)
    assert m.aerr_rel_pct != approx(100.0)


def test_silog_has_no_sqrt_and_is_scale_invariant():
    ln2 = math.log(2.0)
    # z = [1, 2, 4], ẑ = [1, 1, 1]: d = ln z − ln ẑ = [0, ln2, 2 ln2].
    # mean(d²) = 5/3 ln²2, mean(d)² = ln²2 -> SILog = 2/3 ln²2 ≈ 0.3203; log RMSE = sqrt(5/3)·ln2.
    m = compute_depth_metrics([1.0, 1.0, 1.0], [1.0, 2.0, 4.0], UNIT_RIG)
    assert m.silog == approx(2.0 / 3.0 * ln2**2)
    assert m.silog != approx(math.sqrt(2.0 / 3.0) * ln2)  # a sqrt would give this instead
    assert m.log_rmse == approx(math.sqrt(5.0 / 3.0) * ln2)

    # ẑ ×2: d = [−ln2, 0, ln2]; SILog = 2/3 ln²2 − 0 unchanged, log RMSE = sqrt(2/3)·ln2 changes.
    scaled = compute_depth_metrics([2.0, 2.0, 2.0], [1.0, 2.0, 4.0], UNIT_RIG)
    assert scaled.silog == approx(m.silog)
    assert scaled.log_rmse == approx(math.sqrt(2.0 / 3.0) * ln2)
    assert scaled.log_rmse != approx(m.log_rmse)


def test_bad_pix_needs_both_conditions():
    # With b·f = 100: e = 100·|1/ẑ − 1/z| (bad if > 5 px), e_rel = |1/ẑ − 1/z|·z (bad if > 0.05).
    # A: z=10,  ẑ=5:    |0.2 − 0.1| = 0.1;           e = 10   > 5, e_rel = 1.0  > 0.05 -> bad
    # B: z=0.52, ẑ=0.5: |2 − 1/0.52| = 0.02/0.26 ≈ 0.0769; e ≈ 7.69 > 5, e_rel = 0.04 -> not bad
    # C: z=100, ẑ=50:   |0.02 − 0.01| = 0.01;        e = 1   <= 5, e_rel = 1.0 > 0.05 -> not bad
    # D: z=10,  ẑ=10:   0 -> not bad.                1 bad of 4 -> 25 %.
    est = [5.0, 0.5, 50.0, 10.0]
    gt = [10.0, 0.52, 100.0, 10.0]
    assert compute_depth_metrics(est, gt, UNIT_RIG).bad_pix_pct == approx(25.0)
    # Each of B and C alone fails exactly one condition, so neither is bad on its own.
    assert compute_depth_metrics(est[1:2], gt[1:2], UNIT_RIG).bad_pix_pct == 0.0
    assert compute_depth_metrics(est[2:3], gt[2:3], UNIT_RIG).bad_pix_pct == 0.0
    # Either condition alone would have flagged 2 of 4 entries.
    inv = np.abs(1 / np.array(est) - 1 / np.array(gt))
    assert np.mean(inv * 100 > 5) == 0.5 and np.mean(inv * np.array(gt) > 0.05) == 0.5


def test_bad_pix_uses_stereo_constants():
    # MVSEC b·f = 0.09988137641750752 · 226.38018519795807 ≈ 22.611 px·m.
    # z = 2, ẑ = 1: |1 − 0.5| = 0.5 -> e ≈ 11.3 px > 5, e_rel = 1 -> bad.
    # z = 20, ẑ = 10: |0.1 − 0.05| = 0.05 -> e ≈ 1.13 px -> not bad.
    m = compute_depth_metrics([1.0, 10.0], [2.0, 20.0], MVSEC_BAD_PIX)
    assert m.bad_pix_pct == approx(50.0)
    # DSEC b·f = 0.6 · 557.24 ≈ 334.3 px·m: z = 20, ẑ = 10 -> e ≈ 16.7 px -> bad too.
    assert compute_depth_metrics([1.0, 10.0], [2.0, 20.0], DSEC_BAD_PIX).bad_pix_pct == approx(100.0)


def test_deltas_at_boundary_straddling_ratios():
    # Thresholds 1.25, 1.5625, 1.953125. z = 1, ratios max(ẑ/z, z/ẑ):
    #   1.2499 (ẑ above z), 1.2501 (ẑ = 1/1.2501, below z), 1.5624, 1.5626, 1.9531, 1.9532.
    # δ1: {1.2499} = 1/6;  δ2: {1.2499, 1.2501, 1.5624} = 3/6;  δ3: + {1.5626, 1.9531} = 5/6.
    est = [1.2499, 1.0 / 1.2501, 1.5624, 1.5626, 1.9531, 1.9532]
    m = compute_depth_metrics(est, np.ones(6), UNIT_RIG)
    assert m.delta1_pct == approx(100.0 / 6.0)
    assert m.delta2_pct == approx(50.0)
    assert m.delta3_pct == approx(500.0 / 6.0)


def test_nan_and_nonpositive_gt_are_excluded_and_counted_apart_from_n_points():
    # Only entries 0 and 4 have GT > 0 and an estimate: errors |2−1| = 1 and |5−3| = 2.
    # MAE = 1.5, lower median of [1, 2] = 1.
    est = np.array([2.0, 5.0, np.nan, 7.0, 5.0, 3.0])
    gt = np.array([1.0, np.nan, 2.0, 0.0, 3.0, -1.0])
    m = compute_depth_metrics(est, gt, UNIT_RIG)
    assert (m.n_valid, m.n_points) == (2, 2)
    assert m.mae_m == approx(1.5)
    assert m.median_ae_m == approx(1.0)
    # n_points counts every pixel that got a depth, GT or not; metrics are unaffected.
    m10 = compute_depth_metrics(est, gt, UNIT_RIG, n_points=10)
    assert (m10.n_valid, m10.n_points) == (2, 10)
    assert m10.mae_m == m.mae_m


def test_any_shape_is_accepted():
    est = np.array([[11.0, 12.0], [13.0, 14.0]])
    m = compute_depth_metrics(est, np.full((2, 2), 10.0), UNIT_RIG)
    assert m.mae_m == approx(2.5) and m.n_valid == 4


def test_no_valid_entry_gives_nan_metrics_and_warns():
    with pytest.warns(RuntimeWarning, match="no entry"):
        m = compute_depth_metrics([1.0, np.nan], [np.nan, 2.0], UNIT_RIG, n_points=7)
    assert m.n_valid == 0 and m.n_points == 7
    assert all(math.isnan(v) for k, v in m.to_dict().items() if k not in ("n_valid", "n_points"))


def test_shape_mismatch_raises_naming_both_shapes():
    with pytest.raises(InputError, match=r"estimate_m \(3,\).*gt_m \(2,\)"):
        compute_depth_metrics(np.ones(3), np.ones(2), UNIT_RIG)


@pytest.mark.parametrize(
    ("est", "gt", "n_points", "match"),
    [
        ([1.0], [1.0], -1, "n_points"),
        ([1.0], [1.0], 2.5, "n_points"),
        ([-1.0], [1.0], None, "estimate_m"),
        ([np.inf], [1.0], None, "estimate_m"),
        ([1.0], [np.inf], None, "gt_m"),
        (["a"], [1.0], None, "estimate_m"),
    ],
)
def test_bad_inputs_raise_input_error(est, gt, n_points, match):
    with pytest.raises(InputError, match=match):
        compute_depth_metrics(est, gt, UNIT_RIG, n_points=n_points)


def test_stereo_constants_validate():
    with pytest.raises(InputError, match="baseline_m"):
        StereoConstants(0.0, 100.0, "x")
    with pytest.raises(InputError, match="focal_px"):
        StereoConstants(1.0, float("nan"), "x")


def test_dict_round_trip_through_json():
    m = compute_depth_metrics([11.0, 12.0, 13.0, 14.0], [10.0, 10.0, 10.0, 10.0], UNIT_RIG, n_points=9)
    d = m.to_dict()
    assert list(d) == [
        "mae_m", "median_ae_m", "bad_pix_pct", "silog", "aerr_rel_pct", "log_rmse",
        "delta1_pct", "delta2_pct", "delta3_pct", "n_points", "n_valid",
    ]  # fmt: skip
    assert type(d["mae_m"]) is float and type(d["n_points"]) is int
    assert DepthMetrics.from_dict(json.loads(json.dumps(d))) == m
    with pytest.raises(InputError, match="missing"):
        DepthMetrics.from_dict({"mae_m": 1.0})


# EMVS row of the paper's MVSEC table (in SI / raw units): 33.78 cm, 14.35 cm, 3.84 %, 4.20, ...
EMVS = DepthMetrics(
    mae_m=0.3378,
    median_ae_m=0.1435,
    bad_pix_pct=3.84,
    silog=0.0420,
    aerr_rel_pct=12.74,
    log_rmse=0.2072,
    delta1_pct=84.75,
    delta2_pct=94.87,
    delta3_pct=97.99,
    n_points=1_270_000,
    n_valid=1_000_000,
)


def test_table_header_and_row_match_the_paper():
    table = format_metrics_table({"EMVS": EMVS}, length_unit="cm", title="MVSEC")
    lines = table.splitlines()
    assert lines[0] == "**MVSEC**"
    assert lines[2] == (
        "| Method | Mean Err [cm] | Median Err [cm] | bad-pix [%] | SILog Err [×100] | AErrR [%] "
        "| log RMSE [×100] | δ<1.25 [%] | δ<1.25² [%] | δ<1.25³ [%] | #Points [million] |"
    )
    assert lines[4] == (
        "| EMVS | 33.78 | 14.35 | 3.84 | 4.20 | 12.74 | 20.72 | 84.75 | 94.87 | 97.99 | 1.2700 |"
    )


def test_table_cm_values_are_100_times_m_values_and_nan_is_a_dash():
    dsec_like = DepthMetrics(5.64, 2.52, 13.68, 0.1323, 25.52, 0.3649, 72.56, 87.12, math.nan, 1_310_000, 5)
    rows = [("EMVS", dsec_like)]
    m_row = format_metrics_table(rows, length_unit="m").splitlines()[2].split(" | ")
    cm_row = format_metrics_table(rows, length_unit="cm").splitlines()[2].split(" | ")
    assert m_row[1:3] == ["5.64", "2.52"]
    assert cm_row[1:3] == ["564.00", "252.00"]
    assert m_row[3:] == cm_row[3:]  # only the length columns change
    assert m_row[9] == "–"
    assert "[m]" in format_metrics_table(rows).splitlines()[0]


def test_table_rejects_bad_unit_and_rows():
    with pytest.raises(InputError, match="length_unit"):
        format_metrics_table({"EMVS": EMVS}, length_unit="mm")
    with pytest.raises(InputError, match="rows"):
        format_metrics_table([("EMVS", 1.0)])


def _torch_reference(est: np.ndarray, gt: np.ndarray, b: float, f: float) -> dict[str, float]:
    """Independent torch version of the reference ``compute_metrics`` (float64)."""
    torch = pytest.importorskip("torch")
    z_hat = torch.from_numpy(est) + 1e-11
    z = torch.from_numpy(gt) + 1e-11
    err = (z_hat - z).abs()
    inv_err = (1 / z_hat - 1 / z).abs()
    d = torch.log(z) - torch.log(z_hat)
    n = z.numel()
    ratio = torch.maximum(z_hat / z, z / z_hat)
    return {
        "mae_m": err.mean().item(),
        "median_ae_m": torch.median(err).item(),  # torch returns the lower middle value
        "bad_pix_pct": 100 * ((inv_err * b * f > 5) & (inv_err * z > 0.05)).double().mean().item(),
        "silog": ((d**2).sum() / n - d.sum() ** 2 / n**2).item(),
        "aerr_rel_pct": 100 * (err / z_hat).mean().item(),
        "log_rmse": torch.sqrt((d**2).mean()).item(),
        **{f"delta{k}_pct": 100 * (ratio < 1.25**k).double().mean().item() for k in (1, 2, 3)},
    }


def test_matches_independent_torch_implementation_on_random_data():
    rng = np.random.default_rng(0)
    n = 10_000  # even, so the lower-median convention matters
    gt = rng.uniform(4.0, 50.0, n)
    est = gt * np.exp(rng.normal(0.0, 0.3, n))
    expected = _torch_reference(est, gt, DSEC_BAD_PIX.baseline_m, DSEC_BAD_PIX.focal_px)
    got = compute_depth_metrics(est, gt, DSEC_BAD_PIX).to_dict()
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, rel=1e-9), key
    assert got["n_valid"] == got["n_points"] == n
