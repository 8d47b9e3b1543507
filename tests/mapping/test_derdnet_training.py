"""DERD-Net training loop: the loss, targets, the DSI splits, reproducibility, learning a known relation,
and the checkpoints it writes."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from core.errors import ConfigError, InputError
from mapping.derdnet import DerdNet, load_checkpoint, save_checkpoint, sidecar_path
from mapping.derdnet.training import (
    TrainConfig,
    TrainingSamples,
    evaluate,
    masked_l1_loss,
    member_mask,
    normalise_targets,
    split_by_dsi,
    train_member,
    train_network,
    training_metadata,
)

torch.set_num_threads(1)

ZMIN, ZMAX = 4.0, 50.0


def plane_depth(k, num_planes, zmin=ZMIN, zmax=ZMAX):
    """Depth of plane k (near -> far order, inverse spacing) as the official checkpoints see it."""
    return 1.0 / (1.0 / zmin - (np.asarray(k) + 1) / num_planes * (1.0 / zmin - 1.0 / zmax))


def peak_samples(n, num_planes=16, radius=2, seed=0, distractors=False, dsi_of=None):
    """Sub-DSIs whose ray density peaks (sigma 1.5 planes, in every pixel) at the plane of the depth.

    With ``distractors`` half the samples get a sharp spike of 1.5x the peak at a random plane in the
    centre pixel only: the centre's argmax is wrong there, the neighbourhood still tells the depth.
    """
    rng = np.random.default_rng(seed)
    k = rng.integers(0, num_planes, n)
    planes = np.arange(num_planes)
    side = 2 * radius + 1
    profile = np.exp(-0.5 * ((planes[None, :] - k[:, None]) / 1.5) ** 2)
    weight = np.full((side, side), 0.6)
    weight[radius, radius] = 1.0
    sub = profile[:, :, None, None] * weight + 0.05 * rng.random((n, num_planes, side, side))
    if distractors:
        hit = np.nonzero(rng.random(n) < 0.5)[0]
        sub[hit, rng.integers(0, num_planes, hit.size), radius, radius] = 1.5
    sub /= sub.reshape(n, -1).max(axis=1)[:, None, None, None]
    dsi = np.arange(n) % 8 if dsi_of is None else dsi_of
    zeros = np.zeros(n, np.int64)
    return TrainingSamples(
        sub.astype(np.float32),
        plane_depth(k, num_planes)[:, None],
        dsi,
        zeros,
        zeros,
        zeros,
        ("peaks",),
        ZMIN,
        ZMAX,
    )


def test_concatenate_keeps_every_sample_and_offsets_the_sequence_index():
    parts = [peak_samples(n, seed=n) for n in (30, 20, 10)]
    joined = TrainingSamples.concatenate(parts)
    np.testing.assert_array_equal(joined.sub_dsis, np.concatenate([p.sub_dsis for p in parts]))
    np.testing.assert_array_equal(joined.targets_m, np.concatenate([p.targets_m for p in parts]))
    np.testing.assert_array_equal(joined.dsi_index, np.concatenate([p.dsi_index for p in parts]))
    np.testing.assert_array_equal(joined.sequence_index, np.repeat([0, 1, 2], [30, 20, 10]))
    assert joined.sequences == ("peaks",) * 3
    assert all(p is not None for p in parts)  # without release the caller's list is left alone
    released = TrainingSamples.concatenate(parts, release=True)
    assert parts == [None, None, None]
    np.testing.assert_array_equal(released.sub_dsis, joined.sub_dsis)
    with pytest.raises(InputError, match="disagree"):
        TrainingSamples.concatenate([peak_samples(5), peak_samples(5, num_planes=8)])


# the peak resident memory of concatenating 8 parts of 39 MB that only the list holds, in a fresh
# interpreter; the kernel's high-water mark is reset just before, so that a larger transient peak
# earlier in the process (imports, JIT compilation) cannot hide the copy
PEAK_RSS_OF_CONCATENATE = textwrap.dedent(
    """
    import re, sys
    from pathlib import Path
    import numpy as np
    from mapping.derdnet.training import TrainingSamples

    def status_kib(field):
        return int(re.search(field + r":\\s+(\\d+) kB", Path("/proc/self/status").read_text()).group(1))

    def part(n):
        zeros = np.zeros(n, np.int64)
        return TrainingSamples(np.ones((n, 100, 7, 7), np.float32), np.full((n, 1), 10.0, np.float32),
                               zeros, zeros, zeros, zeros, ("s",), 4.0, 50.0)

    parts = [part(2000) for _ in range(8)]
    Path("/proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS
    before = status_kib("VmRSS")
    joined = TrainingSamples.concatenate(parts, release=sys.argv[1] == "release")
    peak = status_kib("VmHWM")
    assert float(joined.sub_dsis.sum()) == 8 * 2000 * 4900
    print((peak - before) / 1024, 8 * 2000 * 4900 * 4 / 2**20)
    """
)


@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux's /proc/self/clear_refs")
@pytest.mark.parametrize("mode", ["release", "keep"])
def test_concatenate_with_release_frees_each_part_once_copied(mode):
    result = subprocess.run(
        [sys.executable, "-c", PEAK_RSS_OF_CONCATENATE, mode],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    growth_mib, total_mib = map(float, result.stdout.split())
    if mode == "release":
        assert growth_mib < 0.3 * total_mib  # one part (1/8) above the parts already resident
    else:
        assert growth_mib > 0.9 * total_mib  # the copy on top of the parts: what release avoids


# ---------------------------------------------------------------- loss and targets


def test_masked_l1_loss_matches_hand_computed_values():
    pred = torch.tensor([[0.1, 0.5, 0.2], [0.3, 0.9, 0.0]], requires_grad=True)
    target = torch.tensor([[0.2, float("nan"), 0.2], [float("nan"), 0.4, 1.0]])
    loss = masked_l1_loss(pred, target)
    # finite entries: |0.1-0.2| + |0.2-0.2| + |0.9-0.4| + |0.0-1.0| = 0.1 + 0 + 0.5 + 1.0 over 4
    assert loss.item() == pytest.approx(1.6 / 4, abs=1e-7)
    loss.backward()
    grad = pred.grad.numpy()
    assert np.all(np.isfinite(grad)), "NaN targets must not leak NaN gradients"
    np.testing.assert_allclose(grad, [[-0.25, 0.0, 0.0], [0.0, 0.25, -0.25]], atol=1e-7)


def test_masked_l1_loss_is_plain_l1_without_nans_and_zero_without_targets():
    pred = torch.tensor([[0.3], [0.8], [0.1]])
    target = torch.tensor([[0.5], [0.2], [0.1]])
    assert float(masked_l1_loss(pred, target)) == pytest.approx(float(torch.nn.L1Loss()(pred, target)))
    assert float(masked_l1_loss(pred, torch.full_like(pred, float("nan")))) == 0.0
    with pytest.raises(InputError, match="differ"):
        masked_l1_loss(pred, target[:2])


def test_targets_are_clipped_linear_normalised_depth():
    z = np.array([[2.0, 4.0, 27.0, 50.0, 80.0, np.nan]])
    np.testing.assert_allclose(normalise_targets(z, 4.0, 50.0), [[0.0, 0.0, 0.5, 1.0, 1.0, np.nan]])
    assert normalise_targets(z, 4.0, 50.0).dtype == np.float32


# ---------------------------------------------------------------- splits


def test_even_odd_members_follow_the_dsi_index():
    dsi = np.array([0, 0, 1, 2, 3, 3, 174, 175])
    np.testing.assert_array_equal(member_mask(dsi, "even"), [1, 1, 0, 1, 0, 0, 1, 0])
    np.testing.assert_array_equal(member_mask(dsi, "odd"), [0, 0, 1, 0, 1, 1, 0, 1])
    assert member_mask(dsi, "all").all()
    with pytest.raises(ConfigError, match="member"):
        member_mask(dsi, "both")


def test_validation_takes_whole_dsis_and_never_shares_one_with_training():
    # two sequences, 20 DSIs each, 5 pixels per DSI
    dsi = np.tile(np.repeat(np.arange(20), 5), 2)
    seq = np.repeat([0, 1], 100)
    base = peak_samples(200, num_planes=4, radius=1, dsi_of=dsi)
    samples = TrainingSamples(
        base.sub_dsis, base.targets_m, dsi, seq, base.rows, base.cols, ("a", "b"), ZMIN, ZMAX
    )
    split = split_by_dsi(samples, "even", val_every=4)
    assert not (split.train & split.val).any()
    assert set(samples.dsi_index[split.train | split.val] % 2) == {0}
    assert not set(split.train_dsis) & set(split.val_dsis)
    train_keys = set(zip(seq[split.train], dsi[split.train], strict=True))
    val_keys = set(zip(seq[split.val], dsi[split.val], strict=True))
    assert not train_keys & val_keys
    # the member's DSIs in order a0 a2 ... a18 b0 ... b18; every 4th (ordinals 3, 7, ...) validates
    assert split.val_dsis == [("a", 6), ("a", 14), ("b", 2), ("b", 10), ("b", 18)]
    assert split.val.sum() == 25 and split.train.sum() == 75  # whole DSIs: 5 pixels each
    assert split.to_json()["val"] == {"a": [6, 14], "b": [2, 10, 18]}
    none = split_by_dsi(samples, "odd", val_every=0)
    assert not none.val.any() and none.train.sum() == 100
    with pytest.raises(ConfigError, match="val_every"):
        split_by_dsi(samples, "odd", val_every=1)


# ---------------------------------------------------------------- training


def test_seeded_runs_give_identical_weights_and_other_seeds_do_not():
    samples = peak_samples(96, num_planes=8, radius=1)
    config = TrainConfig(epochs=2, batch_size=16, seed=3, val_every=0)
    a = train_network(samples, None, config, progress=False)
    b = train_network(samples, None, config, progress=False)
    sa, sb = a.net.state_dict(), b.net.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        assert torch.equal(sa[key], sb[key]), key
    assert [h.train_loss for h in a.history] == [h.train_loss for h in b.history]
    c = train_network(
        samples, None, TrainConfig(epochs=2, batch_size=16, seed=4, val_every=0), progress=False
    )
    assert not torch.equal(c.net.state_dict()["gru.weight_hh_l0"], sa["gru.weight_hh_l0"])


def test_training_on_an_index_equals_training_on_the_copied_subset():
    samples = peak_samples(160, num_planes=8, radius=1, seed=5)
    index = np.flatnonzero(np.arange(160) % 3 != 1)  # 107 of the samples, as a member's split takes them
    config = TrainConfig(epochs=2, batch_size=16, seed=2, val_every=0)
    copied = train_network(samples.subset(index), None, config, progress=False)
    in_place = train_network(samples, None, config, index=index, progress=False)
    for key, value in copied.net.state_dict().items():
        assert torch.equal(in_place.net.state_dict()[key], value), key
    assert [h.train_loss for h in in_place.history] == [h.train_loss for h in copied.history]
    everything = train_network(samples, None, config, progress=False)
    assert not torch.equal(
        everything.net.state_dict()["gru.weight_hh_l0"], copied.net.state_dict()["gru.weight_hh_l0"]
    )
    with pytest.raises(InputError, match=r"index must lie in \[0, 160\)"):
        train_network(samples, None, config, index=np.array([0, 160]), progress=False)


def test_training_learns_depth_from_the_peak_plane():
    train, held_out = peak_samples(512, seed=0), peak_samples(256, seed=1)
    torch.manual_seed(0)
    init_loss, _ = evaluate(DerdNet(2, 1), held_out)
    result = train_network(
        train, held_out, TrainConfig(epochs=10, batch_size=32, val_every=0), progress=False
    )
    t_train = normalise_targets(train.targets_m, ZMIN, ZMAX)
    t_held = normalise_targets(held_out.targets_m, ZMIN, ZMAX)
    constant = np.mean(np.abs(t_held - np.median(t_train)))  # the best input-blind guess
    final = result.history[result.best_epoch - 1].val_loss  # the kept epoch
    assert final < 0.25 * constant and final < 0.25 * init_loss, (final, constant, init_loss)
    assert result.history[-1].train_loss < result.history[0].train_loss
    # the held-out MAE in metres is the loss in metres (single-pixel: no target missing)
    loss, mae_m = evaluate(result.net, held_out)
    assert loss == pytest.approx(final, rel=1e-5) and mae_m <= loss * (ZMAX - ZMIN) + 1e-6


def test_training_from_initial_weights_starts_where_they_left_off():
    train, held_out = peak_samples(512, seed=0), peak_samples(256, seed=1)
    first = train_network(train, None, TrainConfig(epochs=6, batch_size=32, val_every=0), progress=False)
    before = {k: v.clone() for k, v in first.net.state_dict().items()}
    # a vanishing learning rate keeps whatever the run starts from
    still = TrainConfig(epochs=1, batch_size=32, lr=1e-9, weight_decay=0.0, val_every=0)
    kept = train_network(train, None, still, init=first.net, progress=False)
    for key, value in before.items():
        assert torch.allclose(kept.net.state_dict()[key], value, atol=1e-6), key
        assert torch.equal(first.net.state_dict()[key], value), key  # the initial network is not touched
    fresh = train_network(train, None, still, progress=False)
    trained_loss, fresh_loss = evaluate(kept.net, held_out)[0], evaluate(fresh.net, held_out)[0]
    assert trained_loss < 0.3 * fresh_loss, (trained_loss, fresh_loss)
    # continuing at a normal rate starts at the trained loss, not at a random network's
    more = train_network(train, None, TrainConfig(epochs=1, batch_size=32, val_every=0), init=first.net,
                         progress=False)  # fmt: skip
    scratch = train_network(train, None, TrainConfig(epochs=1, batch_size=32, val_every=0), progress=False)
    assert more.history[0].train_loss < 0.5 * scratch.history[0].train_loss
    with pytest.raises(InputError, match="initial weights have radius 1 and 1 output"):
        train_network(train, None, still, init=DerdNet(1, 1), progress=False)
    with pytest.raises(InputError, match="radius 2 and 9 output"):
        train_network(train, None, still, init=DerdNet(2, 9), progress=False)


def test_trained_network_beats_argmax_when_the_centre_is_misleading():
    train = peak_samples(1024, seed=0, distractors=True)
    held_out = peak_samples(256, seed=1, distractors=True)
    result = train_network(train, held_out, TrainConfig(epochs=8, batch_size=32, val_every=0), progress=False)
    _, net_mae = evaluate(result.net, held_out)
    centre = held_out.sub_dsis[:, :, 2, 2]
    argmax_mae = np.mean(np.abs(plane_depth(centre.argmax(axis=1), 16) - held_out.targets_m[:, 0]))
    assert net_mae < 0.5 * argmax_mae, (net_mae, argmax_mae)


def test_multipixel_training_ignores_missing_neighbours():
    base = peak_samples(128, num_planes=8, radius=1)
    targets = np.repeat(base.targets_m, 9, axis=1)
    targets[::2, :4] = np.nan  # half the samples miss some neighbours
    samples = TrainingSamples(
        base.sub_dsis, targets, base.dsi_index, base.sequence_index, base.rows, base.cols, ("p",), ZMIN, ZMAX
    )
    result = train_network(
        samples, samples, TrainConfig(epochs=2, batch_size=16, val_every=0), progress=False
    )
    assert result.net.outputs == 9
    assert all(np.isfinite(h.train_loss) and np.isfinite(h.val_loss) for h in result.history)
    assert all(torch.isfinite(p).all() for p in result.net.parameters())


def test_best_validation_epoch_is_kept():
    samples = peak_samples(160, num_planes=8, radius=1, dsi_of=np.repeat(np.arange(20), 8))
    result, split = train_member(
        samples, "even", TrainConfig(epochs=3, batch_size=16, val_every=3), progress=False
    )
    val_losses = [h.val_loss for h in result.history]
    assert result.best_epoch == int(np.argmin(val_losses)) + 1
    loss, _ = evaluate(result.net, samples.subset(split.val))
    assert loss == pytest.approx(min(val_losses), rel=1e-5)
    assert result.extra["member"] == "even" and result.extra["val_samples"] == split.val.sum()


def test_checkpoint_round_trips_with_its_metadata(tmp_path):
    samples = peak_samples(64, num_planes=8, radius=1)
    result = train_network(samples, None, TrainConfig(epochs=1, batch_size=16, val_every=0), progress=False)
    meta = training_metadata(
        samples, "peaks: a test", {"training": {"member": "even", "split": {"train": {}}}}
    )
    path = save_checkpoint(
        tmp_path / "even_model.pth", result.net, meta, optimizer_state=result.optimizer_state
    )
    payload = torch.load(path, weights_only=True)
    assert set(payload) == {"model_state_dict", "optimizer_state_dict"}
    assert payload["optimizer_state_dict"]["param_groups"][0]["weight_decay"] == 0.01
    fresh = DerdNet(1, 1)
    fresh.load_state_dict(payload["model_state_dict"], strict=True)
    loaded = load_checkpoint(path)
    for key, value in result.net.state_dict().items():
        assert torch.equal(loaded.net.state_dict()[key], value), key
    md = loaded.metadata
    assert (md.radius, md.outputs, md.num_planes, md.zmin_m, md.zmax_m, md.spacing) == (
        1,
        1,
        8,
        4.0,
        50.0,
        "inverse",
    )
    assert md.trained_on == "peaks: a test" and md.extra["training"]["member"] == "even"
    assert json.loads(sidecar_path(path).read_text())["num_planes"] == 8


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"epochs": 0}, "epochs"),
        ({"batch_size": -1}, "batch_size"),
        ({"lr": 0.0}, "lr"),
        ({"weight_decay": float("nan")}, "weight_decay"),
        ({"seed": -2}, "seed"),
        ({"val_every": 1}, "val_every"),
        ({"max_batches_per_epoch": 0}, "max_batches_per_epoch"),
    ],
)
def test_bad_training_settings_name_the_parameter(kwargs, name):
    with pytest.raises(ConfigError, match=name):
        TrainConfig(**kwargs)


def test_no_ground_truth_or_no_samples_is_a_clear_error():
    base = peak_samples(8, num_planes=4, radius=1)
    no_gt = TrainingSamples(
        base.sub_dsis, np.full((8, 1), np.nan), base.dsi_index, base.sequence_index, base.rows, base.cols,
        ("p",), ZMIN, ZMAX,
    )  # fmt: skip
    with pytest.raises(InputError, match="no ground-truth"):
        train_network(no_gt, None, TrainConfig(epochs=1), progress=False)
    with pytest.raises(InputError, match="no training samples"):
        train_network(base.subset(np.zeros(8, bool)), None, progress=False)
    with pytest.raises(InputError, match="targets_m"):
        TrainingSamples(base.sub_dsis, np.zeros((8, 4)), base.dsi_index, base.sequence_index, base.rows,
                        base.cols, ("p",), ZMIN, ZMAX)  # fmt: skip
    with pytest.raises(InputError, match="odd member has no training samples"):
        train_member(base.subset(base.dsi_index % 2 == 0), "odd", TrainConfig(epochs=1), progress=False)
