"""The DERD-Net worker pool: one torch thread inside each worker, no change to any other thread."""

import os
import subprocess
import sys
import textwrap

import torch

from mapping.derdnet.workers import run_parallel

# torch's thread count is process-wide state that each thread reads once, at its first torch call:
# only a fresh interpreter whose main thread has made no torch call yet shows the leak
FRESH_PROCESS = textwrap.dedent(
    """
    import threading
    import torch
    from mapping.derdnet.workers import run_parallel

    def first_count_of_a_new_thread():
        count = []
        thread = threading.Thread(target=lambda: count.append(torch.get_num_threads()))
        thread.start()
        thread.join()
        return count[0]

    default = first_count_of_a_new_thread()
    run_parallel(lambda i: None, range(4), 2)
    main = torch.get_num_threads()
    later = first_count_of_a_new_thread()
    inside = []
    run_parallel(lambda i: inside.append(torch.get_num_threads()), range(8), 2)
    print(default, main, later, min(inside), max(inside))
    """
)


def test_a_new_pool_leaves_the_thread_count_of_every_other_thread_alone():
    result = subprocess.run(
        [sys.executable, "-c", FRESH_PROCESS],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "OMP_NUM_THREADS": "2"},
        timeout=120,
    )
    default, main, later, inside_min, inside_max = map(int, result.stdout.split())
    assert default == 2
    assert (main, later) == (2, 2)  # not the workers' 1, which used to leak into both
    assert (inside_min, inside_max) == (1, 1)


def test_run_parallel_runs_every_item_once_and_inline_for_one_worker():
    seen = []
    run_parallel(seen.append, range(10), 2)
    assert sorted(seen) == list(range(10))
    main_count = torch.get_num_threads()
    inline = []
    run_parallel(lambda i: inline.append(torch.get_num_threads()), range(3), 1)
    assert inline == [main_count] * 3
