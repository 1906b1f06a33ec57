"""Out-of-core warps with Dask: every output block from its own input region.

The closed-form inverse makes output blocks independent: the input box a block reads is
known before anything runs (φ sampled on a parameter lattice: `birffd_cl.apps.dask_plan`),
so each block is one task that reads that box, warps it with the OpenCL kernels (or the numpy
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
from pathlib import Path

import numpy as np

from ..core.errors import HintedError
from ..engine.launch import CUBIC_PAD
from ..engine.runners import make_runner, to_dtype
from ..engine.warp import WarpStats
from ..io.zarr_geometry import geometry_attrs, read_geometry
from .dask_plan import (
    CUBIC_MARGIN,
    DEFAULT_REGION_BYTES,
    BlockPlan,
    BlockRegionFinder,
    Settings,
    _make_settings,
    _pieces,
    _read_cost,
    plan_blocks,
)

__all__ = [
    "CUBIC_MARGIN",
    "DEFAULT_REGION_BYTES",
    "DONE_DIR",
    "BlockPlan",
    "BlockRegionFinder",
    "PoclCachePlugin",
    "Settings",
    "WarpZarrError",
    "ZarrOutputExistsError",
    "block_plans",
    "done_blocks",
    "ensure_process_cache_dir",
    "geometry_attrs",
    "plan_blocks",
    "read_geometry",
    "warp_block",
    "warp_dask",
    "warp_zarr",
]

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

DONE_DIR = ".birffd-done"
"""Folder, inside the output Zarr array, of one marker file per finished block."""
ATTRS_KEY = "birffd"
CACHE_BASE_ENV = "BIRFFD_POCL_CACHE_BASE"


class ZarrOutputExistsError(HintedError, FileExistsError):
    """`warp_zarr`'s output exists and neither `overwrite` nor `resume` was given."""

    hint = "pass overwrite=True to replace it or resume=True to finish an interrupted run"
    cli_hint = "pass --force to replace it or --resume to finish an interrupted run"


class WarpZarrError(HintedError, RuntimeError):
    """`warp_zarr` stopped part way; the blocks written so far are recorded for a resume."""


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

    base = (
        base
        or os.environ.get(CACHE_BASE_ENV)
        or os.environ.get("POCL_CACHE_DIR")
        or str(default_cache_dir())
    )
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


# --------------------------------------------------------------------------- one block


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
    out_chunks = _normalize_chunks(chunks, settings.out_grid.shape, np.dtype(settings.out_dtype))
    plans = plan_blocks(settings, out_chunks, max_region_bytes if zsrc is not None else None)
    return x, zsrc, settings, out_chunks, plans


def block_plans(
    source, ffd, *, chunks=128, max_region_bytes: int | None = DEFAULT_REGION_BYTES, **options
) -> list[BlockPlan]:
    """The blocks `warp_dask(source, ffd, chunks=chunks, **options)` computes, with the
    input box each reads (to inspect a run's memory before starting it)."""
    return _prepare(source, ffd, chunks, max_region_bytes, **_with_defaults(options))[4]


def _with_defaults(options: dict) -> dict:
    defaults = dict(
        order=1,
        mode="constant",
        cval=0.0,
        spacing=None,
        origin=None,
        direction=None,
        output_shape=None,
        output_spacing=None,
        output_origin=None,
        output_direction=None,
        like=None,
        output_dtype=None,
        backend="opencl",
        device=None,
    )
    unknown = set(options) - set(defaults)
    if unknown:
        raise TypeError(f"unknown option(s): {', '.join(sorted(unknown))}")
    return {**defaults, **options}


def warp_dask(
    source,
    ffd,
    *,
    chunks=128,
    order: int = 1,
    mode: str = "constant",
    cval: float = 0.0,
    spacing=None,
    origin=None,
    direction=None,
    output_shape=None,
    output_spacing=None,
    output_origin=None,
    output_direction=None,
    like=None,
    output_dtype=None,
    backend: str = "opencl",
    device: str | None = None,
    max_region_bytes: int | None = DEFAULT_REGION_BYTES,
) -> da.Array:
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
        source,
        ffd,
        chunks,
        max_region_bytes,
        order=order,
        mode=mode,
        cval=cval,
        spacing=spacing,
        origin=origin,
        direction=direction,
        output_shape=output_shape,
        output_spacing=output_spacing,
        output_origin=output_origin,
        output_direction=output_direction,
        like=like,
        output_dtype=output_dtype,
        backend=backend,
        device=device,
    )
    from dask.base import tokenize
    from dask.highlevelgraph import HighLevelGraph

    if x is not None and x.ndim == 4 and len(x.chunks[3]) > 1:
        x = x.rechunk({3: -1})
    src_token = (
        x.name
        if x is not None
        else (str(zsrc.store), getattr(zsrc, "path", ""), zsrc.shape, str(zsrc.dtype))
    )
    wmap = settings.wmap
    name = "birffd-warp-" + tokenize(
        src_token,
        [(st.blocks, st.rest_blocks) for st in wmap.stage_list],
        wmap.index_map,
        wmap.scale,
        wmap.det_scale,
        repr(settings.in_grid),
        repr(settings.out_grid),
        settings.order,
        settings.mode,
        settings.cval,
        settings.in_dtype,
        settings.out_dtype,
        settings.channels,
        settings.backend,
        settings.device,
        out_chunks,
    )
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
            plan = BlockPlan(
                plan.index,
                plan.start,
                plan.shape,
                plan.lo,
                plan.hi,
                plan.read_lo,
                plan.read_hi,
                pieces,
            )
            keys = [(x.name, *i, *((0,) if x.ndim == 4 else ())) for i in indices]
            dsk[key] = (_block_from_chunks, settings, plan, keys)
    deps = [x] if x is not None else []
    graph = HighLevelGraph.from_collections(name, dsk, dependencies=deps)
    out_all = out_chunks + (((settings.channels,),) if settings.channels > 1 else ())
    return da.Array(graph, name, chunks=out_all, dtype=np.dtype(settings.out_dtype))


# --------------------------------------------------------------------------- Zarr in/out


def _done_dir(output_path) -> Path:
    return Path(output_path) / DONE_DIR


def _marker(index) -> str:
    return ".".join(str(int(i)) for i in index)


def done_blocks(output_path) -> set[tuple[int, int, int]]:
    """Indices of the blocks recorded as written in a `warp_zarr` output."""
    d = _done_dir(output_path)
    if not d.is_dir():
        return set()
    return {
        tuple(int(v) for v in p.name.split("."))
        for p in d.iterdir()
        if p.name.count(".") == 2 and not p.name.startswith(".")
    }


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
    return {
        "index": plan.index,
        "seconds": time.perf_counter() - t0,
        "pid": os.getpid(),
        "voxels": int(np.prod(plan.shape)),
        "write": time.perf_counter() - t1,
        **timing,
    }


def _run_config(settings: Settings, input_path, chunks) -> dict:
    from ..core.lattice import lattice_document

    return {
        "version": 1,
        "lattice": lattice_document(settings.ffd),
        "order": settings.order,
        "mode": settings.mode,
        "cval": settings.cval,
        "input": str(input_path),
        "input_shape": list(settings.in_grid.shape),
        "chunks": list(chunks),
        "output_dtype": np.dtype(settings.out_dtype).name,
    }


@contextlib.contextmanager
def _client(scheduler, n_workers: int, memory_limit):
    """A `distributed.Client` for `scheduler` (None/"local": a new LocalCluster), or None
    for `"synchronous"`/`"threads"` (dask's local schedulers)."""
    if scheduler in ("synchronous", "threads"):
        yield None
        return
    from distributed import Client, LocalCluster

    if scheduler is None or scheduler == "local":
        with (
            LocalCluster(
                n_workers=n_workers,
                threads_per_worker=1,
                processes=True,
                memory_limit=memory_limit,
                dashboard_address=":0",
            ) as cluster,
            Client(cluster) as client,
        ):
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


def warp_zarr(
    input_path,
    output_path,
    ffd,
    *,
    chunks=128,
    scheduler=None,
    order: int = 1,
    mode: str = "constant",
    cval: float = 0.0,
    output_shape=None,
    output_spacing=None,
    output_origin=None,
    output_direction=None,
    like=None,
    output_dtype=None,
    backend: str = "opencl",
    device: str | None = None,
    resume: bool = False,
    overwrite: bool = False,
    n_workers: int = 2,
    memory_limit="auto",
    max_region_bytes: int | None = None,
    progress=None,
) -> dict:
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
    settings = _make_settings(
        src.shape,
        src.dtype,
        ffd,
        order=order,
        mode=mode,
        cval=cval,
        spacing=geom["spacing"],
        origin=geom["origin"],
        direction=geom["direction"],
        output_shape=output_shape,
        output_spacing=output_spacing,
        output_origin=output_origin,
        output_direction=output_direction,
        like=like,
        output_dtype=output_dtype,
        backend=backend,
        device=device,
    )
    config = _run_config(settings, input_path, ())
    out_shape = settings.out_grid.shape + ((settings.channels,) if settings.channels > 1 else ())
    if isinstance(chunks, int):
        chunks = (chunks,) * 3
    chunk_shape = tuple(
        min(int(c) if c != -1 else n, n)
        for c, n in zip(chunks, settings.out_grid.shape, strict=True)
    )
    config["chunks"] = list(chunk_shape)
    out_chunks = tuple(
        tuple(min(c, n - s) for s in range(0, n, c))
        for c, n in zip(chunk_shape, settings.out_grid.shape, strict=True)
    )
    grid = settings.out_grid
    attrs = {**geometry_attrs(grid.spacing, grid.origin, grid.direction), ATTRS_KEY: config}
    out_dtype = np.dtype(settings.out_dtype)
    output_path = str(output_path)
    exists = Path(output_path).exists()
    done: set = set()
    if exists and resume:
        out = zarr.open_array(output_path, mode="r")
        old = dict(out.attrs).get(ATTRS_KEY)
        if (
            tuple(out.shape) != out_shape
            or out.dtype != out_dtype
            or json.loads(json.dumps(config)) != old
        ):
            raise ValueError(
                f"{output_path}: cannot resume, it was written with other "
                "settings (shape, dtype, lattice, options or chunks differ)"
            )
        done = done_blocks(output_path)
    elif exists and not overwrite:
        raise ZarrOutputExistsError(f"{output_path} exists")
    if not (exists and resume):
        import shutil

        if exists:
            shutil.rmtree(output_path)
        fill = to_dtype(np.asarray(float(cval)), out_dtype).item()
        zarr.create_array(
            store=output_path,
            shape=out_shape,
            chunks=chunk_shape + out_shape[3:],
            dtype=out_dtype,
            fill_value=fill,
            attributes=attrs,
        )
    _done_dir(output_path).mkdir(exist_ok=True)
    if max_region_bytes is None:
        max_region_bytes = DEFAULT_REGION_BYTES
        if memory_limit not in (None, "auto", 0):
            from dask.utils import parse_bytes

            limit = parse_bytes(memory_limit) if isinstance(memory_limit, str) else memory_limit
            max_region_bytes = int(limit) // 4
    plans = [p for p in plan_blocks(settings, out_chunks, max_region_bytes) if p.index not in done]
    total = int(np.prod([len(c) for c in out_chunks]))
    summary = {
        "blocks": total,
        "skipped": total - len(plans),
        "computed": 0,
        "output_shape": out_shape,
        "chunks": chunk_shape,
        "split_blocks": sum(1 for p in plans if p.parts),
        "max_region_bytes": max(
            [_read_cost(settings, q) for p in plans for q in (p.parts or (p,))], default=0
        ),
    }
    results, seconds = _compute_blocks(
        settings,
        plans,
        src,
        output_path,
        scheduler,
        n_workers,
        memory_limit,
        progress,
        total - len(plans),
        total,
    )
    voxels = sum(r["voxels"] for r in results)
    summary.update({k: sum(r[k] for r in results) for k in ("read", "warp", "write")})
    summary.update(
        computed=len(results),
        seconds=seconds,
        total_seconds=time.perf_counter() - t_start,
        mvoxel_per_s=voxels / seconds / 1e6 if seconds > 0 else 0.0,
        workers=sorted({r["pid"] for r in results}),
    )
    return summary


def _compute_blocks(
    settings, plans, src, output_path, scheduler, n_workers, memory_limit, progress, already, total
) -> tuple[list[dict], float]:
    """Run the block tasks; returns their reports and the seconds they took (cluster
    start-up excluded)."""
    if not plans:
        return [], 0.0
    with _client(scheduler, n_workers, memory_limit) as client:
        t0 = time.perf_counter()
        if client is None:
            tasks = [
                dask.delayed(_warp_store, pure=False)(settings, p, src, output_path) for p in plans
            ]
            results = list(dask.compute(*tasks, scheduler=scheduler))
            return results, time.perf_counter() - t0
        from distributed import as_completed
        from distributed.scheduler import KilledWorker

        futures = [
            client.submit(
                _warp_store,
                settings,
                p,
                src,
                output_path,
                pure=False,
                key=f"birffd-block-{_marker(p.index)}-{os.getpid()}-{time.monotonic_ns()}",
            )
            for p in plans
        ]
        results = []
        try:
            for fut in as_completed(futures):
                results.append(fut.result())
                if progress:
                    progress(already + len(results), total)
        except KilledWorker as exc:
            client.cancel(futures)
            raise WarpZarrError(
                f"warp_zarr: workers kept dying while warping ({exc}); "
                f"{already + len(results)} of {total} blocks are written and recorded in "
                f"{_done_dir(output_path)}",
                hint="rerun with resume=True to finish the rest",
                cli_hint="rerun with --resume to finish the rest",
            ) from exc
        except Exception as exc:
            client.cancel(futures)
            raise WarpZarrError(
                f"warp_zarr failed after {already + len(results)} of {total} blocks "
                f"({type(exc).__name__}: {exc})",
                hint="finished blocks are recorded, rerun with resume=True to finish the rest",
                cli_hint="finished blocks are recorded, rerun with --resume to finish the rest",
            ) from exc
        return results, time.perf_counter() - t0
