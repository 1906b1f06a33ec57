"""The order 3 coefficient cache (engine/coeff_cache.py): repeated warps of one input are
served its coefficients, bitwise the same output; a changed input (in place, one voxel,
even a signed zero) or other pad / reach / device is never served stale ones; memory stays
within the bound."""

from __future__ import annotations

import numpy as np
import pytest
from nets import fig3

from birffd_cl import solve, warp
from birffd_cl.engine import coeff_cache
from birffd_cl.engine.coeff_cache import CACHE, CoefficientCache

SHAPE = (14, 16, 18)


@pytest.fixture
def cache():
    before = CACHE.max_bytes
    CACHE.clear()
    CACHE.max_bytes = 1 << 30
    yield CACHE
    CACHE.clear()
    CACHE.max_bytes = before


def bend():
    """Figure 3's net squeezed onto the input box: a real bend."""
    cp = fig3()
    lo, hi = cp.reshape(8, 3).min(0), cp.reshape(8, 3).max(0)
    return solve((cp - lo) / (hi - lo) * np.array(SHAPE[::-1], float) - 0.5)


def run(vol, ffd, **kw):
    return warp(vol, ffd, order=3, **kw)


def test_repeated_warps_are_served_bitwise(cache):
    vol = np.random.default_rng(0).random(SHAPE, dtype=np.float32)
    ffd = bend()
    with coeff_cache.disabled():
        cold = run(vol, ffd)
    assert cache.nbytes == 0  # disabled: nothing stored
    first = run(vol, ffd)
    assert cache.nbytes == 0  # a one-off warp stores nothing
    second = run(vol, ffd)  # the second stores the input's copy and coefficients
    assert cache.nbytes > 0 and cache.hits == 0
    third = run(vol, ffd, mode="nearest")  # the coefficients do not depend on the mode
    assert cache.hits == 1
    for out in (first, second):
        assert np.array_equal(out, cold)
    with coeff_cache.disabled():
        assert np.array_equal(third, run(vol, ffd, mode="nearest"))


@pytest.mark.parametrize("change", ["voxel", "signed zero"])
def test_changed_input_is_never_stale(cache, change):
    vol = np.random.default_rng(1).random(SHAPE, dtype=np.float32)
    vol[7, 8, 9] = 0.0
    ffd = bend()
    for _ in range(3):
        before = run(vol, ffd)
    assert cache.hits == 1
    if change == "voxel":
        vol[7, 8, 9] = 0.5
    else:
        vol[7, 8, 9] = -0.0  # equal as floats, other bytes: other coefficients' signs
    after = run(vol, ffd)
    assert cache.hits == 1  # the same array and address, new bytes: a miss
    with coeff_cache.disabled():
        fresh = run(vol, ffd)
    assert np.array_equal(after, fresh)
    if change == "voxel":
        assert not np.array_equal(after, before)
    run(vol, ffd)  # the changed input replaces the entry (by its second warp)
    hits = cache.hits
    run(vol, ffd)
    assert cache.hits == hits + 1 and len(cache._entries) == 1


def test_a_refilled_buffer_is_not_copied_each_warp():
    """Frames loaded into one buffer in turn: new content each warp, so nothing is stored
    (no full copy per warp of coefficients never served)."""
    rng = np.random.default_rng(3)
    buf = np.empty((8, 8, 8), np.float32)
    c = CoefficientCache(1 << 20)
    for _ in range(4):
        buf[:] = rng.random(buf.shape, dtype=np.float32)
        c.get(buf, (), lambda: np.zeros(512, np.float32))
    assert c.stores == 0 and c.hits == 0 and c.misses == 4 and c.nbytes == 0


def test_input_written_while_its_coefficients_are_computed_is_not_stored():
    """Another thread writing the input during the prefilter: the coefficients may mix
    both contents, so they are not stored, and the next warp computes afresh."""
    a = np.zeros((8, 8, 8), np.float32)
    c = CoefficientCache(1 << 20)
    c.get(a, (), lambda: np.zeros(512, np.float32))

    def written_meanwhile():
        a[5:7] = 1.0
        return np.zeros(512, np.float32)

    c.get(a, (), written_meanwhile)
    assert c.stores == 0 and c.nbytes == 0
    fresh = np.full(512, 2.0, np.float32)
    assert c.get(a, (), lambda: fresh) is fresh and c.hits == 0


def test_key_holds_pad_reach_dtype_and_shape():
    calls = []
    c = CoefficientCache(1 << 30)

    def compute(tag):
        def f():
            calls.append(tag)
            return np.full(4, float(len(calls)), np.float32)

        return f

    a = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    for key in [("dev", 12, 2), ("dev", 12, None), ("dev", 11, 2), ("other", 12, 2)]:
        for _ in range(3):
            c.get(a, key, compute(key))
    assert [calls.count(k) for k in set(calls)] == [2] * 4 and c.hits == 4
    b = a.view(np.int32)  # same address and bytes, another dtype
    c.get(b, ("dev", 12, 2), compute("int"))
    c.get(a.reshape(6, 4), ("dev", 12, 2), compute("shape"))
    assert calls[-2:] == ["int", "shape"]


def test_served_coefficients_are_read_only():
    c = CoefficientCache(1 << 30)
    a = np.ones((3, 3, 3), np.float32)
    for _ in range(3):
        got = c.get(a, (), lambda: np.zeros(5, np.float32))
    assert c.hits == 1 and not got.flags.writeable
    with pytest.raises(ValueError):
        got[0] = 1.0


def test_memory_bound_and_lru():
    a = np.zeros((8, 8, 8), np.float32)  # 2 KiB, its coefficients 2 KiB: 4 KiB an entry
    b = np.ones((8, 8, 8), np.float32)
    c = CoefficientCache(3 * 4096 // 2)  # room for one entry
    for _ in range(2):
        c.get(a, (), lambda: np.zeros(512, np.float32))
    for _ in range(2):
        c.get(b, (), lambda: np.ones(512, np.float32))
    assert c.nbytes <= c.max_bytes and len(c._entries) == 1 and c.stores == 2
    c.get(b, (), lambda: None)  # b, the most recent, is kept
    assert c.hits == 1
    c.max_bytes = 4095  # below one entry: emptied, and nothing stored any more
    assert c.nbytes == 0
    for _ in range(3):
        c.get(a, (), lambda: np.zeros(512, np.float32))
    assert c.nbytes == 0 and c.hits == 1 and c.stores == 2  # not even copied


def test_environment_sets_the_bound(monkeypatch):
    monkeypatch.setenv("BIRFFD_COEFF_CACHE_BYTES", "0")
    c = CoefficientCache()
    a = np.zeros(4, np.float32)
    for _ in range(3):
        c.get(a, (), lambda: np.zeros(4, np.float32))
    assert c.max_bytes == 0 and c.hits == 0 and c.nbytes == 0


def test_runner_keys_pad_and_reach(cache):
    """The device runner's key: coefficients with reach (zero beyond it) are never served
    for a request without, nor for another pad."""
    from birffd_cl.engine.runners import OpenCLRunner

    runner = OpenCLRunner(None, "row")
    src = np.random.default_rng(2).random(SHAPE + (1,), dtype=np.float32)
    for _ in range(3):
        trimmed = runner.cubic_coefficients(src, reach=2, cache=True)
    assert cache.hits == 1 and not trimmed[0].any()
    full = runner.cubic_coefficients(src, cache=True)
    assert cache.hits == 1 and full[0].all()
    other = runner.cubic_coefficients(src, pad=4, reach=2, cache=True)
    assert cache.hits == 1 and other.shape[0] == SHAPE[0] + 8


def test_forked_child_starts_empty(cache):
    """A forked child (batch workers) gets a new lock and no entries of the parent's."""
    import os

    a = np.ones((4, 4, 4), np.float32)
    for _ in range(2):
        cache.get(a, (), lambda: np.zeros(4, np.float32))
    assert cache.nbytes > 0
    cache._lock.acquire()  # as if another thread held it at the fork
    try:
        pid = os.fork()
        if pid == 0:  # the child: must not block, must hold nothing
            ok = cache._lock.acquire(timeout=5)
            os._exit(0 if ok and cache.nbytes == 0 else 1)
        _, status = os.waitpid(pid, 0)
    finally:
        cache._lock.release()
    assert os.waitstatus_to_exitcode(status) == 0
