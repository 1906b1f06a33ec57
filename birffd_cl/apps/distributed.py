"""Out-of-core warps with Dask: every output block from its own input region.

The closed-form inverse makes output blocks independent: the input box a block reads is
known before anything runs (φ sampled on a parameter lattice, `RegionFinder`), so each
block is one task that reads that box, warps it with the OpenCL kernels (or the numpy
reference) and returns or writes its block. No neighbour exchange, no iteration.

Exactness: the kernels evaluate the inverse in the *full* output grid's index frame and
take the block's start `(x0, y0, z0)` in that frame, so orders 0 and 1 are bitwise equal to
`warp()` for every chunking. Order 3 prefilters each block's region locally with
`CUBIC_MARGIN` extra voxels of context: the B-spline filter's pole (≈ -0.268) makes the
cut's effect ≈ 1e-18 relative, so results agree with `warp()` to float32 rounding.

Workers keep their own OpenCL context (`get_runtime` caches per process; nothing in the
graph holds one) and their own PoCL kernel cache (`POCL_CACHE_DIR`, one directory per
worker, see `ensure_process_cache_dir`).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.grid import Grid
from ..engine.launch import CUBIC_PAD
from ..engine.runners import make_runner, to_dtype
from ..engine.spec import WarpSpec
from ..engine.warp import REGION_SAMPLES, RegionFinder, WarpStats
from ..engine.warpmap import WarpMap

try:
    import dask
    import dask.array as da
except ImportError as exc:  # pragma: no cover - exercised only without dask
    raise ImportError(
        "birffd_cl.apps.distributed needs dask: pip install 'dask[array]' distributed zarr"
    ) from exc
try:
    from distributed import WorkerPlugin as _WorkerPlugin
except ImportError:  # pragma: no cover - warp_dask works with dask alone
    _WorkerPlugin = object

CUBIC_MARGIN = 32
"""Extra input voxels around a block's region for its local cubic prefilter."""
REFINE_SAMPLES = 25
"""Samples per axis of the parameter lattice of each refinement of a block's box."""
REFINE_ROUNDS = 6
REFINE_REACH = 0.5
NEAREST_STRIDE = 8
"""Output-voxel stride of the inverse samples that bound a block's region in mode nearest."""
DEFAULT_REGION_BYTES = 256 << 20
"""Input bytes one block task may hold before its block is computed in z slabs."""
DONE_DIR = ".birffd-done"
"""Folder, inside the output Zarr array, of one marker file per finished block."""
ATTRS_KEY = "birffd"
CACHE_BASE_ENV = "BIRFFD_POCL_CACHE_BASE"


# --------------------------------------------------------------------------- per process


_CACHE_STATE: dict = {}


def ensure_process_cache_dir(tag: str | None = None, base: str | None = None) -> str:
    """Give this process its own `POCL_CACHE_DIR` before its first OpenCL use.

    The directory is `<base>-w<tag>` (tag: the Dask worker name, else `p<pid>`), held with
    an exclusive lock for the process's lifetime so that two live processes never share
    it (a second one gets `<base>-w<tag>-p<pid>`); a restarted worker reuses its
    predecessor's compiled kernels. `base` defaults to `$BIRFFD_POCL_CACHE_BASE`, the
    inherited `POCL_CACHE_DIR`, or the project's default cache directory. Once
    `pyopencl` is imported here the variable is left alone (PoCL may have read it).
    """
    pid = os.getpid()
    if _CACHE_STATE.get("pid") == pid:
        return _CACHE_STATE["path"]
    if "pyopencl" in sys.modules:
        path = os.environ.get("POCL_CACHE_DIR", "")
        _CACHE_STATE.update(pid=pid, path=path, lock=None)
        return path
    import fcntl

    from ..engine.opencl import default_cache_dir

    base = (base or os.environ.get(CACHE_BASE_ENV) or os.environ.get("POCL_CACHE_DIR")
            or str(default_cache_dir()))
    if tag is None:
        tag = _worker_name()
    tag = "".join(c if c.isalnum() or c in "-_." else "_" for c in (tag or f"p{pid}"))
    lock = None
    for path in (f"{base}-w{tag}", f"{base}-w{tag}-p{pid}"):
        try:
            Path(path).mkdir(parents=True, exist_ok=True)
            lock = open(os.path.join(path, ".lock"), "w")  # noqa: SIM115 - held for life
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except OSError:
            if lock is not None:
                lock.close()
                lock = None
    else:  # pragma: no cover - unwritable cache base
        import tempfile

        path = tempfile.mkdtemp(prefix="birffd-pocl-")
    os.environ[CACHE_BASE_ENV] = base
    os.environ["POCL_CACHE_DIR"] = path
    _CACHE_STATE.update(pid=pid, path=path, lock=lock)
    return path


def _worker_name() -> str | None:
    if "distributed" not in sys.modules:
        return None
    try:
        from distributed import get_worker

        return str(get_worker().name)
    except (ImportError, ValueError):
        return None


class PoclCachePlugin(_WorkerPlugin):
    """`distributed` WorkerPlugin: a per-worker `POCL_CACHE_DIR` set at worker start and,
    with `max_cu`, PoCL's thread count per worker (`POCL_MAX_PTHREAD_COUNT`, PoCL <= 3,
    and `POCL_CPU_MAX_CU_COUNT`, later PoCL) unless already set."""

    name = "birffd-pocl-cache"

    def __init__(self, base: str | None = None, max_cu: int | None = None):
        self.base = base
        self.max_cu = max_cu

    def setup(self, worker) -> None:
        if self.max_cu and "pyopencl" not in sys.modules:
            for var in ("POCL_MAX_PTHREAD_COUNT", "POCL_CPU_MAX_CU_COUNT"):
                os.environ.setdefault(var, str(int(self.max_cu)))
        ensure_process_cache_dir(str(worker.name), self.base)


# --------------------------------------------------------------------------- planning


@dataclass(frozen=True)
class Settings:
    """What every block task of one warp shares (small and picklable: no OpenCL state):
    the `WarpSpec`, the input dtype, the backend and the device."""

    spec: WarpSpec
    in_dtype: str
    backend: str
    device: str | None

    @property
    def ffd(self):
        return self.spec.deformation

    @property
    def wmap(self) -> WarpMap:
        return self.spec.map

    @property
    def in_grid(self) -> Grid:
        return self.spec.in_grid

    @property
    def out_grid(self) -> Grid:
        return self.spec.out_grid

    @property
    def order(self) -> int:
        return self.spec.order

    @property
    def mode(self) -> str:
        return self.spec.mode

    @property
    def cval(self) -> float:
        return self.spec.cval

    @property
    def out_dtype(self) -> str:
        return self.spec.out_dtype.str

    @property
    def channels(self) -> int:
        return self.spec.channels


@dataclass(frozen=True)
class BlockPlan:
    """One output block: its index and voxel range, and the input box it reads.

    `start`/`shape` are `(z, y, x)` output indices. `lo`/`hi` `(x, y, z)` is the input
    index box the kernels sample (None: the block maps to no input and is `cval`);
    `read_lo`/`read_hi` is what is read (wider for order 3's local prefilter).
    """

    index: tuple[int, int, int]
    start: tuple[int, int, int]
    shape: tuple[int, int, int]
    lo: tuple[int, int, int] | None
    hi: tuple[int, int, int] | None
    read_lo: tuple[int, int, int] | None
    read_hi: tuple[int, int, int] | None
    pieces: tuple = field(default=(), compare=False)
    parts: tuple = field(default=(), compare=False)

    @property
    def slices(self) -> tuple[slice, slice, slice]:
        """Output slices `(z, y, x)` of the block."""
        return tuple(slice(s, s + n) for s, n in zip(self.start, self.shape, strict=True))

    @property
    def read_slices(self) -> tuple[slice, slice, slice]:
        """Input slices `(z, y, x)` the block reads."""
        return tuple(slice(lo, hi) for lo, hi in zip(self.read_lo[::-1], self.read_hi[::-1],
                                                     strict=True))


class BlockRegionFinder(RegionFinder):
    """`RegionFinder` for 3D output blocks.

    Same lattice and rule as the slab finder, applied along the three output axes: a
    sample belongs to a block when its image lies within the block widened, along each
    output index axis, by the largest image of a lattice cell on that axis (plus one
    voxel); the box is the samples' parameter range widened by one lattice step and
    the stencil.
    """

    def __init__(self, wmap: WarpMap, stencil: int):
        super().__init__(wmap, stencil)
        _, self.index, self.reaches, _ = self._lattice(np.zeros(3), np.ones(3),
                                                       REGION_SAMPLES, 1.0)

    def box(self, start, shape):
        """Input box `(lo, hi)` `(x, y, z)` of output block `start`/`shape` `(z, y, x)`,
        or None when no input maps into it.

        The whole-cube lattice gives a first parameter box; each refinement samples φ on
        a `REFINE_SAMPLES³` lattice over the current box and applies the same rule, so
        the box keeps every parameter that maps into the block and shrinks towards it.
        """
        first = np.asarray(start[::-1], float)
        last = first + np.asarray(shape[::-1], float) - 1
        params, index, reaches, step = self.params, self.index, self.reaches, self.step
        plo, phi = np.zeros(3), np.ones(3)
        for _ in range(REFINE_ROUNDS + 1):
            with np.errstate(invalid="ignore"):
                sel = np.all((index >= first - reaches) & (index <= last + reaches), axis=1)
            if not sel.any():
                return None
            p = params[sel]
            nlo = np.maximum(plo, p.min(axis=0) - step)
            nhi = np.minimum(phi, p.max(axis=0) + step)
            shrink = np.max((nlo - plo) + (phi - nhi))
            plo, phi = nlo, nhi
            if shrink * self.n.max() < max(1.0, 0.05 * float(np.max((phi - plo) * self.n))):
                break
            params, index, reaches, step = self._lattice(plo, phi)
        return self.wmap.voxel_box(plo, phi, self.stencil)

    def _lattice(self, plo, phi, m=REFINE_SAMPLES, factor=REFINE_REACH):
        axes = [np.linspace(plo[a], phi[a], m) for a in range(3)]
        params = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
        world = self.wmap.region_forward(params.reshape(-1, 3))
        idx = self.wmap.output_index(world).reshape(params.shape)
        # refinements: the nearest lattice point of a parameter is half a step away on
        # each axis (REFINE_REACH = 1/2); the whole-cube lattice keeps RegionFinder's rule
        with np.errstate(invalid="ignore"):
            reaches = np.array([
                factor * sum(float(np.nanmax(np.abs(np.diff(idx[..., c], axis=a)),
                                             initial=0.0)) for a in range(3))
                + 1.0 for c in range(3)])
        return params.reshape(-1, 3), idx.reshape(-1, 3), reaches, (phi - plo) / (m - 1)


def _nearest_box(settings: Settings, start, shape, stencil):
    """Input box of a block in mode nearest, from the exact inverse sampled on the block
    every `NEAREST_STRIDE` voxels (faces included), widened by the largest parameter
    step between samples; an axis whose samples leave [-1, 2] is read whole."""
    axes = [np.unique(np.r_[np.arange(s, s + k, NEAREST_STRIDE), s + k - 1])
            for s, k in zip(start, shape, strict=True)]
    iz, iy, ix = np.meshgrid(*axes, indexing="ij")
    pts = np.stack([ix, iy, iz], axis=-1).reshape(-1, 3).astype(float)
    stu = settings.wmap.raw_params(pts, "nearest").reshape(iz.shape + (3,))
    n = settings.in_grid.size_xyz.astype(int)
    nan = np.isnan(stu).any(axis=-1)
    if nan.all():
        return None
    plo, phi = np.zeros(3), np.ones(3)
    for a in range(3):
        v = stu[..., a]
        good = v[~nan]
        if not np.all(np.isfinite(good)) or good.min() < -1.0 or good.max() > 2.0:
            continue
        step = sum(float(np.nanmax(np.abs(np.diff(v, axis=d)), initial=0.0)) for d in range(3))
        step += 2.0 / n[a]
        plo[a], phi[a] = good.min() - step, good.max() + step
    return settings.wmap.voxel_box(plo, phi, stencil)


def _read_box(settings: Settings, lo, hi):
    if settings.order != 3:
        return lo, hi
    n = settings.in_grid.size_xyz.astype(int)
    rlo = np.maximum(np.asarray(lo) - CUBIC_PAD - CUBIC_MARGIN, 0)
    rhi = np.minimum(np.asarray(hi) + CUBIC_PAD + CUBIC_MARGIN, n)
    return tuple(int(v) for v in rlo), tuple(int(v) for v in rhi)


def _read_cost(settings: Settings, plan: BlockPlan) -> int:
    """Bytes a block task holds for its input: the region, plus order 3's filter buffers
    (float64 on the numpy backend)."""
    if plan.read_lo is None:
        return 0
    voxels = int(np.prod(np.subtract(plan.read_hi, plan.read_lo)))
    per = np.dtype(settings.in_dtype).itemsize + (28 if settings.order == 3 else 0)
    return voxels * per * settings.channels


def plan_blocks(settings: Settings, chunks, max_region_bytes: int | None = None
                ) -> list[BlockPlan]:
    """The blocks of the output for dask-style `chunks` `((z...), (y...), (x...))`.

    A block whose input region would cost more than `max_region_bytes` gets `parts`:
    z slabs of itself, each with its own smaller region, computed one after the other
    by the block's task (same x/y frame, so the result is bitwise the same).
    """
    stencil = 2 if settings.order == 3 else 1
    finder = None
    if settings.mode == "constant":
        finder = BlockRegionFinder(settings.wmap, stencil)

    def plan_for(index, start, shape):
        if finder is not None:
            box = finder.box(start, shape)
        else:
            box = _nearest_box(settings, start, shape, stencil)
        if box is None:
            return BlockPlan(index, start, shape, None, None, None, None)
        rlo, rhi = _read_box(settings, *box)
        return BlockPlan(index, start, shape, box[0], box[1], rlo, rhi)

    def split(plan):
        if (max_region_bytes is None or plan.shape[0] < 2
                or _read_cost(settings, plan) <= max_region_bytes):
            return [plan]
        half = plan.shape[0] // 2
        out = []
        for z0, nz in ((0, half), (half, plan.shape[0] - half)):
            start = (plan.start[0] + z0,) + plan.start[1:]
            out.extend(split(plan_for(plan.index, start, (nz,) + plan.shape[1:])))
        return out

    bounds = [np.r_[0, np.cumsum(c)].astype(int) for c in chunks]
    plans = []
    for index in np.ndindex(*(len(c) for c in chunks)):
        start = tuple(int(bounds[a][i]) for a, i in enumerate(index))
        shape = tuple(int(chunks[a][i]) for a, i in enumerate(index))
        plan = plan_for(tuple(index), start, shape)
        pieces = split(plan)
        if len(pieces) > 1:
            parts = tuple(p for p in pieces if p.lo is not None)
            if not parts:
                plan = BlockPlan(plan.index, start, shape, None, None, None, None)
            else:
                plan = BlockPlan(plan.index, start, shape, plan.lo, plan.hi, plan.read_lo,
                                 plan.read_hi, parts=parts)
        plans.append(plan)
    return plans


# --------------------------------------------------------------------------- one block


def _local_coefficients(region: np.ndarray, read_lo, read_hi, lo, hi, n, runner) -> tuple:
    """Cubic coefficients over the padded-frame box `[lo, hi + 2 PAD)` (what `warp()`
    reads for a slab) from the input read over `[read_lo, read_hi)` (x, y, z), by the
    runner's prefilter: edge padding where the read reaches the volume's faces, as for
    the whole volume."""
    pad = []
    for a in range(3):  # region axes are (z, y, x)
        ax = 2 - a
        pad.append((CUBIC_PAD if read_lo[ax] == 0 else 0,
                    CUBIC_PAD if read_hi[ax] == n[ax] else 0))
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
        src, offset = _local_coefficients(src, plan.read_lo, plan.read_hi, plan.lo, plan.hi, n,
                                          runner)
        full = tuple(v + 2 * CUBIC_PAD for v in n)
    else:
        offset, full = plan.read_lo, n
    src = np.ascontiguousarray(src, dtype=runner.src_dtype(src.dtype, order))
    z0, y0, x0 = plan.start
    dst = np.empty(plan.shape + (settings.channels,), out_dtype)
    runner.run(settings.spec, src, tuple(int(v) for v in offset), full, dst, (x0, y0, z0),
               WarpStats())
    return dst if settings.channels > 1 else dst[..., 0]


def _block_from_zarr(settings: Settings, plan: BlockPlan, source,
                     timing: dict | None = None) -> np.ndarray:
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
        out[dz:dz + part.shape[0]] = run(part)
    return out


def _block_from_chunks(settings: Settings, plan: BlockPlan, parts: list) -> np.ndarray:
    region = None
    if plan.lo is not None:
        shape = tuple(h - lo for lo, h in zip(plan.read_lo[::-1], plan.read_hi[::-1],
                                               strict=True))
        first = parts[0]
        region = np.empty(shape + first.shape[3:], first.dtype)
        for (src_sl, dst_sl), part in zip(plan.pieces, parts, strict=True):
            region[dst_sl] = part[src_sl]
    return warp_block(region, settings, plan)


def _pieces(plan: BlockPlan, chunks) -> tuple[list, tuple]:
    """Input chunk indices overlapping the read box, and (chunk slice, region slice) pairs."""
    idx_lists, sl_lists = [], []
    for a in range(3):
        lo, hi = plan.read_lo[2 - a], plan.read_hi[2 - a]
        b = np.r_[0, np.cumsum(chunks[a])].astype(int)
        first = int(np.searchsorted(b, lo, side="right") - 1)
        last = int(np.searchsorted(b, hi, side="left") - 1)
        idx_lists.append(list(range(first, last + 1)))
        sl_lists.append([(slice(max(lo, b[i]) - b[i], min(hi, b[i + 1]) - b[i]),
                          slice(max(lo, b[i]) - lo, min(hi, b[i + 1]) - lo))
                         for i in range(first, last + 1)])
    indices, pieces = [], []
    for k in np.ndindex(*(len(v) for v in idx_lists)):
        indices.append(tuple(idx_lists[a][k[a]] for a in range(3)))
        sls = [sl_lists[a][k[a]] for a in range(3)]
        pieces.append((tuple(s[0] for s in sls), tuple(s[1] for s in sls)))
    return indices, tuple(pieces)


# --------------------------------------------------------------------------- dask graph


def _is_zarr_array(obj) -> bool:
    mod = type(obj).__module__
    return mod.startswith("zarr") and hasattr(obj, "shape") and hasattr(obj, "chunks")


def _open_source(source):
    """`(dask array | None, zarr array | None)` for any accepted input."""
    if isinstance(source, str | os.PathLike):
        import zarr

        return None, zarr.open_array(str(source), mode="r")
    if isinstance(source, da.Array):
        return source, None
    if _is_zarr_array(source):
        return None, source
    arr = np.asarray(source)
    return da.from_array(arr, chunks=arr.shape), None


def _make_settings(shape, dtype, ffd, *, order, mode, cval, spacing, origin, output_shape,
                   output_spacing, output_origin, like, output_dtype, backend, device,
                   direction=None, output_direction=None):
    if device is not None and not isinstance(device, str):
        raise TypeError("device must be a device spec string such as '0:0' (a pyopencl "
                        "Device cannot travel to workers)")
    if len(shape) not in (3, 4):
        raise ValueError(f"volume must be (z, y, x) or (z, y, x, c), got shape {shape}")
    in_grid = Grid(shape[:3], 1.0 if spacing is None else spacing,
                   0.0 if origin is None else origin, direction)
    spec = WarpSpec.build(
        ffd, in_grid, order=order, mode=mode, cval=cval, backend=backend,
        out_dtype=output_dtype if output_dtype is not None else dtype,
        channels=None if len(shape) == 3 else int(shape[3]), output_shape=output_shape,
        output_spacing=output_spacing, output_origin=output_origin,
        output_direction=output_direction, like=like)
    return Settings(spec=spec, in_dtype=np.dtype(dtype).str, backend=backend, device=device)


def _normalize_chunks(chunks, shape, dtype):
    from dask.array.core import normalize_chunks

    if isinstance(chunks, int | str):
        chunks = (chunks,) * 3
    return normalize_chunks(chunks, shape=tuple(shape), dtype=dtype)


def _prepare(source, ffd, chunks, max_region_bytes, **options):
    x, zsrc = _open_source(source)
    arr = x if x is not None else zsrc
    if zsrc is not None and "spacing" in dict(zsrc.attrs):
        geom = read_geometry(zsrc.attrs)
        for key in ("spacing", "origin", "direction"):
            if options.get(key) is None:
                options[key] = geom[key]
    settings = _make_settings(arr.shape, arr.dtype, ffd, **options)
    out_chunks = _normalize_chunks(chunks, settings.out_grid.shape,
                                   np.dtype(settings.out_dtype))
    plans = plan_blocks(settings, out_chunks, max_region_bytes if zsrc is not None else None)
    return x, zsrc, settings, out_chunks, plans


def block_plans(source, ffd, *, chunks=128, max_region_bytes: int | None = DEFAULT_REGION_BYTES,
                **options) -> list[BlockPlan]:
    """The blocks `warp_dask(source, ffd, chunks=chunks, **options)` computes, with the
    input box each reads (to inspect a run's memory before starting it)."""
    return _prepare(source, ffd, chunks, max_region_bytes, **_with_defaults(options))[4]


def _with_defaults(options: dict) -> dict:
    defaults = dict(order=1, mode="constant", cval=0.0, spacing=None, origin=None,
                    direction=None, output_shape=None, output_spacing=None,
                    output_origin=None, output_direction=None, like=None,
                    output_dtype=None, backend="opencl", device=None)
    unknown = set(options) - set(defaults)
    if unknown:
        raise TypeError(f"unknown option(s): {', '.join(sorted(unknown))}")
    return {**defaults, **options}


def warp_dask(source, ffd, *, chunks=128, order: int = 1, mode: str = "constant",
              cval: float = 0.0, spacing=None, origin=None, direction=None, output_shape=None,
              output_spacing=None, output_origin=None, output_direction=None, like=None,
              output_dtype=None, backend: str = "opencl", device: str | None = None,
              max_region_bytes: int | None = DEFAULT_REGION_BYTES) -> da.Array:
    """Lazy `warp()` of a dask array, Zarr array or Zarr path, block by block.

    `chunks` (dask syntax: an int, a `(z, y, x)` tuple with -1 for whole axes, or
    explicit sizes) sets the output blocks; each block task reads only its input box
    (from the Zarr array directly, or from the dask chunks it overlaps). A Zarr input's
    `spacing`/`origin` attributes are the defaults. Other arguments are those of
    `warp()`. Blocks read from Zarr whose region would cost more than
    `max_region_bytes` are computed in z slabs (bitwise the same). See the module
    docstring for exactness.
    """
    x, zsrc, settings, out_chunks, plans = _prepare(
        source, ffd, chunks, max_region_bytes, order=order, mode=mode, cval=cval,
        spacing=spacing, origin=origin, direction=direction, output_shape=output_shape,
        output_spacing=output_spacing, output_origin=output_origin,
        output_direction=output_direction, like=like, output_dtype=output_dtype,
        backend=backend, device=device)
    from dask.base import tokenize
    from dask.highlevelgraph import HighLevelGraph

    if x is not None and x.ndim == 4 and len(x.chunks[3]) > 1:
        x = x.rechunk({3: -1})
    src_token = x.name if x is not None else (str(zsrc.store), getattr(zsrc, "path", ""),
                                             zsrc.shape, str(zsrc.dtype))
    wmap = settings.wmap
    name = "birffd-warp-" + tokenize(
        src_token, wmap.blocks, wmap.index_map, wmap.scale, wmap.det_scale,
        repr(settings.in_grid), repr(settings.out_grid), settings.order, settings.mode,
        settings.cval, settings.in_dtype, settings.out_dtype, settings.channels,
        settings.backend, settings.device, out_chunks)
    tail = (0,) if settings.channels > 1 else ()
    dsk = {}
    for plan in plans:
        key = (name, *plan.index, *tail)
        if plan.lo is None:
            dsk[key] = (warp_block, None, settings, plan)
        elif zsrc is not None:
            dsk[key] = (_block_from_zarr, settings, plan, zsrc)
        else:
            indices, pieces = _pieces(plan, x.chunks[:3])
            plan = BlockPlan(plan.index, plan.start, plan.shape, plan.lo, plan.hi,
                             plan.read_lo, plan.read_hi, pieces)
            keys = [(x.name, *i, *((0,) if x.ndim == 4 else ())) for i in indices]
            dsk[key] = (_block_from_chunks, settings, plan, keys)
    deps = [x] if x is not None else []
    graph = HighLevelGraph.from_collections(name, dsk, dependencies=deps)
    out_all = out_chunks + (((settings.channels,),) if settings.channels > 1 else ())
    return da.Array(graph, name, chunks=out_all, dtype=np.dtype(settings.out_dtype))


# --------------------------------------------------------------------------- Zarr in/out


def read_geometry(attrs) -> dict:
    """`spacing`, `origin` `(x, y, z)` and `direction` (3x3, columns = index axes) from
    Zarr attributes (defaults 1, 0, identity)."""
    attrs = dict(attrs)
    direction = np.asarray(attrs.get("direction", np.eye(3).tolist()), float).reshape(3, 3)
    return {"spacing": tuple(float(v) for v in attrs.get("spacing", (1.0, 1.0, 1.0))),
            "origin": tuple(float(v) for v in attrs.get("origin", (0.0, 0.0, 0.0))),
            "direction": direction}


def geometry_attrs(spacing, origin, direction=None) -> dict:
    """Zarr attributes for a volume's geometry (the inverse of `read_geometry`)."""
    direction = np.eye(3) if direction is None else np.asarray(direction, float)
    return {"spacing": [float(v) for v in spacing], "origin": [float(v) for v in origin],
            "direction": direction.tolist()}


def _done_dir(output_path) -> Path:
    return Path(output_path) / DONE_DIR


def _marker(index) -> str:
    return ".".join(str(int(i)) for i in index)


def done_blocks(output_path) -> set[tuple[int, int, int]]:
    """Indices of the blocks recorded as written in a `warp_zarr` output."""
    d = _done_dir(output_path)
    if not d.is_dir():
        return set()
    return {tuple(int(v) for v in p.name.split(".")) for p in d.iterdir()
            if p.name.count(".") == 2 and not p.name.startswith(".")}


_OUTPUTS: dict = {}


def _open_output(path: str):
    arr = _OUTPUTS.get((os.getpid(), path))
    if arr is None:
        import zarr

        arr = zarr.open_array(path, mode="r+")
        _OUTPUTS[(os.getpid(), path)] = arr
    return arr


def _warp_store(settings: Settings, plan: BlockPlan, source, output_path: str) -> dict:
    """Warp one block, write it into the output array, then record it as done."""
    t0 = time.perf_counter()
    timing = {"read": 0.0, "warp": 0.0}
    block = _block_from_zarr(settings, plan, source, timing)
    t1 = time.perf_counter()
    out = _open_output(output_path)
    out[plan.slices] = block
    d = _done_dir(output_path)
    tmp = d / f".{_marker(plan.index)}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps({"start": plan.start, "shape": plan.shape}))
    os.replace(tmp, d / _marker(plan.index))
    return {"index": plan.index, "seconds": time.perf_counter() - t0, "pid": os.getpid(),
            "voxels": int(np.prod(plan.shape)), "write": time.perf_counter() - t1, **timing}


def _run_config(settings: Settings, input_path, chunks) -> dict:
    from ..core.lattice import lattice_document

    return {"version": 1, "lattice": lattice_document(settings.ffd), "order": settings.order,
            "mode": settings.mode, "cval": settings.cval, "input": str(input_path),
            "input_shape": list(settings.in_grid.shape), "chunks": list(chunks),
            "output_dtype": np.dtype(settings.out_dtype).name}


@contextlib.contextmanager
def _client(scheduler, n_workers: int, memory_limit):
    """A `distributed.Client` for `scheduler` (None/"local": a new LocalCluster), or None
    for `"synchronous"`/`"threads"` (dask's local schedulers)."""
    if scheduler in ("synchronous", "threads"):
        yield None
        return
    from distributed import Client, LocalCluster

    if scheduler is None or scheduler == "local":
        with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                          memory_limit=memory_limit, dashboard_address=":0") as cluster, \
                Client(cluster) as client:
            cores = max(1, (os.cpu_count() or 1) // n_workers)
            client.register_plugin(PoclCachePlugin(max_cu=cores))
            yield client
        return
    if isinstance(scheduler, Client):
        scheduler.register_plugin(PoclCachePlugin())
        yield scheduler
        return
    with Client(scheduler) as client:
        client.register_plugin(PoclCachePlugin())
        yield client


def warp_zarr(input_path, output_path, ffd, *, chunks=128, scheduler=None, order: int = 1,
              mode: str = "constant", cval: float = 0.0, output_shape=None,
              output_spacing=None, output_origin=None, output_direction=None, like=None,
              output_dtype=None, backend: str = "opencl", device: str | None = None,
              resume: bool = False,
              overwrite: bool = False, n_workers: int = 2, memory_limit="auto",
              max_region_bytes: int | None = None, progress=None) -> dict:
    """Warp a Zarr array into a new Zarr array, one task per output chunk.

    Geometry (`spacing`, `origin`, `direction`) comes from the input's attributes and
    is written to the output's, with the lattice and options under `"birffd"`. Each
    block is written whole (blocks are the output's Zarr chunks) and then recorded in
    `<output>/.birffd-done/`; `resume=True` skips recorded blocks of an existing
    output made with the same settings. `scheduler`: None or `"local"` starts a
    LocalCluster (`n_workers` processes, one thread each, `memory_limit` per worker),
    an address or a `distributed.Client` uses that cluster, `"synchronous"`/`"threads"`
    use dask's local schedulers. A block whose input region costs more than
    `max_region_bytes` (default: a quarter of an explicit `memory_limit`, else
    `DEFAULT_REGION_BYTES`) is computed in z slabs. `progress(done, total)` is called
    as blocks finish.
    Returns a summary (blocks total/skipped/computed, seconds, Mvoxel/s).
    """
    import zarr

    t_start = time.perf_counter()
    src = zarr.open_array(str(input_path), mode="r")
    geom = read_geometry(src.attrs)
    settings = _make_settings(src.shape, src.dtype, ffd, order=order, mode=mode, cval=cval,
                              spacing=geom["spacing"], origin=geom["origin"],
                              direction=geom["direction"], output_shape=output_shape,
                              output_spacing=output_spacing, output_origin=output_origin,
                              output_direction=output_direction, like=like,
                              output_dtype=output_dtype, backend=backend, device=device)
    config = _run_config(settings, input_path, ())
    out_shape = settings.out_grid.shape + ((settings.channels,) if settings.channels > 1
                                           else ())
    if isinstance(chunks, int):
        chunks = (chunks,) * 3
    chunk_shape = tuple(min(int(c) if c != -1 else n, n)
                        for c, n in zip(chunks, settings.out_grid.shape, strict=True))
    config["chunks"] = list(chunk_shape)
    out_chunks = tuple(tuple(min(c, n - s) for s in range(0, n, c))
                       for c, n in zip(chunk_shape, settings.out_grid.shape, strict=True))
    grid = settings.out_grid
    attrs = {**geometry_attrs(grid.spacing, grid.origin, grid.direction), ATTRS_KEY: config}
    out_dtype = np.dtype(settings.out_dtype)
    output_path = str(output_path)
    exists = Path(output_path).exists()
    done: set = set()
    if exists and resume:
        out = zarr.open_array(output_path, mode="r")
        old = dict(out.attrs).get(ATTRS_KEY)
        if (tuple(out.shape) != out_shape or out.dtype != out_dtype
                or json.loads(json.dumps(config)) != old):
            raise ValueError(f"{output_path}: cannot resume, it was written with other "
                             "settings (shape, dtype, lattice, options or chunks differ)")
        done = done_blocks(output_path)
    elif exists and not overwrite:
        raise FileExistsError(f"{output_path} exists; pass overwrite=True to replace it or "
                              "resume=True to finish an interrupted run")
    if not (exists and resume):
        import shutil

        if exists:
            shutil.rmtree(output_path)
        fill = to_dtype(np.asarray(float(cval)), out_dtype).item()
        zarr.create_array(store=output_path, shape=out_shape,
                          chunks=chunk_shape + out_shape[3:], dtype=out_dtype,
                          fill_value=fill, attributes=attrs)
    _done_dir(output_path).mkdir(exist_ok=True)
    if max_region_bytes is None:
        max_region_bytes = DEFAULT_REGION_BYTES
        if memory_limit not in (None, "auto", 0):
            from dask.utils import parse_bytes

            limit = parse_bytes(memory_limit) if isinstance(memory_limit, str) else memory_limit
            max_region_bytes = int(limit) // 4
    plans = [p for p in plan_blocks(settings, out_chunks, max_region_bytes)
             if p.index not in done]
    total = int(np.prod([len(c) for c in out_chunks]))
    summary = {"blocks": total, "skipped": total - len(plans), "computed": 0,
               "output_shape": out_shape, "chunks": chunk_shape,
               "split_blocks": sum(1 for p in plans if p.parts),
               "max_region_bytes": max([_read_cost(settings, q) for p in plans
                                        for q in (p.parts or (p,))], default=0)}
    results, seconds = _compute_blocks(settings, plans, src, output_path, scheduler,
                                       n_workers, memory_limit, progress,
                                       total - len(plans), total)
    voxels = sum(r["voxels"] for r in results)
    summary.update({k: sum(r[k] for r in results) for k in ("read", "warp", "write")})
    summary.update(computed=len(results), seconds=seconds,
                   total_seconds=time.perf_counter() - t_start,
                   mvoxel_per_s=voxels / seconds / 1e6 if seconds > 0 else 0.0,
                   workers=sorted({r["pid"] for r in results}))
    return summary


def _compute_blocks(settings, plans, src, output_path, scheduler, n_workers, memory_limit,
                    progress, already, total) -> tuple[list[dict], float]:
    """Run the block tasks; returns their reports and the seconds they took (cluster
    start-up excluded)."""
    if not plans:
        return [], 0.0
    with _client(scheduler, n_workers, memory_limit) as client:
        t0 = time.perf_counter()
        if client is None:
            tasks = [dask.delayed(_warp_store, pure=False)(settings, p, src, output_path)
                     for p in plans]
            results = list(dask.compute(*tasks, scheduler=scheduler))
            return results, time.perf_counter() - t0
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        futures = [client.submit(_warp_store, settings, p, src, output_path, pure=False,
                                 key=f"birffd-block-{_marker(p.index)}-{os.getpid()}-"
                                     f"{time.monotonic_ns()}")
                   for p in plans]
        results = []
        try:
            for fut in as_completed(futures):
                results.append(fut.result())
                if progress:
                    progress(already + len(results), total)
        except KilledWorker as exc:
            client.cancel(futures)
            raise RuntimeError(
                f"warp_zarr: workers kept dying while warping ({exc}); "
                f"{already + len(results)} of {total} blocks are written and recorded in "
                f"{_done_dir(output_path)}; rerun with resume=True to finish the rest"
            ) from exc
        except Exception as exc:
            client.cancel(futures)
            raise RuntimeError(
                f"warp_zarr failed after {already + len(results)} of {total} blocks "
                f"({type(exc).__name__}: {exc}); finished blocks are recorded, rerun with "
                "resume=True to finish the rest") from exc
        return results, time.perf_counter() - t0
