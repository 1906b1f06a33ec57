"""Warps in `multiprocessing.Pool` workers after a warp in the parent, for the fork, spawn
and forkserver start methods, under a timeout (a hang fails, it does not block CI).

PoCL's device threads do not survive `fork()`: a child forked after the parent started
OpenCL refuses it with `OpenCLForkError` (naming the start methods that work and the
numpy backend) instead of hanging, and never touches the parent's context; its numpy
warps work. A child forked before any OpenCL use, or started by spawn or forkserver,
builds its own runtime and gives the parent's result bitwise."""

from __future__ import annotations

import multiprocessing as mp
import subprocess
import sys
import threading

import numpy as np
import pytest

from birffd_cl import warp
from birffd_cl.engine import opencl
from tests.test_distributed import placed

POOL_TIMEOUT = 60.0
SHAPE = (24, 26, 28)


def job(backend="opencl"):
    ffd, vol, sp, org = placed("figure3", SHAPE, seed=11)
    return warp(vol, ffd, spacing=sp, origin=org, order=1, backend=backend)


def in_pool(method, n=2, backend="opencl"):
    with mp.get_context(method).Pool(2) as pool:
        return pool.map_async(job, [backend] * n).get(POOL_TIMEOUT)


@pytest.fixture(scope="module")
def parent_result():
    return job()  # the parent has started OpenCL before any pool


@pytest.mark.parametrize("method", ["spawn", "forkserver"])
def test_pool_after_a_warp(parent_result, method):
    for out in in_pool(method):
        np.testing.assert_array_equal(out, parent_result)


def test_fork_after_a_warp_is_refused_clearly(parent_result):
    with pytest.raises(opencl.OpenCLForkError, match="forked from process") as err:
        in_pool("fork")
    assert "forkserver" in str(err.value) and "backend='numpy'" in str(err.value)
    # the refusal is the child's only: the parent's runtime still works
    np.testing.assert_array_equal(job(), parent_result)
    # and the numpy backend, which needs no OpenCL, works in forked children
    ref = job("numpy")
    for out in in_pool("fork", backend="numpy"):
        np.testing.assert_array_equal(out, ref)


FRESH = """
import multiprocessing as mp, sys, numpy as np
sys.path.insert(0, {root!r})
from tests.test_fork import job
if __name__ == "__main__":
    with mp.get_context("fork").Pool(2) as pool:  # forked before any OpenCL use here
        outs = pool.map_async(job, ["opencl"] * 2).get({timeout})
    ref = job()
    assert all(np.array_equal(o, ref) for o in outs)
    print("fresh fork ok")
"""


def test_fork_before_any_opencl_use_works(tmp_path):
    import os

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    script = tmp_path / "fresh.py"
    script.write_text(FRESH.format(root=root, timeout=POOL_TIMEOUT))
    run = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=POOL_TIMEOUT + 30
    )
    assert run.returncode == 0 and "fresh fork ok" in run.stdout, run.stderr[-3000:]


def test_fork_handler_leaves_the_parent_alone(parent_result):
    """The at-fork handler runs in the child only: the parent keeps its runtime, and the
    host pool's lock is a new one in the child (one held at the fork cannot block it)."""
    from birffd_cl.engine import pool

    rt = opencl.get_runtime()
    held = threading.Event()
    release = threading.Event()

    def hold():
        with pool.POOL._lock:
            held.set()
            release.wait(30)

    t = threading.Thread(target=hold)
    t.start()
    held.wait(10)
    try:
        with mp.get_context("fork").Pool(1) as p:
            nbytes = p.apply_async(_pool_alloc).get(POOL_TIMEOUT)
    finally:
        release.set()
        t.join(30)
    assert nbytes == 4 * 1000
    assert opencl.get_runtime() is rt


def _pool_alloc():
    from birffd_cl.engine import pool

    return pool.empty((1000,), np.float32).nbytes
