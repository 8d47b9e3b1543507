"""DERD-Net on a CUDA device: the fast forward, depth maps and training against the CPU.

Skipped without a CUDA device. TF32 is switched off in these tests so that float32 means float32 on
both sides (cuDNN convolutions use TF32 by default, cuBLAS GEMMs do not).
"""

import numpy as np
import pytest
import torch
from test_derdnet_inference import make_dsi, random_model, random_votes
from test_derdnet_model import random_sub_dsis
from test_derdnet_training import ZMAX, ZMIN, peak_samples

from mapping.derdnet import DerdNet, predict_depth
from mapping.derdnet.fast_forward import FastDerdNet
from mapping.derdnet.training import TrainConfig, evaluate, normalise_targets, train_network

DEVICE = "cuda"

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


@pytest.fixture(autouse=True)
def exact_float32():
    # set and restored by hand: cuBLAS' flags are module properties that monkeypatch cannot undo
    matmul, cudnn = torch.backends.cuda.matmul, torch.backends.cudnn
    saved = matmul.allow_tf32, cudnn.allow_tf32
    matmul.allow_tf32 = cudnn.allow_tf32 = False
    try:
        yield
    finally:
        matmul.allow_tf32, cudnn.allow_tf32 = saved


@pytest.mark.parametrize(("outputs", "num_planes"), [(1, 100), (9, 100), (1, 37)])
def test_fast_ensemble_on_the_device_equals_the_modules_on_the_cpu(outputs, num_planes):
    torch.manual_seed(outputs + num_planes)
    nets = [DerdNet(3, outputs).eval(), DerdNet(3, outputs).eval()]
    x = torch.from_numpy(random_sub_dsis(np.random.default_rng(num_planes), 300, num_planes, 7))
    with torch.no_grad():
        reference = (nets[0](x) + nets[1](x)) / 2
    fast = FastDerdNet(nets, device=DEVICE, tile=128)  # several tiles, the last one partial
    on_device = fast(x.to(DEVICE))
    assert on_device.device.type == torch.device(DEVICE).type
    assert torch.max(torch.abs(on_device.cpu() - reference)) <= 1e-5


def test_depth_map_on_the_device_equals_the_cpu_module_path():
    votes = random_votes((100, 40, 48), seed=3)
    dsi = make_dsi(votes)
    mask = np.zeros(votes.shape[1:], bool)
    mask[5:35:2, 4:44:3] = True
    ensemble = [random_model(0), random_model(1)]
    cpu = predict_depth(dsi, mask, ensemble, device="cpu", fast=False)
    on_device = predict_depth(dsi, mask, ensemble, device=DEVICE, batch_size=64)  # several batches
    np.testing.assert_array_equal(np.isnan(on_device.depth_m), np.isnan(cpu.depth_m))
    assert np.isfinite(cpu.depth_m).sum() == mask[3:-3, 3:-3].sum()
    np.testing.assert_allclose(on_device.depth_m, cpu.depth_m, atol=1e-3, equal_nan=True)  # 1e-5 x 46 m
    np.testing.assert_array_equal(on_device.confidence, cpu.confidence)


def test_training_on_the_device_follows_the_cpu_run_and_returns_a_cpu_network():
    train, held_out = peak_samples(512, seed=0), peak_samples(256, seed=1)
    settings = {"epochs": 6, "batch_size": 32, "val_every": 0}
    cpu = train_network(train, held_out, TrainConfig(**settings), progress=False)
    on_device = train_network(train, held_out, TrainConfig(**settings, device=DEVICE), progress=False)
    # the same seed gives the same initial weights and data order; only round-off differs
    assert on_device.history[0].train_loss == pytest.approx(cpu.history[0].train_loss, rel=1e-3)
    assert all(p.device.type == "cpu" for p in on_device.net.parameters())
    constant = np.mean(
        np.abs(
            normalise_targets(held_out.targets_m, ZMIN, ZMAX)
            - np.median(normalise_targets(train.targets_m, ZMIN, ZMAX))
        )
    )
    loss, _ = evaluate(on_device.net, held_out)  # on the CPU: 0.09x the input-blind guess
    assert loss < 0.25 * constant, (loss, constant)
