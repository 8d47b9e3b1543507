"""Peak memory of ``slam-run`` against the sequence length: events are streamed by window, never whole.

Runs ``slam-run`` (default ``--mode offline --map-source argmax``) in a child process on simulated
DSEC-like streets of each ``--durations`` (default 10 and 30 s) at ``--scale`` of the DSEC resolution
(default 0.3: 192 x 144, so that the 30 s drive simulates in about a minute on 2 cores), and reads
each child's peak resident set size (``os.wait4``'s ``ru_maxrss``). Bounded memory means the peak
stays flat as the sequence grows: the ratio longest / shortest should be close to 1, while the event
files grow with the duration (their size is printed beside it). Also printed: the peak against the
machine's memory.

The simulated streets are cached in ``$DERD_SLAM_CACHE`` like the registered ones. The last line is
one JSON object (``peak_rss_mb_<T>s``, ``event_mb_<T>s``, ``rss_ratio_longest_vs_shortest``).

Usage: python benchmarks/bench_memory.py [--durations 10 30] [--scale 0.3] [--mode offline]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sequences.registry import ensure_synthetic_spec
from sequences.synthetic.generate import SyntheticSequenceSpec


def street(duration_s: float, scale: float) -> Path:
    spec = SyntheticSequenceSpec(
        "street", "dsec_zurich_city_04", "dsec", duration_s, seed=3, resolution_scale=scale,
        gt_max_depth_m=100.0,
    )  # fmt: skip
    return ensure_synthetic_spec(spec, f"bench_memory_street_{duration_s:g}s", progress=True)


def event_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in (root / "events").rglob("*.h5"))


# The child runs slam-run's main (the recorder is not needed for memory)
_RUN = "import sys; from slam.cli.run import main; raise SystemExit(main(sys.argv[1:]))"


def peak_rss_of_run(root: Path, out: Path, mode: str, map_source: str) -> tuple[float, float]:
    """(peak RSS [MiB], wall time [s]) of one slam-run child process."""
    args = ["--sequence", str(root), "--mode", mode, "--map-source", map_source, "--out", str(out)]
    t0 = time.perf_counter()
    child = subprocess.Popen([sys.executable, "-c", _RUN, *args], stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(child.pid, 0)
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise SystemExit(f"slam-run failed on {root} (exit {code})")
    return usage.ru_maxrss / 1024.0, time.perf_counter() - t0  # ru_maxrss is in KiB on Linux


def machine_memory_mb() -> float:
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--durations", nargs="+", type=float, default=[10.0, 30.0], help="[s]")
    parser.add_argument("--scale", type=float, default=0.3, help="fraction of the DSEC resolution")
    parser.add_argument("--mode", choices=["offline", "online", "reprojection"], default="offline")
    parser.add_argument("--map-source", choices=["argmax", "derdnet", "gt"], default="argmax")
    args = parser.parse_args()

    result: dict[str, float] = {"scale": args.scale}
    peaks = []
    total_mb = machine_memory_mb()
    with tempfile.TemporaryDirectory() as tmp:
        for duration in sorted(args.durations):
            root = street(duration, args.scale)
            rss, wall = peak_rss_of_run(root, Path(tmp) / f"run_{duration:g}", args.mode, args.map_source)
            events_mb = event_bytes(root) / 2**20
            peaks.append(rss)
            print(
                f"{duration:5.1f} s: peak RSS {rss:7.1f} MiB ({100 * rss / total_mb:.2f} % of "
                f"{total_mb / 1024:.0f} GiB), event files {events_mb:7.1f} MiB, run {wall:.0f} s"
            )
            result[f"peak_rss_mb_{duration:g}s"] = round(rss, 1)
            result[f"event_mb_{duration:g}s"] = round(events_mb, 1)
            result[f"run_s_{duration:g}s"] = round(wall, 1)
    result["rss_ratio_longest_vs_shortest"] = round(peaks[-1] / peaks[0], 3)
    result["peak_rss_fraction_of_machine"] = round(max(peaks) / total_mb, 4)
    print(f"peak RSS longest / shortest: {result['rss_ratio_longest_vs_shortest']:.3f} (bounded: about 1)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
