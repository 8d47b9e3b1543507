"""Real-time factor of online tracking and mapping: the sequential loop against the parallel schedule.

Runs :func:`slam.online_slam.run_online` on ``synthetic_street`` (640x480, DERD-Net keyframe maps
from tracked poses, the shipped stereo ensemble) over ``--time-range`` (default 1-4 s on the sequence
clock, as ``slam-run --time-range``), in one process, each schedule ``--repeats`` times, interleaved
(the cores may be shared), medians reported:

* ``sequential``: the tracker waits for every keyframe, both ensemble members map it (the naive
  reference: ``map_latency_windows=0``);
* ``parallel``: the online preset (``configs/run/synthetic_street_online.yaml``): keyframes built in a
  mapping thread, entering the map 2 DSI windows after their time, one ensemble member;
* ``parallel_ensemble``: the same schedule with both members.

For each: the whole loop's real-time factor (its wall time after the GT bootstrap / the tracked
sequence time; the target is 3), the tracker's own (target 1, and the floor of the loop's), the
bootstrap seconds, keyframes, mapping seconds per keyframe, seconds the tracker waited for a late
map, and the unaligned ATE / ARE (the run starts at the GT pose).

The ATE of one span is chaotic: arithmetic that differs by 1e-16 (another compiler flag, another
reduction order) moves it by up to a third, as the tracked poses feed the next maps. So the preset's
ATE / ARE is also given as the mean over spans of the same length starting at ``--ate-starts``
(poses do not depend on the machine's speed, so each span runs once). The last line is one JSON
object.

Usage: python benchmarks/bench_online.py [--time-range 1 4] [--repeats 3] [--threads 2]
       [--ate-starts 1 2 4 6]
"""

from __future__ import annotations

import argparse
import json
import statistics

from mapping.derdnet.checkpoints import load_checkpoint
from mapping.derdnet.inference import thread_limit
from mapping.derdnet.shipped import shipped_checkpoint_paths
from sequences.registry import open_sequence
from slam.offline_tracking import MapNetworks
from slam.online_slam import OnlineConfig, OnlineResult, run_online

SCHEDULES = {
    "sequential": {},
    "parallel": {"parallel_mapping": True, "map_latency_windows": 2, "networks": MapNetworks(members=1)},
    "parallel_ensemble": {"parallel_mapping": True, "map_latency_windows": 2},
}


def figures(result: OnlineResult) -> dict[str, float]:
    keyframes = len(result.keyframe_times_us)
    raw = result.errors_unaligned
    return {
        "loop_rtf": result.loop_realtime_factor,
        "tracking_rtf": result.realtime_factor,
        "keyframes": keyframes,
        "mapping_s_per_keyframe": result.mapping_s / keyframes,
        "mapping_wait_s": result.mapping_wait_s,
        "bootstrap_s": result.bootstrap_s,
        "lost": result.num_lost,
        "ate_unaligned_m": raw.ate_m.rmse if raw is not None else float("nan"),
        "are_unaligned_deg": raw.are_deg.rmse if raw is not None else float("nan"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--time-range", nargs=2, type=float, default=[1.0, 4.0], metavar=("T0", "T1"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--ate-starts", nargs="*", type=float, default=[1.0, 2.0, 4.0, 6.0], metavar="T")
    args = ap.parse_args()
    sequence = open_sequence("synthetic_street")
    ensemble = [load_checkpoint(p) for p in shipped_checkpoint_paths("stereo")]
    t0_us, t1_us = (round(t * 1e6) for t in args.time_range)  # the sequence clock, as slam-run --time-range
    runs: dict[str, list[dict[str, float]]] = {name: [] for name in SCHEDULES}
    with thread_limit(args.threads):
        for _ in range(args.repeats):
            for name, schedule in SCHEDULES.items():
                config = OnlineConfig(t0_us=t0_us, t1_us=t1_us, **schedule)
                runs[name].append(figures(run_online(sequence, config, derdnet=ensemble)))
        length_s = args.time_range[1] - args.time_range[0]
        spans = preset_spans(sequence, ensemble, args.ate_starts, length_s) if args.ate_starts else []
    median = {name: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for name, rs in runs.items()}
    for name, m in median.items():
        loops = " ".join(f"{r['loop_rtf']:.2f}" for r in runs[name])
        print(
            f"{name:18s} loop RTF {m['loop_rtf']:.2f} (runs {loops}), tracking RTF {m['tracking_rtf']:.2f}, "
            f"bootstrap {m['bootstrap_s']:.1f} s, "
            f"{m['keyframes']:.0f} keyframes at {m['mapping_s_per_keyframe']:.2f} s, waited "
            f"{m['mapping_wait_s']:.1f} s, {m['lost']:.0f} LOST, ATE {100 * m['ate_unaligned_m']:.1f} cm / "
            f"ARE {m['are_unaligned_deg']:.2f}° (unaligned)"
        )
    speedup = median["sequential"]["loop_rtf"] / median["parallel"]["loop_rtf"]
    print(f"parallel schedule {speedup:.2f}x faster than the sequential loop")
    result = {"time_range_s": args.time_range, "repeats": args.repeats, "parallel_speedup": round(speedup, 2)}
    for name, m in median.items():
        result.update({f"{name}_{k}": round(v, 4) for k, v in m.items()})
    if spans:
        ate, are = (statistics.mean(s[k] for s in spans) for k in ("ate_unaligned_m", "are_unaligned_deg"))
        pairs = zip(args.ate_starts, spans, strict=True)
        listed = ", ".join(f"{t:g} s: {100 * s['ate_unaligned_m']:.1f} cm" for t, s in pairs)
        print(f"parallel preset over {len(spans)} spans: ATE {100 * ate:.1f} cm / ARE {are:.2f}° ({listed})")
        result["parallel_spans_ate_unaligned_mean_m"] = round(ate, 4)
        result["parallel_spans_are_unaligned_mean_deg"] = round(are, 4)
    print(json.dumps(result))


def preset_spans(sequence, ensemble, starts: list[float], length_s: float) -> list[dict[str, float]]:
    """The parallel preset's figures over spans [t, t + length_s] of the sequence clock, once each."""
    out = []
    for t in starts:
        t0_us, t1_us = round(t * 1e6), round((t + length_s) * 1e6)
        config = OnlineConfig(t0_us=t0_us, t1_us=t1_us, **SCHEDULES["parallel"])
        out.append(figures(run_online(sequence, config, derdnet=ensemble)))
    return out


if __name__ == "__main__":
    main()
