"""Out-of-core warps with Dask: every output block from its own input region.

The closed-form inverse makes output blocks independent: the input box a block reads is
known before anything runs (φ sampled on a parameter lattice: `birffd_cl.apps.dask_plan`),
so each block is one task that reads that box, warps it with the OpenCL kernels (or the numpy
reference) and returns or writes its block (`dask_blocks`). No neighbour exchange, no
iteration. Every task is a pure function of its arguments: the output array (path, shape,
chunks, dtype, run token: `dask_store.OutputTarget`), the block's plan and the warp's
settings; a worker reused across runs or by two warps at once keeps nothing between tasks
but its OpenCL runtime (per process, rebuilt never shared after a fork: `engine.opencl`).

Exactness: the kernels evaluate the inverse in the *full* output grid's index frame and
take the block's start `(x0, y0, z0)` in that frame, so orders 0 and 1 are bitwise equal to
`warp()` for every chunking. Order 3 prefilters each block's region locally with
`CUBIC_MARGIN` extra voxels of context: the B-spline filter's pole (≈ -0.268) makes the
cut's effect ≈ 1e-18 relative, so results agree with `warp()` to float32 rounding.

Workers keep their own PoCL kernel cache (`POCL_CACHE_DIR`, one directory per worker, see
`dask_worker.ensure_process_cache_dir`). Running the tasks: `dask_cluster`.
"""

from __future__ import annotations

import inspect
import os
import time

import numpy as np

from ..io.zarr_geometry import geometry_attrs, read_geometry
from .dask_blocks import _block_from_chunks, _block_from_zarr, warp_block
from .dask_cluster import WarpZarrError, _compute_blocks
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
from .dask_store import (
    ATTRS_KEY,
    DONE_DIR,
    OutputTarget,
    ZarrOutputExistsError,
    done_blocks,
    open_input_array,
    prepare_output,
)
from .dask_worker import PoclCachePlugin, ensure_process_cache_dir

__all__ = [
    "ATTRS_KEY",
    "CUBIC_MARGIN",
    "DEFAULT_REGION_BYTES",
    "DONE_DIR",
    "BlockPlan",
    "BlockRegionFinder",
    "OutputTarget",
    "PoclCachePlugin",
    "Settings",
    "WarpZarrError",
    "ZarrOutputExistsError",
    "block_plans",
    "done_blocks",
    "ensure_process_cache_dir",
    "geometry_attrs",
    "open_input_array",
    "plan_blocks",
    "read_geometry",
    "warp_block",
    "warp_dask",
    "warp_zarr",
]

try:
    import dask.array as da
except ImportError as exc:  # pragma: no cover - exercised only without dask
    raise ImportError(
        "birffd_cl.apps.distributed needs dask: pip install 'dask[array]' distributed zarr"
    ) from exc

# --------------------------------------------------------------------------- dask graph


def _is_zarr_array(obj) -> bool:
    mod = type(obj).__module__
    return mod.startswith("zarr") and hasattr(obj, "shape") and hasattr(obj, "chunks")


def _open_source(source):
    """`(dask array | None, zarr array | None, geometry | None)` for any accepted input
    (the geometry of a Zarr path, or of a Zarr array with `spacing` attributes)."""
    if isinstance(source, str | os.PathLike):
        return None, *open_input_array(source)
    if isinstance(source, da.Array):
        return source, None, None
    if _is_zarr_array(source):
        return None, source, (read_geometry(source.attrs) if "spacing" in source.attrs else None)
    arr = np.asarray(source)
    return da.from_array(arr, chunks=arr.shape), None, None


def _normalize_chunks(chunks, shape, dtype):
    from dask.array.core import normalize_chunks

    if isinstance(chunks, int | str):
        chunks = (chunks,) * 3
    return normalize_chunks(chunks, shape=tuple(shape), dtype=dtype)


def _prepare(source, ffd, chunks, max_region_bytes, **options):
    x, zsrc, geom = _open_source(source)
    arr = x if x is not None else zsrc
    if geom is not None:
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
    """`options` with `warp_dask`'s defaults for the `warp()` options not given."""
    unknown = set(options) - set(_OPTIONS)
    if unknown:
        raise TypeError(f"unknown option(s): {', '.join(sorted(unknown))}")
    return {**_OPTIONS, **options}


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
    options = {k: v for k, v in locals().items() if k in _OPTIONS}
    x, zsrc, settings, out_chunks, plans = _prepare(
        source, ffd, chunks, max_region_bytes, **options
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


_OPTIONS = {
    k: p.default
    for k, p in inspect.signature(warp_dask).parameters.items()
    if p.kind is p.KEYWORD_ONLY and k not in ("chunks", "max_region_bytes")
}
"""The `warp()` options of `warp_dask` (and of `warp_zarr`, less the input's geometry)
with their defaults."""


# --------------------------------------------------------------------------- Zarr in/out


def warp_zarr(
    input_path,
    output_path,
    ffd,
    *,
    chunks=128,
    scheduler=None,
    resume: bool = False,
    overwrite: bool = False,
    n_workers: int = 2,
    memory_limit="auto",
    max_region_bytes: int | None = None,
    progress=None,
    level: int = 0,
    pyramid: int = 0,
    ome: bool | None = None,
    compressors="auto",
    **options,
) -> dict:
    """Warp a Zarr array into a new Zarr array, one task per output chunk.

    The input is the project's Zarr array or an OME-NGFF image (level `level`); the output
    is an OME-NGFF 0.4 image (with `pyramid` coarser levels) when `ome` is True or, by
    default, when the input is OME-Zarr, the name ends in ``.ome.zarr`` or a pyramid is
    asked, else the project's array (`birffd_cl.io.zarr_store`). A lattice in another
    length unit than the input's is converted (`core.lattice_units`).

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
    as blocks finish. `options` are `warp()`'s (`order`, `mode`, `cval`, `output_shape`,
    `output_spacing`, `output_origin`, `output_direction`, `like`, `output_dtype`,
    `backend`, `device`); the input's geometry comes from its attributes.
    `compressors`: the output's Zarr codecs (zarr's `create_array(compressors=...)`:
    "auto" is zarr's default, None none, or e.g.
    `zarr.codecs.BloscCodec(cname="lz4", shuffle="shuffle")`).
    Returns a summary (blocks total/skipped/computed, seconds, Mvoxel/s).
    """
    from ..core.lattice_units import in_unit
    from ..io import zarr_store

    t_start = time.perf_counter()
    src, geom = open_input_array(input_path, level)
    ffd = in_unit(ffd, geom["unit"])
    ome = zarr_store.wants_ome(input_path, output_path, pyramid, ome)
    options = _with_defaults(options)
    placed = {k: geom[k] for k in ("spacing", "origin", "direction")}
    given = [k for k in placed if options[k] is not None]
    if given:
        raise TypeError(f"warp_zarr takes {', '.join(given)} from the input's attributes")
    settings = _make_settings(src.shape, src.dtype, ffd, **{**options, **placed})
    if isinstance(chunks, int):
        chunks = (chunks,) * 3
    chunk_shape = tuple(
        min(int(c) if c != -1 else n, n)
        for c, n in zip(chunks, settings.out_grid.shape, strict=True)
    )
    out_chunks = tuple(
        tuple(min(c, n - s) for s in range(0, n, c))
        for c, n in zip(chunk_shape, settings.out_grid.shape, strict=True)
    )
    target, done = prepare_output(
        settings,
        input_path,
        output_path,
        chunk_shape,
        resume=resume,
        overwrite=overwrite,
        compressors=compressors,
        ome=ome,
        unit=geom["unit"],
    )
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
        "output_shape": target.shape,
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
        target,
        scheduler,
        n_workers,
        memory_limit,
        progress,
        total - len(plans),
        total,
    )
    zarr_store.finish_output(
        output_path, ome=ome, grid=settings.out_grid, unit=geom["unit"], pyramid=pyramid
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
