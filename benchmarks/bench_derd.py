"""DERD-Net inference speed: Sub-DSIs per second, GFLOP/s against a matmul peak, a 500-pixel depth map.

All in one run, variants interleaved per repeat (the cores may be shared), medians reported:

* the float32 and bfloat16 matmul peaks: ``torch.mm`` of two 2048x2048 matrices of that dtype with
  the same thread count (bfloat16: oneDNN, AMX where the CPU has it; 512x512 where the CPU has
  neither AVX512-BF16 nor AMX, whose emulated bf16 would take minutes at 2048);
* Sub-DSIs per second of the fast forward (:class:`FastDerdNet`) for a single-pixel and a
  multi-pixel network (``--planes`` x 7x7 random Sub-DSIs, 9x9 with ``--radius 4``, ``--batch`` per
  call), in float32 and with ``precision="bfloat16"``, of the same fast forward as torch ops
  (``compiled=False``: the GPU path, run on the CPU) and of the plain nn.Module forward on the first
  ``--module-batch`` of them (256: its fastest batch here);
* achieved GFLOP/s = counted model FLOPs per Sub-DSI x Sub-DSIs/s, and its fraction of the peak
  (bfloat16 rates against both peaks). The count is the model's multiply-adds x 2 (27 conv taps
  per conv output, GRU input and hidden projections of every step, dense layers); biases and the
  gates' elementwise ops are not counted, nor the zeros the banded-GEMM conv of the fast path also
  multiplies (5.4x the conv's count);
* ``predict_depth`` on a 640x480x``--planes`` DSI with 500 selected pixels and an ensemble of two
  single-pixel networks, whole call (confidence map, Sub-DSI gather, networks, depth map), fast vs
  ``fast=False`` vs bfloat16, and with one network (the paper's 1.12 ms for a 500-pixel MVSEC map does
  not say whether it is the ensemble); plus the network share of it (``predict_normalised`` on its
  500 Sub-DSIs, both precisions, one network too), and the one-network map given the confidence map
  that the pixel selection computed (``predict_depth(..., confidence=)``, as the keyframe maps run:
  the DSI is then read only at the 500 Sub-DSIs, not once more in full);
* the same one-network map from an MVSEC-size DSI (346x260x``--planes``), where the paper timed its
  1.12 ms (its pixel selection, 0.2 ms, apart: the given-confidence case).

The fast and module outputs are compared on the benchmark inputs (max |difference|), and so are
bfloat16 and float32 (``bf16_*``: random networks and votes here; the figures on real DSIs with the
shipped weights are in :mod:`mapping.derdnet.fast_forward`). Rates come from wall time;
``*_per_cpu_s`` also from the process's CPU time, which other jobs on shared cores inflate less.
Each timed call starts after a 20 ms pause, so that an OpenMP team still spinning after the
previous case (the matmul peaks) does not take a core from the next. The last line is one JSON
object.

Usage: python benchmarks/bench_derd.py [--threads 2] [--planes 100] [--radius 3] [--batch 2048] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from geometry.camera import PinholeCamera
from mapping import DepthPlanes, Dsi, DsiGrid
from mapping.derdnet import (
    DerdNet,
    DerdNetCheckpoint,
    DerdNetMetadata,
    extract_sub_dsis,
    predict_depth,
    predict_normalised,
)
from mapping.derdnet.fast_forward import FastDerdNet, cpu_has_native_bfloat16
from mapping.derdnet.inference import thread_limit
from mapping.pixel_selection import confidence_and_argmax

PEAK_SIZE = 2048
PEAK_SIZE_EMULATED_BF16 = 512  # an emulated bf16 2048^3 matmul takes minutes (~0.7 GFLOP/s)
MAP_PIXELS = 500
PAUSE_S = 0.02  # before each timed call: lets OpenMP threads of the previous case stop spinning


def model_flops(
    num_planes: int, radius: int = 3, outputs: int = 1, channels: int = 4, hidden: int = 100
) -> int:
    """Counted FLOPs (2 per multiply-add) of one Sub-DSI through DerdNet; see the module docstring."""
    steps, inner = (num_planes + 1) // 2, 2 * radius - 1
    features = channels * inner * inner
    conv = steps * features * 27  # the full 3x3x3 kernel per output, as conv FLOP counters do
    gru = steps * (features + hidden) * 3 * hidden
    dense = hidden * hidden + hidden * outputs
    return 2 * (conv + gru + dense)


def timed(fn) -> tuple[float, float]:
    """(wall seconds, CPU seconds of the whole process: all threads) of one call."""
    w0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w0, time.process_time() - c0


def random_sub_dsis(rng: np.random.Generator, n: int, planes: int, side: int = 7) -> np.ndarray:
    x = rng.random((n, planes, side, side), dtype=np.float32) ** 3
    return x / x.reshape(n, -1).max(axis=1)[:, None, None, None]


def map_case(rng: np.random.Generator, planes: int, width: int, height: int) -> tuple[Dsi, np.ndarray]:
    """A DSI of random ray densities and a mask of 500 distinct pixels at least 4 px inside (any radius
    up to 4 keeps them all)."""
    votes = (rng.random((planes, height, width), dtype=np.float32) ** 4) * 10
    camera = PinholeCamera(500.0, 500.0, width / 2, height / 2, (width, height))
    mask = np.zeros((height, width), bool)
    flat = rng.choice((height - 8) * (width - 8), MAP_PIXELS, replace=False)
    mask[4 + flat // (width - 8), 4 + flat % (width - 8)] = True
    return Dsi(votes, DsiGrid(camera, DepthPlanes(4.0, 50.0, planes), np.eye(4))), mask


def checkpoint(net: DerdNet) -> DerdNetCheckpoint:
    meta = DerdNetMetadata(net.radius, net.outputs, zmin_m=4.0, zmax_m=50.0, spacing="inverse")
    return DerdNetCheckpoint(net.eval(), meta, "random")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--planes", type=int, default=100)
    ap.add_argument("--radius", type=int, default=3, choices=(2, 3, 4), help="Sub-DSI half size (3: 7x7)")
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--module-batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    r = args.radius
    single, multi = DerdNet(r, 1).eval(), DerdNet(r, 9).eval()
    fast_single, fast_multi = FastDerdNet(single), FastDerdNet(multi)
    ops_single, ops_multi = FastDerdNet(single, compiled=False), FastDerdNet(multi, compiled=False)
    bf16_single = FastDerdNet(single, precision="bfloat16")
    bf16_multi = FastDerdNet(multi, precision="bfloat16")
    x = torch.from_numpy(random_sub_dsis(rng, args.batch, args.planes, 2 * r + 1))
    xm = x[: args.module_batch].clone()

    # the 500-pixel maps: DSEC-size (640x480) and MVSEC-size (346x260, the paper's timing) DSIs
    dsi, mask = map_case(rng, args.planes, 640, 480)
    votes = dsi.votes
    mvsec_dsi, mvsec_mask = map_case(rng, args.planes, 346, 260)
    ensemble = [checkpoint(DerdNet(r, 1)), checkpoint(DerdNet(r, 1))]
    rows, cols = np.nonzero(mask)
    map_sub = extract_sub_dsis(votes, rows, cols, r)
    confidence = confidence_and_argmax(votes)[0]  # as the pixel selection computes it
    mvsec_confidence = confidence_and_argmax(mvsec_dsi.votes)[0]

    cases = {
        "peak": lambda: torch.mm(a, b),
        "peak_bf16": lambda: torch.mm(a16, b16),
        "fast_single": lambda: fast_single(x),
        "fast_multi": lambda: fast_multi(x),
        "ops_single": lambda: ops_single(x),
        "ops_multi": lambda: ops_multi(x),
        "bf16_single": lambda: bf16_single(x),
        "bf16_multi": lambda: bf16_multi(x),
        "module_single": lambda: single(xm),
        "module_multi": lambda: multi(xm),
        "map_fast": lambda: predict_depth(dsi, mask, ensemble),
        "map_one_net": lambda: predict_depth(dsi, mask, ensemble[:1]),
        "map_one_net_conf": lambda: predict_depth(dsi, mask, ensemble[:1], confidence=confidence),
        "mvsec_one_net": lambda: predict_depth(mvsec_dsi, mvsec_mask, ensemble[:1]),
        "mvsec_one_net_conf": lambda: predict_depth(
            mvsec_dsi, mvsec_mask, ensemble[:1], confidence=mvsec_confidence
        ),
        "map_bf16": lambda: predict_depth(dsi, mask, ensemble, precision="bfloat16"),
        "map_module": lambda: predict_depth(dsi, mask, ensemble, fast=False),
        "map_net_fast": lambda: predict_normalised(map_sub, ensemble),
        "map_net_one": lambda: predict_normalised(map_sub, ensemble[:1]),
        "map_net_bf16": lambda: predict_normalised(map_sub, ensemble, precision="bfloat16"),
    }
    a = torch.randn(PEAK_SIZE, PEAK_SIZE)
    b = torch.randn(PEAK_SIZE, PEAK_SIZE)
    bf16_native = cpu_has_native_bfloat16()
    peak16_size = PEAK_SIZE if bf16_native else PEAK_SIZE_EMULATED_BF16
    a16, b16 = a[:peak16_size, :peak16_size].bfloat16(), b[:peak16_size, :peak16_size].bfloat16()
    times: dict[str, list[float]] = {k: [] for k in cases}
    cpu: dict[str, list[float]] = {k: [] for k in cases}
    with thread_limit(args.threads), torch.inference_mode():
        for fn in cases.values():  # warm-up: numba compilation, packing, allocator
            fn()
        for _ in range(args.repeats):
            for name, fn in cases.items():
                time.sleep(PAUSE_S)
                wall, used = timed(fn)
                times[name].append(wall)
                cpu[name].append(used)
        with torch.no_grad():
            err_single = (fast_single(x[:256]) - single(x[:256])).abs().max().item()
            err_multi = (fast_multi(x[:256]) - multi(x[:256])).abs().max().item()
            err_ops = max(
                (ops_single(x[:256]) - single(x[:256])).abs().max().item(),
                (ops_multi(x[:256]) - multi(x[:256])).abs().max().item(),
            )
        bf16_err = max(
            (bf16_single(x) - fast_single(x)).abs().max().item(),
            (bf16_multi(x) - fast_multi(x)).abs().max().item(),
        )
        fast_map = predict_depth(dsi, mask, ensemble).depth_m
        module_map = predict_depth(dsi, mask, ensemble, fast=False).depth_m
        bf16_map = predict_depth(dsi, mask, ensemble, precision="bfloat16").depth_m
    med = {k: statistics.median(v) for k, v in times.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu.items()}

    peak = 2 * PEAK_SIZE**3 / med["peak"] / 1e9
    peak16 = 2 * peak16_size**3 / med["peak_bf16"] / 1e9
    emulated = "" if bf16_native else f" (emulated, {peak16_size}^3: no AVX512-BF16 / AMX)"
    flops1 = model_flops(args.planes, r, outputs=1)
    flops9 = model_flops(args.planes, r, outputs=9)
    rate1, rate9 = args.batch / med["fast_single"], args.batch / med["fast_multi"]
    mod1, mod9 = args.module_batch / med["module_single"], args.module_batch / med["module_multi"]
    ops1, ops9 = args.batch / med["ops_single"], args.batch / med["ops_multi"]
    gflops1, gflops9 = rate1 * flops1 / 1e9, rate9 * flops9 / 1e9
    rate1_16, rate9_16 = args.batch / med["bf16_single"], args.batch / med["bf16_multi"]
    gflops1_16, gflops9_16 = rate1_16 * flops1 / 1e9, rate9_16 * flops9 / 1e9
    map_diff_16 = np.abs(bf16_map - fast_map)[np.isfinite(fast_map)]
    for name, v in times.items():
        runs = " ".join(f"{t * 1e3:.1f}" for t in v)
        print(f"{name:14s} median {med[name] * 1e3:9.2f} ms (CPU {med_cpu[name] * 1e3:9.2f} ms) runs {runs}")
    print(
        f"peak {peak:.1f} GFLOP/s, bf16 {peak16:.1f}{emulated}; MFLOP per Sub-DSI "
        f"{flops1 / 1e6:.3f} (single), {flops9 / 1e6:.3f} (multi)"
    )
    print(
        f"single: {rate1:.0f} Sub-DSIs/s = {gflops1:.1f} GFLOP/s ({gflops1 / peak:.0%}); torch ops "
        f"{ops1:.0f}/s, module {mod1:.0f}/s"
    )
    print(
        f"multi:  {rate9:.0f} Sub-DSIs/s = {gflops9:.1f} GFLOP/s ({gflops9 / peak:.0%}); torch ops "
        f"{ops9:.0f}/s, module {mod9:.0f}/s"
    )
    for label, rate, gf in (("single", rate1_16, gflops1_16), ("multi", rate9_16, gflops9_16)):
        print(
            f"bf16 {label + ':':7s} {rate:.0f} Sub-DSIs/s = {gf:.1f} GFLOP/s ({gf / peak:.0%} of the fp32 "
            f"peak, {gf / peak16:.1%} of the bf16 peak)"
        )
    print(
        f"500-px map: {med['map_fast'] * 1e3:.1f} ms float32 ({med['map_one_net'] * 1e3:.1f} ms with one "
        f"network, {med['map_one_net_conf'] * 1e3:.1f} ms given the selection's confidence, the network "
        f"alone {med['map_net_one'] * 1e3:.1f} ms), {med['map_bf16'] * 1e3:.1f} ms bfloat16 "
        f"(networks {med['map_net_fast'] * 1e3:.1f} / {med['map_net_bf16'] * 1e3:.1f} ms); bf16 depth "
        f"|diff| max {map_diff_16.max():.3f} m, median {np.median(map_diff_16):.4f} m"
    )
    print(
        f"500-px map from an MVSEC-size DSI (346x260), one network: {med['mvsec_one_net'] * 1e3:.1f} ms, "
        f"{med['mvsec_one_net_conf'] * 1e3:.1f} ms given the selection's confidence (the paper: 1.12 ms "
        "on an RTX A6000, pixel selection timed apart)"
    )
    result = {
        "threads": args.threads,
        "planes": args.planes,
        "radius": r,
        "batch": args.batch,
        "repeats": args.repeats,
        "subdsi_per_s": round(rate1),
        "subdsi_per_s_multipixel": round(rate9),
        "torch_ops_subdsi_per_s": round(ops1),
        "torch_ops_subdsi_per_s_multipixel": round(ops9),
        "speedup_vs_torch_ops": round(rate1 / ops1, 2),
        "speedup_vs_torch_ops_multipixel": round(rate9 / ops9, 2),
        "module_subdsi_per_s": round(mod1),
        "module_subdsi_per_s_multipixel": round(mod9),
        "speedup_vs_module": round(rate1 / mod1, 1),
        "speedup_vs_module_multipixel": round(rate9 / mod9, 1),
        "model_flops_per_subdsi": flops1,
        "model_flops_per_subdsi_multipixel": flops9,
        "gflop_per_s": round(gflops1, 1),
        "gflop_per_s_multipixel": round(gflops9, 1),
        "matmul_peak_gflop_per_s": round(peak, 1),
        "fraction_of_matmul_peak": round(gflops1 / peak, 3),
        "fraction_of_matmul_peak_multipixel": round(gflops9 / peak, 3),
        "ms_500px_map": round(med["map_fast"] * 1e3, 1),
        "ms_500px_map_module": round(med["map_module"] * 1e3, 1),
        "ms_500px_map_one_network": round(med["map_one_net"] * 1e3, 1),
        "ms_500px_map_networks_only": round(med["map_net_fast"] * 1e3, 1),
        "ms_500px_map_one_network_given_confidence": round(med["map_one_net_conf"] * 1e3, 1),
        "ms_500px_map_one_network_network_only": round(med["map_net_one"] * 1e3, 1),
        "ms_500px_map_mvsec_size_one_network": round(med["mvsec_one_net"] * 1e3, 1),
        "ms_500px_map_mvsec_size_one_network_given_confidence": round(med["mvsec_one_net_conf"] * 1e3, 1),
        # per CPU-second (all threads): less sensitive to other jobs taking the cores than wall time
        "subdsi_per_cpu_s": round(args.batch / med_cpu["fast_single"]),
        "module_subdsi_per_cpu_s": round(args.module_batch / med_cpu["module_single"]),
        "matmul_peak_gflop_per_cpu_s": round(2 * PEAK_SIZE**3 / med_cpu["peak"] / 1e9, 1),
        "max_abs_diff_vs_module": max(err_single, err_multi),
        "max_abs_diff_vs_module_torch_ops": err_ops,
        "max_abs_diff_500px_map_m": float(np.nanmax(np.abs(fast_map - module_map))),
        # precision="bfloat16": bf16 conv and GRU input projections, float32 recurrence
        "subdsi_per_s_bf16": round(rate1_16),
        "subdsi_per_s_multipixel_bf16": round(rate9_16),
        "speedup_bf16": round(rate1_16 / rate1, 2),
        "speedup_bf16_multipixel": round(rate9_16 / rate9, 2),
        "gflop_per_s_bf16": round(gflops1_16, 1),
        "gflop_per_s_multipixel_bf16": round(gflops9_16, 1),
        "bf16_native": bf16_native,
        "bf16_matmul_peak_gflop_per_s": round(peak16, 1),
        "bf16_matmul_peak_size": peak16_size,
        "fraction_of_matmul_peak_bf16": round(gflops1_16 / peak, 3),
        "fraction_of_matmul_peak_multipixel_bf16": round(gflops9_16 / peak, 3),
        "fraction_of_bf16_matmul_peak": round(gflops1_16 / peak16, 4),
        "fraction_of_bf16_matmul_peak_multipixel": round(gflops9_16 / peak16, 4),
        "ms_500px_map_bf16": round(med["map_bf16"] * 1e3, 1),
        "ms_500px_map_networks_only_bf16": round(med["map_net_bf16"] * 1e3, 1),
        "subdsi_per_cpu_s_bf16": round(args.batch / med_cpu["bf16_single"]),
        "bf16_max_abs_diff": bf16_err,
        "bf16_max_abs_depth_diff_m": float(map_diff_16.max()),
        "bf16_median_abs_depth_diff_m": float(np.median(map_diff_16)),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
