"""Order 3's B-spline coefficients of one input kept across warps of it (animations, batches).

The prefilter is about half of an order 3 warp at 256³; frames of one input warped in turn
filter the same volume each time. `CoefficientCache` keeps the float32 coefficients of
the inputs last warped, each with a copy of its input: an entry is served only when the
input now has the same shape, strides, dtype and bytes (compared in full: about 10 ms at
256³, against about 55 ms for the prefilter) and the same device, pad and reach, so an
input changed in place, or another array at the same address, is never served stale
coefficients. An input is stored on its second warp with the same sampled content (the
first costs nothing extra: a one-off warp, or a buffer refilled between warps, pays no
copy), copied before its coefficients are computed and kept only if its bytes did not
change meanwhile (another thread writing it); entries are dropped least recently used
first beyond `max_bytes` (default: 1/16 of the memory available when first used, at most
`MAX_CACHE_CAP`; `BIRFFD_COEFF_CACHE_BYTES` overrides, 0 disables). Served coefficients
are read-only arrays. `disabled()` holds for the calling thread only.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np

from . import memory

MAX_CACHE_CAP = 2 << 30
"""Bytes kept at most by default (inputs' copies and coefficients together)."""
COMPARE_BYTES = 4 << 20
"""Bytes compared per step (an early exit at the first differing block)."""
SEEN = 8
"""Inputs remembered as seen (by key and `_fingerprint`, without a copy), so that a second
warp of unchanged content stores one."""


def _same_bytes(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two C-contiguous arrays of one shape and dtype hold the same bytes (NaN
    payloads and signed zeros included)."""
    x, y = a.reshape(-1).view(np.uint8), b.reshape(-1).view(np.uint8)
    return all(
        np.array_equal(x[i : i + COMPARE_BYTES], y[i : i + COMPARE_BYTES])
        for i in range(0, x.size, COMPARE_BYTES)
    )


FINGERPRINT_SAMPLES = 4096
"""Elements `_fingerprint` reads, evenly spread (a refilled buffer shows as changed)."""


def _fingerprint(data: np.ndarray) -> bytes:
    """A cheap sample of `data`'s bytes: its first and last elements and
    `FINGERPRINT_SAMPLES` spread between them."""
    flat = data.reshape(-1)
    step = max(1, flat.size // FINGERPRINT_SAMPLES)
    return flat[::step].tobytes() + flat[-1:].tobytes()


class CoefficientCache:
    """Coefficients by input content (see the module docstring); thread-safe."""

    def __init__(self, max_bytes: int | None = None):
        self._max = max_bytes
        self._entries: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._seen: OrderedDict[tuple, bytes] = OrderedDict()
        self._lock = threading.RLock()
        self.hits = 0
        self.misses = 0
        self.stores = 0
        self._local = threading.local()

    @property
    def max_bytes(self) -> int:
        if self._max is None:
            self._max = memory.byte_budget("BIRFFD_COEFF_CACHE_BYTES", 16, MAX_CACHE_CAP)
        return self._max

    @max_bytes.setter
    def max_bytes(self, value: int) -> None:
        with self._lock:
            self._max = max(0, int(value))
            self._trim()

    @property
    def nbytes(self) -> int:
        with self._lock:
            return self._nbytes()

    def _nbytes(self) -> int:
        return sum(a.nbytes + c.nbytes for a, c in self._entries.values())

    @property
    def enabled(self) -> bool:
        """False in this thread inside `disabled()`: `get` computes afresh and neither
        serves nor stores (other threads' warps keep the cache)."""
        return getattr(self._local, "enabled", True)

    @enabled.setter
    def enabled(self, value: bool) -> None:
        self._local.enabled = bool(value)

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
            self._seen.clear()
            self.hits = self.misses = self.stores = 0

    def get(self, data: np.ndarray, key: tuple, compute: Callable[[], np.ndarray]) -> np.ndarray:
        """The coefficients of `data` for `key` (device, pad, reach): cached ones when an
        entry holds the same bytes, else `compute()`, stored when the same array was last
        seen with the same sampled content (a buffer refilled between warps is not copied
        each time) and its bytes did not change while they were computed."""
        key = (data.__array_interface__["data"][0], data.shape, data.strides, data.dtype.str, key)
        if not self.enabled or self.max_bytes == 0 or not data.flags.c_contiguous:
            return compute()
        with self._lock:
            entry = self._entries.get(key)
        if entry is not None and _same_bytes(entry[0], data):
            with self._lock:
                if key in self._entries:
                    self._entries.move_to_end(key)
                self.hits += 1
            return entry[1]
        mark = _fingerprint(data)
        with self._lock:
            store = self._seen.get(key) == mark
            self._seen[key] = mark
            self._seen.move_to_end(key)
            while len(self._seen) > SEEN:
                self._seen.popitem(last=False)
            self.misses += 1
        store = store and data.nbytes + 4 * data.size <= self.max_bytes  # float32 coefficients
        copy = data.copy() if store else None  # the bytes the coefficients are made from
        coeffs = compute()
        if copy is None or data.nbytes + coeffs.nbytes > self.max_bytes:
            return coeffs
        if not _same_bytes(copy, data):  # written meanwhile: the coefficients may mix both
            return coeffs
        coeffs.flags.writeable = False
        copy.flags.writeable = False
        with self._lock:
            self.stores += 1
            self._entries[key] = (copy, coeffs)
            self._entries.move_to_end(key)
            self._trim()
        return coeffs

    def _after_fork_in_child(self) -> None:
        """A new lock (another thread may have held the old one at the fork) and no
        entries (the child's copies of the parent's pages)."""
        self._lock = threading.RLock()
        self._entries = OrderedDict()
        self._seen = OrderedDict()

    def _trim(self) -> None:
        while self._entries and self._nbytes() > self._max:
            self._entries.popitem(last=False)


CACHE = CoefficientCache()
"""The cache `OpenCLRunner.cubic_coefficients` uses for `warp()`."""
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=CACHE._after_fork_in_child)


@contextmanager
def disabled() -> Iterator[None]:
    """Warps inside compute their coefficients afresh, serve and store none (cold timings);
    the entries stay."""
    before, CACHE.enabled = CACHE.enabled, False
    try:
        yield
    finally:
        CACHE.enabled = before
