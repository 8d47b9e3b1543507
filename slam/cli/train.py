"""``slam-train``: train DERD-Net ensemble members on sequences with ground-truth depth.

    slam-train --config configs/training/synthetic_street.yaml --out runs/derdnet_street
    slam-train --sequences synthetic_street_train1 --out runs/x --epochs 1 --multipixel
    slam-train --sequences my_drive --init-weights even_model.pth odd_model.pth --lr 3e-4 --out runs/ft

``--init-weights`` starts each member from a trained checkpoint (ours or an official one) instead of
random weights: fine-tuning on new data, or a warm restart of a finished learning-rate schedule. One
checkpoint starts every member; two start the even and the odd member. The checkpoint must be made for
the samples' Sub-DSIs (radius, outputs, D, depth range and spacing, from its sidecar); the optimizer
starts afresh. With ``--widen-init`` a checkpoint for smaller Sub-DSIs starts a larger radius (e.g.
7x7 weights for ``--radius 4``): :func:`mapping.derdnet.model.widen_radius` embeds it so that it first
sees only the centre of each Sub-DSI, and training learns what the border adds.

Writes into ``--out`` (which must not exist yet, or be empty):

- ``even_model.pth`` / ``odd_model.pth``: the official format (``model_state_dict``,
  ``optimizer_state_dict``), the epoch with the lowest validation loss of each member;
- ``even_model.json`` / ``odd_model.json``: the metadata sidecars (D, depth range, spacing, radius,
  outputs, the training sequences and the DSI split) that :func:`mapping.derdnet.load_checkpoint` reads;
- ``training_log.json``: the resolved settings, the per-sequence sample reports and each member's
  per-epoch losses and MAE;
- ``samples/<sequence>-<key>.npz`` with ``--cache-samples``.

Settings: the defaults are the paper's; a ``--config`` preset overrides them; explicit flags
override the preset.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import sys
import time
from pathlib import Path

import torch

from core.errors import ConfigError, InputError
from mapping.depth_planes import DepthPlanes
from mapping.derdnet.checkpoints import DerdNetCheckpoint, load_checkpoint, save_checkpoint
from mapping.derdnet.inference import resolve_device, thread_limit
from mapping.derdnet.model import widen_radius
from mapping.derdnet.training import TrainingSamples, train_member, training_metadata
from slam.cli.common import fresh_output_dir, require_new_output_dir, run_cli
from slam.training_config import TrainingProtocol, load_training_config
from slam.training_data import SequenceSelection, TrainingDataConfig, build_training_samples

log = logging.getLogger(__name__)

MEMBER_FILES = {"even": "even_model.pth", "odd": "odd_model.pth"}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="slam-train",
        description="Train the DERD-Net ensemble members (even- and odd-indexed DSIs) on sequences.",
    )
    parser.add_argument("--sequences", nargs="+", help="training sequences (default: the preset fold's)")
    parser.add_argument("--out", type=Path, required=True, help="output folder (must not exist)")
    parser.add_argument("--config", type=Path, help="a training preset, e.g. configs/training/<name>.yaml")
    parser.add_argument("--fold", help="the preset's fold (needed when it has several)")
    # None = "not given": the preset's (or the paper's default) value stays
    parser.add_argument("--epochs", type=int, help="epochs (default 3)")
    parser.add_argument("--batch-size", type=int, help="samples per step (default 64)")
    parser.add_argument("--lr", type=float, help="AdamW learning rate (default 1e-3)")
    parser.add_argument("--weight-decay", type=float, help="AdamW weight decay (default 0.01)")
    parser.add_argument(
        "--lr-schedule", choices=["constant", "cosine"], help="learning rate over the run (constant)"
    )
    parser.add_argument("--seed", type=int, help="seed of weights, data order and pixel subsets (default 0)")
    parser.add_argument("--val-every", type=int, help="every k-th DSI of a member validates (0: none; 10)")
    parser.add_argument("--max-batches", type=int, help="stop each epoch after this many steps (quick runs)")
    parser.add_argument("--multipixel", action="store_true", default=None, help="3x3 (9-output) networks")
    parser.add_argument("--monocular", action="store_true", default=None, help="left-camera DSIs")
    parser.add_argument("--filter", choices=["orig", "denser"], help="pixel selection preset (orig)")
    parser.add_argument("--max-confidence", type=float, help="8-bit confidence pin (0: per DSI)")
    parser.add_argument("--radius", type=int, help="Sub-DSI half size r (default 3: 7x7)")
    parser.add_argument("--num-planes", type=int, help="D (default 100)")
    parser.add_argument("--max-samples-per-dsi", type=int, help="seeded subset of pixels per DSI")
    parser.add_argument("--member", choices=["even", "odd", "both"], help="members to train (both)")
    parser.add_argument(
        "--init-weights",
        nargs="+",
        type=Path,
        metavar="PTH",
        help="start from these checkpoints: one for every member, or the even and the odd member's",
    )
    parser.add_argument(
        "--widen-init",
        action="store_true",
        help="let --init-weights made for a smaller radius start this one (the new border starts at zero)",
    )
    parser.add_argument("--threads", type=int, help="torch / numba threads (default: leave as they are)")
    parser.add_argument("--device", help="cpu, cuda, cuda:N or auto (default cpu)")
    parser.add_argument("--data-root", type=Path, help="folder with real datasets ($DSEC_ROOT / $MVSEC_ROOT)")
    parser.add_argument("--poses", type=Path, help="DSEC: TUM file or LiDAR-IMU odometry bag")
    parser.add_argument("--cache-samples", action="store_true", help="write the samples to <out>/samples/")
    parser.add_argument("--cache-dir", type=Path, help="reuse / write sample caches in this folder")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser.parse_args(argv)


def resolve_protocol(
    args: argparse.Namespace,
) -> tuple[TrainingProtocol, list[SequenceSelection], list[SequenceSelection]]:
    """The preset with the command-line overrides applied, the training and the test sequences."""
    protocol = load_training_config(args.config) if args.config else TrainingProtocol()
    if args.sequences:
        train, test = [SequenceSelection(name) for name in args.sequences], []
    elif args.config:
        fold = protocol.fold(args.fold)
        train, test = list(fold.train), list(fold.test)
    else:
        raise ConfigError("give --sequences NAME [NAME ...] or a --config preset with folds")
    data_over = {
        "multipixel": args.multipixel,
        "monocular": args.monocular,
        "filter": args.filter,
        "max_confidence": args.max_confidence,
        "radius": args.radius,
        "num_planes": args.num_planes,
        "max_samples_per_dsi": args.max_samples_per_dsi,
        "sample_seed": args.seed,
    }
    train_over = {
        "epochs": args.epochs,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "weight_decay": args.weight_decay,
        "lr_schedule": args.lr_schedule,
        "seed": args.seed,
        "val_every": args.val_every,
        "max_batches_per_epoch": args.max_batches,
        "device": args.device,
    }
    data = dataclasses.replace(protocol.data, **{k: v for k, v in data_over.items() if v is not None})
    train_over = {k: v for k, v in train_over.items() if v is not None}
    training = dataclasses.replace(protocol.training, **train_over)
    member = args.member or protocol.member
    return dataclasses.replace(protocol, data=data, training=training, member=member), train, test


def load_initial_weights(
    paths: list[Path] | None, members: list[str], data: TrainingDataConfig, *, widen: bool = False
) -> dict[str, DerdNetCheckpoint]:
    """The checkpoint each member starts from (``--init-weights``), checked against the data settings
    that are known before the samples are made: radius, outputs and D. ``widen``: a checkpoint with
    a smaller radius is widened to the data's (:func:`widen_radius`)."""
    if not paths:
        return {}
    if len(paths) not in (1, len(members)):
        raise ConfigError(
            f"--init-weights takes one checkpoint for every member or one per member "
            f"({' '.join(members)}), got {len(paths)}"
        )
    loaded = {path: load_checkpoint(path) for path in dict.fromkeys(paths)}
    outputs = 9 if data.multipixel else 1
    for path, checkpoint in loaded.items():
        md = checkpoint.metadata
        if md.radius < data.radius and md.outputs == outputs:
            if not widen:
                raise ConfigError(
                    f"--init-weights {path}: made for radius {md.radius}, the training data has radius "
                    f"{data.radius}; add --widen-init to start the larger Sub-DSIs from these weights, or "
                    f"pass --radius {md.radius}"
                )
            net = widen_radius(checkpoint.net, data.radius)
            trained_on = f"{md.trained_on} [radius {md.radius}, widened to {data.radius}]"
            md = dataclasses.replace(md, radius=data.radius, trained_on=trained_on)
            loaded[path] = checkpoint = DerdNetCheckpoint(net, md, checkpoint.source)
        if (md.radius, md.outputs) != (data.radius, outputs):
            raise ConfigError(
                f"--init-weights {path}: made for radius {md.radius} with {md.outputs} output(s), the "
                f"training data has radius {data.radius} with {outputs}; use --radius / --multipixel "
                "to match it or start from other weights"
            )
        if md.num_planes is not None and md.num_planes != data.num_planes:
            raise ConfigError(
                f"--init-weights {path}: trained on D = {md.num_planes} planes, the training DSIs have "
                f"D = {data.num_planes}; pass --num-planes {md.num_planes} or start from other weights"
            )
    chosen = paths * len(members) if len(paths) == 1 else paths
    return {member: loaded[path] for member, path in zip(members, chosen, strict=True)}


def check_initial_range(initial: dict[str, DerdNetCheckpoint], samples: TrainingSamples) -> None:
    """Refuse initial weights whose depth range or plane spacing differ from the samples' DSIs."""
    planes = DepthPlanes(samples.zmin_m, samples.zmax_m, samples.num_planes, samples.spacing)
    for checkpoint in initial.values():
        try:
            checkpoint.metadata.check_planes(planes)
        except InputError as exc:
            raise InputError(f"--init-weights {checkpoint.source}: {exc}") from exc


def _main(argv: list[str] | None) -> int:
    args = parse_args(argv)
    require_new_output_dir(args.out)  # before any work
    protocol, train_sel, test_sel = resolve_protocol(args)
    resolve_device(protocol.training.device)  # a missing CUDA fails now, not after the samples
    members = ["even", "odd"] if protocol.member == "both" else [protocol.member]
    if args.widen_init and not args.init_weights:
        raise ConfigError("--widen-init widens --init-weights: give the checkpoints to start from")
    initial = load_initial_weights(args.init_weights, members, protocol.data, widen=args.widen_init)
    initial_sources = {member: _describe_source(c) for member, c in initial.items()}  # as read now
    progress = not args.no_progress
    t0 = time.perf_counter()
    with fresh_output_dir(args.out) as staging, thread_limit(args.threads):
        cache_dir = args.cache_dir or (staging / "samples" if args.cache_samples else None)
        samples, reports = build_training_samples(
            train_sel,
            protocol.data,
            data_root=args.data_root,
            poses=args.poses,
            cache_dir=cache_dir,
            progress=progress,
        )
        t_samples = time.perf_counter() - t0
        log.info("%d training samples from %d sequence(s) in %.1f s", len(samples), len(reports), t_samples)
        check_initial_range(initial, samples)
        names = list(dict.fromkeys(samples.sequences))  # as the sequences name themselves
        results = {}
        for member in members:
            start = initial.get(member)
            result, split = train_member(
                samples,
                member,
                protocol.training,
                progress=progress,
                init=None if start is None else start.net,
            )
            trained_on = (
                f"{', '.join(names)}: {protocol.data.modality}, F_{protocol.data.filter}, {member}-indexed "
                f"DSIs, {result.extra['train_samples']} samples, epoch {result.best_epoch} of "
                f"{protocol.training.epochs} (lowest validation loss)"
                + ("" if start is None else f", starting from {Path(start.source).name}")
            )
            extra = {
                "training": {
                    "protocol": protocol.name,
                    "fold": args.fold,
                    "member": member,
                    "sequences": names,
                    "test_sequences": [s.name for s in test_sel],
                    "split": split.to_json(),
                    "best_epoch": result.best_epoch,
                    "init_weights": initial_sources.get(member),
                    "history": result.to_json()["history"],
                    "data": dataclasses.asdict(protocol.data),
                    "optimizer": dataclasses.asdict(protocol.training),
                }
            }
            metadata = training_metadata(samples, trained_on, extra)
            save_checkpoint(
                staging / MEMBER_FILES[member], result.net, metadata, optimizer_state=result.optimizer_state
            )
            results[member] = result.to_json()
        training_log = {
            "command": ["slam-train", *(sys.argv[1:] if argv is None else argv)],
            "protocol": protocol.to_dict(),
            "train_sequences": [dataclasses.asdict(s) for s in train_sel],
            "test_sequences": [dataclasses.asdict(s) for s in test_sel],
            "samples": {"total": len(samples), "per_sequence": reports, "seconds": t_samples},
            "members": results,
            "torch": torch.__version__,
            "seconds": time.perf_counter() - t0,
        }
        (staging / "training_log.json").write_text(json.dumps(training_log, indent=2, default=str))
    for member in members:
        last = results[member]["history"][-1]
        val = "" if last["val_loss"] is None else f", val MAE {last['val_mae_m']:.3f} m"
        best = results[member]["best_epoch"]
        print(f"{member}: epoch {best} kept; last epoch train MAE {last['train_mae_m']:.3f} m{val}")
    print(f"wrote {args.out}/ ({', '.join(MEMBER_FILES[m] for m in members)}, training_log.json)")
    return 0


def _describe_source(checkpoint: DerdNetCheckpoint) -> dict[str, str]:
    """Where a member's initial weights came from: the file, its SHA-256 and what it was trained on."""
    path = Path(checkpoint.source)
    return {
        "path": str(path.resolve()),
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "trained_on": checkpoint.metadata.trained_on,
    }


def main(argv: list[str] | None = None) -> int:
    return run_cli(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
