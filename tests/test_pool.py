"""Recycled host memory (birffd_cl.engine.pool): reused only once nothing refers to it."""

from __future__ import annotations

import gc
import threading

import numpy as np

from birffd_cl import BirationalFFD, pool, warp
from birffd_cl.engine.pool import ALIGN, HostPool


def addr(a: np.ndarray) -> int:
    return a.__array_interface__["data"][0]


def test_reuses_memory_only_after_release():
    p = HostPool(1 << 24)
    a = p.empty((64, 64), np.float32)
    assert a.flags.c_contiguous and a.flags.writeable and addr(a) % ALIGN == 0
    b = p.empty((64, 64), np.float32)
    assert addr(b) != addr(a)  # both alive: distinct memory
    first = addr(a)
    del a
    gc.collect()
    assert p.idle_bytes > 0
    c = p.empty((4096,), np.float32)  # same byte size, other shape and dtype view
    assert addr(c) == first and p.idle_bytes == 0
    assert not np.shares_memory(b, c)


def test_views_keep_the_memory():
    p = HostPool(1 << 24)
    a = p.empty((10, 100), np.float64)
    view = a[3:5]
    mem = addr(a)
    del a
    gc.collect()
    assert p.idle_bytes == 0  # the view still uses it
    view[...] = 7.0
    b = p.empty((10, 100), np.float64)
    assert addr(b) != mem
    del view
    gc.collect()
    assert p.idle_bytes == b.nbytes + ALIGN


def test_idle_limit_and_disabled():
    p = HostPool(3 * (1000 + ALIGN))
    arrays = [p.empty((1000,), np.uint8) for _ in range(5)]
    del arrays
    gc.collect()
    assert p.idle_bytes == 3 * (1000 + ALIGN)
    p.clear()
    assert p.idle_bytes == 0
    off = HostPool(0)
    a = off.empty((5, 5), np.int16)
    assert a.shape == (5, 5) and a.base is None


def test_threads_never_share_live_buffers():
    """Each round every thread takes a buffer from the same idle list and writes it, all
    hold theirs until all have written (a barrier), then each checks its own: two threads
    handed the same live memory would see each other's writes."""
    p = HostPool(1 << 26)
    threads_n, rounds = 4, 200
    barrier = threading.Barrier(threads_n, timeout=30)
    seen, errors = [], []

    def work(seed):
        try:
            for _ in range(rounds):
                a = p.empty((256,), np.int64)
                a[:] = seed
                seen.append(addr(a))
                barrier.wait()  # every thread's buffer is alive and written now
                if np.any(a != seed):
                    errors.append(seed)
                del a
                barrier.wait()  # all freed: the next round's buffers share one idle list
        except threading.BrokenBarrierError:
            errors.append(f"thread {seed}: barrier broken")

    threads = [threading.Thread(target=work, args=(s,)) for s in range(threads_n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(seen) == threads_n * rounds
    assert len(set(seen)) < threads_n * rounds  # recycled


def test_warp_outputs_come_from_the_pool_and_stay_correct():
    vol = np.random.default_rng(0).random((20, 22, 24)).astype(np.float32)
    ffd = BirationalFFD.identity(([-0.5] * 3, [23.5, 21.5, 19.5]))
    first = warp(vol, ffd)
    np.testing.assert_array_equal(first, vol)
    mem = addr(first)
    del first
    gc.collect()
    again = warp(vol * 2, ffd)
    assert addr(again) == mem  # recycled, and fully rewritten
    np.testing.assert_array_equal(again, vol * 2)
    keep = warp(vol, ffd)
    assert addr(keep) != addr(again)
    assert pool.POOL.max_idle_bytes > 0
