"""Training presets: every file in configs/training parses, encodes the paper's protocols, and a bad
key or value is an error that names it."""

from pathlib import Path

import pytest

from core.errors import ConfigError, InputError
from sequences.registry import DSEC_DRIVES, MVSEC_SEQUENCES, SYNTHETIC
from slam.training_config import load_training_config, protocol_from_dict

PRESETS = Path(__file__).resolve().parents[2] / "configs" / "training"
KNOWN = set(SYNTHETIC) | set(DSEC_DRIVES) | set(MVSEC_SEQUENCES)


@pytest.mark.parametrize("path", sorted(PRESETS.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_preset_parses_with_known_sequences_and_paper_settings(path):
    protocol = load_training_config(path)
    assert protocol.name == path.stem and protocol.member == "both"
    t = protocol.training
    assert (t.epochs, t.batch_size, t.lr, t.weight_decay) == (3, 64, 1e-3, 0.01)
    assert protocol.data.num_planes == 100 and protocol.data.radius == 3
    for fold in protocol.folds.values():
        for selection in fold.train + fold.test:
            assert selection.name in KNOWN


def test_presets_cover_the_three_protocols():
    assert {p.stem for p in PRESETS.glob("*.yaml")} == {
        "synthetic_street",
        "mvsec_cross_validation",
        "dsec_half_split",
    }
    mvsec = load_training_config(PRESETS / "mvsec_cross_validation.yaml")
    assert sorted(mvsec.folds) == list(MVSEC_SEQUENCES)
    for name, fold in mvsec.folds.items():  # train on the other two, test on the fold's own
        assert [s.name for s in fold.test] == [name]
        assert sorted(s.name for s in fold.train) == sorted(set(MVSEC_SEQUENCES) - {name})
    pins = {s.name: s.max_confidence for f in mvsec.folds.values() for s in f.train + f.test}
    assert pins == {"indoor_flying1": 57.7, "indoor_flying2": 78.0, "indoor_flying3": 78.8}
    assert mvsec.data.depth_range_m == (1.0, 6.5)

    dsec = load_training_config(PRESETS / "dsec_half_split.yaml")
    half1, half2 = dsec.fold("dsec_half1"), dsec.fold("dsec_half2")
    assert half1.train[0].dsi_range == (174, None) and half1.test[0].dsi_range == (0, 174)
    assert half2.train[0].dsi_range == (0, 174) and half2.test[0].dsi_range == (174, None)
    assert dsec.data.max_confidence == 468.0 and dsec.data.depth_range_m == (4.0, 50.0)

    street = load_training_config(PRESETS / "synthetic_street.yaml").fold(None)
    assert [s.name for s in street.train] == [f"synthetic_street_train{i}" for i in (1, 2, 3)]
    assert [s.name for s in street.test] == ["synthetic_street"]


def minimal(**extra):
    return {"folds": {"f": {"train": ["a"]}}, **extra}


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (minimal(epochs=3), r"unknown key\(s\) \['epochs'\]"),
        (minimal(data={"multi_pixel": True}), "multi_pixel"),
        (minimal(training={"learning_rate": 1e-3}), "learning_rate"),
        ({"folds": {"f": {"train": ["a"], "tset": ["b"]}}}, "tset"),
        ({"folds": {"f": {"train": [{"name": "a", "range": [0, 3]}]}}}, "range"),
        (minimal(training={"epochs": 0}), "epochs"),
        (minimal(data={"filter": "densest"}), "filter"),
        (minimal(member="all"), "member"),
        ({"folds": {"f": {"test": ["a"]}}}, "train"),
        ({"folds": {}}, "folds"),
    ],
)
def test_bad_presets_name_the_offending_key(data, match):
    with pytest.raises(ConfigError, match=match):
        protocol_from_dict(data, source="x.yaml")


def test_fold_choice_and_missing_file(tmp_path):
    mvsec = load_training_config(PRESETS / "mvsec_cross_validation.yaml")
    with pytest.raises(ConfigError, match="--fold"):
        mvsec.fold(None)
    with pytest.raises(ConfigError, match="no fold 'indoor_flying4'"):
        mvsec.fold("indoor_flying4")
    with pytest.raises(InputError, match="does not exist"):
        load_training_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("folds: [unclosed")
    with pytest.raises(InputError, match="not valid YAML"):
        load_training_config(bad)
