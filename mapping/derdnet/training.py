"""DERD-Net training: the official implementation's protocol (tub-rip/DERD-Net) in plain torch.

- Targets are normalised LINEAR depth ``(z - zmin) / (zmax - zmin)`` clipped to [0, 1] (depth clipped
  to [zmin, zmax], the reference's ``clip_targets=True`` for training).
- Loss: L1 between the RAW (unclipped) output and the target; for multi-pixel networks the mean runs
  over the non-NaN targets only (the reference's ``CustomMAELoss``), which for single-pixel targets
  (all present) is ``nn.L1Loss``.
- AdamW (lr 1e-3, weight decay 0.01, PyTorch's betas and eps), batch 64, 3 epochs, no scheduler
  (``lr_schedule: cosine`` optionally anneals the rate for longer runs),
  no augmentation; the step order forward -> backward -> step -> zero_grad.
- The two ensemble members learn from the even- and the odd-indexed DSIs (index within the sequence).

On purpose unlike the reference: python, numpy and torch are seeded and each epoch's order is a
seeded permutation, so a run is reproducible (bit-exact on CPU); a validation split of whole DSIs
(every ``val_every``-th DSI of the member, never single pixels: neighbouring pixels of one DSI are
nearly the same sample and would leak) picks the epoch that is kept.

This module sees only arrays (no sequences); :mod:`slam.training_data` builds the samples.
"""

from __future__ import annotations

import copy
import logging
import math
import random
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from tqdm import tqdm

from core.errors import ConfigError, InputError
from mapping.depth_planes import PlaneSpacing
from mapping.derdnet.checkpoints import DerdNetMetadata
from mapping.derdnet.inference import depth_to_normalised, resolve_device
from mapping.derdnet.model import MULTIPIXEL_OUTPUTS, DerdNet

log = logging.getLogger(__name__)

Member = Literal["even", "odd", "all"]
MEMBERS: tuple[Member, ...] = ("even", "odd", "all")


@dataclass(frozen=True, eq=False)
class TrainingSamples:
    """Sub-DSIs with their ground-truth depth, and where each one came from.

    Attributes:
        sub_dsis: (N, D, S, S) float32, as :func:`~mapping.derdnet.subdsi.extract_sub_dsis` makes them
            (planes near -> far, each divided by its maximum).
        targets_m: (N, outputs) float32 ground-truth depth [m], raw (not clipped), NaN = no ground
            truth; outputs = 1 (the pixel) or 9 (its 3x3 neighbourhood in ``NEIGHBOUR_OFFSETS`` order).
        dsi_index: (N,) int64 index of the sample's DSI among its sequence's standard windows.
        sequence_index: (N,) int64 index into ``sequences``.
        rows, cols: (N,) int64 pixel of the Sub-DSI centre.
        sequences: names of the sequences the samples came from.
        zmin_m, zmax_m: depth range [m] of the DSIs (and of the output normalisation).
        spacing: plane spacing of the DSIs.
    """

    sub_dsis: np.ndarray
    targets_m: np.ndarray
    dsi_index: np.ndarray
    sequence_index: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    sequences: tuple[str, ...]
    zmin_m: float
    zmax_m: float
    spacing: PlaneSpacing = "inverse"

    def __post_init__(self) -> None:
        sub = np.ascontiguousarray(self.sub_dsis, np.float32)
        if sub.ndim != 4 or sub.shape[2] != sub.shape[3] or sub.shape[2] % 2 == 0 or sub.shape[1] < 1:
            raise InputError(f"sub_dsis must be (N, D, S, S) with odd S, got shape {sub.shape}")
        n = len(sub)
        targets = np.asarray(self.targets_m, np.float32)
        if targets.ndim == 1:
            targets = targets[:, None]
        if targets.shape not in ((n, 1), (n, MULTIPIXEL_OUTPUTS)):
            raise InputError(f"targets_m must be (N, 1) or (N, 9) with N = {n}, got shape {targets.shape}")
        object.__setattr__(self, "sub_dsis", sub)
        object.__setattr__(self, "targets_m", targets)
        for name in ("dsi_index", "sequence_index", "rows", "cols"):
            a = np.asarray(getattr(self, name), np.int64).reshape(-1)
            if a.shape != (n,):
                raise InputError(f"{name} must have N = {n} entries, got {a.shape}")
            object.__setattr__(self, name, a)
        object.__setattr__(self, "sequences", tuple(self.sequences))
        if n and (self.sequence_index.min() < 0 or self.sequence_index.max() >= len(self.sequences)):
            raise InputError(f"sequence_index must index the {len(self.sequences)} sequences")
        if not (0 < self.zmin_m < self.zmax_m):
            raise ConfigError(f"need 0 < zmin_m < zmax_m, got {self.zmin_m}, {self.zmax_m}")

    def __len__(self) -> int:
        return len(self.sub_dsis)

    @property
    def num_planes(self) -> int:
        return self.sub_dsis.shape[1]

    @property
    def radius(self) -> int:
        return self.sub_dsis.shape[2] // 2

    @property
    def outputs(self) -> int:
        return self.targets_m.shape[1]

    def subset(self, index: np.ndarray) -> TrainingSamples:
        """The samples at ``index`` (a bool mask or integer indices), in that order."""
        return TrainingSamples(
            self.sub_dsis[index],
            self.targets_m[index],
            self.dsi_index[index],
            self.sequence_index[index],
            self.rows[index],
            self.cols[index],
            self.sequences,
            self.zmin_m,
            self.zmax_m,
            self.spacing,
        )

    def dsi_keys(self) -> list[tuple[str, int]]:
        """The distinct (sequence name, DSI index) of the samples, sorted by sequence order and index."""
        pairs = np.unique(np.stack([self.sequence_index, self.dsi_index], axis=1), axis=0)
        return [(self.sequences[s], int(d)) for s, d in pairs]

    @classmethod
    def concatenate(cls, parts: list[TrainingSamples], *, release: bool = False) -> TrainingSamples:
        """All samples of ``parts`` (each part keeps its own sequences); they must share D, S, outputs,
        depth range and spacing.

        With ``release`` the list gives up each part (its entry becomes None) once its Sub-DSIs are
        copied, so parts that nothing else holds are freed on the way: the peak stays near the total
        plus one part instead of twice the total (gigabytes for a few sequences).
        """
        if not parts:
            raise InputError("no training samples to concatenate")
        first = parts[0]
        for i in range(1, len(parts)):
            _check_compatible(parts[i], first)
        offsets = np.cumsum([0] + [len(p.sequences) for p in parts[:-1]])
        sub_dsis = np.empty((sum(len(p) for p in parts), *first.sub_dsis.shape[1:]), np.float32)
        joined = cls(
            sub_dsis,  # filled below: np.empty's pages are committed as each part is copied in
            np.concatenate([p.targets_m for p in parts]),
            np.concatenate([p.dsi_index for p in parts]),
            np.concatenate([p.sequence_index + o for p, o in zip(parts, offsets, strict=True)]),
            np.concatenate([p.rows for p in parts]),
            np.concatenate([p.cols for p in parts]),
            tuple(name for p in parts for name in p.sequences),
            first.zmin_m,
            first.zmax_m,
            first.spacing,
        )
        del first  # with release, the last reference to the first part is the list's
        start = 0
        for i in range(len(parts)):
            n = len(parts[i])
            joined.sub_dsis[start : start + n] = parts[i].sub_dsis
            start += n
            if release:
                parts[i] = None  # type: ignore[call-overload]
        return joined


def _check_compatible(part: TrainingSamples, first: TrainingSamples) -> None:
    if part.sub_dsis.shape[1:] != first.sub_dsis.shape[1:] or part.outputs != first.outputs:
        raise InputError(
            f"samples disagree: Sub-DSIs {part.sub_dsis.shape[1:]} with {part.outputs} outputs vs "
            f"{first.sub_dsis.shape[1:]} with {first.outputs} outputs"
        )
    if (part.zmin_m, part.zmax_m, part.spacing) != (first.zmin_m, first.zmax_m, first.spacing):
        raise InputError(
            f"samples come from DSIs over {part.zmin_m:g}-{part.zmax_m:g} m ({part.spacing}) and "
            f"{first.zmin_m:g}-{first.zmax_m:g} m ({first.spacing}); one network needs one range"
        )


def normalise_targets(targets_m: np.ndarray, zmin_m: float, zmax_m: float) -> np.ndarray:
    """Training targets ``(clip(z, zmin, zmax) - zmin) / (zmax - zmin)``, float32 in [0, 1]; NaN stays NaN."""
    return np.clip(depth_to_normalised(targets_m, zmin_m, zmax_m), 0.0, 1.0).astype(np.float32)


def masked_l1_loss(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean ``|prediction - target|`` over the entries where ``target`` is finite.

    Args:
        prediction: (B, K) raw network output.
        target: (B, K) normalised targets, NaN where there is no ground truth.

    Returns:
        a scalar; 0 (still attached to the graph) when no target is finite. Masked entries get zero
        gradient: the NaNs are replaced before the subtraction, never multiplied into it.
    """
    if prediction.shape != target.shape:
        raise InputError(f"prediction {tuple(prediction.shape)} and target {tuple(target.shape)} differ")
    valid = torch.isfinite(target)
    filled = torch.where(valid, target, torch.zeros_like(target))
    err = (prediction - filled).abs() * valid
    return err.sum() / valid.sum().clamp(min=1)


def member_mask(dsi_index: np.ndarray, member: Member) -> np.ndarray:
    """(N,) bool: the samples whose DSI belongs to the ensemble member (even / odd DSI index, or all)."""
    if member not in MEMBERS:
        raise ConfigError(f"member must be one of {list(MEMBERS)}, got {member!r}")
    dsi_index = np.asarray(dsi_index, np.int64)
    if member == "all":
        return np.ones(dsi_index.shape, bool)
    return dsi_index % 2 == (0 if member == "even" else 1)


@dataclass(frozen=True)
class DsiSplit:
    """Which samples (and DSIs) train a member and which validate it.

    Attributes:
        train, val: (N,) bool masks over the samples; disjoint, and no DSI has samples in both.
        train_dsis, val_dsis: the (sequence, DSI index) pairs on each side.
    """

    train: np.ndarray
    val: np.ndarray
    train_dsis: list[tuple[str, int]]
    val_dsis: list[tuple[str, int]]

    def to_json(self) -> dict[str, dict[str, list[int]]]:
        """``{"train": {sequence: [DSI indices]}, "val": {...}}``."""

        def group(keys):
            out: dict[str, list[int]] = {}
            for name, index in keys:
                out.setdefault(name, []).append(int(index))
            return out

        return {"train": group(self.train_dsis), "val": group(self.val_dsis)}


def split_by_dsi(samples: TrainingSamples, member: Member, val_every: int) -> DsiSplit:
    """The member's DSIs, every ``val_every``-th of them (ordinal ``val_every - 1``, ``2 val_every - 1``,
    ... in sequence order and DSI index) held out for validation; ``val_every = 0``: no validation.

    Whole DSIs go to one side, never single pixels.
    """
    if not isinstance(val_every, int) or val_every < 0 or val_every == 1:
        raise ConfigError(f"val_every must be 0 (no validation) or an integer >= 2, got {val_every!r}")
    in_member = member_mask(samples.dsi_index, member)
    keys = np.stack([samples.sequence_index, samples.dsi_index], axis=1)
    member_keys = np.unique(keys[in_member], axis=0)  # sorted by (sequence, DSI index)
    ordinal = np.arange(len(member_keys))
    is_val = (ordinal % val_every == val_every - 1) if val_every else np.zeros(len(member_keys), bool)
    val_keys = member_keys[is_val]
    stride = int(keys[:, 1].max()) + 1 if len(keys) else 1  # one integer code per (sequence, DSI)
    in_val = in_member & np.isin(keys[:, 0] * stride + keys[:, 1], val_keys[:, 0] * stride + val_keys[:, 1])

    def named(rows):
        return [(samples.sequences[s], int(d)) for s, d in rows]

    return DsiSplit(in_member & ~in_val, in_val, named(member_keys[~is_val]), named(val_keys))


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (defaults: the paper's).

    Attributes:
        epochs: passes over the training samples.
        batch_size: samples per step.
        lr: AdamW learning rate.
        weight_decay: AdamW (decoupled) weight decay.
        seed: seeds python, numpy, torch, the weight init and the data order.
        val_every: every val_every-th DSI of a member validates it (0: no validation, the last
            epoch is kept).
        max_batches_per_epoch: stop each epoch after this many steps (None: all; for quick checks).
        eval_batch_size: samples per forward pass when evaluating.
        device: ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``"auto"``.
        lr_schedule: ``"constant"`` (the paper's) or ``"cosine"``: per step from ``lr`` down to
            ``lr / 100`` over all epochs, for runs longer than the paper's three epochs.
    """

    epochs: int = 3
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.01
    seed: int = 0
    val_every: int = 10
    max_batches_per_epoch: int | None = None
    eval_batch_size: int = 1024
    device: str = "cpu"
    lr_schedule: str = "constant"

    def __post_init__(self) -> None:
        if self.lr_schedule not in ("constant", "cosine"):
            raise ConfigError(
                f"training lr_schedule must be 'constant' or 'cosine', got {self.lr_schedule!r}"
            )
        for name in ("epochs", "batch_size", "eval_batch_size"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"training {name} must be a positive integer, got {value!r}")
        mb = self.max_batches_per_epoch
        if mb is not None and (not isinstance(mb, int) or isinstance(mb, bool) or mb < 1):
            raise ConfigError(f"training max_batches_per_epoch must be null or an integer >= 1, got {mb!r}")
        for name in ("lr", "weight_decay"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                raise ConfigError(f"training {name} must be a finite number >= 0, got {value!r}")
        if self.lr <= 0:
            raise ConfigError(f"training lr must be positive, got {self.lr!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ConfigError(f"training seed must be an integer >= 0, got {self.seed!r}")
        k = self.val_every
        if not isinstance(k, int) or k < 0 or k == 1:
            raise ConfigError(f"val_every must be 0 (no validation) or an integer >= 2, got {k!r}")


@dataclass(frozen=True)
class EpochStats:
    """One epoch's figures: losses in normalised units, MAE in metres against the clipped targets.

    ``train_*`` are accumulated over the epoch's steps (the weights change meanwhile); ``val_*`` are
    None without validation samples.
    """

    epoch: int
    train_loss: float
    train_mae_m: float
    val_loss: float | None
    val_mae_m: float | None
    steps: int
    seconds: float


@dataclass(eq=False)
class TrainResult:
    """A trained member.

    Attributes:
        net: the kept network (the best validation epoch, else the last), in eval mode, on the CPU.
        optimizer_state: the AdamW state at the end of that epoch.
        history: per-epoch figures.
        best_epoch: the kept epoch (1-based).
        config: the settings used.
    """

    net: DerdNet
    optimizer_state: dict[str, Any]
    history: list[EpochStats]
    best_epoch: int
    config: TrainConfig
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "best_epoch": self.best_epoch,
            "config": asdict(self.config),
            "history": [asdict(h) for h in self.history],
            **self.extra,
        }


def seed_everything(seed: int) -> None:
    """Seed python's ``random``, numpy's global generator and torch (CPU and CUDA)."""
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002  code that draws from the global generator
    torch.manual_seed(seed)


def evaluate(
    net: DerdNet,
    samples: TrainingSamples,
    *,
    batch_size: int = 1024,
    device: str | torch.device = "cpu",
) -> tuple[float, float]:
    """``(loss, MAE [m])`` of ``net`` on ``samples``: the masked L1 of the raw output and the MAE of the
    output clipped to [0, 1], both over every finite target entry and against the clipped targets."""
    dev = resolve_device(device)
    targets = normalise_targets(samples.targets_m, samples.zmin_m, samples.zmax_m)
    was_training = net.training
    net.eval()
    abs_raw = abs_clip = 0.0
    count = 0
    with torch.inference_mode():
        for start in range(0, len(samples), batch_size):
            x = torch.from_numpy(samples.sub_dsis[start : start + batch_size]).to(dev)
            t = torch.from_numpy(targets[start : start + batch_size]).to(dev)
            y = net(x)
            valid = torch.isfinite(t)
            t = torch.where(valid, t, torch.zeros_like(t))
            abs_raw += float(((y - t).abs() * valid).sum())
            abs_clip += float(((y.clamp(0.0, 1.0) - t).abs() * valid).sum())
            count += int(valid.sum())
    net.train(was_training)
    if count == 0:
        return math.nan, math.nan
    return abs_raw / count, abs_clip / count * (samples.zmax_m - samples.zmin_m)


def _check_trainable(targets_m: np.ndarray, what: str) -> None:
    if len(targets_m) == 0:
        raise InputError(f"no {what} samples: the selected DSIs have no selected pixels with ground truth")
    if not np.isfinite(targets_m).any():
        raise InputError(f"the {what} samples have no ground-truth depth at all")


def train_network(
    train: TrainingSamples,
    val: TrainingSamples | None = None,
    config: TrainConfig | None = None,
    *,
    index: np.ndarray | None = None,
    progress: bool = True,
    desc: str = "train",
    init: DerdNet | None = None,
) -> TrainResult:
    """Train one DERD-Net on ``train``, keeping the epoch with the lowest loss on ``val``.

    Args:
        train: training samples (their D, radius and outputs set the network's).
        val: validation samples (None or empty: the last epoch is kept).
        config: optimisation settings.
        index: (M,) int positions in ``train`` to learn from, as ``train.subset(index)`` would (the
            same network bit for bit) without copying their Sub-DSIs; None: all samples.
        progress: show a tqdm bar per epoch with the running loss.
        desc: label of the bar.
        init: start from (a copy of) these weights instead of the seeded random ones: fine-tuning,
            or a warm restart of a finished schedule; its radius and outputs must be the samples'.
            The optimizer starts afresh.

    Returns:
        the kept network (eval mode, CPU), its optimizer state and the history.

    Raises:
        InputError: no samples or no ground truth; val samples shaped unlike the training ones; init
            shaped unlike the samples.
    """
    config = config or TrainConfig()
    rows = np.arange(len(train)) if index is None else np.asarray(index, np.int64).reshape(-1)
    if rows.size and not (0 <= rows.min() and rows.max() < len(train)):
        raise InputError(
            f"index must lie in [0, {len(train)}), the training samples; got {rows.min()}..{rows.max()}"
        )
    targets_m = train.targets_m[rows]  # small (N x outputs); the Sub-DSIs are read per batch
    _check_trainable(targets_m, "training")
    if val is not None and len(val) == 0:
        val = None
    if val is not None and (val.sub_dsis.shape[1:], val.outputs) != (train.sub_dsis.shape[1:], train.outputs):
        raise InputError("validation samples must have the training samples' Sub-DSI shape and outputs")
    if init is not None and (init.radius, init.outputs) != (train.radius, train.outputs):
        raise InputError(
            f"the initial weights have radius {init.radius} and {init.outputs} output(s), the samples "
            f"radius {train.radius} and {train.outputs}; start from weights made for these Sub-DSIs"
        )
    dev = resolve_device(config.device)
    seed_everything(config.seed)
    net = (DerdNet(train.radius, train.outputs) if init is None else copy.deepcopy(init).cpu()).to(dev)
    optimizer = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    targets = normalise_targets(targets_m, train.zmin_m, train.zmax_m)
    order_rng = torch.Generator().manual_seed(config.seed)  # the data order depends on the seed only
    scale_m = train.zmax_m - train.zmin_m
    n = len(rows)
    steps_per_epoch = math.ceil(n / config.batch_size)
    if config.max_batches_per_epoch is not None:
        steps_per_epoch = min(steps_per_epoch, config.max_batches_per_epoch)

    scheduler = None
    if config.lr_schedule == "cosine":
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
            optimizer, T_max=config.epochs * steps_per_epoch, eta_min=config.lr / 100
        )
    history: list[EpochStats] = []
    best: tuple[float, int, dict, dict] | None = None  # (val loss, epoch, net state, optimizer state)
    for epoch in range(1, config.epochs + 1):
        t0 = time.perf_counter()
        net.train()
        order = torch.randperm(n, generator=order_rng).numpy()
        abs_raw = abs_clip = 0.0
        count = 0
        bar = tqdm(
            range(steps_per_epoch),
            desc=f"{desc} epoch {epoch}/{config.epochs}",
            unit="batch",
            disable=not progress,
            leave=False,
        )
        for step in bar:
            batch = np.sort(order[step * config.batch_size : (step + 1) * config.batch_size])
            x = torch.from_numpy(train.sub_dsis[rows[batch]]).to(dev)
            t = torch.from_numpy(targets[batch]).to(dev)
            y = net(x)
            loss = masked_l1_loss(y, t)
            loss.backward()
            optimizer.step()
            optimizer.zero_grad()
            if scheduler is not None:
                scheduler.step()
            with torch.no_grad():
                valid = torch.isfinite(t)
                k = int(valid.sum())
                abs_raw += loss.item() * k
                abs_clip += float(((y.clamp(0.0, 1.0) - torch.nan_to_num(t)).abs() * valid).sum())
                count += k
            bar.set_postfix(loss=f"{abs_raw / max(count, 1):.4f}")
        bar.close()
        val_loss = val_mae = None
        if val is not None:
            val_loss, val_mae = evaluate(net, val, batch_size=config.eval_batch_size, device=dev)
        stats = EpochStats(
            epoch,
            abs_raw / max(count, 1),
            abs_clip / max(count, 1) * scale_m,
            val_loss,
            val_mae,
            steps_per_epoch,
            time.perf_counter() - t0,
        )
        history.append(stats)
        val_text = "" if val_loss is None else f", val loss {val_loss:.4f} (MAE {val_mae:.3f} m)"
        log.info(
            "%s epoch %d/%d: train loss %.4f (MAE %.3f m)%s",
            desc,
            epoch,
            config.epochs,
            stats.train_loss,
            stats.train_mae_m,
            val_text,
        )
        # without validation every epoch "improves", so the last one is kept
        score = -epoch if val_loss is None else val_loss
        if best is None or score < best[0]:
            state = {k: v.detach().cpu().clone() for k, v in net.state_dict().items()}
            best = (score, epoch, state, copy.deepcopy(optimizer.state_dict()))
    assert best is not None
    kept = DerdNet(train.radius, train.outputs)
    kept.load_state_dict(best[2], strict=True)
    return TrainResult(kept.eval(), _to_cpu(best[3]), history, best[1], config)


def _to_cpu(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_to_cpu(v) for v in obj]
    return obj


def training_metadata(samples: TrainingSamples, trained_on: str, extra: dict[str, Any]) -> DerdNetMetadata:
    """Sidecar metadata of a network trained on ``samples`` (D, range, spacing, radius, outputs)."""
    return DerdNetMetadata(
        radius=samples.radius,
        outputs=samples.outputs,
        num_planes=samples.num_planes,
        zmin_m=samples.zmin_m,
        zmax_m=samples.zmax_m,
        spacing=samples.spacing,
        trained_on=trained_on,
        extra=extra,
    )


def train_member(
    samples: TrainingSamples,
    member: Member,
    config: TrainConfig | None = None,
    *,
    progress: bool = True,
    init: DerdNet | None = None,
) -> tuple[TrainResult, DsiSplit]:
    """Split ``samples`` for an ensemble member (:func:`split_by_dsi`) and train it (from ``init``'s
    weights when given, see :func:`train_network`).

    Raises:
        InputError: the member has no training DSIs with ground truth.
    """
    config = config or TrainConfig()
    split = split_by_dsi(samples, member, config.val_every)
    if not split.train.any():
        raise InputError(
            f"the {member} member has no training samples ({len(split.val_dsis)} validation DSIs); "
            "use more DSIs or a larger val_every"
        )
    val = samples.subset(split.val) if split.val.any() else None
    # the member's half of the samples is not copied: gigabytes for a few sequences
    train_rows = np.flatnonzero(split.train)
    result = train_network(samples, val, config, index=train_rows, progress=progress, desc=member, init=init)
    result.extra.update(
        member=member,
        train_samples=int(split.train.sum()),
        val_samples=int(split.val.sum()),
        split=split.to_json(),
    )
    return result, split
