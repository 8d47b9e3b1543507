"""DERD-Net inference: depth mapping, ensembles, multi-pixel layout and merging, the DSI contract."""

from pathlib import Path

import numpy as np
import pytest
import torch

from core.errors import ConfigError, InputError
from geometry.camera import PinholeCamera
from mapping import DepthPlanes, Dsi, DsiGrid, SemiDenseDepth
from mapping.derdnet import (
    DerdNet,
    DerdNetCheckpoint,
    DerdNetMetadata,
    extract_sub_dsis,
    load_checkpoint,
    merge_neighbourhoods,
    normalised_to_depth,
    predict_depth,
    predict_normalised,
    resolve_device,
    thread_limit,
)

torch.set_num_threads(1)

REFERENCE = Path(__file__).resolve().parents[2].parent / "shared" / "reference" / "derd-net"
ZMIN, ZMAX = 4.0, 50.0


def make_dsi(votes, zmin=ZMIN, zmax=ZMAX, spacing="inverse"):
    d, h, w = votes.shape
    grid = DsiGrid(
        PinholeCamera(100.0, 100.0, w / 2, h / 2, (w, h)), DepthPlanes(zmin, zmax, d, spacing), np.eye(4)
    )
    return Dsi(np.ascontiguousarray(votes, np.float32), grid)


def constant_model(values, *, num_planes=None, zmin=ZMIN, zmax=ZMAX):
    """A network whose raw output is ``values`` for every input (zero last-layer weights)."""
    values = np.atleast_1d(np.asarray(values, np.float32))
    net = DerdNet(3, len(values))
    with torch.no_grad():
        net.dense_output[3].weight.zero_()
        net.dense_output[3].bias.copy_(torch.from_numpy(values))
    meta = DerdNetMetadata(3, len(values), num_planes=num_planes, zmin_m=zmin, zmax_m=zmax, spacing="inverse")
    return DerdNetCheckpoint(net.eval(), meta, f"constant {values.tolist()}")


def random_model(seed, outputs=1, **meta_kw):
    torch.manual_seed(seed)
    net = DerdNet(3, outputs).eval()
    meta = DerdNetMetadata(3, outputs, **{"zmin_m": ZMIN, "zmax_m": ZMAX, **meta_kw})
    return DerdNetCheckpoint(net, meta, f"random {seed}")


def random_votes(shape=(20, 12, 14), seed=0):
    return (np.random.default_rng(seed).random(shape) ** 4 * 10).astype(np.float32)


def test_normalised_depth_maps_linearly_after_clipping():
    y = np.array([-0.5, 0.0, 0.25, 0.5, 1.0, 1.3])
    np.testing.assert_allclose(normalised_to_depth(y, 4.0, 50.0), [4.0, 4.0, 15.5, 27.0, 50.0, 50.0])
    np.testing.assert_allclose(normalised_to_depth(np.array([0.5]), 1.0, 6.5), [3.75])


@pytest.mark.parametrize(
    ("raw", "expected_y"),
    [
        ((1.4, -0.2), 0.6),  # clipping first would give (1 + 0) / 2 = 0.5
        ((1.6, 0.8), 1.0),  # the mean 1.2 is clipped; clip-then-mean would give 0.9
        ((-0.3, 0.1), 0.0),
        ((0.2, 0.4), 0.3),
    ],
)
def test_ensemble_averages_raw_outputs_then_clips(raw, expected_y):
    members = [constant_model(v) for v in raw]
    sub = np.zeros((3, 10, 7, 7), np.float32)
    np.testing.assert_allclose(predict_normalised(sub, members), expected_y, atol=1e-6)
    votes = random_votes((10, 9, 9))
    mask = np.zeros((9, 9), bool)
    mask[4, 4] = True
    depth = predict_depth(make_dsi(votes), mask, members)
    assert depth.depth_m[4, 4] == pytest.approx(ZMIN + expected_y * (ZMAX - ZMIN), abs=1e-4)


def test_depth_map_has_nan_outside_the_selection_and_matches_a_direct_computation():
    votes = random_votes()
    mask = np.zeros((12, 14), bool)
    mask[[3, 3, 5, 8, 1, 6], [3, 10, 7, 6, 5, 12]] = True  # the last two lie inside the 3-px border
    model = random_model(3)
    dsi = make_dsi(votes)
    depth = predict_depth(dsi, mask, model)

    assert isinstance(depth, SemiDenseDepth)
    assert depth.depth_m.dtype == np.float32 and depth.depth_m.shape == (12, 14)
    expected_mask = mask.copy()
    expected_mask[1, 5] = expected_mask[6, 12] = False
    np.testing.assert_array_equal(depth.mask, expected_mask)
    np.testing.assert_array_equal(depth.confidence, votes.max(axis=0))
    assert depth.camera is dsi.grid.camera and np.array_equal(depth.T_world_rv, np.eye(4))

    rows, cols = np.nonzero(expected_mask)
    with torch.inference_mode():
        y = model.net(torch.from_numpy(extract_sub_dsis(votes, rows, cols, 3))).numpy()[:, 0]
    np.testing.assert_allclose(depth.depth_m[rows, cols], ZMIN + np.clip(y, 0, 1) * (ZMAX - ZMIN), rtol=1e-6)


def test_chunking_does_not_change_the_result():
    votes = random_votes(seed=4)
    mask = np.ones((12, 14), bool)
    models = [random_model(1), random_model(2)]
    a = predict_depth(make_dsi(votes), mask, models, batch_size=3)
    b = predict_depth(make_dsi(votes), mask, models, batch_size=1000)
    np.testing.assert_allclose(a.depth_m, b.depth_m, rtol=1e-6)
    assert a.num_points == 6 * 8


def test_multipixel_outputs_are_written_row_major():
    values = np.arange(1, 10) / 10.0  # output k predicts (row - 1 + k // 3, col - 1 + k % 3)
    votes = random_votes()
    mask = np.zeros((12, 14), bool)
    mask[5, 8] = True
    depth = predict_depth(make_dsi(votes), mask, constant_model(values))
    window = depth.depth_m[4:7, 7:10]
    expected = ZMIN + values.reshape(3, 3) * (ZMAX - ZMIN)
    np.testing.assert_allclose(window, expected, rtol=1e-6)
    assert not np.allclose(window, expected.T)  # column-major would put 0.4 at the top middle
    assert depth.num_points == 9  # nothing written outside the 3x3 window


def test_multipixel_overlaps_are_averaged():
    rows, cols = np.array([4, 4]), np.array([4, 5])
    values = np.array([np.full(9, 1.0), np.full(9, 3.0)])
    merged = merge_neighbourhoods(rows, cols, values, (9, 10))
    np.testing.assert_array_equal(merged[3:6, 3], 1.0)  # only the first window
    np.testing.assert_array_equal(merged[3:6, 4:6], 2.0)  # both windows: the mean
    np.testing.assert_array_equal(merged[3:6, 6], 3.0)  # only the second window
    assert np.isnan(merged).sum() == 90 - 12


def test_multipixel_false_keeps_only_the_centre_output():
    values = np.arange(1, 10) / 10.0
    mask = np.zeros((12, 14), bool)
    mask[5, 8] = True
    depth = predict_depth(make_dsi(random_votes()), mask, constant_model(values), multipixel=False)
    assert depth.num_points == 1
    assert depth.depth_m[5, 8] == pytest.approx(ZMIN + 0.5 * (ZMAX - ZMIN), rel=1e-6)
    with pytest.raises(ConfigError, match="9-output"):
        predict_depth(make_dsi(random_votes()), mask, constant_model(0.5), multipixel=True)


@pytest.mark.parametrize("num_planes", [50, 100, 120])
def test_variable_number_of_planes(num_planes):
    mask = np.ones((9, 9), bool)
    depth = predict_depth(make_dsi(random_votes((num_planes, 9, 9))), mask, random_model(5))
    assert depth.num_points == 9
    assert np.all((depth.depth_m[3:6, 3:6] >= ZMIN) & (depth.depth_m[3:6, 3:6] <= ZMAX))


def test_empty_selection_gives_an_empty_depth_map():
    depth = predict_depth(make_dsi(random_votes()), np.zeros((12, 14), bool), random_model(0, 9))
    assert depth.num_points == 0 and np.all(np.isnan(depth.depth_m))


def test_callers_network_is_left_as_it_was():
    model = random_model(7)
    model.net.train()
    mask = np.ones((9, 9), bool)
    predict_depth(make_dsi(random_votes((10, 9, 9))), mask, model)
    assert model.net.training
    old = torch.get_num_threads()
    with thread_limit(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == old


def test_dsi_and_checkpoint_mismatch_raise_input_error():
    mask = np.ones((9, 9), bool)
    fixed_d = constant_model(0.5, num_planes=100)
    with pytest.raises(InputError, match=r"D = 100 planes.*D = 50"):
        predict_depth(make_dsi(random_votes((50, 9, 9))), mask, fixed_d)
    with pytest.raises(InputError, match=r"4-50 m.*1-6\.5 m"):
        predict_depth(make_dsi(random_votes((100, 9, 9)), 1.0, 6.5), mask, fixed_d)
    with pytest.raises(InputError, match="inverse plane spacing"):
        predict_depth(make_dsi(random_votes((100, 9, 9)), spacing="linear"), mask, fixed_d)
    with pytest.raises(InputError, match=r"mask has shape \(9, 8\)"):
        predict_depth(make_dsi(random_votes((100, 9, 9))), mask[:, 1:], fixed_d)
    with pytest.raises(InputError, match="bool"):
        predict_depth(make_dsi(random_votes((100, 9, 9))), mask.astype(np.float32), fixed_d)


def test_bad_configuration_raises_config_error(tmp_path):
    dsi = make_dsi(random_votes((10, 9, 9)))
    mask = np.ones((9, 9), bool)
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            predict_depth(dsi, mask, random_model(0), device="cuda")
        assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(ConfigError, match="unknown device"):
        resolve_device("gpu0")
    with pytest.raises(ConfigError, match="ensemble members disagree"):
        predict_depth(dsi, mask, [random_model(0), random_model(1, zmax_m=40.0)])
    with pytest.raises(ConfigError, match="batch_size"):
        predict_depth(dsi, mask, random_model(0), batch_size=0)
    with pytest.raises(ConfigError, match="num_threads"):
        predict_depth(dsi, mask, random_model(0), num_threads=0)
    with pytest.raises(ConfigError, match="at least one"):
        predict_depth(dsi, mask, [])
    torch.save(DerdNet(3).state_dict(), tmp_path / "bare.pth")  # no sidecar, not official
    with pytest.raises(ConfigError, match="no depth range"):
        predict_depth(dsi, mask, tmp_path / "bare.pth")


# --- the official checkpoints -------------------------------------------------------------------


def official(rel):
    path = REFERENCE / rel
    if not path.is_file():
        pytest.skip(f"official DERD-Net checkpoint {path} absent (../shared/reference not checked out)")
    return load_checkpoint(path)


# A convention check of the official checkpoints: a Gaussian peak (sigma 2 planes) at
# near-first plane k, centre 1.0, other pixels 0.2 of it; the official outputs in metres.
CONVENTION_PROBE = {
    "dsec/dsec_half1/dsec_half1_stereo_even_model.pth": (
        4.0,
        50.0,
        [4.66, 4.84, 5.52, 7.21, 11.13, 18.40, 32.56],
    ),
    "mvsec/indoor_flying1/indoor_flying1_stereo_even_model.pth": (
        1.0,
        6.5,
        [1.92, 1.42, 1.40, 1.76, 2.39, 3.19, 4.18],
    ),
}


@pytest.mark.parametrize("rel", sorted(CONVENTION_PROBE))
def test_official_checkpoint_reproduces_the_convention_probe(rel):
    model = official(rel)
    zmin, zmax, expected = CONVENTION_PROBE[rel]
    num_planes, peaks = 100, [5, 15, 30, 50, 70, 85, 95]
    j = np.arange(num_planes)
    mask = np.zeros((7, 7 * len(peaks)), bool)
    near_first = np.zeros((num_planes, 7, 7 * len(peaks)), np.float32)
    for i, k in enumerate(peaks):
        g = np.exp(-0.5 * ((j - k) / 2.0) ** 2)
        near_first[:, :, 7 * i : 7 * i + 7] = 0.2 * g[:, None, None]
        near_first[:, 3, 7 * i + 3] = g
        mask[3, 7 * i + 3] = True
    dsi = make_dsi(near_first[::-1], zmin, zmax)  # our layout is far-first
    depth = predict_depth(dsi, mask, model)
    np.testing.assert_allclose(depth.depth_m[3, 3::7], expected, atol=0.006)


def test_official_ensembles_run_single_and_multipixel():
    even = official("dsec/dsec_half2/dsec_half2_multipixel_even_model.pth")
    odd = official("dsec/dsec_half2/dsec_half2_multipixel_odd_model.pth")
    votes = random_votes((100, 16, 18), seed=9)
    mask = np.zeros((16, 18), bool)
    mask[5:11:2, 5:13:3] = True
    depth = predict_depth(make_dsi(votes), mask, [even, odd])
    assert depth.num_points > mask.sum()  # the 3x3 neighbourhoods
    finite = depth.depth_m[depth.mask]
    assert np.all((finite >= 4.0) & (finite <= 50.0))
    centre = predict_depth(make_dsi(votes), mask, [even, odd], multipixel=False)
    np.testing.assert_array_equal(centre.mask, mask)
