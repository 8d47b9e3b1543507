"""DERD-Net fast forward: the NumPy reference forward, ensembles, tiles and threads, the public API."""

import numpy as np
import pytest
import torch
from test_derdnet_inference import make_dsi, random_votes
from test_derdnet_model import MULTI, SINGLE, as_numpy, numpy_forward, official, random_sub_dsis
from threadpoolctl import ThreadpoolController

from core.errors import ConfigError, InputError
from mapping.derdnet import (
    DerdNet,
    DerdNetCheckpoint,
    DerdNetMetadata,
    cpu_forward,
    predict_depth,
    predict_normalised,
)
from mapping.derdnet.fast_forward import FastDerdNet, conv_band_matrices

torch.set_num_threads(1)


def scaled_net(radius, outputs, seed, scale=3.0, **kw):
    """Random init with larger weights than the default, so every nonlinearity is exercised."""
    torch.manual_seed(seed)
    net = DerdNet(radius, outputs, **kw).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(scale)
    return net


def run(fast, x):
    return fast(torch.from_numpy(x)).numpy()


@pytest.mark.parametrize(
    ("radius", "outputs", "num_planes"),
    [(2, 1, 50), (3, 1, 100), (3, 9, 100), (3, 9, 99), (4, 1, 120), (3, 1, 1), (3, 1, 2), (3, 9, 7)],
)
@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "torch-ops"])
def test_fast_forward_matches_numpy_reference(radius, outputs, num_planes, compiled):
    net = scaled_net(radius, outputs, radius * 100 + num_planes)
    x = random_sub_dsis(np.random.default_rng(num_planes), 37, num_planes, 2 * radius + 1)
    expected = numpy_forward(as_numpy(net), x)
    assert np.abs(expected).max() > 0.05  # not a trivially zero output
    for tile in (16, 37, 128):  # partial last tile, one exact tile, one tile larger than the batch
        y = run(FastDerdNet(net, tile=tile, compiled=compiled), x)
        assert y.shape == (37, outputs) and y.dtype == np.float32
        assert np.max(np.abs(y - expected)) <= 1e-5


@pytest.mark.parametrize("path", [SINGLE, MULTI], ids=["single", "multipixel"])
def test_fast_forward_of_official_checkpoint_matches_numpy(path):
    net = official(path)
    x = random_sub_dsis(np.random.default_rng(1), 300, 100, 7)  # 3 tiles of 128, the last partial
    expected = numpy_forward(as_numpy(net), x)
    assert np.max(np.abs(run(FastDerdNet(net), x) - expected)) <= 1e-5


@pytest.mark.parametrize(("outputs", "members"), [(1, 2), (9, 2), (1, 3)])
@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "torch-ops"])
def test_ensemble_is_the_mean_of_raw_member_outputs(outputs, members, compiled):
    nets = [scaled_net(3, outputs, 10 + k) for k in range(members)]
    x = random_sub_dsis(np.random.default_rng(3), 40, 100, 7)
    expected = np.mean([numpy_forward(as_numpy(n), x) for n in nets], axis=0)
    fast = FastDerdNet(nets, tile=16, compiled=compiled)
    assert len(fast) == members
    assert np.max(np.abs(run(fast, x) - expected)) <= 1e-5


def test_conv_band_matrix_places_each_tap_at_its_pixel():
    # One nonzero tap w[c=1, kd=2, kh=0, kw=2] = 5: feature (1, h, w) reads pixel (h, w + 2) of the
    # plane after the centre one, with weight 5, and nothing else.
    side, inner = 7, 5
    weight = torch.zeros(4, 1, 3, 3, 3)
    weight[1, 0, 2, 0, 2] = 5.0
    band = conv_band_matrices(weight, side)
    assert band.shape == (3, side * side, 4 * inner * inner)
    expected = torch.zeros_like(band)
    for h in range(inner):
        for w in range(inner):
            expected[2, h * side + w + 2, 1 * inner * inner + h * inner + w] = 5.0
    assert torch.equal(band, expected)


def test_conv_taps_are_the_band_matrix_entries_and_the_compiled_conv_uses_them():
    weight = torch.randn(4, 1, 3, 3, 3)
    side, inner = 7, 5
    bands = conv_band_matrices(weight, side).numpy()
    pixels = cpu_forward.conv_tap_pixels(side, 4)
    taps = cpu_forward.conv_tap_weights(bands, pixels)
    assert pixels.shape == taps.shape == (4 * inner * inner, 27)
    # feature (c=2, h=1, w=3), tap (kd=1, kh=2, kw=0): pixel (1 + 2, 3 + 0), weight w[2, 0, 1, 2, 0]
    f, k = 2 * 25 + 1 * 5 + 3, 9 * 1 + 3 * 2 + 0
    assert pixels[f, k] == 3 * side + 3
    assert taps[f, k] == weight[2, 0, 1, 2, 0].item()
    # the 27 taps of a feature are all of its nonzero band entries
    assert all(np.count_nonzero(bands[:, :, g]) == np.count_nonzero(taps[g]) for g in range(100))


def test_compiled_forward_reads_plane_major_sub_dsis_without_a_copy_and_propagates_nan():
    net = scaled_net(3, 9, 8)
    x = random_sub_dsis(np.random.default_rng(8), 45, 30, 7)
    plane_major = np.ascontiguousarray(x.transpose(1, 0, 2, 3)).transpose(1, 0, 2, 3)  # as the gather makes
    fast = FastDerdNet(net, tile=16)
    assert fast.compiled
    np.testing.assert_array_equal(run(fast, plane_major), run(fast, x))
    x[5, 17, 3, 4] = np.nan  # one bad vote: that Sub-DSI's outputs are NaN, no other one changes
    for compiled in (True, False):
        y = run(FastDerdNet(net, tile=16, compiled=compiled), x)
        assert np.isnan(y[5]).all()
        np.testing.assert_allclose(np.delete(y, 5, 0), np.delete(run(fast, plane_major), 5, 0), atol=1e-5)


def test_compiled_tanh_is_within_3e7_of_tanh_and_keeps_nan():
    special = [0.0, 1e-30, np.inf, -np.inf, np.nan]
    x = np.concatenate([np.linspace(-30, 30, 600_001), special]).astype(np.float32)
    y = np.empty_like(x)
    cpu_forward.tanh32_array(x, y)
    finite = np.isfinite(x)
    assert np.max(np.abs(y[finite] - np.tanh(x[finite].astype(np.float64)))) <= 3e-7
    np.testing.assert_array_equal(y[:300_001], -y[300_000:600_001][::-1])  # odd
    assert y[-4] == pytest.approx(1e-30, rel=1e-6) and abs(y[-3] - 1) < 3e-7 and abs(y[-2] + 1) < 3e-7
    assert np.isnan(y[-1])


def test_single_threaded_blas_nests_and_restores_the_thread_counts():
    blas = ThreadpoolController().select(user_api="blas")
    before = [lib["num_threads"] for lib in blas.info()]
    with cpu_forward.single_threaded_blas:
        with cpu_forward.single_threaded_blas:
            pass
        assert all(lib["num_threads"] == 1 for lib in blas.info())  # the inner exit keeps the limit
    assert [lib["num_threads"] for lib in blas.info()] == before


def test_compiled_needs_the_cpu():
    with pytest.raises(ConfigError, match="compiled=True runs on the CPU only"):
        FastDerdNet(DerdNet(3, 1), device="meta", compiled=True)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "torch-ops"])
def test_a_sub_dsis_output_depends_on_its_tile_only_by_round_off(compiled):
    # BLAS picks kernels by matrix size, so bits may differ between tile sizes; values may not
    net = scaled_net(3, 9, 81, scale=1.0)
    x = torch.from_numpy(random_sub_dsis(np.random.default_rng(9), 70, 100, 7))
    one, *others = (FastDerdNet(net, tile=t, compiled=compiled)(x) for t in (1, 16, 70, 128))
    assert all(torch.max(torch.abs(one - other)) <= 1e-6 for other in others)


def test_threads_run_tiles_in_parallel_with_the_same_result():
    net = scaled_net(3, 9, 5)
    x = torch.from_numpy(random_sub_dsis(np.random.default_rng(4), 70, 100, 7))
    fast = FastDerdNet(net, tile=16)
    one = fast(x)
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        two = fast(x)
        assert torch.get_num_threads() == 2  # restored after the call
    finally:
        torch.set_num_threads(old)
    assert torch.equal(one, two)


def test_packing_follows_weight_updates_and_ignores_dropout():
    net = scaled_net(3, 1, 6, dropout=0.5)
    x = random_sub_dsis(np.random.default_rng(5), 8, 20, 7)
    before = run(FastDerdNet(net), x)
    net.train()  # dropout active in the module; the fast path has eval semantics
    np.testing.assert_array_equal(run(FastDerdNet(net), x), before)
    compiled_weights = FastDerdNet(net)._cpu_weights
    assert FastDerdNet(net)._cpu_weights is compiled_weights  # unchanged weights: stacked once
    with torch.no_grad():
        net.dense_output[3].bias.add_(1.0)  # in place: the cached pack must be renewed
    assert FastDerdNet(net)._cpu_weights is not compiled_weights
    after = run(FastDerdNet(net), x)
    np.testing.assert_allclose(after, before + 1.0, atol=1e-5)
    assert np.max(np.abs(after - numpy_forward(as_numpy(net), x))) <= 1e-5


def test_empty_batch_and_bad_input_raise():
    fast = FastDerdNet(DerdNet(3, 9))
    assert fast(torch.zeros(0, 100, 7, 7)).shape == (0, 9)
    with pytest.raises(InputError, match=r"\(B, D, 7, 7\)"):
        fast(torch.zeros(2, 100, 5, 5))
    with pytest.raises(InputError, match="float32"):
        fast(torch.zeros(2, 100, 7, 7, dtype=torch.float64))
    with pytest.raises(ConfigError, match="members differ"):
        FastDerdNet([DerdNet(3, 1), DerdNet(3, 9)])
    with pytest.raises(ConfigError, match="tile"):
        FastDerdNet(DerdNet(3, 1), tile=0)
    with pytest.raises(ConfigError, match="one or more"):
        FastDerdNet([])


def checkpoint(net):
    meta = DerdNetMetadata(net.radius, net.outputs, zmin_m=4.0, zmax_m=50.0, spacing="inverse")
    return DerdNetCheckpoint(net, meta, "random")


@pytest.mark.parametrize("outputs", [1, 9])
def test_public_api_uses_the_fast_path_with_the_module_result(outputs):
    models = [
        checkpoint(scaled_net(3, outputs, 20, scale=1.0)),
        checkpoint(scaled_net(3, outputs, 21, scale=1.0)),
    ]
    x = random_sub_dsis(np.random.default_rng(6), 50, 100, 7)
    fast = predict_normalised(x, models, batch_size=32)
    module = predict_normalised(x, models, batch_size=32, fast=False)
    np.testing.assert_allclose(fast, module, atol=1e-6)
    dsi = make_dsi(random_votes((100, 14, 16), seed=7))
    mask = np.ones((14, 16), bool)
    a, b = predict_depth(dsi, mask, models), predict_depth(dsi, mask, models, fast=False)
    np.testing.assert_array_equal(a.mask, b.mask)
    np.testing.assert_allclose(a.depth_m, b.depth_m, atol=1e-4)  # metres: 1e-6 of the 46 m range
