"""DERD-Net checkpoints: the 24 official files, our format with its sidecar, and broken files."""

import json
from pathlib import Path

import pytest
import torch

from core.errors import ConfigError, InputError
from mapping.derdnet import (
    OFFICIAL_CHECKPOINTS,
    DerdNet,
    DerdNetMetadata,
    architecture_from_state_dict,
    load_checkpoint,
    save_checkpoint,
    sidecar_path,
)

torch.set_num_threads(1)

REFERENCE = Path(__file__).resolve().parents[2].parent / "shared" / "reference" / "derd-net"
OFFICIAL_FILES = sorted(REFERENCE.rglob("*.pth")) if REFERENCE.is_dir() else []
ABSENT = f"official DERD-Net checkpoints absent: {REFERENCE} not found (../shared/reference not checked out)"


@pytest.mark.parametrize(
    "path",
    OFFICIAL_FILES or [pytest.param(None, marks=pytest.mark.skip(reason=ABSENT))],
    ids=lambda p: p and p.stem,
)
def test_every_official_checkpoint_loads_strictly(path):
    sd = torch.load(path, map_location="cpu", weights_only=True)["model_state_dict"]
    outputs = 9 if "multipixel" in path.name else 1
    DerdNet(3, outputs).load_state_dict(sd, strict=True)  # raises on any key or shape mismatch

    ckpt = load_checkpoint(path)
    meta = ckpt.metadata
    assert (ckpt.net.radius, ckpt.net.outputs) == (3, outputs)
    assert sum(p.numel() for p in ckpt.net.parameters()) == (71_721 if outputs == 9 else 70_913)
    assert not ckpt.net.training
    # recognised by hash: D, range and spacing of the paper's DSIs
    assert (meta.num_planes, meta.spacing, meta.radius, meta.outputs) == (100, "inverse", 3, outputs)
    dataset = path.relative_to(REFERENCE).parts[0]
    assert (meta.zmin_m, meta.zmax_m) == ({"dsec": (4.0, 50.0), "mvsec": (1.0, 6.5)}[dataset])
    assert meta.extra["official"] == path.relative_to(REFERENCE).as_posix()
    for key, value in sd.items():
        assert torch.equal(ckpt.net.state_dict()[key], value)


def test_the_official_table_is_complete():
    assert len(OFFICIAL_CHECKPOINTS) == 24
    if not OFFICIAL_FILES:
        pytest.skip(ABSENT)
    assert len(OFFICIAL_FILES) == 24


def test_official_training_split_is_the_complement_of_the_folder():
    path = REFERENCE / "dsec" / "dsec_half1" / "dsec_half1_multipixel_odd_model.pth"
    if not path.is_file():
        pytest.skip(ABSENT)
    text = load_checkpoint(path).metadata.trained_on
    assert "174..end" in text and "odd" in text and "multipixel" in text


def make_meta(**kw):
    base = dict(radius=3, outputs=1, num_planes=100, zmin_m=4.0, zmax_m=50.0, spacing="inverse")
    base.update(kw)
    return DerdNetMetadata(**base)


@pytest.mark.parametrize(("radius", "outputs"), [(2, 1), (3, 9), (4, 1)])
def test_save_and_load_round_trip_with_sidecar(tmp_path, radius, outputs):
    torch.manual_seed(0)
    net = DerdNet(radius, outputs)
    meta = make_meta(
        radius=radius, outputs=outputs, trained_on="synthetic street, even DSIs", extra={"epochs": 3}
    )
    path = save_checkpoint(tmp_path / "m.pth", net, meta, optimizer_state={"state": {}, "param_groups": []})
    assert sidecar_path(path) == tmp_path / "m.json"
    assert json.loads((tmp_path / "m.json").read_text())["epochs"] == 3

    loaded = load_checkpoint(path)
    assert (loaded.net.radius, loaded.net.outputs) == (radius, outputs)
    assert loaded.metadata.to_json() == meta.to_json()
    for key, value in net.state_dict().items():
        assert torch.equal(loaded.net.state_dict()[key], value)
    payload = torch.load(path, weights_only=True)
    assert set(payload) == {"model_state_dict", "optimizer_state_dict"}  # the official layout


def test_bare_state_dict_without_sidecar_loads_with_unknown_range(tmp_path):
    net = DerdNet(3, 9)
    torch.save(net.state_dict(), tmp_path / "bare.pth")
    ckpt = load_checkpoint(tmp_path / "bare.pth")
    assert (ckpt.metadata.radius, ckpt.metadata.outputs) == (3, 9)
    assert ckpt.metadata.zmin_m is None and ckpt.metadata.num_planes is None


def test_explicit_metadata_overrides_the_sidecar(tmp_path):
    path = save_checkpoint(tmp_path / "m.pth", DerdNet(3), make_meta())
    ckpt = load_checkpoint(path, metadata=make_meta(zmin_m=1.0, zmax_m=6.5))
    assert (ckpt.metadata.zmin_m, ckpt.metadata.zmax_m) == (1.0, 6.5)


def test_architecture_is_read_from_shapes():
    assert architecture_from_state_dict(DerdNet(4, 9, hidden=32).state_dict()) == {
        "radius": 4,
        "outputs": 9,
        "channels": 4,
        "hidden": 32,
    }


def test_missing_and_unreadable_files_raise_input_error(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a zip at all")
    with pytest.raises(InputError, match="not a readable torch checkpoint"):
        load_checkpoint(tmp_path / "junk.pth")


def test_foreign_or_misshapen_state_dicts_raise_config_error(tmp_path):
    torch.save({"model_state_dict": torch.nn.Linear(3, 2).state_dict()}, tmp_path / "linear.pth")
    with pytest.raises(ConfigError, match=r"not a DERD-Net state dict.*missing keys"):
        load_checkpoint(tmp_path / "linear.pth")

    sd = DerdNet(3).state_dict()
    sd["dense_output.3.weight"] = torch.zeros(4, 100)
    sd["dense_output.3.bias"] = torch.zeros(4)
    torch.save(sd, tmp_path / "four.pth")
    with pytest.raises(ConfigError, match="4 outputs"):
        load_checkpoint(tmp_path / "four.pth")

    sd = DerdNet(3).state_dict()
    sd["gru.weight_ih_l0"] = torch.zeros(300, 99)
    torch.save(sd, tmp_path / "odd_gru.pth")
    with pytest.raises(ConfigError, match="shapes"):
        load_checkpoint(tmp_path / "odd_gru.pth")

    torch.save({"model_state_dict": {"a": 1}}, tmp_path / "not_tensors.pth")
    with pytest.raises(ConfigError, match="not a DERD-Net checkpoint"):
        load_checkpoint(tmp_path / "not_tensors.pth")


def test_sidecar_contradicting_the_weights_or_invalid_raises(tmp_path):
    path = save_checkpoint(tmp_path / "m.pth", DerdNet(3), make_meta())
    side = sidecar_path(path)
    data = json.loads(side.read_text())

    side.write_text(json.dumps({**data, "radius": 4}))
    with pytest.raises(ConfigError, match=r"radius 4.*network has radius 3"):
        load_checkpoint(path)
    side.write_text(json.dumps({**data, "version": 7}))
    with pytest.raises(ConfigError, match="version"):
        load_checkpoint(path)
    side.write_text(json.dumps({**data, "zmin_m": 60.0}))
    with pytest.raises(ConfigError, match="zmin_m must be smaller"):
        load_checkpoint(path)
    side.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_checkpoint(path)
    with pytest.raises(ConfigError, match="radius"):
        save_checkpoint(tmp_path / "x.pth", DerdNet(2), make_meta())
