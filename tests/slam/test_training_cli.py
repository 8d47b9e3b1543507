"""``slam-train`` end to end on a small simulated street: both ensemble members, their sidecars and the
training log; an existing --out is refused."""

import hashlib
import json

import numpy as np
import torch

from mapping.derdnet import DerdNet, DerdNetMetadata, load_checkpoint, save_checkpoint
from mapping.derdnet.model import widen_radius
from slam.cli.train import main

torch.set_num_threads(1)


def test_slam_train_writes_both_members_and_refuses_an_existing_out(small_street_root, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["--sequences", str(small_street_root), "--out", str(out), "--epochs", "1", "--batch-size", "8",
            "--max-batches", "2", "--num-planes", "40", "--val-every", "2", "--threads", "1",
            "--no-progress"]  # fmt: skip
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "even_model.json",
        "even_model.pth",
        "odd_model.json",
        "odd_model.pth",
        "training_log.json",
    ]
    name = small_street_root.name
    for member, train_dsis, val_dsis in [("even", [0], [2]), ("odd", [1], [])]:
        payload = torch.load(out / f"{member}_model.pth", weights_only=True)
        assert set(payload) == {"model_state_dict", "optimizer_state_dict"}
        DerdNet(3, 1).load_state_dict(payload["model_state_dict"], strict=True)
        ckpt = load_checkpoint(out / f"{member}_model.pth")
        md = ckpt.metadata
        assert (md.num_planes, md.zmin_m, md.zmax_m, md.spacing, md.radius, md.outputs) == (
            40, 4.0, 50.0, "inverse", 3, 1,
        )  # fmt: skip
        training = md.extra["training"]
        assert training["member"] == member and training["sequences"] == [name]
        assert training["split"]["train"] == {name: train_dsis}
        assert training["split"]["val"] == ({name: val_dsis} if val_dsis else {})
        assert name in md.trained_on and f"{member}-indexed" in md.trained_on
    log = json.loads((out / "training_log.json").read_text())
    assert set(log["members"]) == {"even", "odd"}
    even = log["members"]["even"]["history"][0]
    assert even["steps"] == 2 and np.isfinite(even["train_loss"]) and np.isfinite(even["val_mae_m"])
    assert log["members"]["odd"]["history"][0]["val_loss"] is None  # one odd DSI: nothing to validate on
    assert log["samples"]["per_sequence"][name]["windows_used"] == 3
    assert "even: epoch 1 kept" in capsys.readouterr().out

    before = (out / "even_model.pth").read_bytes()
    assert main(args) == 2
    assert "already exists" in capsys.readouterr().err
    assert (out / "even_model.pth").read_bytes() == before


def test_slam_train_needs_sequences_or_a_fold(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "a")]) == 2
    assert "--sequences" in capsys.readouterr().err
    assert (
        main(["--config", "configs/training/mvsec_cross_validation.yaml", "--out", str(tmp_path / "b")]) == 2
    )
    assert "--fold" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_slam_train_with_a_preset_and_overrides(small_street_root, tmp_path):
    out = tmp_path / "preset"
    args = ["--config", "configs/training/synthetic_street.yaml", "--sequences", str(small_street_root),
            "--out", str(out), "--member", "odd", "--multipixel", "--epochs", "1", "--max-batches", "1",
            "--num-planes", "40", "--threads", "1", "--cache-samples", "--no-progress"]  # fmt: skip
    assert main(args) == 0
    assert (out / "odd_model.pth").is_file() and not (out / "even_model.pth").exists()
    assert len(list((out / "samples").glob("*.npz"))) == 1
    ckpt = load_checkpoint(out / "odd_model.pth")
    assert ckpt.net.outputs == 9 and ckpt.metadata.num_planes == 40
    log = json.loads((out / "training_log.json").read_text())
    assert log["protocol"]["name"] == "synthetic_street"
    assert log["protocol"]["data"]["multipixel"] is True
    cap = log["protocol"]["data"]["max_samples_per_dsi"]
    assert 0 < log["samples"]["total"] <= 3 * cap  # the preset's per-DSI cap applies
    assert log["members"]["odd"]["history"][0]["steps"] == 1


def _quick(root, out, *more):
    return ["--sequences", str(root), "--out", str(out), "--epochs", "1", "--batch-size", "8",
            "--max-batches", "2", "--num-planes", "40", "--val-every", "0", "--threads", "1",
            "--no-progress", *more]  # fmt: skip


def test_slam_train_starts_from_initial_weights(small_street_root, tmp_path):
    first = tmp_path / "first"
    assert main(_quick(small_street_root, first)) == 0
    even, odd = first / "even_model.pth", first / "odd_model.pth"
    # a vanishing rate keeps what each member starts from: one checkpoint for both, or one each
    still = ["--lr", "1e-9", "--weight-decay", "0"]
    one, swapped = tmp_path / "one", tmp_path / "swapped"
    assert main(_quick(small_street_root, one, "--init-weights", str(even), *still)) == 0
    assert main(_quick(small_street_root, swapped, "--init-weights", str(odd), str(even), *still)) == 0
    for out, starts in [(one, {"even": even, "odd": even}), (swapped, {"even": odd, "odd": even})]:
        for member, start in starts.items():
            ckpt = load_checkpoint(out / f"{member}_model.pth")
            initial = load_checkpoint(start).net.state_dict()
            for key, value in initial.items():
                assert torch.allclose(ckpt.net.state_dict()[key], value, atol=1e-6), (out.name, member, key)
            recorded = ckpt.metadata.extra["training"]["init_weights"]
            assert recorded["path"] == str(start.resolve())
            assert recorded["sha256"] == hashlib.sha256(start.read_bytes()).hexdigest()
            assert f"starting from {start.name}" in ckpt.metadata.trained_on
    assert load_checkpoint(even).metadata.extra["training"]["init_weights"] is None
    differs = (
        load_checkpoint(even).net.state_dict()["gru.weight_hh_l0"]
        - load_checkpoint(odd).net.state_dict()["gru.weight_hh_l0"]
    )
    assert differs.abs().max() > 1e-4  # the members differ, so the swap above is visible


def test_slam_train_widens_initial_weights_to_a_larger_radius(small_street_root, tmp_path, capsys):
    first = tmp_path / "first"
    assert main(_quick(small_street_root, first, "--member", "even")) == 0
    start = first / "even_model.pth"
    out = tmp_path / "wide"
    _refused(_quick(small_street_root, out, "--radius", "4", "--init-weights", str(start)), out, capsys,
             "even_model.pth", "radius 3", "radius 4", "--widen-init", "--radius 3")  # fmt: skip
    _refused(_quick(small_street_root, out, "--radius", "4", "--widen-init"), out, capsys,
             "--widen-init", "--init-weights")  # fmt: skip
    # widening never narrows
    _refused(_quick(small_street_root, out, "--radius", "2", "--widen-init", "--init-weights", str(start)),
             out, capsys, "radius 3 with 1 output(s)", "radius 2 with 1")  # fmt: skip
    still = ["--lr", "1e-9", "--weight-decay", "0", "--member", "even"]
    assert main(_quick(small_street_root, out, "--radius", "4", "--widen-init", "--init-weights", str(start),
                       *still)) == 0  # fmt: skip
    ckpt = load_checkpoint(out / "even_model.pth")
    assert (ckpt.net.radius, ckpt.metadata.radius) == (4, 4)
    expected = widen_radius(load_checkpoint(start).net, 4).state_dict()
    for key, value in expected.items():
        assert torch.allclose(ckpt.net.state_dict()[key], value, atol=1e-6), key
    recorded = ckpt.metadata.extra["training"]["init_weights"]
    assert recorded["sha256"] == hashlib.sha256(start.read_bytes()).hexdigest()
    assert "[radius 3, widened to 4]" in recorded["trained_on"]


def _refused(args, out, capsys, *words):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert not out.exists() and not list(out.parent.glob(f".{out.name}*"))


def test_slam_train_refuses_initial_weights_made_for_other_data(small_street_root, tmp_path, capsys):
    net = DerdNet(3, 1)
    single = save_checkpoint(tmp_path / "single.pth", net, DerdNetMetadata(num_planes=40, zmin_m=4.0,
                             zmax_m=50.0, spacing="inverse"))  # fmt: skip
    out = tmp_path / "out"
    _refused(_quick(small_street_root, out, "--init-weights", str(single), str(single), str(single)), out,
             capsys, "--init-weights", "one per member (even odd), got 3")  # fmt: skip
    _refused(_quick(small_street_root, out, "--multipixel", "--init-weights", str(single)), out, capsys,
             "single.pth", "radius 3 with 1 output(s)", "radius 3 with 9")  # fmt: skip
    other_d = save_checkpoint(tmp_path / "d30.pth", net, DerdNetMetadata(num_planes=30))
    _refused(_quick(small_street_root, out, "--init-weights", str(other_d)), out, capsys,
             "d30.pth", "D = 30", "D = 40", "--num-planes 30")  # fmt: skip
    indoor = save_checkpoint(tmp_path / "indoor.pth", net, DerdNetMetadata(num_planes=40, zmin_m=1.0,
                             zmax_m=6.5))  # fmt: skip
    _refused(_quick(small_street_root, out, "--init-weights", str(indoor)), out, capsys,
             "indoor.pth", "1-6.5 m", "4-50 m")  # fmt: skip
    _refused(_quick(small_street_root, out, "--init-weights", str(tmp_path / "missing.pth")), out, capsys,
             "missing.pth", "does not exist")  # fmt: skip
