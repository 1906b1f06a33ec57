"""Recycled host memory for warp outputs and order 3 scratch volumes.

A fresh allocation of N bytes costs a page fault per 4 KiB page the first time it is
written (measured here: a 64 MiB output takes 16 ms to fill fresh, 9 ms warm), which is
10-20% of a 256³ warp. Arrays from `empty()` are ordinary numpy arrays; when the last
reference to one goes, its memory returns to the pool and the next request of that size
reuses it, already faulted in. At most `max_idle_bytes` are kept idle (default: 1/8 of
the memory available when first used, at most `MAX_IDLE_CAP`; `BIRFFD_POOL_BYTES`
overrides, 0 disables). Buffers are 4096-byte aligned, so OpenCL `USE_HOST_PTR` uses them in place.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict

import numpy as np

from . import memory

ALIGN = 4096
MAX_IDLE_CAP = 4 << 30
"""Idle bytes kept at most by default: a 512³ float32 order 3 warp frees 2.4 GiB (its
double prefilter volume, its coefficients and its output); with a 1 GiB cap each such
warp faulted in 3 GiB of fresh pages again (measured: 1.7x its CPU time)."""


class _Lease:
    """The base object of an array handed out by the pool: gives the memory back on
    deletion (numpy keeps the object that exposed `__array_interface__` as `.base`)."""

    def __init__(self, pool: HostPool, raw: np.ndarray, offset: int, shape, dtype):
        self._pool, self._raw = pool, raw
        self.__array_interface__ = {
            "shape": tuple(shape),
            "typestr": dtype.str,
            "version": 3,
            "data": (raw.ctypes.data + offset, False),
        }

    def __del__(self):
        pool, self._pool = self._pool, None
        if pool is not None:
            pool._give_back(self._raw)


class HostPool:
    """Aligned host buffers, recycled by exact byte size, least recently freed dropped
    first when more than `max_idle_bytes` would be idle."""

    def __init__(self, max_idle_bytes: int | None = None):
        self._max = max_idle_bytes
        self._idle: OrderedDict[int, list[np.ndarray]] = OrderedDict()
        self._idle_bytes = 0
        self._lock = threading.Lock()

    @property
    def max_idle_bytes(self) -> int:
        if self._max is None:
            self._max = memory.byte_budget("BIRFFD_POOL_BYTES", 8, MAX_IDLE_CAP)
        return self._max

    @property
    def idle_bytes(self) -> int:
        return self._idle_bytes

    def empty(self, shape, dtype) -> np.ndarray:
        """An uninitialised C-contiguous array, from recycled memory when there is some."""
        dtype = np.dtype(dtype)
        shape = tuple(int(n) for n in shape)
        nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if nbytes == 0 or self.max_idle_bytes == 0:
            return np.empty(shape, dtype)
        size = nbytes + ALIGN
        with self._lock:
            free = self._idle.get(size)
            raw = free.pop() if free else None
            if raw is not None:
                self._idle_bytes -= size
                if not free:
                    del self._idle[size]
        if raw is None:
            raw = np.empty(size, np.uint8)
        offset = (-raw.ctypes.data) % ALIGN
        return np.asarray(_Lease(self, raw, offset, shape, dtype))

    def _give_back(self, raw: np.ndarray) -> None:
        size = raw.nbytes
        with self._lock:
            if size > self.max_idle_bytes:
                return
            self._idle.setdefault(size, []).append(raw)
            self._idle.move_to_end(size)
            self._idle_bytes += size
            while self._idle_bytes > self.max_idle_bytes:
                old_size, bufs = next(iter(self._idle.items()))
                bufs.pop(0)
                self._idle_bytes -= old_size
                if not bufs:
                    del self._idle[old_size]

    def clear(self) -> None:
        """Release every idle buffer."""
        with self._lock:
            self._idle.clear()
            self._idle_bytes = 0

    def _after_fork_in_child(self) -> None:
        """A new lock (another thread may have held the old one at the fork) and no idle
        buffers (the child's copies of the parent's)."""
        self._lock = threading.Lock()
        self._idle = OrderedDict()
        self._idle_bytes = 0


POOL = HostPool()
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=POOL._after_fork_in_child)


def empty(shape, dtype) -> np.ndarray:
    """`numpy.empty` from the shared pool."""
    return POOL.empty(shape, dtype)
