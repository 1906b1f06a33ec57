"""One output block's task body: read its input box, warp it in the full output frame.

Each function is a pure function of its arguments (the `Settings`, the `BlockPlan` and
the input it is handed): nothing is kept in the worker between tasks but the OpenCL
runtime and its built programs, which depend only on the device and build options.
Exactness: the kernels evaluate the inverse in the *full* output grid's index frame and
take the block's start in that frame, so orders 0 and 1 are bitwise equal to `warp()`
for every chunking; order 3 prefilters each block's region locally with `CUBIC_MARGIN`
voxels of context (see `birffd_cl.apps.distributed`).
"""

from __future__ import annotations

import time

import numpy as np

from ..engine.launch import CUBIC_PAD
from ..engine.runners import make_runner, to_dtype
from ..engine.warp import WarpStats
from .dask_plan import BlockPlan, Settings
from .dask_worker import ensure_process_cache_dir


def _local_coefficients(region: np.ndarray, read_lo, read_hi, lo, hi, n, runner) -> tuple:
    """Cubic coefficients over the padded-frame box `[lo, hi + 2 PAD)` (what `warp()`
    reads for a slab) from the input read over `[read_lo, read_hi)` (x, y, z), by the
    runner's prefilter: edge padding where the read reaches the volume's faces, as for
    the whole volume."""
    pad = []
    for a in range(3):  # region axes are (z, y, x)
        ax = 2 - a
        pad.append((CUBIC_PAD if read_lo[ax] == 0 else 0, CUBIC_PAD if read_hi[ax] == n[ax] else 0))
    padded = runner.cubic_coefficients(region, pad)
    # padded-frame index of padded[0] along each axis (x, y, z)
    first = [read_lo[ax] + CUBIC_PAD - pad[2 - ax][0] for ax in range(3)]
    want_lo = [lo[ax] for ax in range(3)]
    want_hi = [hi[ax] + 2 * CUBIC_PAD for ax in range(3)]
    sl = tuple(slice(want_lo[ax] - first[ax], want_hi[ax] - first[ax]) for ax in (2, 1, 0))
    return padded[sl], tuple(want_lo)


def warp_block(region: np.ndarray | None, settings: Settings, plan: BlockPlan) -> np.ndarray:
    """Warp one output block from the input read over `plan.read_lo:plan.read_hi`.

    `region` is `(z, y, x[, c])`; the kernels see it at its offset in the full input,
    so the parameter cube stays the full input box.
    """
    ensure_process_cache_dir()
    out_dtype = np.dtype(settings.out_dtype)
    shape = plan.shape + ((settings.channels,) if settings.channels > 1 else ())
    if region is None or plan.lo is None:
        return np.full(shape, to_dtype(np.asarray(float(settings.cval)), out_dtype), out_dtype)
    in_grid, order = settings.in_grid, settings.order
    runner = make_runner(settings.backend, settings.device)
    src = region if region.ndim == 4 else region[..., None]
    n = tuple(int(v) for v in in_grid.size_xyz)
    if order == 3:
        src, offset = _local_coefficients(
            src, plan.read_lo, plan.read_hi, plan.lo, plan.hi, n, runner
        )
        full = tuple(v + 2 * CUBIC_PAD for v in n)
    else:
        offset, full = plan.read_lo, n
    src = np.ascontiguousarray(src, dtype=runner.src_dtype(src.dtype, order))
    z0, y0, x0 = plan.start
    dst = np.empty(plan.shape + (settings.channels,), out_dtype)
    runner.run(
        settings.spec, src, tuple(int(v) for v in offset), full, dst, (x0, y0, z0), WarpStats()
    )
    return dst if settings.channels > 1 else dst[..., 0]


def _block_from_zarr(
    settings: Settings, plan: BlockPlan, source, timing: dict | None = None
) -> np.ndarray:
    """One block read straight from a Zarr array (part by part when it has `parts`)."""
    timing = {"read": 0.0, "warp": 0.0} if timing is None else timing

    def run(part):
        t0 = time.perf_counter()
        region = None if part.lo is None else np.asarray(source[part.read_slices])
        t1 = time.perf_counter()
        block = warp_block(region, settings, part)
        timing["read"] += t1 - t0
        timing["warp"] += time.perf_counter() - t1
        return block

    if plan.lo is None or not plan.parts:
        return run(plan)
    out = warp_block(None, settings, plan)  # cval where no part maps
    for part in plan.parts:
        dz = part.start[0] - plan.start[0]
        out[dz : dz + part.shape[0]] = run(part)
    return out


def _block_from_chunks(settings: Settings, plan: BlockPlan, parts: list) -> np.ndarray:
    region = None
    if plan.lo is not None:
        shape = tuple(h - lo for lo, h in zip(plan.read_lo[::-1], plan.read_hi[::-1], strict=True))
        first = parts[0]
        region = np.empty(shape + first.shape[3:], first.dtype)
        for (src_sl, dst_sl), part in zip(plan.pieces, parts, strict=True):
            region[dst_sl] = part[src_sl]
    return warp_block(region, settings, plan)
