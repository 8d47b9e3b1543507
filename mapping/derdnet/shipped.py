"""DERD-Net weights shipped inside the package (state dicts only, with their metadata sidecars).

They were trained on the toolkit's synthetic training drives (``synthetic_street_train1..12``: DSEC-like
streets seen by the zurich_city_04 stereo calibration, D = 100 planes over 4-50 m) with::

    TWELVE=$(printf 'synthetic_street_train%d ' $(seq 1 12))
    TRAIN="slam-train --config configs/training/synthetic_street.yaml --lr-schedule cosine \
        --sequences $TWELVE --max-samples-per-dsi 1000"
    $TRAIN --epochs 24 --out runs/derdnet/stereo24
    $TRAIN --epochs 6 --lr 3e-4 --seed 1 --out runs/derdnet/stereo7x7 \
        --init-weights runs/derdnet/stereo24/even_model.pth runs/derdnet/stereo24/odd_model.pth
    $TRAIN --epochs 6 --lr 3e-4 --seed 3 --radius 4 --widen-init --out runs/derdnet/stereo9x9 \
        --init-weights runs/derdnet/stereo7x7/even_model.pth runs/derdnet/stereo7x7/odd_model.pth
    $TRAIN --epochs 6 --lr 3e-4 --seed 4 --radius 4 --out runs/derdnet/stereo \
        --init-weights runs/derdnet/stereo9x9/even_model.pth runs/derdnet/stereo9x9/odd_model.pth
    $TRAIN --epochs 12 --multipixel --out runs/derdnet/multipixel12
    $TRAIN --epochs 6 --lr 3e-4 --seed 1 --multipixel --out runs/derdnet/multipixel7x7 \
        --init-weights runs/derdnet/multipixel12/even_model.pth runs/derdnet/multipixel12/odd_model.pth
    $TRAIN --epochs 6 --lr 3e-4 --seed 3 --multipixel --radius 4 --widen-init --out runs/derdnet/multipixel \
        --init-weights runs/derdnet/multipixel7x7/even_model.pth runs/derdnet/multipixel7x7/odd_model.pth
    $TRAIN --epochs 12 --monocular --out runs/derdnet/monocular

followed by ``python -m mapping.derdnet.shipped runs/derdnet``, which strips the optimizer state and
copies ``{even,odd}_model.pth`` with their sidecars into ``mapping/derdnet/weights/<kind>_<member>.pth``.

Why this recipe:

* Cosine learning rates over 24 epochs (stereo) and 12 (the other kinds) instead of the paper's 3
  constant ones, which leave the synthetic training set underfitted; twelve street layouts instead of
  the preset's three (456k samples, 8.9 GB at 7x7, which training holds once).
* Warm restarts: 6 epochs at a lower rate on another 1000 pixels of each DSI (``--seed 1``; the 24
  stereo epochs had fitted their own pixels to 1.13 / 1.09 m against 1.49 / 1.43 m on validation).
  The validation DSIs are the same, so no restart sees them. Each restart starts from the then-shipped
  files, which the sidecars' ``init_weights`` name with their SHA-256.
* 9x9 Sub-DSIs for stereo and multi-pixel (the paper's sensitivity study found 5 % lower MAE than 7x7
  after one epoch): :func:`mapping.derdnet.model.widen_radius` embeds the 7x7 restart's weights so that
  they first compute their 7x7 answer on each Sub-DSI's centre, and 6 epochs on another 1000 pixels of
  each DSI (``--seed 3``) learn what the border adds. 456k 9x9 samples are 14.8 GB in memory; on the
  AVX2-only EPYC the stereo widening took 1 h 28 min, the multi-pixel one 1 h 6 min, both 17.3 GB peak.
  The stereo weights had one more 6-epoch restart at 9x9 on another 1000 pixels of each DSI
  (``--seed 4``; 1 h 19 min, 17.2 GB).
  A 9x9 Sub-DSI costs 1.5x the FLOPs of a 7x7 one, and the fast forward runs it at a higher share of
  the matmul peak (``benchmarks/bench_derd.py --radius 4``, back to back with ``--radius 3`` on that
  EPYC: 3.6k against 3.9k Sub-DSIs/s, 87 % against 64 % of the peak). 9x9 Sub-DSIs leave out the
  selected pixels 3 px from the border (0.5 % of the F_orig points).
* Each drive is simulated on first use (~2.5 min, then cached). On 2 Sapphire Rapids cores a 12-epoch
  training takes ~30 min, the 24-epoch one ~65 min; an AVX2-only EPYC takes ~2-3x as long.

Validation MAE of the members (every 10th DSI of the twelve layouts, even / odd, m):

=========== =========== =========== ==================================
kind        shipped     7x7 restart first training (epochs)
=========== =========== =========== ==================================
stereo      1.31 / 1.29 1.42 / 1.42 1.49 / 1.43 (24; 12: 1.66 / 1.57)
multi-pixel 1.43 / 1.47 1.57 / 1.59 1.66 / 1.62 (12)
monocular   2.01 / 2.01 --          2.01 / 2.01 (12, shipped)
=========== =========== =========== ==================================

Each restart validates on its own pixels of the same DSIs (``--seed``), and 1000 heavy-tailed errors
per DSI differ by a few percent between seeds: on the pixels of the ``--seed 4`` restart the first 9x9
stereo weights (1.31 / 1.33 on their own) give 1.35 for the even member, the shipped ones 1.31.

On the held-out ``synthetic_street`` (MAE in m):

* The default ``slam-run`` (GT-pose rows; 28.7 min on the AVX2-only EPYC, 44.6 min beside other
  work): the shipped stereo weights give F_orig 2.319 against MC-EMVS's 3.999 (on the pixels both
  estimated 2.319 against 4.018: 0.577x), F_denser 2.661 on 2.6x the points (1 233 229 against
  474 838), and tracking against their maps ATE 1.58 cm, ARE 0.195°. The same 95 windows with the
  first 9x9 weights gave 2.349 (0.585x), F_denser 2.706, ATE 1.56 cm, ARE 0.180°; the 7x7
  weights 2.406 (0.601x on the same pixels), F_denser 2.807, ATE 1.62 cm, ARE 0.160°; before their
  restart 2.44 (F_denser 2.85), 12 epochs 2.57 (3.01), six layouts 2.63 (2000 per DSI) and 2.69 (1000
  per DSI), three layouts 2.87 against 4.02.
* ``slam-eval depth --max-windows 20`` (MC-EMVS F_orig 3.560, F_denser 5.506): the first 9x9 stereo
  weights 2.220 / 2.775 against 7x7 2.274 / 2.860, lower in every ground-truth class; multi-pixel 9x9
  2.692 / 3.072 against 7x7 2.784 / 3.212 (same-pixel ratio on F_orig 0.634 against 0.659; on
  monocular DSIs 5.669 against 5.914). On the 18 windows of 5.2-7.2 s (``--time-range 5.2 7.2``;
  MC-EMVS 2.410 / 3.967) the first 9x9 stereo weights give 1.699 / 2.185 against 7x7 1.729 / 2.246.
* ``slam-eval depth`` over all 98 windows: multi-pixel 9x9 F_orig 2.666 against MC-EMVS's 3.992 on
  3.7x its points (same-pixel ratio 0.599), F_denser 2.917 (7x7: 2.762 / 3.092, before their restart
  2.82 / 3.16, three layouts 3.23); monocular F_orig 3.58 against EMVS's 5.63 (three layouts and 20
  epochs: 3.91).

Tried and not shipped: stereo weights trained for 12 epochs on F_orig pixels instead of F_denser ones
(``--filter orig``) gave 2.61 on F_orig and 3.53 on F_denser in the default run. A further 6-epoch
restart of the 7x7 stereo weights on six new layouts (``--seed 2 --sequences $(printf
'synthetic_street_train%d ' $(seq 13 18))``) lowered the validation MAE on those layouts to
1.34 / 1.37 m but not the held-out street's (20 windows: 2.280 / 2.870 against 2.274 / 2.860).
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
