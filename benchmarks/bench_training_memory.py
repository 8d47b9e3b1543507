"""Peak memory of preparing DERD-Net training against the size of its Sub-DSIs.

Each training sequence yields one :class:`TrainingSamples` part (1.5 GB for a 4 s street drive at
2000 Sub-DSIs per DSI); ``slam-train`` joins the parts and trains each ensemble member on its half.
Two ways of doing that are run, each in a fresh child process on the same ``--parts`` random parts
of ``--part-samples`` 7x7x``--planes`` Sub-DSIs held only by the list:

* ``lean`` (what ``slam-train`` does): ``TrainingSamples.concatenate(parts, release=True)``, which
  frees each part once it is copied, then ``train_network(..., index=half)``, which reads the
  member's half in place;
* ``copying`` (the plain way, for reference): the parts stay alive while they are joined, and the
  member's half is copied out with ``subset`` before training on it.

Both train a few batches of one epoch (the copies, not the steps, set the peak). Each child resets the
kernel's high-water mark (``/proc/self/clear_refs``) after its imports and prints its peak resident
set size above that point (``VmHWM``), so the figures are the samples' own cost. Printed: each peak
against the Sub-DSI bytes, the ratio copying / lean, and the largest sample set each way fits in
the machine's memory. Linux only. The last line is one JSON object.

Usage: python benchmarks/bench_training_memory.py [--parts 6] [--part-samples 10000] [--planes 100]
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

STATUS = Path("/proc/self/status")


def status_kib(field: str) -> int:
    return int(re.search(rf"{field}:\s+(\d+) kB", STATUS.read_text()).group(1))


def machine_mib() -> float:
    """The machine's memory [MiB] (MemTotal)."""
    return int(re.search(r"MemTotal:\s+(\d+) kB", Path("/proc/meminfo").read_text()).group(1)) / 1024


def child(mode: str, parts: int, part_samples: int, planes: int) -> None:
    """Build the parts, join them and train on the even half the ``mode`` way; print the peak [MiB]."""
    import numpy as np

    from mapping.derdnet.training import TrainConfig, TrainingSamples, train_network

    config = TrainConfig(epochs=1, max_batches_per_epoch=4, val_every=0)
    rng = np.random.default_rng(0)
    Path("/proc/self/clear_refs").write_text("5")  # VmHWM := VmRSS: the imports are not counted
    base = status_kib("VmRSS")

    def part(seed: int) -> TrainingSamples:
        n = part_samples
        index = np.arange(n)
        return TrainingSamples(
            rng.random((n, planes, 7, 7), np.float32),
            rng.uniform(4.0, 50.0, (n, 1)).astype(np.float32),
            index // 1000,  # 1000 Sub-DSIs per DSI
            np.zeros(n, np.int64),
            index % 640,
            index % 480,
            (f"drive{seed}",),
            4.0,
            50.0,
        )

    samples = [part(seed) for seed in range(parts)]
    if mode == "lean":
        joined = TrainingSamples.concatenate(samples, release=True)
        half = np.flatnonzero(joined.dsi_index % 2 == 0)
        train_network(joined, None, config, index=half, progress=False)
    else:
        joined = TrainingSamples.concatenate(samples)
        half = np.flatnonzero(joined.dsi_index % 2 == 0)
        train_network(joined.subset(half), None, config, progress=False)
    print((status_kib("VmHWM") - base) / 1024)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", type=int, default=6, help="training sequences (parts)")
    ap.add_argument("--part-samples", type=int, default=10000, help="Sub-DSIs per part")
    ap.add_argument("--planes", type=int, default=100, help="depth planes D of each Sub-DSI")
    ap.add_argument("--child", choices=("lean", "copying"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.parts, args.part_samples, args.planes)
        return
    if not Path("/proc/self/clear_refs").exists():
        raise SystemExit("bench_training_memory needs Linux's /proc/self/clear_refs")
    sizes = [f"--parts={args.parts}", f"--part-samples={args.part_samples}", f"--planes={args.planes}"]
    total_mib = args.parts * args.part_samples * args.planes * 49 * 4 / 2**20
    memory_mib = machine_mib()
    peaks = {}
    for mode in ("lean", "copying"):
        out = subprocess.run(
            [sys.executable, __file__, "--child", mode, *sizes], capture_output=True, text=True, check=True
        )
        peaks[mode] = float(out.stdout.split()[-1])
        ratio = peaks[mode] / total_mib
        print(
            f"{mode:8s} peak {peaks[mode]:8.0f} MiB = {ratio:.2f} x the {total_mib:.0f} MiB of Sub-DSIs; "
            f"fits {memory_mib / ratio / 1024:.1f} GiB of Sub-DSIs in the machine's "
            f"{memory_mib / 1024:.1f} GiB"
        )
    print(f"copying / lean: {peaks['copying'] / peaks['lean']:.2f}x")
    print(
        json.dumps(
            {
                "sub_dsi_mib": round(total_mib, 1),
                "peak_mib_lean": round(peaks["lean"], 1),
                "peak_mib_copying": round(peaks["copying"], 1),
                "peak_over_samples_lean": round(peaks["lean"] / total_mib, 3),
                "peak_over_samples_copying": round(peaks["copying"] / total_mib, 3),
                "copying_over_lean": round(peaks["copying"] / peaks["lean"], 3),
                "machine_mib": round(memory_mib, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
