"""DERD-Net training protocols: ``configs/training/*.yaml`` -> :class:`TrainingProtocol`.

A preset names the data settings, the optimisation settings, the ensemble members and one or more
folds (train / test sequences). Layout (every section and key optional except ``folds``)::

    name: mvsec_cross_validation
    description: free text
    member: both                       # even | odd | both
    data:     {monocular: false, multipixel: false, filter: orig, max_confidence: 0, num_planes: 100,
               radius: 3, depth_range_m: null, voting: bilinear, max_samples_per_dsi: null, sample_seed: 0}
    training: {epochs: 3, batch_size: 64, lr: 1.0e-3, weight_decay: 0.01, seed: 0, val_every: 10,
               max_batches_per_epoch: null, eval_batch_size: 1024, device: cpu}
    folds:
      <fold name>:                     # by the reference's habit, named after the TEST split
        train: [name, {name: ..., dsi_range: [start, stop or null], max_confidence: ...}, ...]
        test:  [...]                   # informational: what the fold's weights should be evaluated on

Unknown keys anywhere are a :class:`~core.errors.ConfigError` naming the key and the file.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from core.errors import ConfigError, InputError
from mapping.derdnet.training import TrainConfig
from slam.training_data import SequenceSelection, TrainingDataConfig

MemberChoice = Literal["even", "odd", "both"]


@dataclass(frozen=True)
class Fold:
    """One train / test division of the data.

    Attributes:
        name: the fold's name (the official checkpoints name the test split).
        train: the training sequences.
        test: the held-out sequences (not read by training).
    """

    name: str
    train: tuple[SequenceSelection, ...]
    test: tuple[SequenceSelection, ...] = ()


@dataclass(frozen=True)
class TrainingProtocol:
    """A training preset.

    Attributes:
        name: the preset's name.
        description: what it reproduces.
        data: how samples are made.
        training: optimisation settings.
        member: ``"even"``, ``"odd"`` or ``"both"`` ensemble members.
        folds: the folds by name.
    """

    name: str = "custom"
    description: str = ""
    data: TrainingDataConfig = field(default_factory=TrainingDataConfig)
    training: TrainConfig = field(default_factory=TrainConfig)
    member: MemberChoice = "both"
    folds: dict[str, Fold] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.member not in ("even", "odd", "both"):
            raise ConfigError(f"member must be 'even', 'odd' or 'both', got {self.member!r}")

    def fold(self, name: str | None) -> Fold:
        """The fold ``name``; None is fine when there is exactly one."""
        if name is None:
            if len(self.folds) != 1:
                raise ConfigError(
                    f"training preset {self.name!r} has folds {sorted(self.folds)}; choose one with --fold"
                )
            return next(iter(self.folds.values()))
        if name not in self.folds:
            known = sorted(self.folds)
            raise ConfigError(f"training preset {self.name!r} has no fold {name!r}; its folds: {known}")
        return self.folds[name]

    def to_dict(self) -> dict[str, Any]:
        """Plain data (for the training log)."""
        return dataclasses.asdict(self)


def _check_keys(data: Any, allowed: set[str], where: str) -> dict[str, Any]:
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a mapping, got {type(data).__name__}")
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    return data


def _dataclass_from(cls, data: Any, where: str):
    names = {f.name for f in dataclasses.fields(cls)}
    data = _check_keys(data or {}, names, where)
    if "depth_range_m" in data and data["depth_range_m"] is not None:
        data = {**data, "depth_range_m": tuple(data["depth_range_m"])}
    try:
        return cls(**data)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from exc
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def _selection(item: Any, where: str) -> SequenceSelection:
    if isinstance(item, str):
        return SequenceSelection(item)
    data = _check_keys(item, {"name", "dsi_range", "max_confidence"}, where)
    if "name" not in data:
        raise ConfigError(f"{where}: a sequence entry needs a 'name'")
    if "dsi_range" in data:
        data = {**data, "dsi_range": tuple(data["dsi_range"])}
    return SequenceSelection(**data)


def _fold(name: str, data: Any, where: str) -> Fold:
    data = _check_keys(data, {"train", "test"}, f"{where} fold {name!r}")
    if not data.get("train"):
        raise ConfigError(f"{where} fold {name!r}: 'train' must list at least one sequence")
    lists = {}
    for key in ("train", "test"):
        items = data.get(key) or []
        if not isinstance(items, list):
            raise ConfigError(f"{where} fold {name!r}: '{key}' must be a list of sequences")
        lists[key] = tuple(_selection(it, f"{where} fold {name!r} {key}[{i}]") for i, it in enumerate(items))
    return Fold(name, lists["train"], lists["test"])


def protocol_from_dict(data: Any, *, source: str = "training config") -> TrainingProtocol:
    """Build a :class:`TrainingProtocol` from parsed YAML (see the module docstring for the layout)."""
    data = _check_keys(data, {"name", "description", "member", "data", "training", "folds"}, source)
    folds_data = _check_keys(data.get("folds") or {}, set(data.get("folds") or {}), f"{source} folds")
    if not folds_data:
        raise ConfigError(f"{source}: 'folds' must name at least one fold")
    folds = {str(k): _fold(str(k), v, source) for k, v in folds_data.items()}
    return TrainingProtocol(
        name=str(data.get("name", Path(source).stem)),
        description=str(data.get("description", "")),
        data=_dataclass_from(TrainingDataConfig, data.get("data"), f"{source} data"),
        training=_dataclass_from(TrainConfig, data.get("training"), f"{source} training"),
        member=data.get("member", "both"),
        folds=folds,
    )


def load_training_config(path: str | Path) -> TrainingProtocol:
    """Read a training preset (``configs/training/<name>.yaml``).

    Raises:
        InputError: the file is missing or not YAML.
        ConfigError: unknown keys or bad values (the message names them).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"training config {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise InputError(f"{path} is not valid YAML: {exc}") from exc
    return protocol_from_dict(data, source=str(path))
