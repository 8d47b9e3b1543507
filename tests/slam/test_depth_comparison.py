"""The paper's depth comparison on the small synthetic street (slam.depth_comparison).

Known answers: the argmax rows equal window_dsi + argmax_depth + compute_depth_metrics run by hand;
the DERD-Net maps equal mapping.derdnet.predict_depth; an ensemble of two identical members equals
the member. The official DSEC checkpoints (when ../shared has them) must run and give finite errors.
"""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from core.errors import ConfigError, InputError
from evaluation import compute_depth_metrics
from mapping import ArgmaxDepthConfig, argmax_depth, morphological_filter, pixel_filter
from mapping.derdnet import (
    DerdNet,
    DerdNetMetadata,
    load_checkpoint,
    predict_depth,
    save_checkpoint,
    selection_mask,
)
from sequences.dsec.sequence import open_dsec_sequence
from slam.depth_comparison import (
    CAMERA_SETUPS,
    FILTERS,
    METHODS,
    ComparisonConfig,
    ComparisonWeights,
    bad_pix_constants,
    default_weights,
    run_depth_comparison,
)
from slam.window_dsi import DsiConfig, WindowDsiBuilder

OFFICIAL = Path(__file__).resolve().parents[3] / "shared" / "reference" / "derd-net" / "dsec" / "dsec_half1"
TEN_METRICS = (
    "mae_m",
    "median_ae_m",
    "bad_pix_pct",
    "silog",
    "aerr_rel_pct",
    "log_rmse",
    "delta1_pct",
    "delta2_pct",
    "delta3_pct",
    "n_points",
)
# D = 20 keeps the tiny networks' Conv3d (the CPU cost) small; the official test uses the paper's D = 100
D = 20
CONFIG = ComparisonConfig(num_planes=D, num_threads=1)


def tiny_checkpoint(path: Path, outputs: int, seed: int, *, zmin=4.0, zmax=50.0, num_planes=D):
    """A randomly initialised, tiny (hidden 8) DERD-Net saved with its sidecar and loaded back."""
    torch.manual_seed(seed)
    net = DerdNet(3, outputs, channels=2, hidden=8)
    meta = DerdNetMetadata(3, outputs, num_planes, zmin, zmax, "inverse", trained_on="random init (test)")
    return load_checkpoint(save_checkpoint(path, net, meta))


@pytest.fixture(scope="module")
def street(small_street_root):
    torch.set_num_threads(1)
    return open_dsec_sequence(small_street_root)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny_weights")
    return {
        "single": (tiny_checkpoint(d / "s_even.pth", 1, 0), tiny_checkpoint(d / "s_odd.pth", 1, 1)),
        "multi": (tiny_checkpoint(d / "m_even.pth", 9, 2), tiny_checkpoint(d / "m_odd.pth", 9, 3)),
    }


@pytest.fixture(scope="module")
def result(street, tiny):
    weights = ComparisonWeights(single=tiny["single"], multi=tiny["multi"])
    return run_depth_comparison(street, weights, config=CONFIG, max_windows=2, keep_maps=2)


def test_every_combination_has_all_ten_metrics(result):
    expected = {(c, m, f) for c in CAMERA_SETUPS for m in METHODS for f in FILTERS}
    assert set(result.metrics) == expected
    records = result.to_dict()["results"]
    assert {(r["cameras"], r["method"], r["filter"]) for r in records} == expected
    for r in records:
        for name in TEN_METRICS:
            value = r["metrics"][name]
            assert value is not None and math.isfinite(value), (r["cameras"], r["method"], r["filter"], name)
        assert r["metrics"]["n_points"] >= r["metrics"]["n_valid"] > 0
    assert len(result.windows_us) == 2 and len(result.maps) == 2


def test_argmax_rows_equal_the_direct_pipeline(street, result):
    # known answer: build the same windows, run argmax_depth and compute_depth_metrics by hand
    constants = bad_pix_constants(street)
    for cameras, dsi_cameras in (("stereo", "stereo"), ("monocular", "left")):
        builder = WindowDsiBuilder(street, DsiConfig(num_planes=D, cameras=dsi_cameras))
        for f in FILTERS:
            est, gts, n_points, est_mf, gts_mf, n_mf = [], [], 0, [], [], 0
            for t_ref in result.windows_us:
                depth = argmax_depth(builder.build(t_ref).fused, ArgmaxDepthConfig(pixel_filter(f, "dsec")))
                _, gt = street.depth_gt.nearest(t_ref, 50_000)
                est.append(depth.depth_m[depth.mask])
                gts.append(gt[depth.mask])
                n_points += depth.num_points
                grown = morphological_filter(depth)
                est_mf.append(grown.depth_m[grown.mask])
                gts_mf.append(gt[grown.mask])
                n_mf += grown.num_points
            direct = compute_depth_metrics(np.concatenate(est), np.concatenate(gts), constants, n_points)
            direct_mf = compute_depth_metrics(np.concatenate(est_mf), np.concatenate(gts_mf), constants, n_mf)
            assert result.metrics[(cameras, "argmax", f)] == direct
            assert result.metrics[(cameras, "argmax_mf", f)] == direct_mf


def test_derdnet_maps_equal_predict_depth(street, tiny, result):
    # known answer for the one-forward-per-member path: mapping.derdnet.predict_depth on the same DSI
    maps = result.maps[0]
    window = WindowDsiBuilder(street, DsiConfig(num_planes=D)).build(maps.t_ref_us)
    for cameras, dsi in (("stereo", window.fused), ("monocular", window.per_camera["left"])):
        for f in FILTERS:
            mask = selection_mask(dsi.votes, pixel_filter(f, "dsec"))
            np.testing.assert_array_equal(maps.selection[(cameras, f)], mask)
            for method, models in (
                ("derdnet", tiny["single"]),
                ("derdnet_member", tiny["single"][:1]),
                ("derdnet_multipixel", tiny["multi"]),
                ("derdnet_multipixel_member", tiny["multi"][:1]),
            ):
                expected = predict_depth(dsi, mask, list(models), num_threads=1).depth_m
                got = maps.depth_m[(cameras, method, f)]
                np.testing.assert_array_equal(np.isfinite(got), np.isfinite(expected))
                np.testing.assert_allclose(got, expected, rtol=1e-6, equal_nan=True)


def test_derdnet_rows_are_paired_with_the_argmax_on_the_pixels_both_estimated(street, result):
    # known answer: both maps finite and GT valid, recomputed from the kept maps of both windows
    assert len(result.maps) == len(result.windows_us)
    derd_methods = [m for m in METHODS if m.startswith("derdnet")]
    assert {k for k in result.paired} == {
        (c, m, f) for c in CAMERA_SETUPS for m in derd_methods for f in FILTERS
    }
    records = {(r["cameras"], r["method"], r["filter"]): r for r in result.to_dict()["results"]}
    for (cameras, method, f), paired in result.paired.items():
        errors, reference = [], []
        for maps in result.maps:
            est, ref, gt = (
                np.asarray(a, np.float64)
                for a in (maps.depth_m[(cameras, method, f)], maps.depth_m[(cameras, "argmax", f)], maps.gt_m)
            )
            both = np.isfinite(est) & np.isfinite(ref) & (gt > 0)
            errors.append(np.abs(est[both] - gt[both]))
            reference.append(np.abs(ref[both] - gt[both]))
        errors, reference = np.concatenate(errors), np.concatenate(reference)
        assert paired.n_points == errors.size > 0
        assert paired.mae_m == pytest.approx(errors.mean(), rel=1e-9)
        assert paired.reference_mae_m == pytest.approx(reference.mean(), rel=1e-9)
        assert records[(cameras, method, f)]["same_pixels_as_argmax"]["ratio"] == pytest.approx(paired.ratio)
    assert "same_pixels_as_argmax" not in records[("stereo", "argmax", "orig")]
    # a shared pixel holds GT and both estimates, so there are at most as many as either row's
    for (cameras, method, f), paired in result.paired.items():
        assert paired.n_points <= result.metrics[(cameras, method, f)].n_valid
        assert paired.n_points <= result.metrics[(cameras, "argmax", f)].n_valid


def test_denser_filter_gives_more_points(result):
    for cameras in CAMERA_SETUPS:
        for method in METHODS:
            orig = result.metrics[(cameras, method, "orig")].n_points
            denser = result.metrics[(cameras, method, "denser")].n_points
            assert denser > orig > 0, (cameras, method, orig, denser)
    # multi-pixel covers the 3x3 dilation of the single-pixel selection
    for f in FILTERS:
        single = result.metrics[("stereo", "derdnet", f)].n_points
        assert result.metrics[("stereo", "derdnet_multipixel", f)].n_points > 2 * single


def test_ensemble_of_identical_members_equals_the_member(street, tiny):
    even = tiny["single"][0]
    weights = ComparisonWeights(single=(even, even), multi=(tiny["multi"][0],) * 2)
    r = run_depth_comparison(street, weights, config=CONFIG, max_windows=1, camera_setups=("stereo",))
    for f in FILTERS:
        assert r.metrics[("stereo", "derdnet", f)] == r.metrics[("stereo", "derdnet_member", f)]
        assert (
            r.metrics[("stereo", "derdnet_multipixel", f)]
            == r.metrics[("stereo", "derdnet_multipixel_member", f)]
        )
    # and differs from a genuinely different second member (the ensemble is not a no-op)
    mixed = run_depth_comparison(
        street,
        ComparisonWeights(single=tiny["single"]),
        config=CONFIG,
        max_windows=1,
        camera_setups=("stereo",),
    )
    assert mixed.metrics[("stereo", "derdnet", "orig")] != mixed.metrics[("stereo", "derdnet_member", "orig")]


@pytest.mark.parametrize(
    "make, error, words",
    [
        (
            lambda d: tiny_checkpoint(d / "d50.pth", 1, 0, num_planes=50),
            InputError,
            f"D = 50 planes, the DSI has D = {D}",
        ),
        (lambda d: tiny_checkpoint(d / "mvsec.pth", 1, 0, zmin=1.0, zmax=6.5), InputError, "1-6.5 m"),
        (lambda d: tiny_checkpoint(d / "multi.pth", 9, 0), ConfigError, "9 output"),
    ],
)
def test_incompatible_weights_are_refused_before_any_dsi(street, tmp_path, monkeypatch, make, error, words):
    def no_build(*args, **kwargs):
        raise AssertionError("a DSI was built before the weights were checked")

    monkeypatch.setattr(WindowDsiBuilder, "build", no_build)
    with pytest.raises(error, match=words):
        run_depth_comparison(street, ComparisonWeights(single=(make(tmp_path),)), config=CONFIG)


def test_checkpoint_without_depth_range_is_refused(street, tmp_path):
    torch.save(DerdNet(3, 1, channels=2, hidden=8).state_dict(), tmp_path / "bare.pth")
    with pytest.raises(ConfigError, match="no depth range"):
        run_depth_comparison(street, ComparisonWeights.load(single=[tmp_path / "bare.pth"]), config=CONFIG)


def test_default_weights_without_shipped_ones_name_the_flags(tmp_path, monkeypatch):
    import mapping.derdnet.shipped as shipped

    monkeypatch.setattr(shipped, "weights_folder", lambda: tmp_path)
    with pytest.raises(ConfigError, match="--weights-single EVEN ODD"):
        default_weights()


@pytest.mark.skipif(not OFFICIAL.is_dir(), reason=f"official DERD-Net checkpoints not found in {OFFICIAL}")
def test_official_dsec_checkpoints_run_on_the_synthetic_street(street):
    def pair(kind):
        return [OFFICIAL / f"dsec_half1_{kind}_{member}_model.pth" for member in ("even", "odd")]

    weights = ComparisonWeights.load(single=pair("stereo"), multi=pair("multipixel"))
    config = ComparisonConfig(num_planes=100, num_threads=1)
    r = run_depth_comparison(street, weights, config=config, max_windows=1, camera_setups=("stereo",))
    for method in METHODS:
        for f in FILTERS:
            m = r.metrics[("stereo", method, f)]
            assert math.isfinite(m.median_ae_m) and m.n_valid > 100, (method, f)
    summary = {
        f"{m}/{f}": (
            round(r.metrics[("stereo", m, f)].mae_m, 2),
            round(r.metrics[("stereo", m, f)].median_ae_m, 2),
        )
        for m in ("argmax", "derdnet", "derdnet_multipixel")
        for f in FILTERS
    }
    print("official DSEC checkpoints on the 192x144 synthetic street, (MAE, MedAE) [m]:", summary)
