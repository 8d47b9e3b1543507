"""How far ``precision="bfloat16"`` moves DERD-Net's depths on real DSIs: a shipped ensemble on
windows of the held-out synthetic street.

For each window (reference views nearest to ``--times``): the DSI (fused stereo; the left one for
``--kind monocular``), its F_denser pixel selection, ``predict_depth`` in float32 and in bfloat16 on
the same pixels. Printed: the number of pixels, the absolute depth difference (median, 99th
percentile, maximum) and the largest relative one; these are the figures the README and
:mod:`mapping.derdnet.fast_forward` quote. The last line is one JSON object. The street is
simulated on first use (~20 min on 2 cores, then cached).

Usage: python benchmarks/bench_bf16_accuracy.py [--kind stereo|multipixel|monocular]
       [--times 2.2 5.8 9.5] [--threads 2]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from mapping.derdnet import load_checkpoint, predict_depth, selection_mask
from mapping.derdnet.shipped import KINDS, shipped_checkpoint_paths
from mapping.pixel_selection import confidence_and_argmax, pixel_filter
from sequences.registry import open_sequence
from slam.window_dsi import DsiConfig, WindowDsiBuilder


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequence", default="synthetic_street", help="a stereo sequence (held out)")
    parser.add_argument("--times", type=float, nargs="+", default=[2.2, 5.8, 9.5], help="seconds")
    parser.add_argument("--kind", choices=KINDS, default="stereo", help="the shipped ensemble")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    sequence = open_sequence(args.sequence)
    cameras = "left" if args.kind == "monocular" else "stereo"
    builder = WindowDsiBuilder(sequence, DsiConfig(cameras=cameras))
    ensemble = [load_checkpoint(p) for p in shipped_checkpoint_paths(args.kind)]
    f_denser = pixel_filter("denser", sequence.dataset)
    refs = builder.reference_times()
    t0 = sequence.time_range_us[0]
    chosen = sorted({int(refs[np.argmin(np.abs(refs - (t0 + s * 1e6)))]) for s in args.times})

    diffs, relative = [], []
    for t_ref in chosen:
        dsi = builder.build(t_ref, keep_cameras=False).fused
        confidence, _ = confidence_and_argmax(dsi.votes)
        mask = selection_mask(dsi.votes, f_denser, confidence=confidence)
        depth = {
            p: predict_depth(dsi, mask, ensemble, confidence=confidence, precision=p).depth_m
            for p in ("float32", "bfloat16")
        }
        valid = np.isfinite(depth["float32"])
        if not np.array_equal(valid, np.isfinite(depth["bfloat16"])):
            raise SystemExit(f"window at {(t_ref - t0) / 1e6:.2f} s: the precisions give other pixels")
        d32, d16 = depth["float32"][valid], depth["bfloat16"][valid]
        diffs.append(np.abs(d16 - d32))
        relative.append(np.abs(d16 - d32) / d32)
        at_s = (t_ref - t0) / 1e6
        print(f"window at {at_s:.2f} s: {valid.sum()} px, max |bf16 - fp32| {diffs[-1].max():.3f} m")

    diff, rel = np.concatenate(diffs), np.concatenate(relative)
    result = {
        "kind": args.kind,
        "pixels": int(diff.size),
        "windows_s": [round((t - t0) / 1e6, 3) for t in chosen],
        "median_m": float(np.median(diff)),
        "p99_m": float(np.percentile(diff, 99)),
        "max_m": float(diff.max()),
        "max_relative": float(rel.max()),
    }
    print(
        f"{args.kind}, {result['pixels']} F_denser pixels: |bf16 - fp32| "
        f"median {1000 * result['median_m']:.1f} mm, "
        f"p99 {100 * result['p99_m']:.1f} cm, max {100 * result['max_m']:.0f} cm, "
        f"max relative {100 * result['max_relative']:.1f} %"
    )
    print(json.dumps(result))


if __name__ == "__main__":
    main()
