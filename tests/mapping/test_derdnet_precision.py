"""DERD-Net inference precision: float32 unchanged, the bfloat16 option, its validation and accuracy."""

import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
from test_derdnet_fast import checkpoint, run, scaled_net
from test_derdnet_inference import make_dsi, random_votes
from test_derdnet_model import random_sub_dsis

import mapping.derdnet.fast_forward as ff
from core.errors import ConfigError, InputError
from mapping import pixel_filter
from mapping.derdnet import (
    DerdNet,
    extract_sub_dsis,
    load_checkpoint,
    predict_depth,
    predict_normalised,
    selected_pixels,
    selection_mask,
)
from mapping.derdnet.fast_forward import PRECISIONS, FastDerdNet
from mapping.derdnet.shipped import shipped_checkpoint_paths
from mapping.pixel_selection import confidence_and_argmax
from slam.depth_comparison import ComparisonConfig

torch.set_num_threads(1)


# --- float32: the default -------------------------------------------------------------------------


def test_float32_predict_depth_is_unchanged_by_the_option_and_the_one_pass_gather():
    models = [checkpoint(scaled_net(3, 1, 50, scale=1.0)), checkpoint(scaled_net(3, 1, 51, scale=1.0))]
    votes = random_votes((100, 20, 24), seed=3)
    dsi = make_dsi(votes)
    mask = np.random.default_rng(4).random((20, 24)) < 0.5
    # the pipeline before: confidence map, Sub-DSIs one by one, the networks, the centre depths
    rows, cols = selected_pixels(mask, 3)
    y = predict_normalised(extract_sub_dsis(votes, rows, cols, 3), models)
    expected = np.full(mask.shape, np.nan, np.float32)
    expected[rows, cols] = (4.0 + y[:, 0] * 46.0).astype(np.float32)
    for batch_size in (2048, 17):  # one batch, and batches after the first (confidence reused)
        got = predict_depth(dsi, mask, models, batch_size=batch_size)
        np.testing.assert_array_equal(got.confidence, confidence_and_argmax(votes)[0])
        np.testing.assert_array_equal(got.depth_m, expected)
        np.testing.assert_array_equal(
            predict_depth(dsi, mask, models, batch_size=batch_size, precision="float32").depth_m, expected
        )


# --- validation -----------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", ["fp16", "bf16", "float64", "", None, 16, torch.bfloat16])
def test_bad_precision_is_a_config_error_naming_the_parameter_and_the_choices(bad):
    message = r"precision must be one of 'float32', 'bfloat16', got"
    with pytest.raises(ConfigError, match=message):
        FastDerdNet(DerdNet(3, 1), precision=bad)
    models = [checkpoint(DerdNet(3, 1).eval())]
    with pytest.raises(ConfigError, match=message):
        predict_normalised(np.zeros((2, 10, 7, 7), np.float32), models, precision=bad)
    with pytest.raises(ConfigError, match=message):
        predict_depth(make_dsi(random_votes()), np.ones((12, 14), bool), models, precision=bad)
    with pytest.raises(ConfigError, match=message):
        ComparisonConfig(precision=bad)


def test_bfloat16_needs_the_fast_forward():
    models = [checkpoint(DerdNet(3, 1).eval())]
    with pytest.raises(ConfigError, match=r"precision='bfloat16' needs the fast forward \(fast=True\)"):
        predict_normalised(np.zeros((2, 10, 7, 7), np.float32), models, fast=False, precision="bfloat16")
    assert PRECISIONS == ("float32", "bfloat16")
    assert ComparisonConfig().precision == "float32"
    assert replace(ComparisonConfig(), precision="bfloat16").precision == "bfloat16"


@pytest.mark.parametrize("native", [False, True])
def test_bfloat16_warns_where_the_cpu_would_emulate_it(monkeypatch, native):
    monkeypatch.setattr(ff, "cpu_has_native_bfloat16", lambda: native)
    net = DerdNet(3, 1).eval()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        FastDerdNet(net, precision="bfloat16")
        FastDerdNet(net)  # float32 never warns
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == (0 if native else 1)
    assert all("emulated" in m and "--precision float32" in m for m in messages)


def test_native_bfloat16_probe_answers_for_this_cpu():
    probes = (torch.cpu._is_avx512_bf16_supported(), torch.cpu._is_amx_tile_supported())
    assert ff.cpu_has_native_bfloat16() is any(probes)


# --- the bfloat16 path ------------------------------------------------------------------------------


@pytest.mark.parametrize("num_planes", [100, 99, 2, 1])
def test_bfloat16_rows_match_torch_rounding_on_any_strides(num_planes):
    x = torch.from_numpy(random_sub_dsis(np.random.default_rng(num_planes), 37, num_planes, 7))
    x[0, 0, 0, 0], x[1, 0, 0, 1] = float("nan"), 1.0 + 2.0**-8  # NaN; a tie, rounded to even (1.0)
    reference = ff._time_major_bf16_torch(x)  # the device-agnostic (GPU) path, on the CPU
    plane_major = x.permute(1, 0, 2, 3).contiguous().permute(1, 0, 2, 3)  # the layout the gather makes
    for got in (ff._time_major_bf16(x), ff._time_major_bf16(plane_major)):
        torch.testing.assert_close(got, reference, rtol=0, atol=0, equal_nan=True)  # every bit but NaN's
        assert torch.isnan(got[0, 0, 0])
    steps, pixels = (num_planes + 1) // 2, 49
    assert reference.shape == (steps, 37, 3 * pixels + 2)
    first_pair = torch.zeros(35, 2, pixels)  # planes 0 and 1 (zero when absent: the conv's padding)
    first_pair[:, : min(2, num_planes)] = x[2:, :2].reshape(35, -1, pixels)
    assert torch.equal(reference[0, 2:, : 2 * pixels], first_pair.reshape(35, -1).bfloat16())
    assert torch.all(reference[0, :, 2 * pixels : 3 * pixels] == 0)  # no plane before the first
    assert torch.all(reference[:, :, 3 * pixels :] == 1)
    if steps > 1:  # the third block of step t is plane 2t - 1
        assert torch.equal(reference[1, :, 2 * pixels : 3 * pixels], reference[0, :, pixels : 2 * pixels])


def test_bfloat16_bias_rows_carry_the_float32_bias_to_16_bits():
    net = scaled_net(3, 1, 60)
    packed = ff._pack_bf16(ff._pack(net, torch.device("cpu")))
    member = packed.exact
    pixels, features = member.w_prev.shape
    bias = packed.w_conv[3 * pixels].float() + packed.w_conv[3 * pixels + 1].float()
    np.testing.assert_allclose(bias[:features], member.b_conv, rtol=2.0**-15, atol=0)
    assert bias[features] == 1.0 and bias[features + 1] == 1.0  # the two constant-one features
    bias_i = packed.w_ih[features].float() + packed.w_ih[features + 1].float()
    np.testing.assert_allclose(bias_i, member.b_i, rtol=2.0**-15, atol=0)


@pytest.mark.parametrize(("outputs", "num_planes"), [(1, 100), (9, 100), (1, 99), (9, 1)])
def test_bfloat16_stays_close_to_float32_on_random_nets(outputs, num_planes):
    nets = [scaled_net(3, outputs, 70 + k, scale=1.0) for k in range(2)]
    x = random_sub_dsis(np.random.default_rng(7), 100, num_planes, 7)
    exact = run(FastDerdNet(nets), x)
    fast = FastDerdNet(nets, tile=32, precision="bfloat16")
    assert fast.precision == "bfloat16" and len(fast) == 2
    approx = run(fast, x)
    assert approx.dtype == np.float32 and approx.shape == exact.shape
    diff = np.abs(approx - exact)
    assert 0 < diff.max() <= 0.02 and np.median(diff) <= 1e-3


def test_bfloat16_threads_tiles_and_packing_cache():
    net = scaled_net(3, 9, 80, scale=1.0)
    x = torch.from_numpy(random_sub_dsis(np.random.default_rng(8), 70, 100, 7))
    one = FastDerdNet(net, tile=16, precision="bfloat16")(x)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        two = FastDerdNet(net, tile=16, precision="bfloat16")(x)
    finally:
        torch.set_num_threads(old)
    assert torch.equal(one, two)
    # another tile size: the same values to round-off (BLAS picks kernels by matrix size)
    assert torch.max(torch.abs(FastDerdNet(net, tile=70, precision="bfloat16")(x) - one)) <= 1e-6
    with torch.no_grad():
        net.dense_output[3].bias.add_(1.0)  # the cached bf16 pack must follow the update
    np.testing.assert_allclose(FastDerdNet(net, tile=16, precision="bfloat16")(x), one + 1.0, atol=1e-5)


def test_nets_made_under_inference_mode_are_packed_afresh():
    with torch.inference_mode():
        net = DerdNet(3, 1).eval()  # inference tensors: no version counter to follow updates by
        x = torch.from_numpy(random_sub_dsis(np.random.default_rng(9), 5, 20, 7))
        before = FastDerdNet(net)(x)
        net.dense_output[3].bias.add_(1.0)
        np.testing.assert_allclose(FastDerdNet(net)(x), before + 1.0, atol=1e-5)
        assert FastDerdNet(net, precision="bfloat16")(x).shape == (5, 1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_bfloat16_on_cuda_matches_the_cpu_path():
    net = scaled_net(3, 1, 90, scale=1.0)
    x = torch.from_numpy(random_sub_dsis(np.random.default_rng(10), 300, 100, 7))
    cpu = FastDerdNet(net, precision="bfloat16")(x)
    gpu = FastDerdNet(net, device="cuda", precision="bfloat16")(x.cuda()).cpu()
    assert torch.max(torch.abs(gpu - cpu)) <= 0.01


# --- accuracy on a real DSI with the shipped weights ----------------------------------------------


@pytest.fixture(scope="module")
def street_window(small_street_root):
    """One window of a small synthetic street drive (192x144, the shipped weights' D = 100, 4-50 m)."""
    from sequences.dsec.sequence import open_dsec_sequence
    from slam.window_dsi import DsiConfig, WindowDsiBuilder

    root = small_street_root
    builder = WindowDsiBuilder(open_dsec_sequence(root), DsiConfig(num_planes=100))
    return builder.build(int(builder.reference_times()[1]))


@pytest.mark.parametrize("kind", ["stereo", "multipixel", "monocular"])
def test_bfloat16_depth_stays_within_centimetres_of_float32_on_a_real_dsi(street_window, kind):
    # Tolerances from the measurements in the fast_forward docstring (640x480 windows: median 2-3 mm,
    # p99 9-16 cm, max 0.4-2.6 m; this 192x144 window: median 5.5-15.5 mm, p99 15-29 cm, max 0.34-1.67 m,
    # the 1.67 m of the restarted stereo weights at one pixel 39 m away, 4.3 % of its depth and half
    # a plane step there), with a margin for other CPUs: the median stays far below the networks' own
    # median error against ground truth (0.2-0.9 m).
    dsi = street_window.per_camera["left"] if kind == "monocular" else street_window.fused
    models = [load_checkpoint(p) for p in shipped_checkpoint_paths(kind)]
    mask = selection_mask(dsi.votes, pixel_filter("denser", "dsec"))
    exact = predict_depth(dsi, mask, models)
    approx = predict_depth(dsi, mask, models, precision="bfloat16")
    np.testing.assert_array_equal(approx.mask, exact.mask)
    np.testing.assert_array_equal(approx.confidence, exact.confidence)
    diff = np.abs(approx.depth_m - exact.depth_m)[exact.mask]
    assert diff.size > 500
    assert 0 < np.max(diff) <= 2.5
    assert np.quantile(diff, 0.99) <= 0.4
    assert np.median(diff) <= 0.025
    radius = models[0].metadata.radius  # the shipped stereo weights use 9x9 Sub-DSIs, the others 7x7
    rows, cols = selected_pixels(mask, radius)
    normalised = [
        predict_normalised(extract_sub_dsis(dsi.votes, rows, cols, radius), models, precision=p)
        for p in PRECISIONS
    ]
    assert np.max(np.abs(normalised[1] - normalised[0])) <= 2.5 / 46  # the same bound, normalised


@pytest.mark.parametrize("kind", ["stereo", "multipixel", "monocular"])
def test_compiled_float32_depth_matches_the_torch_ops_on_a_real_dsi(street_window, kind):
    # measured on 3 windows of the 640x480 street: median 0, p99 7.6 um, max 61 um
    dsi = street_window.per_camera["left"] if kind == "monocular" else street_window.fused
    nets = [load_checkpoint(p).net for p in shipped_checkpoint_paths(kind)]
    radius = nets[0].radius
    rows, cols = selected_pixels(selection_mask(dsi.votes, pixel_filter("denser", "dsec")), radius)
    x = extract_sub_dsis(dsi.votes, rows, cols, radius)
    assert len(x) > 500
    compiled, ops = (run(FastDerdNet(nets, compiled=c), x) for c in (True, False))
    assert np.max(np.abs(np.clip(compiled, 0, 1) - np.clip(ops, 0, 1))) * 46 <= 1e-3  # metres


def test_bfloat16_compiled_recurrence_matches_the_torch_ops():
    nets = [scaled_net(3, 9, 95 + k, scale=1.0) for k in range(2)]
    x = random_sub_dsis(np.random.default_rng(11), 150, 99, 7)
    compiled = run(FastDerdNet(nets, tile=64, precision="bfloat16"), x)
    ops = run(FastDerdNet(nets, tile=64, precision="bfloat16", compiled=False), x)
    assert np.max(np.abs(compiled - ops)) <= 1e-5


def test_predict_depth_with_the_selections_confidence_reads_only_the_sub_dsis():
    models = [checkpoint(scaled_net(3, 9, 52, scale=1.0))]
    votes = random_votes((60, 20, 24), seed=5)
    dsi = make_dsi(votes)
    confidence, _ = confidence_and_argmax(votes)
    mask = selection_mask(votes, pixel_filter("denser", "dsec"))
    np.testing.assert_array_equal(
        selection_mask(votes, pixel_filter("denser", "dsec"), confidence=confidence), mask
    )
    for batch_size in (2048, 7):
        full = predict_depth(dsi, mask, models, batch_size=batch_size)
        given = predict_depth(dsi, mask, models, batch_size=batch_size, confidence=confidence)
        np.testing.assert_array_equal(given.depth_m, full.depth_m)
        np.testing.assert_array_equal(given.confidence, full.confidence)
    # the given map is what scales the Sub-DSIs: a map of another DSI gives other depths
    other = predict_depth(dsi, mask, models, confidence=confidence * 2)
    assert np.nanmax(np.abs(other.depth_m - full.depth_m)) > 0.01
    with pytest.raises(InputError, match="confidence"):
        predict_depth(dsi, mask, models, confidence=confidence[:-1])
    with pytest.raises(InputError, match="confidence"):
        selection_mask(votes, pixel_filter("denser", "dsec"), confidence=confidence[:, :-1])
