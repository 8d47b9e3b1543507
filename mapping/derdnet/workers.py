"""Worker threads shared by the DERD-Net hot paths (the tiled fast forward, the fused DSI pass).

Work is split over these threads instead of torch's or numba's OpenMP teams: on cores shared with
other jobs a descheduled team thread stalls every barrier, and an OpenMP team keeps spinning for
milliseconds after its region, taking a core from whatever runs next. Each thread runs torch with
one intra-op thread; numba kernels called from them must be ``nogil`` to run in parallel, and
those that call BLAS run under :data:`~mapping.derdnet.cpu_forward.single_threaded_blas`.

torch keeps one process-wide value that every thread reads at its first parallel op: the last
count given to ``torch.set_num_threads`` in any thread. The workers' own 1 must not become that
value, or a thread started later (the main thread before its first torch op, a mapping thread)
would run torch, and the tiled forward that sizes its team by ``torch.get_num_threads()``, on one
thread: :func:`one_torch_thread_executor` starts every worker at once and then gives the value back.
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


def _one_intra_op_thread() -> None:
    """A worker's initializer: torch on one thread, in this thread only."""
    torch.get_num_threads()  # a thread's first call sets its count from the process-wide value: do it first
    torch.set_num_threads(1)


def one_torch_thread_executor(workers: int, name: str) -> ThreadPoolExecutor:
    """A thread pool whose ``workers`` threads run torch on one intra-op thread each, started now.

    Other threads keep their torch thread count, those started later too (see the module docstring).
    """
    intra_op = torch.get_num_threads()  # this thread's count (read before the workers set theirs)
    pool = ThreadPoolExecutor(workers, thread_name_prefix=name, initializer=_one_intra_op_thread)
    all_started = threading.Barrier(workers)  # each task waits for the others: one per thread
    list(pool.map(lambda _: all_started.wait(), range(workers)))
    torch.set_num_threads(intra_op)  # the process-wide value again, for threads started later
    return pool


def worker_pool(workers: int) -> ThreadPoolExecutor:
    """The process-wide pool of ``workers`` threads (created on first use, then kept)."""
    with _POOLS_LOCK:
        if workers not in _POOLS:
            _POOLS[workers] = one_torch_thread_executor(workers, "derdnet")
        return _POOLS[workers]


def run_parallel(fn: Callable[[T], None], items: Iterable[T], workers: int) -> None:
    """``fn(item)`` for every item, on ``workers`` pool threads (inline when ``workers <= 1``)."""
    items = list(items)
    if workers <= 1 or len(items) <= 1:
        for item in items:
            fn(item)
        return
    list(worker_pool(min(workers, len(items))).map(fn, items))
