"""DERD-Net weights shipped inside the package (state dicts only, with their metadata sidecars).

They were trained on the toolkit's synthetic training drives (``synthetic_street_train1..12``: DSEC-like
streets seen by the zurich_city_04 stereo calibration, D = 100 planes over 4-50 m) with::

    TWELVE=$(printf 'synthetic_street_train%d ' $(seq 1 12))
    slam-train --config configs/training/synthetic_street.yaml --epochs 24 --lr-schedule cosine \
        --sequences $TWELVE --max-samples-per-dsi 1000 --out runs/derdnet/stereo24
    slam-train --config configs/training/synthetic_street.yaml --epochs 6 --lr 3e-4 --lr-schedule cosine \
        --seed 1 --sequences $TWELVE --max-samples-per-dsi 1000 --out runs/derdnet/stereo7x7 \
        --init-weights runs/derdnet/stereo24/even_model.pth runs/derdnet/stereo24/odd_model.pth
    slam-train --config configs/training/synthetic_street.yaml --epochs 6 --lr 3e-4 --lr-schedule cosine \
        --seed 3 --radius 4 --widen-init --sequences $TWELVE --max-samples-per-dsi 1000 \
        --out runs/derdnet/stereo \
        --init-weights runs/derdnet/stereo7x7/even_model.pth runs/derdnet/stereo7x7/odd_model.pth
    slam-train --config configs/training/synthetic_street.yaml --epochs 12 --lr-schedule cosine \
        --multipixel --sequences $TWELVE --max-samples-per-dsi 1000 --out runs/derdnet/multipixel12
    slam-train --config configs/training/synthetic_street.yaml --epochs 6 --lr 3e-4 --lr-schedule cosine \
        --seed 1 --multipixel --sequences $TWELVE --max-samples-per-dsi 1000 --out runs/derdnet/multipixel \
        --init-weights runs/derdnet/multipixel12/even_model.pth runs/derdnet/multipixel12/odd_model.pth
    slam-train --config configs/training/synthetic_street.yaml --epochs 12 --lr-schedule cosine \
        --monocular --sequences $TWELVE --max-samples-per-dsi 1000 --out runs/derdnet/monocular

(Cosine learning rates over 24 epochs for stereo and 12 for the other kinds instead of the paper's 3
constant ones, which leave the synthetic training set underfitted, and twelve street layouts instead of
the preset's three: 456k samples, 8.9 GB, which training holds once. The stereo and multi-pixel weights
then restart for 6 epochs at a lower rate (a warm restart) on another 1000 pixels of each DSI
(``--seed 1``; the 24 stereo epochs had fitted their own pixels to 1.13 / 1.09 m against 1.49 / 1.43 m
on validation); the validation DSIs are the same, so the restarts see none of them. The shipped restarts
started from the then-shipped 24- and 12-epoch files, which the sidecars' ``init_weights`` name with
their SHA-256. The stereo weights then grow from 7x7 to 9x9 Sub-DSIs (the paper's sensitivity study found
5 % lower MAE with 9x9 after one epoch): :func:`mapping.derdnet.model.widen_radius` embeds the 7x7
restart's weights so that they first compute their 7x7 answer on each Sub-DSI's centre, and 6 epochs on
another 1000 pixels of each DSI (``--seed 3``) learn what the border adds (456k 9x9 samples, 14.8 GB in
memory; 1 h 28 min and 17.2 GB peak memory on the AVX2-only EPYC). A 9x9 Sub-DSI costs 1.5x the FLOPs of a
7x7 one; the fast forward runs it at a higher share of the matmul peak (``benchmarks/bench_derd.py
--radius 4``, back to back with ``--radius 3`` on that EPYC: 3.6k against 3.9k Sub-DSIs/s, 87 % against
64 % of the peak). Each drive is simulated on first use (~2.5 min, then cached); on 2 Sapphire Rapids cores a
12-epoch training takes ~30 min, the 24-epoch one ~65 min (an AVX2-only EPYC takes ~2-3x as long: the 7x7
6-epoch restarts took 1 h 22 min for stereo and 1 h 7 min for multi-pixel).
Validation MAE of the members (every 10th DSI of the twelve layouts): stereo 1.31 m (even) and 1.33 m (odd)
(7x7 before the widening 1.42 / 1.42 m, before its restart 1.49 / 1.43 m, 12 epochs: 1.66 / 1.57 m),
multi-pixel 1.57 / 1.59 m (before the restart 1.66 / 1.62 m), monocular 2.01 / 2.01 m. On the held-out
synthetic_street, in the default ``slam-run`` (28.7 min on the AVX2-only EPYC), the 9x9 stereo weights
give an F_orig MAE of 2.349 m against MC-EMVS's 3.999 m (on the pixels both estimated, 2.349 against
4.018 m: 0.585x), F_denser 2.706 m on 2.6x the points, and the tracking against their maps ATE 1.56 cm
and ARE 0.180°. The 7x7 weights gave 2.406 m (0.601x on the same pixels), F_denser 2.807 m, ATE 1.62 cm
and ARE 0.160°; before their restart 2.44 m (F_denser 2.85 m), 12 epochs gave 2.57 m
(F_denser 3.01 m), six layouts 2.63 m (2000 per DSI) and 2.69 m (1000 per DSI), three layouts 2.87 m against
4.02 m. ``slam-eval depth`` over all 98 windows: multi-pixel F_orig 2.76 m against MC-EMVS's 3.99 m, on
3.7x its points (before the restart 2.82 m, three layouts: 3.23 m), F_denser 3.09 m (before the restart
3.16 m); monocular F_orig 3.58 m against EMVS's 5.63 m (three layouts and 20 epochs: 3.91 m). Stereo
weights trained for 12 epochs on F_orig pixels instead of F_denser ones (``--filter orig``) gave 2.61 m
on F_orig and 3.53 m on F_denser. A further 6-epoch restart of the 7x7 stereo weights on six new
layouts (``--seed 2 --sequences $(printf 'synthetic_street_train%d ' $(seq 13 18))``) lowered the
validation MAE on those layouts to 1.34 / 1.37 m but not the held-out street's: ``slam-eval depth
--max-windows 20`` gives F_orig 2.280 m and F_denser 2.870 m against the 7x7 weights' 2.274 /
2.860 m (MC-EMVS: 3.560 m), so they do not ship. On those 20 windows the 9x9 weights give 2.220 m (F_orig)
and 2.775 m (F_denser), lower in every ground-truth class; their Sub-DSIs leave out the pixels 3 px from
the border, 0.5 % of the points (63 611 F_orig pixels with GT against 63 962). On the 18 windows of
5.2-7.2 s (``--time-range 5.2 7.2``) they give 1.699 / 2.185 m against the 7x7 weights' 1.729 / 2.246 m
(MC-EMVS: 2.410 / 3.967 m).)

followed by ``python -m mapping.derdnet.shipped runs/derdnet``, which strips the optimizer state and
copies ``{even,odd}_model.pth`` with their sidecars into ``mapping/derdnet/weights/<kind>_<member>.pth``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from importlib import resources
from pathlib import Path
from typing import Literal

import torch

from core.errors import ConfigError
from mapping.derdnet.checkpoints import DerdNetMetadata, load_checkpoint, save_checkpoint, sidecar_path

WeightKind = Literal["stereo", "monocular", "multipixel"]
KINDS: tuple[WeightKind, ...] = ("stereo", "monocular", "multipixel")
MEMBERS = ("even", "odd")


def weights_folder() -> Path:
    return Path(str(resources.files("mapping.derdnet") / "weights"))


def shipped_checkpoint_paths(kind: WeightKind) -> list[Path]:
    """The even and odd members of ``kind``; raises ConfigError when they are not installed."""
    if kind not in KINDS:
        raise ConfigError(f"shipped weights are {', '.join(KINDS)}, not {kind!r}")
    paths = [weights_folder() / f"{kind}_{member}.pth" for member in MEMBERS]
    missing = [p.name for p in paths if not p.is_file()]
    if missing:
        raise ConfigError(
            f"the shipped DERD-Net {kind} weights ({', '.join(missing)}) are not installed in "
            f"{weights_folder()}; pass checkpoints explicitly (e.g. --weights) or reinstall the package"
        )
    return paths


def install_from_runs(
    runs_root: Path, destination: Path | None = None, kinds: tuple[WeightKind, ...] = KINDS
) -> list[Path]:
    """Copy trained ensembles ``runs_root/<kind>/{even,odd}_model.pth`` as state-dict-only weights."""
    destination = destination or weights_folder()
    written = []
    for kind in kinds:
        for member in MEMBERS:
            source = runs_root / kind / f"{member}_model.pth"
            if not source.is_file():
                raise ConfigError(f"{source} not found: train the {kind} ensemble first (see this module)")
            checkpoint = load_checkpoint(source)
            target = destination / f"{kind}_{member}.pth"
            metadata = _without_local_paths(checkpoint.metadata)
            save_checkpoint(target, checkpoint.net, metadata)  # no optimizer state
            written.append(target)
    return written


def _without_local_paths(metadata: DerdNetMetadata) -> DerdNetMetadata:
    """The metadata with a warm start's source path relative to the package, if it lies inside it.

    ``slam-train --init-weights`` records the absolute path of the starting checkpoint; weights that
    ship record a start from the package's own weights by its package path
    (``mapping/derdnet/weights/stereo_even.pth``), so no path of the training machine ships. The
    SHA-256 still identifies the file.
    """
    training = metadata.extra.get("training")
    source = (training or {}).get("init_weights")
    if not source:
        return metadata
    package_root = Path(str(resources.files("mapping"))).resolve().parent
    path = Path(source["path"])
    if not path.is_relative_to(package_root):
        return metadata
    training = {**training, "init_weights": {**source, "path": path.relative_to(package_root).as_posix()}}
    return dataclasses.replace(metadata, extra={**metadata.extra, "training": training})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="install trained ensembles as the shipped weights")
    parser.add_argument("runs_root", type=Path, help="folder holding stereo/, monocular/, multipixel/")
    parser.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS), help="ensembles to install")
    args = parser.parse_args(argv)
    for path in install_from_runs(args.runs_root, kinds=tuple(args.kinds)):
        meta = json.loads(sidecar_path(path).read_text())
        size_kib = path.stat().st_size / 1024
        print(f"{path} ({size_kib:.0f} KiB, D={meta.get('num_planes')}, outputs={meta.get('outputs')})")
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)
    raise SystemExit(main())
