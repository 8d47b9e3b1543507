"""Shipped weights: installed from training runs without optimizer state, found by kind."""

import dataclasses

import pytest
import torch

import mapping.derdnet.shipped as shipped
from core.errors import ConfigError
from mapping.derdnet import DerdNet, DerdNetMetadata, load_checkpoint, save_checkpoint


def fake_runs(root):
    for kind, outputs in (("stereo", 1), ("monocular", 1), ("multipixel", 9)):
        for seed, member in enumerate(("even", "odd")):
            torch.manual_seed(seed)
            net = DerdNet(outputs=outputs)
            meta = DerdNetMetadata(3, outputs, num_planes=100, zmin_m=4.0, zmax_m=50.0, spacing="inverse")
            opt = torch.optim.AdamW(net.parameters()).state_dict()
            (root / kind).mkdir(parents=True, exist_ok=True)
            save_checkpoint(root / kind / f"{member}_model.pth", net, meta, optimizer_state=opt)


def test_install_strips_the_optimizer_and_keeps_weights(tmp_path, monkeypatch):
    runs, weights = tmp_path / "runs", tmp_path / "weights"
    weights.mkdir()
    fake_runs(runs)
    monkeypatch.setattr(shipped, "weights_folder", lambda: weights)
    shipped.install_from_runs(runs)
    even, odd = shipped.shipped_checkpoint_paths("multipixel")
    payload = torch.load(even, map_location="cpu", weights_only=True)
    assert set(payload) == {"model_state_dict"}
    assert even.stat().st_size < 1_000_000
    original = load_checkpoint(runs / "multipixel" / "even_model.pth").net.state_dict()
    for key, value in load_checkpoint(even).net.state_dict().items():
        assert torch.equal(value, original[key]), key
    assert load_checkpoint(odd).metadata.zmax_m == 50.0


def test_install_ships_a_warm_start_source_inside_the_package_by_its_package_path(tmp_path, monkeypatch):
    runs, weights = tmp_path / "runs", tmp_path / "weights"
    weights.mkdir()
    fake_runs(runs)
    inside = shipped.weights_folder().resolve() / "stereo_even.pth"
    outside = tmp_path / "elsewhere" / "stereo_odd.pth"
    for member, start in (("even", inside), ("odd", outside)):
        path = runs / "stereo" / f"{member}_model.pth"
        checkpoint = load_checkpoint(path)
        source = {"path": str(start), "sha256": "ab" * 32, "trained_on": "an earlier run"}
        meta = dataclasses.replace(checkpoint.metadata, extra={"training": {"init_weights": source}})
        save_checkpoint(path, checkpoint.net, meta)
    monkeypatch.setattr(shipped, "weights_folder", lambda: weights)
    shipped.install_from_runs(runs, kinds=("stereo",))
    even, odd = (
        load_checkpoint(p).metadata.extra["training"]["init_weights"]
        for p in (weights / "stereo_even.pth", weights / "stereo_odd.pth")
    )
    assert even == {
        "path": "mapping/derdnet/weights/stereo_even.pth",
        "sha256": "ab" * 32,
        "trained_on": "an earlier run",
    }
    assert odd["path"] == str(outside)  # a user's own file keeps its absolute path


def test_missing_weights_are_a_config_error(tmp_path, monkeypatch):
    monkeypatch.setattr(shipped, "weights_folder", lambda: tmp_path)
    with pytest.raises(ConfigError, match="not installed"):
        shipped.shipped_checkpoint_paths("stereo")
    with pytest.raises(ConfigError, match="stereo, monocular, multipixel"):
        shipped.shipped_checkpoint_paths("fisheye")


def test_the_installed_stereo_weights_load_and_describe_their_training():
    even, odd = shipped.shipped_checkpoint_paths("stereo")
    for path in (even, odd):
        checkpoint = load_checkpoint(path)
        meta = checkpoint.metadata
        assert (meta.num_planes, meta.zmin_m, meta.zmax_m, meta.outputs) == (100, 4.0, 50.0, 1)
        assert "synthetic_street_train1" in meta.trained_on
        assert set(torch.load(path, map_location="cpu", weights_only=True)) == {"model_state_dict"}
