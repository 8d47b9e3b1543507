"""Time-window reads from a large DSEC ``events.h5``: speed and peak memory against the file's size.

It writes a synthetic recording in the DSEC layout (``--seconds`` at a mean ``--rate`` events/s,
>= 100 M events by default) with :class:`sequences.dsec.events.DsecEventWriter`, a quarter second
per block, so the process never holds the whole recording. The events are realistic for the format:
integer µs stamps from a Poisson process whose rate swings ±40 % around the mean (several events
share a µs), 75 % of the events on a few moving edges (normal spread 1.5 px, polarity by edge
direction, 10 % flipped) and 25 % uniform noise, x/y uint16 inside 640x480, Blosc-ZSTD level 5.

Then it reads ``--window-ms`` windows at ``--positions`` places spread over the recording through
:meth:`DsecEventFile.read` (median of ``--repeats`` warm reads per place; the OS page cache holds
the file after writing it) and, once per place, after evicting the file from the page cache with
``posix_fadvise(DONTNEED)`` (cold). Times are taken with glibc's default allocator behaviour.
Afterwards the peak memory of each read is measured twice: as the rise of the resident set
(``VmHWM`` after resetting it through ``/proc/self/clear_refs``, with every allocation >= 128 KiB
served by mmap so that freed memory does not hide it; this includes HDF5's chunk cache and the
decompression buffers) and as the peak of numpy allocations (``tracemalloc``), the result included.
The same windows are read the naive way in the same run (``h5py`` read of the whole ``/events/t``
column, ``np.searchsorted``, then the window of x, y, p) and both results are checked equal.

The last line printed is one JSON object. With ``--path`` an existing file is reused (and a missing
one written there and kept); otherwise the file lives in a temporary folder that is removed unless
``--keep``.

Usage: python benchmarks/bench_dsec_slice.py [--seconds 21] [--rate 5e6] [--window-ms 200]
       [--positions 9] [--repeats 5] [--naive-repeats 3] [--path FILE] [--keep]
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import statistics
import tempfile
import time
import tracemalloc
from pathlib import Path

import h5py
import numpy as np

from events import EventArray
from sequences.dsec.events import DsecEventFile, DsecEventWriter

SENSOR_WH = (640, 480)
T_OFFSET_US = 36_470_599_680  # a DSEC-like clock origin (zurich_city_04's t_offset)
MIB = 2**20
BLOCK_US = 250_000  # the recording is generated and appended a quarter second at a time
BYTES_PER_EVENT_IN_MEMORY = 8 + 2 + 2 + 1  # EventArray: int64 t, uint16 x, uint16 y, int8 p
BYTES_PER_EVENT_ON_DISK_RAW = 4 + 2 + 2 + 1  # uint32 t, uint16 x, uint16 y, uint8 p, uncompressed


# -- synthetic recording ------------------------------------------------------------------------


def synthetic_block(rng: np.random.Generator, block: int, rate: float, edges: np.ndarray) -> EventArray:
    """Events of the ``block``-th block of BLOCK_US of the recording, absolute µs on the DSEC clock.

    Args:
        rng: random generator (advanced).
        block: index of the block; it covers [block, block + 1) * BLOCK_US after T_OFFSET_US.
        rate: mean event rate [events/s].
        edges: (K, 5) edges: x0 [px], y0 [px], angle [rad], speed along the normal [px/s], polarity ±1.
    """
    w, h = SENSOR_WH
    t_rel = np.arange(BLOCK_US, dtype=np.int64) + block * BLOCK_US  # µs of this block
    lam = rate / 1e6 * (1.0 + 0.4 * np.sin(2 * np.pi * t_rel / 7e6))  # events per µs
    t_us = np.repeat(t_rel, rng.poisson(lam)) + T_OFFSET_US
    n = len(t_us)
    on_edge = rng.random(n) < 0.75
    k = rng.integers(0, len(edges), n)
    x0, y0, angle, speed, pol = (edges[k, i] for i in range(5))
    shift = speed * ((t_us - T_OFFSET_US) * 1e-6)  # the edge moves along its normal
    along = rng.uniform(-400.0, 400.0, n)
    across = rng.normal(0.0, 1.5, n) + shift
    c, s = np.cos(angle), np.sin(angle)
    x = np.where(on_edge, x0 + c * along - s * across, rng.uniform(0, w, n))
    y = np.where(on_edge, y0 + s * along + c * across, rng.uniform(0, h, n))
    x = np.mod(x, w).astype(np.uint16)  # edges wrap around the sensor
    y = np.mod(y, h).astype(np.uint16)
    p = np.where(on_edge, pol, rng.choice([-1.0, 1.0], n))
    p = np.where(rng.random(n) < 0.1, -p, p).astype(np.int8)
    return EventArray(t_us, x, y, p, SENSOR_WH)


def write_recording(path: Path, seconds: int, rate: float, seed: int) -> dict:
    """Write the synthetic recording with DsecEventWriter block by block: time [s], peak RSS rise
    [MiB] (generation included) and the number of events."""
    rng = np.random.default_rng(seed)
    k = 8
    edges = np.column_stack(
        [
            rng.uniform(0, SENSOR_WH[0], k),
            rng.uniform(0, SENSOR_WH[1], k),
            rng.uniform(0, np.pi, k),
            rng.uniform(-60.0, 60.0, k),
            rng.choice([-1.0, 1.0], k),
        ]
    )
    reset_peak_rss()
    rss0 = rss_bytes()
    t0 = time.perf_counter()
    with DsecEventWriter(path, T_OFFSET_US) as writer:
        for block in range(seconds * 1_000_000 // BLOCK_US):
            writer.append(synthetic_block(rng, block, rate, edges))
        n = writer.num_events
    elapsed = time.perf_counter() - t0
    return {"write_s": elapsed, "write_peak_rise_mib": (peak_rss_bytes() - rss0) / MIB, "n": n}


# -- memory -------------------------------------------------------------------------------------


def _status_kib(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {key}")


def rss_bytes() -> int:
    return _status_kib("VmRSS") * 1024


def peak_rss_bytes() -> int:
    return _status_kib("VmHWM") * 1024


def return_freed_memory_to_the_os() -> None:
    """Make glibc serve every allocation >= 128 KiB by mmap and give it back on free.

    By default glibc raises its mmap threshold after the first large free (up to 32 MiB) and keeps
    freed heap memory resident, so a later read reuses it and the RSS peak shows no rise at all.
    Setting the thresholds explicitly turns that adjustment off (``mallopt``); ``malloc_trim``
    returns what the heap already holds.
    """
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:  # not glibc: RSS rises may read low
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    libc.mallopt(m_mmap_threshold, 128 * 1024)
    libc.mallopt(m_trim_threshold, 128 * 1024)
    libc.malloc_trim(0)


def reset_peak_rss() -> bool:
    """Reset VmHWM to the current RSS (Linux >= 4.0); False where that is not allowed."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def evict_from_page_cache(path: Path) -> None:
    """Ask the kernel to drop the file's clean pages, so the next read comes from the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def measure_memory(fn) -> tuple[float, float]:
    """Run ``fn`` twice: (RSS rise [bytes] of the first run, numpy peak [bytes] of the second).

    Call :func:`return_freed_memory_to_the_os` once before, or the RSS rise reads 0.
    """
    return_freed_memory_to_the_os()
    reset_peak_rss()
    rss0 = rss_bytes()
    result = fn()
    rss_rise = peak_rss_bytes() - rss0
    del result
    tracemalloc.start()
    result = fn()
    _, np_peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    del result
    return rss_rise, np_peak


def timed(fn) -> tuple[object, float]:
    t0 = time.perf_counter()
    result = fn()
    return result, time.perf_counter() - t0


# -- the two ways of reading a window -----------------------------------------------------------


def naive_read(path: Path, t0_us: int, t1_us: int) -> EventArray:
    """The whole /events/t column, np.searchsorted, then the window of x, y and p."""
    with h5py.File(path, "r") as f:
        offset = int(f["t_offset"][()])
        t = f["events/t"][:]  # (N,) uint32: 4 bytes per event of the recording
        i0, i1 = np.searchsorted(t, np.array([t0_us - offset, t1_us - offset], dtype=t.dtype))
        window = slice(int(i0), int(i1))
        return EventArray.from_raw(
            t[window].astype(np.int64) + offset,
            f["events/x"][window],
            f["events/y"][window],
            f["events/p"][window],
            SENSOR_WH,
        )


def same_events(a: EventArray, b: EventArray) -> bool:
    return all(np.array_equal(getattr(a, name), getattr(b, name)) for name in ("t_us", "x", "y", "p"))


# -- main ---------------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=int, default=21, help="length of the recording [s]")
    parser.add_argument("--rate", type=float, default=5e6, help="mean event rate [events/s]")
    parser.add_argument("--window-ms", type=int, default=200, help="window length [ms]")
    parser.add_argument("--positions", type=int, default=9, help="window places spread over the file")
    parser.add_argument("--repeats", type=int, default=5, help="warm reads per place (median)")
    parser.add_argument("--naive-repeats", type=int, default=3, help="places read the naive way")
    parser.add_argument("--path", type=Path, help="events.h5 to reuse (written there when missing)")
    parser.add_argument("--keep", action="store_true", help="keep the temporary file")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    tmp_dir = None
    if args.path is None:
        tmp_dir = Path(tempfile.mkdtemp(prefix="bench_dsec_slice-"))
        path = tmp_dir / "events.h5"
    else:
        path = args.path
    write = {}
    try:
        if not path.is_file():
            expected = args.seconds * args.rate
            need = 2 * expected * BYTES_PER_EVENT_ON_DISK_RAW  # generous: compressed files are smaller
            free = shutil.disk_usage(path.parent).free
            print(f"disk: {free / 2**30:.1f} GiB free in {path.parent}, need at most {need / 2**30:.1f} GiB")
            if free < need:
                raise SystemExit(f"not enough disk space in {path.parent}; pass --path elsewhere")
            print(f"writing {expected / 1e6:.0f} M events ({args.seconds} s at {args.rate / 1e6:g} M/s) ...")
            write = write_recording(path, args.seconds, args.rate, args.seed)
            print(
                f"  {write['n'] / 1e6:.1f} M events in {write['write_s']:.1f} s "
                f"({write['n'] / write['write_s'] / 1e6:.1f} M events/s), peak RSS rise "
                f"{write['write_peak_rise_mib']:.0f} MiB"
            )
        file_bytes = path.stat().st_size
        with DsecEventFile(path) as f:
            n = f.num_events
            start, end = f.time_range_us
        print(
            f"file: {path} {file_bytes / MIB:.0f} MiB, {n / 1e6:.1f} M events over "
            f"{(end - start) / 1e6:.1f} s "
            f"({file_bytes / n:.2f} bytes/event, raw {BYTES_PER_EVENT_ON_DISK_RAW})"
        )
        window_us = args.window_ms * 1000
        places = np.linspace(start, end - window_us, args.positions).astype(np.int64).tolist()
        # Timing first, with glibc's default allocator behaviour (freed memory is reused, as in a
        # pipeline that reads window after window); the memory phase then changes it
        rows = []
        with DsecEventFile(path) as f:
            f.read(places[0], places[0] + window_us)  # warm-up (imports, first chunk cache fill)
            for t0 in places:
                read = lambda t0=t0: f.read(t0, t0 + window_us)  # noqa: E731
                evict_from_page_cache(path)
                events, cold = timed(read)
                times = [timed(read)[1] for _ in range(args.repeats)]
                rows.append(
                    {
                        "t0": t0,
                        "events": len(events),
                        "ms": 1e3 * statistics.median(times),
                        "cold_ms": 1e3 * cold,
                    }
                )
                del events
        naive_rows = []
        picks = np.linspace(0, len(places) - 1, max(1, args.naive_repeats)).round().astype(int)
        naive_places = [places[i] for i in sorted(set(picks.tolist()))]
        with DsecEventFile(path) as f:
            for t0 in naive_places:
                result, elapsed = timed(lambda t0=t0: naive_read(path, t0, t0 + window_us))
                if not same_events(result, f.read(t0, t0 + window_us)):
                    raise SystemExit(f"naive read and DsecEventFile.read disagree at t0 = {t0}")
                naive_rows.append({"t0": t0, "ms": 1e3 * elapsed})
                del result
        # Memory: every allocation >= 128 KiB from mmap, so the RSS peak shows what a read adds
        return_freed_memory_to_the_os()
        can_reset = reset_peak_rss()
        if not can_reset:
            print("warning: /proc/self/clear_refs is not writable; RSS peaks include earlier peaks")
        with DsecEventFile(path) as f:
            for r in rows:
                r["rss_mib"], r["np_mib"] = (
                    v / MIB for v in measure_memory(lambda t0=r["t0"]: f.read(t0, t0 + window_us))
                )
        for r in naive_rows:
            r["rss_mib"], r["np_mib"] = (
                v / MIB for v in measure_memory(lambda t0=r["t0"]: naive_read(path, t0, t0 + window_us))
            )

        print(f"\nDsecEventFile.read of {args.window_ms} ms windows (warm: median of {args.repeats}):")
        print("   t - start [s]   events   warm [ms]   cold [ms]   RSS rise [MiB]   numpy peak [MiB]")
        for r in rows:
            print(
                f"  {(r['t0'] - start) / 1e6:13.2f} {r['events']:9d} {r['ms']:10.1f} {r['cold_ms']:10.1f} "
                f"{r['rss_mib']:15.1f} {r['np_mib']:17.1f}"
            )
        print(f"\nnaive read (whole /events/t + searchsorted), {len(naive_rows)} places, results equal:")
        for r in naive_rows:
            print(
                f"  {(r['t0'] - start) / 1e6:13.2f} s: {r['ms']:8.1f} ms   "
                f"RSS rise {r['rss_mib']:7.1f} MiB   numpy peak {r['np_mib']:7.1f} MiB"
            )

        window_events = int(statistics.median(r["events"] for r in rows))
        window_mib = window_events * BYTES_PER_EVENT_IN_MEMORY / MIB
        summary = {
            "num_events": n,
            "file_bytes": file_bytes,
            "bytes_per_event": round(file_bytes / n, 3),
            "window_ms": args.window_ms,
            "window_events": window_events,
            "window_mib": round(window_mib, 2),
            "slice_ms_median": round(statistics.median(r["ms"] for r in rows), 2),
            "slice_ms_max": round(max(r["ms"] for r in rows), 2),
            "slice_cold_ms_median": round(statistics.median(r["cold_ms"] for r in rows), 2),
            "slice_peak_mib": round(max(r["rss_mib"] for r in rows), 1),
            "slice_numpy_peak_mib": round(max(r["np_mib"] for r in rows), 1),
            # per place: the RSS rise over that window's own EventArray size
            "slice_peak_vs_window": round(
                max(r["rss_mib"] * MIB / (r["events"] * BYTES_PER_EVENT_IN_MEMORY) for r in rows), 2
            ),
            "slice_peak_vs_file": round(max(r["rss_mib"] for r in rows) * MIB / file_bytes, 4),
            "naive_full_read_ms": round(statistics.median(r["ms"] for r in naive_rows), 1),
            "naive_full_read_ms_min": round(min(r["ms"] for r in naive_rows), 1),
            "naive_peak_mib": round(max(r["rss_mib"] for r in naive_rows), 1),
            "naive_numpy_peak_mib": round(max(r["np_mib"] for r in naive_rows), 1),
            "speedup_vs_naive": round(
                statistics.median(r["ms"] for r in naive_rows) / statistics.median(r["ms"] for r in rows), 1
            ),
            "rss_peak_reset": can_reset,
            "write_s": round(write["write_s"], 1) if write else None,
            "write_peak_rise_mib": round(write["write_peak_rise_mib"], 1) if write else None,
        }
        print(
            f"\nmedian window {window_events} events = {window_mib:.1f} MiB as an EventArray; read peak "
            f"{summary['slice_peak_mib']} MiB RSS (at most {summary['slice_peak_vs_window']}x its window, "
            f"{100 * summary['slice_peak_vs_file']:.2f} % of the file); naive peak "
            f"{summary['naive_peak_mib']} MiB, {summary['speedup_vs_naive']}x slower"
        )
        print(json.dumps(summary))
    finally:
        if tmp_dir is not None and not args.keep:
            shutil.rmtree(tmp_dir, ignore_errors=True)
        elif tmp_dir is not None:
            print(f"kept {path}")


if __name__ == "__main__":
    main()
