"""Worker threads shared by the DERD-Net hot paths (the tiled fast forward, the fused DSI pass).

Work is split over these threads instead of torch's or numba's OpenMP teams: on cores shared with
other jobs a descheduled team thread stalls every barrier, and an OpenMP team keeps spinning for
milliseconds after its region, taking a core from whatever runs next. Each thread runs torch with
one intra-op thread; numba kernels called from them must be ``nogil`` to run in parallel, and
those that call BLAS run under :data:`~mapping.derdnet.cpu_forward.single_threaded_blas`.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import torch

T = TypeVar("T")

_POOLS: dict[int, ThreadPoolExecutor] = {}
_POOLS_LOCK = threading.Lock()


def worker_pool(workers: int) -> ThreadPoolExecutor:
    """The process-wide pool of ``workers`` threads (created on first use, then kept)."""
    with _POOLS_LOCK:
        if workers not in _POOLS:
            _POOLS[workers] = ThreadPoolExecutor(
                workers, thread_name_prefix="derdnet", initializer=torch.set_num_threads, initargs=(1,)
            )
        return _POOLS[workers]


def run_parallel(fn: Callable[[T], None], items: Iterable[T], workers: int) -> None:
    """``fn(item)`` for every item, on ``workers`` pool threads (inline when ``workers <= 1``)."""
    items = list(items)
    if workers <= 1 or len(items) <= 1:
        for item in items:
            fn(item)
        return
    list(worker_pool(min(workers, len(items))).map(fn, items))
