"""A process that forks after a threaded batch (a DataLoader worker, a multiprocessing pool
with the fork start method, a mutation tester) can still run one in the child."""

import os
import sys
import time

import numpy as np
import pytest
import torch

import eaip_torch as ep


@pytest.mark.skipif(not hasattr(os, "fork") or sys.platform == "darwin", reason="POSIX fork")
def test_a_forked_child_runs_a_threaded_dtw_batch():
    g = np.random.default_rng(9)
    a = torch.tensor(g.normal(size=(70, 6, 2)))  # 70 pairs: split across two threads
    b = torch.tensor(g.normal(size=(8, 2)))
    old = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        want = ep.dtw_distance(a, b)  # the parent's pool now has its threads
        time.sleep(0.2)  # ... gone idle, as they are when a process forks later on
        read, write = os.pipe()
        pid = os.fork()
        if pid == 0:  # the child: one more batch, its result back through the pipe
            try:
                os.write(write, ep.dtw_distance(a, b).numpy().tobytes())
            finally:
                os._exit(0)
        os.close(write)
        deadline = time.monotonic() + 60  # the batch itself takes milliseconds
        while os.waitpid(pid, os.WNOHANG)[0] == 0:
            if time.monotonic() > deadline:
                os.kill(pid, 9)
                os.waitpid(pid, 0)
                pytest.fail("the forked child never finished its DTW batch")
            time.sleep(0.01)
        got = np.frombuffer(os.read(read, 70 * 8), dtype=np.float64)
        os.close(read)
    finally:
        torch.set_num_threads(old)
    np.testing.assert_array_equal(got, want.numpy())  # the same loop on the same data
