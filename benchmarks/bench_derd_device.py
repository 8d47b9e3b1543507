"""DERD-Net inference on a torch device (a GPU): the figures of ``bench_derd.py`` measured there.

Medians of ``--repeats`` timed calls, each synchronised with the device before and after:

* the device's float32 matmul peak: ``torch.mm`` of two 4096x4096 matrices, TF32 off (as in the
  forward, whose float32 GEMMs run without TF32);
* Sub-DSIs per second of the fast forward (:class:`FastDerdNet`, torch ops on a GPU) for a single- and
  a multi-pixel network in float32 and bfloat16, and of the nn.Module forward, on ``--batch`` random
  7x7x``--planes`` Sub-DSIs already on the device; GFLOP/s as counted by ``bench_derd.model_flops``;
* ``predict_depth`` with 500 selected pixels, an ensemble of two single-pixel networks and one of
  them, from a 640x480 and an MVSEC-size (346x260) DSI: the whole call (the confidence pass and the
  Sub-DSI gather on the CPU, the copies to the device and back) and given the selection's confidence
  map (the paper: 1.12 ms on an RTX A6000 for a 500-pixel MVSEC map).

Accuracy: the largest |fast forward on the device - nn.Module on the CPU| and the largest depth
difference of the 500-pixel map against the CPU call. The last line is one JSON object with the
keys of ``bench_derd.py`` that apply, plus the device's name.

Usage: python benchmarks/bench_derd_device.py [--device cuda] [--planes 100] [--batch 65536] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch
from bench_derd import MAP_PIXELS, checkpoint, map_case, model_flops, random_sub_dsis

from core.errors import ConfigError
from mapping.derdnet import DerdNet, predict_depth
from mapping.derdnet.fast_forward import FastDerdNet
from mapping.derdnet.inference import resolve_device
from mapping.pixel_selection import confidence_and_argmax

PEAK_SIZE = 4096
MAP_KEYS = {  # JSON key (as in bench_derd.py) -> timed case of a 500-pixel map
    "ms_500px_map": "map_ensemble",
    "ms_500px_map_given_confidence": "map_ensemble_conf",
    "ms_500px_map_one_network": "map_one_net",
    "ms_500px_map_one_network_given_confidence": "map_one_net_conf",
    "ms_500px_map_mvsec_size_one_network": "mvsec_one_net",
    "ms_500px_map_mvsec_size_one_network_given_confidence": "mvsec_one_net_conf",
}


def synchronised(device: torch.device):
    """A timer of one call (wall seconds) that waits for the device's queued work before and after."""

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    def timed(fn) -> float:
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        return time.perf_counter() - t0

    return timed


def device_name(device: torch.device) -> str:
    return torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda", help="cuda, cuda:N or cpu (default cuda)")
    ap.add_argument("--planes", type=int, default=100)
    ap.add_argument("--batch", type=int, default=65536)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    try:
        device = resolve_device(args.device)
    except ConfigError as exc:
        ap.error(str(exc))  # exit 2 with the reason (e.g. no CUDA in this torch build)
    timed = synchronised(device)
    torch.backends.cuda.matmul.allow_tf32 = False  # float32 is float32 in the peak and the forward
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    single, multi = DerdNet(3, 1).eval(), DerdNet(3, 9).eval()
    x_cpu = torch.from_numpy(random_sub_dsis(rng, args.batch, args.planes))
    x = x_cpu.to(device)
    module_single, module_multi = DerdNet(3, 1).eval().to(device), DerdNet(3, 9).eval().to(device)
    module_single.load_state_dict(single.state_dict())
    module_multi.load_state_dict(multi.state_dict())
    fast = {
        (name, precision): FastDerdNet(net, device=device, precision=precision)
        for name, net in (("single", single), ("multi", multi))
        for precision in ("float32", "bfloat16")
    }
    dsi, mask = map_case(rng, args.planes, 640, 480)
    mvsec_dsi, mvsec_mask = map_case(rng, args.planes, 346, 260)
    ensemble = [checkpoint(DerdNet(3, 1)), checkpoint(DerdNet(3, 1))]
    confidence = confidence_and_argmax(dsi.votes)[0]
    mvsec_confidence = confidence_and_argmax(mvsec_dsi.votes)[0]
    a = torch.randn(PEAK_SIZE, PEAK_SIZE, device=device)
    b = torch.randn(PEAK_SIZE, PEAK_SIZE, device=device)

    def depth_map(d, m, models, conf=None):
        return predict_depth(d, m, models, confidence=conf, device=device)

    cases = {
        "peak": lambda: torch.mm(a, b),
        **{f"fast_{n}_{p}": (lambda f=f: f(x)) for (n, p), f in fast.items()},
        "module_single": lambda: module_single(x),
        "module_multi": lambda: module_multi(x),
        "map_ensemble": lambda: depth_map(dsi, mask, ensemble),
        "map_ensemble_conf": lambda: depth_map(dsi, mask, ensemble, confidence),
        "map_one_net": lambda: depth_map(dsi, mask, ensemble[:1]),
        "map_one_net_conf": lambda: depth_map(dsi, mask, ensemble[:1], confidence),
        "mvsec_one_net": lambda: depth_map(mvsec_dsi, mvsec_mask, ensemble[:1]),
        "mvsec_one_net_conf": lambda: depth_map(mvsec_dsi, mvsec_mask, ensemble[:1], mvsec_confidence),
    }
    times: dict[str, list[float]] = {k: [] for k in cases}
    with torch.inference_mode():
        for fn in cases.values():  # warm-up: kernels, packing, the allocator
            fn()
        for _ in range(args.repeats):
            for name, fn in cases.items():
                times[name].append(timed(fn))
        check = x_cpu[:1024]
        err = max(
            (fast[("single", "float32")](check.to(device)).cpu() - single(check)).abs().max().item(),
            (fast[("multi", "float32")](check.to(device)).cpu() - multi(check)).abs().max().item(),
        )
        map_on_device = depth_map(dsi, mask, ensemble).depth_m
        map_on_cpu = predict_depth(dsi, mask, ensemble, device="cpu").depth_m
    med = {k: statistics.median(v) for k, v in times.items()}

    peak = 2 * PEAK_SIZE**3 / med["peak"] / 1e9
    flops = {"single": model_flops(args.planes, outputs=1), "multi": model_flops(args.planes, outputs=9)}
    rate = {(n, p): args.batch / med[f"fast_{n}_{p}"] for n, p in fast}
    gflops = {key: r * flops[key[0]] / 1e9 for key, r in rate.items()}
    for name, v in times.items():
        runs = " ".join(f"{t * 1e3:.2f}" for t in v)
        print(f"{name:20s} median {med[name] * 1e3:9.3f} ms  runs {runs}")
    print(f"{device_name(device)}: float32 matmul peak {peak:.0f} GFLOP/s")
    for (n, p), r in rate.items():
        print(f"{n:6s} {p:8s}: {r:,.0f} Sub-DSIs/s = {gflops[n, p]:.0f} GFLOP/s ({gflops[n, p] / peak:.1%})")
    print(
        f"{MAP_PIXELS}-px map: ensemble {med['map_ensemble'] * 1e3:.2f} ms (given the confidence "
        f"{med['map_ensemble_conf'] * 1e3:.2f} ms), one network {med['map_one_net'] * 1e3:.2f} ms; "
        f"MVSEC size, one network {med['mvsec_one_net'] * 1e3:.2f} ms, given the confidence "
        f"{med['mvsec_one_net_conf'] * 1e3:.2f} ms (the paper: 1.12 ms on an RTX A6000)"
    )
    result = {
        "device": device_name(device),
        "planes": args.planes,
        "batch": args.batch,
        "repeats": args.repeats,
        "subdsi_per_s": round(rate["single", "float32"]),
        "subdsi_per_s_multipixel": round(rate["multi", "float32"]),
        "subdsi_per_s_bf16": round(rate["single", "bfloat16"]),
        "subdsi_per_s_multipixel_bf16": round(rate["multi", "bfloat16"]),
        "module_subdsi_per_s": round(args.batch / med["module_single"]),
        "module_subdsi_per_s_multipixel": round(args.batch / med["module_multi"]),
        "gflop_per_s": round(gflops["single", "float32"], 1),
        "gflop_per_s_multipixel": round(gflops["multi", "float32"], 1),
        "matmul_peak_gflop_per_s": round(peak, 1),
        "fraction_of_matmul_peak": round(gflops["single", "float32"] / peak, 3),
        "fraction_of_matmul_peak_multipixel": round(gflops["multi", "float32"] / peak, 3),
        **{key: round(med[case] * 1e3, 2) for key, case in MAP_KEYS.items()},
        "max_abs_diff_vs_cpu_module": err,
        "max_abs_diff_500px_map_vs_cpu_m": float(np.nanmax(np.abs(map_on_device - map_on_cpu))),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
