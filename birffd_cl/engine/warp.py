"""Warp volumes through a deformation of world space: grids, slabs, input regions, backends.

Per output voxel centre `X` (world, from the output grid's affine): `p = D⁻¹`'s parameters
in closed form, stage by stage for a chain (`warpmap`); inside the cube the input is
sampled at the continuous index of the world point `B(p)` (its own inverse affine:
spacing, origin, direction), outside it is `cval` (`mode="constant"`) or the cube is
clamped (`mode="nearest"`).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Unpack

import numpy as np
from numpy.typing import ArrayLike, DTypeLike

from ..core.grid import Grid
from ..core.hints import Deformation, DeviceLike, Shape
from ..core.lattice_units import in_unit
from ..io.volume import Volume
from . import launch, layout, memory, pool, reference, warpmap
from .launch import CUBIC_PAD, CUBIC_REACH
from .runners import check_finite, make_runner, to_dtype
from .spec import (
    BACKENDS,
    MODES,
    ORDERS,
    GridKeywords,
    WarpSpec,
    check_options,
    grid_keywords,
    resolve,
    split_grid_keywords,
)

__all__ = [
    "BACKENDS",
    "MODES",
    "ORDERS",
    "PARAM_ERROR_BOUND",
    "WarpSpec",
    "WarpStats",
    "check_options",
    "jacobian_map",
    "jacobian_volume",
    "resolve",
    "to_dtype",
    "warp",
    "warp_volume",
]

PARAM_ERROR_BOUND = 2e-6
"""Guaranteed error of the float32 kernels' parameters inside the deformed region (about
17 float32 ulps of 1; measured worst case about 7e-7): the continuous input index is
within `PARAM_ERROR_BOUND * n` voxels of the exact one along an axis of n voxels."""
CUBIC_GAIN = 27.0
"""Largest ratio of a cubic B-spline coefficient to the largest input magnitude: the
prefilter's gain on an alternating line, 3 per axis (its impulse response's l1 norm), so
float32 input below float32-max / 27 cannot overflow."""
REGION_SAMPLES = 33


def default_memory_limit() -> int:
    """Half of the memory available now (MemAvailable), or 4 GiB if unknown."""
    avail = memory.available_memory()
    return avail // 2 if avail else 4 << 30


@dataclass
class Slab:
    """Output planes `z0:z1` and the input index box `lo:hi` (x, y, z) they read."""

    z0: int
    z1: int
    lo: tuple[int, int, int]
    hi: tuple[int, int, int]

    @property
    def empty(self) -> bool:
        return any(h <= lo for lo, h in zip(self.lo, self.hi, strict=True))


@dataclass
class WarpStats:
    """What a warp did: slab count, kernel seconds, bytes of input copied."""

    slabs: int = 0
    kernel_seconds: float = 0.0
    total_seconds: float = 0.0
    copied_input_bytes: int = 0
    peak_working_bytes: int = 0
    """Most bytes a slab's OpenCL run held at once besides the output and the input block:
    the output's staging plus the bricked input copy."""
    grid: Grid | None = None
    """The output grid of the last warp."""
    details: dict = field(default_factory=dict)
    """`output_grid`, `input_grid`; OpenCL: `input_layout` ("c" or "bricks") and
    `brick_seconds`; order 3: `prefilter_seconds` (wall time of the coefficients, a lookup
    when `engine.coeff_cache` has them). Seconds add up over warps given the same stats."""

    def record_grids(self, spec: WarpSpec) -> None:
        """Keep the spec's output grid (`grid`) and both grids in `details`."""
        self.grid = spec.out_grid
        self.details.update(output_grid=spec.out_grid, input_grid=spec.in_grid)


class RegionFinder:
    """Input index box read by a set of output planes, from samples of the deformation.

    The last map's parameter cube is sampled on a `REGION_SAMPLES³` lattice and carried
    forward through the chain (`WarpMap.region_forward`) to output indices; a sample
    belongs to a slab when its image lies within the slab widened by the largest image of
    a lattice cell (plus one voxel), and the box is the input indices of the samples'
    parameter range widened by one lattice step and the interpolation stencil.
    """

    def __init__(self, wmap: warpmap.WarpMap, stencil: int):
        m = REGION_SAMPLES
        g = np.linspace(0.0, 1.0, m)
        params = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1)
        world = wmap.region_forward(params.reshape(-1, 3))
        zi = wmap.output_index(world)[:, 2].reshape(m, m, m)
        with np.errstate(invalid="ignore"):
            diffs = [np.abs(np.diff(zi, axis=a)) for a in range(3)]
        reach = sum(float(np.nanmax(d)) if np.isfinite(d).any() else 0.0 for d in diffs)
        self.wmap = wmap
        self.params = params.reshape(-1, 3)
        self.zi = zi.reshape(-1)
        self.reach = reach + 1.0
        self.step = 1.0 / (m - 1)
        self.n = wmap.in_grid.size_xyz.astype(int)
        self.stencil = stencil

    def slab(self, z0: int, z1: int) -> Slab:
        with np.errstate(invalid="ignore"):
            sel = (self.zi >= z0 - self.reach) & (self.zi <= z1 - 1 + self.reach)
        if not sel.any():
            return Slab(z0, z1, (0, 0, 0), (0, 0, 0))
        p = self.params[sel]
        lo, hi = self.wmap.voxel_box(
            p.min(axis=0) - self.step, p.max(axis=0) + self.step, self.stencil
        )
        return Slab(z0, z1, lo, hi)


def _full_slab(z0, z1, n) -> Slab:
    return Slab(z0, z1, (0, 0, 0), tuple(int(v) for v in n))


def _as_data_and_grid(volume, spacing, origin, direction=None):
    if isinstance(volume, Volume):
        data = volume.data
        spacing = volume.spacing if spacing is None else spacing
        origin = volume.origin if origin is None else origin
        direction = volume.direction if direction is None else direction
    else:
        data = volume
    if not isinstance(data, np.ndarray):
        data = np.asarray(data)
    if data.ndim not in (3, 4):
        raise ValueError(f"volume must be (z, y, x) or (z, y, x, c), got shape {data.shape}")
    if data.size == 0:
        raise ValueError(f"volume is empty (shape {data.shape})")
    grid = Grid(
        data.shape[:3],
        1.0 if spacing is None else spacing,
        0.0 if origin is None else origin,
        direction,
    )
    return data, grid


def _input_and_spec(
    name: str, volume, ffd, grid: dict, *, sampled: bool, output_dtype=None, **options
) -> tuple[np.ndarray, WarpSpec]:
    """The input array and the `WarpSpec` of `name()` (`warp` or `jacobian_map`) from its
    `**grid` keywords and spec `options`; `sampled`: the output's dtype and channels follow
    the input's."""
    placement, output = split_grid_keywords(name, grid)
    data, in_grid = _as_data_and_grid(volume, **placement)
    ffd = in_unit(ffd, getattr(volume, "unit", None))
    if sampled:
        options["out_dtype"] = output_dtype if output_dtype is not None else data.dtype
        options["channels"] = None if data.ndim == 3 else data.shape[3]
    return data, WarpSpec.build(ffd, in_grid, **options, **output)


def _check_memory(
    out_shape, out_dtype, data, order, *, allocate_out: bool, cubic_bytes: int = 24
) -> None:
    """Fail fast, before allocating, when the output (and cubic coefficients, `cubic_bytes`
    per padded voxel and channel) cannot fit."""
    need, parts = 0, []
    if allocate_out:
        need += math.prod(out_shape) * out_dtype.itemsize
        parts.append(f"the output array {tuple(out_shape)} {out_dtype}")
    if order == 3:
        padded = math.prod(n + 2 * CUBIC_PAD for n in data.shape[:3])
        channels = 1 if data.ndim == 3 else data.shape[3]
        need += padded * channels * cubic_bytes
        parts.append("the cubic B-spline coefficients")
    if need:
        memory.check_allocation(
            need,
            " and ".join(parts),
            hint="use a smaller output grid (output_shape / output_spacing) "
            "or pass out= (e.g. a numpy.memmap)",
            cli_hint="use a smaller output grid (--output-shape / --output-spacing)",
        )


def _progress_callback(progress, total: int) -> Callable[[int], None] | None:
    if progress is None or progress is False:
        return None
    if progress is True:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, unit="slab", leave=False)

        def update(done):
            bar.update(done - bar.n)
            if done == total:
                bar.close()

        return update
    return lambda done: progress(done, total)


def plan_slabs(
    spec: WarpSpec,
    data: np.ndarray,
    *,
    memory_limit: int | None,
    slab_depth: int | None,
    needs_copy: bool,
    backend: str,
    bricks: bool = False,
) -> list[Slab]:
    """Split the output into z slabs so the per-slab working set fits `memory_limit`.

    The working set counts what a slab allocates besides the caller's arrays: input
    copies (memory-mapped, strided or converted inputs, cubic coefficients), staging,
    and the numpy backend's temporaries, and with `bricks` the bricked copy of the input
    block (`layout.bricked_size`, its planes whole). One pass reads the whole input; slabs
    read only the input region they need (`RegionFinder`, for `mode="constant"`).
    """
    in_grid, out_grid, order = spec.in_grid, spec.out_grid, spec.order
    nz = out_grid.shape[0]
    plane_out = out_grid.shape[1] * out_grid.shape[2] * spec.channels * spec.out_dtype.itemsize
    in_voxel = spec.channels * (4 if order == 3 else data.dtype.itemsize)
    finder = None

    def slabs_for(depth):
        nonlocal finder
        if depth >= nz:
            return [_full_slab(0, nz, in_grid.size_xyz)]
        # identity outside a lattice: voxels off its cube read the input at their own point
        if finder is None and spec.mode == "constant" and not spec.map.identity_outside:
            finder = RegionFinder(spec.map, spec.stencil)
        out = []
        for z0 in range(0, nz, depth):
            z1 = min(nz, z0 + depth)
            out.append(finder.slab(z0, z1) if finder else _full_slab(z0, z1, in_grid.size_xyz))
        return out

    def working_set(slabs):
        worst = 0
        for s in slabs:
            region = int(np.prod([h - lo for lo, h in zip(s.lo, s.hi, strict=True)]))
            temp = region * in_voxel if (needs_copy or order == 3) else 0
            if bricks:
                nx_in, ny_in = in_grid.size_xyz[:2]
                temp += layout.bricked_size((s.hi[2] - s.lo[2], ny_in, nx_in)) * in_voxel
            planes = s.z1 - s.z0
            if backend == "numpy":
                temp += min(reference.NUMPY_CHUNK_POINTS, planes * plane_out) * 400
            worst = max(worst, temp + planes * plane_out)
        return worst

    if slab_depth is not None:
        if int(slab_depth) < 1:
            raise ValueError(f"slab_depth must be >= 1, got {slab_depth}")
        return slabs_for(int(slab_depth))
    limit = default_memory_limit() if memory_limit is None else int(memory_limit)
    depth = nz
    slabs = slabs_for(depth)
    while depth > 1 and working_set(slabs) > limit:
        depth = -(-depth // 2)
        slabs = slabs_for(depth)
    if working_set(slabs) > limit:
        raise memory.OutOfMemoryError(
            f"even one output plane needs {working_set(slabs) / 2**20:.0f} MiB, over the "
            f"memory limit of {limit / 2**20:.0f} MiB",
            hint="raise memory_limit or reduce the grid",
            cli_hint="raise --memory-limit or reduce the grid",
        )
    return slabs


def _input_block(data, slab: Slab, needs_copy: bool, dtype) -> tuple[np.ndarray, tuple]:
    """C-contiguous input block for a slab and its offset `(x, y, z)`."""
    (x0, y0, z0), (x1, y1, z1) = slab.lo, slab.hi
    full_xy = (x0, y0) == (0, 0) and (x1, y1) == data.shape[2:0:-1]
    if not needs_copy and full_xy:
        return data[z0:z1], (0, 0, z0)
    if not needs_copy and (x1 - x0) * (y1 - y0) > 0.75 * data.shape[1] * data.shape[2]:
        return data[z0:z1], (0, 0, z0)
    block = np.ascontiguousarray(data[z0:z1, y0:y1, x0:x1], dtype=dtype)
    return block, (x0, y0, z0)


@grid_keywords
def warp(
    volume: ArrayLike | Volume,
    ffd: Deformation,
    *,
    order: int = 1,
    mode: str = "constant",
    cval: float = 0.0,
    backend: str = "opencl",
    out: np.ndarray | None = None,
    output_dtype: DTypeLike | None = None,
    mass_preserving: bool = False,
    memory_limit: int | None = None,
    slab_depth: int | None = None,
    progress: bool | Callable[[int, int], object] | None = None,
    device: DeviceLike | None = None,
    variant: str = "row",
    stats: WarpStats | None = None,
    input_layout: str = "auto",
    **grid: Unpack[GridKeywords],
) -> np.ndarray:
    """Warp `volume` `(z, y, x[, c])` through the deformation `ffd` (a `BirationalFFD` or
    a chain from `compose`), a map of world space; returns the output array.

    `spacing`/`origin`/`direction` place the input in world space (default 1, 0 and the
    identity, or those of a `Volume`). The map's rest box (its own, `rest_box=`, or the
    input's axis-aligned world bounding box) carries the parameter cube. The output grid
    is `like=` a `Grid`/`Volume` whole (shape, spacing, origin, direction), or is built
    from `output_shape`/`output_spacing`/`output_origin`/`output_direction` (default:
    the input's direction, covering the deformed region at the input spacing; see
    `grid.output_grid`); `stats.grid` is the grid used. `order` 0, 1 or 3 (cubic B-spline,
    prefiltered like scipy's `mode="nearest"`). Integer outputs are rounded and
    saturated. `mass_preserving` multiplies by the inverse Jacobian determinant
    (density volumes keep their integral). Output is computed in z slabs whose
    working set fits `memory_limit` bytes (default half the available RAM); an output
    that cannot fit in the available memory is refused with `MemoryError` before it is
    allocated (pass `out=`, e.g. a `numpy.memmap`, to go beyond). Non-finite input
    voxels reach only the output voxels whose order 0/1 stencil reads them; order 3
    refuses non-finite input (docs/reliability.md). `input_layout` ("auto", "c",
    "bricks", checked first): how the OpenCL backend stores the input for orders 0 and 1
    (`layout.py`; "auto" bricks it for maps whose rows cross input rows); results are
    bitwise the same. Order 3 and the numpy backend (float64, no device copy) accept any
    of the three and read C order; `stats.details["input_layout"]` is the layout used.
    """
    layout.check_layout(input_layout)
    t_start = time.perf_counter()
    data, spec = _input_and_spec(
        "warp",
        volume,
        ffd,
        grid,
        sampled=True,
        output_dtype=output_dtype,
        order=order,
        mode=mode,
        cval=cval,
        backend=backend,
        mass_preserving=mass_preserving,
    )
    stats = stats if stats is not None else WarpStats()
    out = run_warp(
        spec,
        data,
        backend=backend,
        device=device,
        variant=variant,
        out=out,
        memory_limit=memory_limit,
        slab_depth=slab_depth,
        progress=progress,
        stats=stats,
        input_layout=input_layout,
    )
    stats.total_seconds = time.perf_counter() - t_start
    return out


def run_warp(
    spec: WarpSpec,
    data: np.ndarray,
    *,
    backend: str = "opencl",
    device: DeviceLike | None = None,
    variant: str = "row",
    out: np.ndarray | None = None,
    memory_limit: int | None = None,
    slab_depth: int | None = None,
    progress: bool | Callable[[int, int], object] | None = None,
    stats: WarpStats | None = None,
    input_layout: str = "auto",
) -> np.ndarray:
    """Run a `WarpSpec` over the input array `data` `(z, y, x[, c])` in slabs; returns the
    output (`out` if given). The one entry point of every whole-volume warp."""
    layout.check_layout(input_layout)
    order, mode, out_dtype = spec.order, spec.mode, spec.out_dtype
    if order == 3 and backend == "numpy":
        check_finite(data)
    _check_memory(
        spec.out_shape,
        out_dtype,
        data,
        order,
        allocate_out=out is None,
        cubic_bytes=24 if backend == "numpy" else 12,
    )
    if out is None:
        out = pool.empty(spec.out_shape, out_dtype)
    elif out.shape != spec.out_shape or out.dtype != out_dtype:
        raise ValueError(
            f"out must have shape {spec.out_shape} and dtype {out_dtype}, "
            f"got {out.shape} {out.dtype}"
        )
    stats = stats if stats is not None else WarpStats()
    runner = make_runner(backend, device, variant, input_layout)
    src_dtype = runner.src_dtype(data.dtype, order)
    needs_copy = (
        isinstance(data, np.memmap) or not data.flags.c_contiguous or data.dtype != src_dtype
    )
    slabs = plan_slabs(
        spec,
        data,
        memory_limit=memory_limit,
        slab_depth=slab_depth,
        needs_copy=needs_copy,
        backend=backend,
        bricks=runner.layout_for(spec) == "bricks",
    )
    source = data if data.ndim == 4 else data[..., None]
    if order == 3:
        # only the coefficients the sampler can read (the input box's stencil); those of
        # an input warped before, unchanged, from the cache (engine/coeff_cache.py)
        t0 = time.perf_counter()
        source = runner.cubic_coefficients(source, reach=CUBIC_REACH, cache=True)
        stats.details["prefilter_seconds"] = (
            stats.details.get("prefilter_seconds", 0.0) + time.perf_counter() - t0
        )
        needs_copy = False
    full = tuple(int(v) for v in source.shape[2::-1])
    report = _progress_callback(progress, len(slabs))
    out4 = out if out.ndim == 4 else out[..., None]
    for n_done, slab in enumerate(slabs, start=1):
        dst = out4[slab.z0 : slab.z1]
        if slab.empty and mode == "constant":
            dst[...] = to_dtype(np.asarray(spec.cval), out_dtype)
        else:
            if order == 3:
                slab = Slab(slab.z0, slab.z1, slab.lo, tuple(v + 2 * CUBIC_PAD for v in slab.hi))
            src, offset = _input_block(source, slab, needs_copy, src_dtype)
            if needs_copy:
                stats.copied_input_bytes += src.nbytes
            runner.run(spec, src, offset, full, dst, (0, 0, slab.z0), stats)
        if isinstance(out, np.memmap):
            out.flush()
        if report:
            report(n_done)
    stats.slabs = len(slabs)
    stats.record_grids(spec)
    return out


@grid_keywords
def jacobian_map(
    volume: ArrayLike | Volume | Shape,
    ffd: Deformation,
    *,
    cval: float = 0.0,
    backend: str = "opencl",
    device: DeviceLike | None = None,
    stats: WarpStats | None = None,
    **grid: Unpack[GridKeywords],
) -> np.ndarray:
    """Jacobian determinant of the deformation on the output grid (float32).

    The deformation maps its rest box to the deformed region; each value is its local
    volume change at the preimage of the output voxel centre (1 for the identity, > 1
    where it expands), `cval` where no input maps. `volume` is the input array, a
    `Volume`, or just its shape `(z, y, x)`; the grid options are `warp`'s.
    """
    if (
        isinstance(volume, tuple | list)
        and len(volume) == 3
        and all(isinstance(v, int | np.integer) for v in volume)
    ):
        volume = np.broadcast_to(np.zeros((), np.uint8), tuple(volume))
    data, spec = _input_and_spec(
        "jacobian_map", volume, ffd, grid, sampled=False, cval=cval, backend=backend
    )
    if stats is not None:
        stats.record_grids(spec)
    return run_jacobian(spec, data, backend=backend, device=device)


def run_jacobian(
    spec: WarpSpec, data: np.ndarray, *, backend: str = "opencl", device: DeviceLike | None = None
) -> np.ndarray:
    """The Jacobian determinant map of a `WarpSpec` (float32 on its output grid)."""
    wmap, shape = spec.map, spec.out_grid.shape
    _check_memory(shape, np.dtype(np.float32), data, 1, allocate_out=True)
    out = np.empty(shape, np.float32)
    if backend == "numpy":
        per_chunk = max(1, reference.NUMPY_CHUNK_POINTS // (shape[1] * shape[2]))
        for z0 in range(0, shape[0], per_chunk):
            z1 = min(shape[0], z0 + per_chunk)
            out[z0:z1] = reference.jacobian_planes(wmap, (z0, z1), cval=spec.cval)
        return out
    from .opencl import get_runtime, reported

    rt = get_runtime(device)
    values, mask = wmap.kernel_buffer(unit_scale=True)
    with reported(rt, "computing the Jacobian map"):
        buf = launch.host_buffer(rt, out, write=True)
        launch.launch_jacobian(
            rt,
            wmap.quadric_axis,
            buf,
            launch.constant_buffer(rt, values),
            dst_shape=out.shape[::-1],
            cval=spec.cval,
            det_scale=wmap.det_scale,
            chain=wmap.stages - 1,
            affine_mask=mask,
            stage_defines=wmap.stage_defines(),
        ).wait()
        launch.sync_to_host(rt, buf, out)
    return out


def _result_volume(data, grid: Grid, volume: Volume, like=None) -> Volume:
    """The output `Volume` on `grid`, with the input's metadata (and `like`'s file codes)."""
    meta = dict(volume.metadata)
    if isinstance(like, Volume) and isinstance(like.metadata.get("nifti"), dict):
        nifti = dict(meta.get("nifti") or {})
        for key in ("sform_code", "qform_code"):
            if key in like.metadata["nifti"]:
                nifti[key] = like.metadata["nifti"][key]
        meta["nifti"] = nifti
    return Volume(data, grid.spacing, grid.origin, grid.direction, meta, unit=volume.unit)


def jacobian_volume(volume: Volume, ffd: Deformation, **kwargs: Any) -> Volume:
    """`jacobian_map` of a `Volume` (any direction) as a `Volume` on its output grid."""
    stats = kwargs.pop("stats", None) or WarpStats()
    data = jacobian_map(volume, ffd, stats=stats, **kwargs)
    return _result_volume(data, stats.grid, volume, kwargs.get("like"))


def warp_volume(volume: Volume, ffd: Deformation, **kwargs: Any) -> Volume:
    """Warp a `Volume` (any direction matrix) to a `Volume` on the output grid.

    The deformation is a map of world space, so the voxel order, flips and direction of
    the file never change the result; the output grid's direction is `like`'s, or
    `output_direction`, or by default the input's.
    """
    if kwargs.pop("spacing", None) is not None or kwargs.pop("origin", None) is not None:
        raise ValueError("warp_volume takes spacing and origin from the Volume")
    if kwargs.get("stats") is None:
        kwargs["stats"] = WarpStats()
    data = warp(volume, ffd, **kwargs)
    return _result_volume(data, kwargs["stats"].grid, volume, kwargs.get("like"))


def env_summary() -> dict:
    """PoCL-related environment variables, for benchmark records."""
    return {k: v for k, v in os.environ.items() if k.startswith(("POCL_", "PYOPENCL_"))}
