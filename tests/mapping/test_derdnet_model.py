"""DERD-Net network: architecture, variable D, and a forward pass against an independent NumPy version."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from core.errors import ConfigError, InputError
from mapping.derdnet import DerdNet
from mapping.derdnet.model import widen_radius

torch.set_num_threads(1)

REFERENCE = Path(__file__).resolve().parents[2].parent / "shared" / "reference" / "derd-net"
SINGLE = REFERENCE / "dsec" / "dsec_half1" / "dsec_half1_stereo_even_model.pth"
MULTI = REFERENCE / "mvsec" / "indoor_flying2" / "indoor_flying2_multipixel_odd_model.pth"


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def numpy_forward(sd: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    """The paper's network written from its equations, in float64.

    x: (B, D, S, S). Conv3d (kernel 3, stride 2 in depth, zero padding 1 in depth only) -> ReLU ->
    per step features c*(S-2)^2 + h*(S-2) + w -> GRU (gates r, z, n) from h0 = 0 -> last state ->
    Linear -> ReLU -> Linear.
    """
    x = x.astype(np.float64)
    b, d, s, _ = x.shape
    w_conv, b_conv = sd["conv3d.0.weight"].astype(np.float64), sd["conv3d.0.bias"].astype(np.float64)
    channels, inner, steps = w_conv.shape[0], s - 2, (d - 1) // 2 + 1
    xp = np.zeros((b, d + 2, s, s))
    xp[:, 1:-1] = x
    conv = np.zeros((b, steps, channels, inner, inner))
    for t in range(steps):
        for c in range(channels):
            acc = np.full((b, inner, inner), b_conv[c])
            for kd in range(3):
                for kh in range(3):
                    for kw in range(3):
                        patch = xp[:, 2 * t + kd, kh : kh + inner, kw : kw + inner]
                        acc += w_conv[c, 0, kd, kh, kw] * patch
            conv[:, t, c] = acc
    feats = np.zeros((b, steps, channels * inner * inner))
    for c in range(channels):
        for h in range(inner):
            for w in range(inner):
                feats[:, :, c * inner * inner + h * inner + w] = np.maximum(conv[:, :, c, h, w], 0.0)

    w_ih, w_hh = sd["gru.weight_ih_l0"].astype(np.float64), sd["gru.weight_hh_l0"].astype(np.float64)
    b_ih, b_hh = sd["gru.bias_ih_l0"].astype(np.float64), sd["gru.bias_hh_l0"].astype(np.float64)
    hid = w_hh.shape[1]
    wir, wiz, win = w_ih[:hid], w_ih[hid : 2 * hid], w_ih[2 * hid :]
    whr, whz, whn = w_hh[:hid], w_hh[hid : 2 * hid], w_hh[2 * hid :]
    bir, biz, bin_ = b_ih[:hid], b_ih[hid : 2 * hid], b_ih[2 * hid :]
    bhr, bhz, bhn = b_hh[:hid], b_hh[hid : 2 * hid], b_hh[2 * hid :]
    h = np.zeros((b, hid))
    for t in range(steps):
        xt = feats[:, t]
        r = sigmoid(xt @ wir.T + bir + h @ whr.T + bhr)
        z = sigmoid(xt @ wiz.T + biz + h @ whz.T + bhz)
        n = np.tanh(xt @ win.T + bin_ + r * (h @ whn.T + bhn))
        h = (1.0 - z) * n + z * h

    y = np.maximum(h @ sd["dense_output.0.weight"].T + sd["dense_output.0.bias"], 0.0)
    return y @ sd["dense_output.3.weight"].T + sd["dense_output.3.bias"]


def random_sub_dsis(rng, b, d, s):
    x = rng.random((b, d, s, s)).astype(np.float32) ** 3  # sparse-ish, like ray densities
    return x / x.reshape(b, -1).max(axis=1)[:, None, None, None]


def as_numpy(net: torch.nn.Module) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy() for k, v in net.state_dict().items()}


def official(path: Path) -> DerdNet:
    if not path.is_file():
        pytest.skip(f"official DERD-Net checkpoint {path} absent (../shared/reference not checked out)")
    sd = torch.load(path, map_location="cpu", weights_only=True)["model_state_dict"]
    net = DerdNet(3, sd["dense_output.3.weight"].shape[0])
    net.load_state_dict(sd, strict=True)
    return net.eval()


@pytest.mark.parametrize("path", [SINGLE, MULTI], ids=["single", "multipixel"])
def test_forward_of_official_checkpoint_matches_numpy(path):
    net = official(path)
    x = random_sub_dsis(np.random.default_rng(1), 6, 100, 7)
    with torch.inference_mode():
        y = net(torch.from_numpy(x)).numpy()
    expected = numpy_forward(as_numpy(net), x)
    assert y.shape == expected.shape == (6, net.outputs)
    assert np.max(np.abs(y - expected)) <= 1e-5


@pytest.mark.parametrize(
    ("radius", "outputs", "num_planes"), [(2, 1, 50), (3, 9, 99), (4, 1, 120), (3, 1, 7)]
)
def test_forward_of_random_init_matches_numpy(radius, outputs, num_planes):
    torch.manual_seed(radius * 100 + num_planes)
    net = DerdNet(radius, outputs).eval()
    with torch.no_grad():  # larger weights than the default init, so every nonlinearity is exercised
        for p in net.parameters():
            p.mul_(3.0)
    x = random_sub_dsis(np.random.default_rng(2), 4, num_planes, 2 * radius + 1)
    with torch.inference_mode():
        y = net(torch.from_numpy(x)).numpy()
    expected = numpy_forward(as_numpy(net), x)
    assert np.abs(expected).max() > 0.05  # not a trivially zero output
    assert np.max(np.abs(y - expected)) <= 1e-5


def test_parameter_counts_are_the_papers():
    count = lambda net: sum(p.numel() for p in net.parameters())  # noqa: E731
    assert count(DerdNet(3, 1)) == 70_913
    assert count(DerdNet(3, 9)) == 71_721


@pytest.mark.parametrize(("radius", "gru_inputs"), [(2, 4 * 3 * 3), (3, 4 * 5 * 5), (4, 4 * 7 * 7)])
def test_gru_input_size_follows_the_radius(radius, gru_inputs):
    net = DerdNet(radius)
    assert net.side == 2 * radius + 1
    assert net.gru.input_size == gru_inputs
    assert net(torch.zeros(2, 30, net.side, net.side)).shape == (2, 1)


@pytest.mark.parametrize("num_planes", [1, 50, 99, 100, 120])
def test_variable_depth_gives_ceil_half_gru_steps(num_planes):
    net = DerdNet(3, 9).eval()
    x = torch.rand(3, num_planes, 7, 7)
    with torch.inference_mode():
        conv = net.conv3d(x.unsqueeze(1))
        assert conv.shape == (3, 4, math.ceil(num_planes / 2), 5, 5)
        assert net(x).shape == (3, 9)


def test_the_prediction_is_read_after_the_last_depth_step():
    # The planes after the last conv step's window cannot matter; changing the last plane must.
    torch.manual_seed(0)
    net = DerdNet(3).eval()
    x = torch.rand(1, 20, 7, 7)
    x2 = x.clone()
    x2[:, -1] += 1.0
    with torch.inference_mode():
        assert not torch.allclose(net(x), net(x2))


def test_wrong_input_shape_and_bad_config_raise():
    net = DerdNet(3)
    with pytest.raises(InputError, match=r"\(B, D, 7, 7\)"):
        net(torch.zeros(2, 100, 5, 5))
    with pytest.raises(InputError):
        net(torch.zeros(100, 7, 7))
    with pytest.raises(ConfigError, match="radius"):
        DerdNet(0)
    with pytest.raises(ConfigError, match="outputs"):
        DerdNet(3, 4)


@pytest.mark.parametrize("radius, wider, outputs", [(3, 4, 1), (2, 4, 9), (3, 3, 1)])
def test_a_widened_network_computes_the_original_on_the_centre(radius, wider, outputs):
    torch.manual_seed(radius + wider)
    net = DerdNet(radius, outputs).eval()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    wide = widen_radius(net, wider)
    assert (wide.radius, wide.outputs) == (wider, outputs)
    x = torch.rand(6, 23, 2 * wider + 1, 2 * wider + 1)
    k = wider - radius
    with torch.inference_mode():
        expected = numpy_forward({n: v.numpy() for n, v in before.items()}, x[..., k : x.shape[2] - k,
                                 k : x.shape[3] - k].numpy())  # fmt: skip
        np.testing.assert_allclose(wide(x).numpy(), expected, atol=1e-5)
        border = x.clone()
        border[..., k : x.shape[2] - k, k : x.shape[3] - k] = 0.0
        changed = wide(x + 5.0 * (border > 0)).numpy()  # louder rays on the border only
    np.testing.assert_allclose(changed, expected, atol=1e-5)  # the new inputs start at zero weight
    assert all(torch.equal(net.state_dict()[n], v) for n, v in before.items())  # net itself unchanged
    # the GRU's new input columns are trainable zeros, not absent: gradients reach them
    wide.train()
    wide(x).sum().backward()
    grad = wide.gru.weight_ih_l0.grad.view(300, 4, 2 * wider - 1, 2 * wider - 1)
    if k:
        assert grad[:, :, 0].abs().max() > 0


def test_widening_to_a_smaller_radius_is_refused():
    with pytest.raises(ConfigError, match="radius-3 DERD-Net to radius >= 3, got 2"):
        widen_radius(DerdNet(3), 2)
