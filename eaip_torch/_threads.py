"""Running independent slices of a batch side by side.

The compiled DTW loop and torch's kernels release the GIL, so Python threads over disjoint
slices of one batch use the cores that ``torch.get_num_threads()`` allows. With one thread (a
real-time loop pinned with ``torch.set_num_threads(1)``) everything runs in the caller.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

_POOL: list = [None, 0]
_LOCK = threading.Lock()
# a forked child has none of the parent's pool threads: it starts a pool of its own (a pool
# inherited from the parent would queue work that no thread ever runs)
if hasattr(os, "register_at_fork"):  # POSIX
    os.register_at_fork(after_in_child=lambda: _POOL.__setitem__(slice(None), [None, 0]))


def _pool(workers: int) -> ThreadPoolExecutor:
    """One shared pool, replaced by a larger one when more workers are asked for (the old one
    is not shut down: a caller in another thread may still be submitting to it; its idle
    threads end when it is collected)."""
    with _LOCK:
        if _POOL[1] < workers:
            _POOL[0], _POOL[1] = ThreadPoolExecutor(workers, thread_name_prefix="eaip"), workers
        return _POOL[0]


def run_split(fn: Callable[[int, int], None], n: int, workers: int, bounds=None) -> None:
    """Call fn(lo, hi) over ``workers`` consecutive slices of range(n) (or the given
    ``bounds``, workers + 1 increasing ints from 0 to n), in parallel where workers > 1.
    Exceptions propagate to the caller."""
    if workers <= 1 or n <= 1:
        fn(0, n)
        return
    if bounds is None:
        bounds = [n * i // workers for i in range(workers + 1)]
    futures = [_pool(workers).submit(fn, bounds[i], bounds[i + 1]) for i in range(workers)]
    for f in futures:
        f.result()


@contextlib.contextmanager
def one_thread():
    """torch on one thread for the block, the caller's setting restored after: small
    problems (a study's 20-40 parameters, tiny batched kinematics) run several times faster on
    one thread than on several contended ones."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)
