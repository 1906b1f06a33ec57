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

import numpy as np

from ..core.chain import Chain
from ..core.grid import Grid, output_grid
from ..io.volume import Volume
from . import launch, memory, pool, reference, warpmap
from .launch import CUBIC_PAD

ORDERS = (0, 1, 3)
MODES = ("constant", "nearest")
BACKENDS = ("opencl", "numpy")
PARAM_ERROR_BOUND = 2e-6
"""Guaranteed error of the float32 kernels' parameters inside the deformed region (about
17 float32 ulps of 1; measured worst case about 7e-7): the continuous input index is
within `PARAM_ERROR_BOUND * n` voxels of the exact one along an axis of n voxels."""
NUMPY_CHUNK_POINTS = 1 << 19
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
    grid: Grid | None = None
    """The output grid of the last warp."""
    details: dict = field(default_factory=dict)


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
        lo, hi = self.wmap.voxel_box(p.min(axis=0) - self.step, p.max(axis=0) + self.step,
                                     self.stencil)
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
    grid = Grid(data.shape[:3], 1.0 if spacing is None else spacing,
                0.0 if origin is None else origin, direction)
    return data, grid


def resolve(deformation, in_grid: Grid):
    """`deformation` with every missing rest box set to the input's axis-aligned world box."""
    from ..core.solver import BirationalFFD

    box = in_grid.world_box()
    if isinstance(deformation, Chain):
        return deformation.with_rest_box(box)
    if isinstance(deformation, BirationalFFD):
        return deformation if deformation.rest_box is not None else deformation.with_rest_box(box)
    if callable(getattr(deformation, "with_rest_box", None)) and getattr(
            deformation, "rest_box", 0) is None:
        resolved = deformation.with_rest_box(box)  # e.g. a lattice in box units
        if isinstance(resolved, BirationalFFD | Chain):
            return resolved
    raise TypeError(f"deformation must be a BirationalFFD or a Chain (birffd_cl.compose), "
                    f"got {type(deformation).__name__}")


def _check_options(order, mode, backend, cval):
    if order not in ORDERS:
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if not isinstance(cval, int | float | np.number):
        raise ValueError(f"cval must be a number, got {cval!r}")


def to_dtype(values: np.ndarray, dtype) -> np.ndarray:
    """Float results to `dtype`: integers rounded half-even, saturated, NaN -> 0."""
    dtype = np.dtype(dtype)
    if dtype.kind in "iub":
        info = np.iinfo(np.uint8 if dtype == np.bool_ else dtype)
        v = np.nan_to_num(np.rint(values), nan=0.0, posinf=info.max, neginf=info.min)
        return np.clip(v, info.min, info.max).astype(dtype)
    return values.astype(dtype)




def _count_non_finite(data: np.ndarray) -> int:
    if data.dtype.kind not in "fc":
        return 0
    step = max(1, (1 << 24) // max(1, data[0].size))
    return sum(int(np.count_nonzero(~np.isfinite(data[z0:z0 + step])))
               for z0 in range(0, data.shape[0], step))


def _non_finite_error(bad: int) -> ValueError:
    return ValueError(
        f"order=3 needs finite input, but {bad} voxel(s) are NaN or inf: the cubic "
        "B-spline prefilter would spread them over whole lines of the volume; use "
        "order=0 or 1 (non-finite values then reach only the output voxels whose "
        "stencil holds them) or replace them first (e.g. numpy.nan_to_num)"
    )


def _check_finite(data: np.ndarray) -> None:
    """Refuse non-finite input for order 3: the B-spline prefilter is a recursive filter along
    whole lines, so one NaN or inf would spread over every line through it, on all axes.
    (The OpenCL prefilter reports non-finite coefficients itself, see `_OpenCLRunner`.)"""
    bad = _count_non_finite(data)
    if bad:
        raise _non_finite_error(bad)


def _check_memory(out_shape, out_dtype, data, order, *, allocate_out: bool,
                  cubic_bytes: int = 24) -> None:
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
        memory.check_allocation(need, " and ".join(parts),
                                "; use a smaller output grid (output_shape / output_spacing) "
                                "or pass out= (e.g. a numpy.memmap)")


def cubic_coefficients(data: np.ndarray, dtype=np.float32, pad=CUBIC_PAD) -> np.ndarray:
    """Cubic B-spline coefficients of `(z, y, x, c)` data, padded by `pad` voxels per side
    (or `((z_lo, z_hi), (y_lo, y_hi), (x_lo, x_hi))`), in float64 (scipy).

    Padding replicates the edge voxels and the filter uses mirror boundaries: the same
    construction as `scipy.ndimage.map_coordinates(order=3, mode="nearest")`. The OpenCL
    backend's mirror is `launch.cubic_coefficients` (kernels/prefilter.cl).
    """
    from scipy import ndimage

    pads = [(pad, pad)] * 3 if np.ndim(pad) == 0 else [tuple(p) for p in pad]
    padded = np.pad(data.astype(np.float64, copy=False), pads + [(0, 0)], mode="edge")
    for axis in range(3):
        padded = ndimage.spline_filter1d(padded, 3, axis=axis, mode="mirror",
                                         output=np.float64)
    with np.errstate(over="ignore"):  # overflow to inf is refused by warp()
        return padded.astype(dtype, copy=False)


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


def plan_slabs(wmap: warpmap.WarpMap, data: np.ndarray, *, order: int, mode: str,
               out_itemsize: int, channels: int, memory_limit: int | None,
               slab_depth: int | None, needs_copy: bool, backend: str) -> list[Slab]:
    """Split the output into z slabs so the per-slab working set fits `memory_limit`.

    The working set counts what a slab allocates besides the caller's arrays: input
    copies (memory-mapped, strided or converted inputs, cubic coefficients), staging,
    and the numpy backend's temporaries. One pass reads the whole input; slabs read
    only the input region they need (`RegionFinder`, for `mode="constant"`).
    """
    in_grid, out_grid = wmap.in_grid, wmap.out_grid
    nz = out_grid.shape[0]
    plane_out = out_grid.shape[1] * out_grid.shape[2] * channels * out_itemsize
    in_voxel = channels * (4 if order == 3 else data.dtype.itemsize)
    finder = None

    def slabs_for(depth):
        nonlocal finder
        if depth >= nz:
            return [_full_slab(0, nz, in_grid.size_xyz)]
        if finder is None and mode == "constant":
            finder = RegionFinder(wmap, stencil=2 if order == 3 else 1)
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
            planes = s.z1 - s.z0
            if backend == "numpy":
                temp += min(NUMPY_CHUNK_POINTS, planes * plane_out) * 400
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
        raise MemoryError(
            f"even one output plane needs {working_set(slabs) / 2**20:.0f} MiB, over the "
            f"memory limit of {limit / 2**20:.0f} MiB; raise memory_limit or reduce the grid"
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


def warp(volume, ffd, *, order: int = 1, mode: str = "constant", cval: float = 0.0,
         output_shape=None, spacing=None, origin=None, direction=None, output_spacing=None,
         output_origin=None, output_direction=None, like=None, rest_box=None,
         backend: str = "opencl", out: np.ndarray | None = None, output_dtype=None,
         mass_preserving: bool = False, memory_limit: int | None = None,
         slab_depth: int | None = None, progress=None, device=None, variant: str = "row",
         stats: WarpStats | None = None) -> np.ndarray:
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
    refuses non-finite input (docs/reliability.md).
    """
    t_start = time.perf_counter()
    _check_options(order, mode, backend, cval)
    data, in_grid = _as_data_and_grid(volume, spacing, origin, direction)
    if rest_box is not None:
        ffd = ffd.with_rest_box(rest_box)
    ffd = resolve(ffd, in_grid)
    out_grid = output_grid(ffd, in_grid, output_shape=output_shape,
                           output_spacing=output_spacing, output_origin=output_origin,
                           output_direction=output_direction, like=like)
    wmap = warpmap.build(ffd, in_grid, out_grid)
    channels = 1 if data.ndim == 3 else data.shape[3]
    out_dtype = np.dtype(output_dtype if output_dtype is not None else data.dtype)
    out_shape = out_grid.shape + (() if data.ndim == 3 else (channels,))
    if order == 3 and backend == "numpy":
        _check_finite(data)
    _check_memory(out_shape, out_dtype, data, order, allocate_out=out is None,
                  cubic_bytes=24 if backend == "numpy" else 12)
    if out is None:
        out = pool.empty(out_shape, out_dtype)
    elif out.shape != out_shape or out.dtype != out_dtype:
        raise ValueError(f"out must have shape {out_shape} and dtype {out_dtype}, "
                         f"got {out.shape} {out.dtype}")
    stats = stats if stats is not None else WarpStats()
    runner = _OpenCLRunner(device, variant) if backend == "opencl" else _NumpyRunner()
    src_dtype = runner.src_dtype(data.dtype, order)
    needs_copy = (isinstance(data, np.memmap) or not data.flags.c_contiguous
                  or data.dtype != src_dtype)
    slabs = plan_slabs(wmap, data, order=order, mode=mode,
                       out_itemsize=out_dtype.itemsize, channels=channels,
                       memory_limit=memory_limit, slab_depth=slab_depth,
                       needs_copy=needs_copy, backend=backend)
    source = data if data.ndim == 4 else data[..., None]
    if order == 3:
        source = runner.cubic_coefficients(source)
        needs_copy = False
    common = dict(order=order, mode=mode, cval=float(cval), mass_preserving=mass_preserving,
                  channels=channels, full=tuple(int(v) for v in (np.array(source.shape[2::-1]))))
    report = _progress_callback(progress, len(slabs))
    out4 = out if out.ndim == 4 else out[..., None]
    for n_done, slab in enumerate(slabs, start=1):
        dst = out4[slab.z0:slab.z1]
        if slab.empty and mode == "constant":
            dst[...] = to_dtype(np.asarray(float(cval)), out_dtype)
        else:
            if order == 3:
                pad_slab = Slab(slab.z0, slab.z1, slab.lo,
                                tuple(v + 2 * CUBIC_PAD for v in slab.hi))
                src, offset = _input_block(source, pad_slab, needs_copy, src_dtype)
            else:
                src, offset = _input_block(source, slab, needs_copy, src_dtype)
            if needs_copy:
                stats.copied_input_bytes += src.nbytes
            runner.run(src, offset, wmap, dst, (0, 0, slab.z0), stats=stats, **common)
        if isinstance(out, np.memmap):
            out.flush()
        if report:
            report(n_done)
    stats.slabs = len(slabs)
    stats.total_seconds = time.perf_counter() - t_start
    stats.grid = out_grid
    stats.details.update(output_grid=out_grid, input_grid=in_grid)
    return out


def _first_xyz(first) -> tuple[int, int, int]:
    """An output box start `(x, y, z)`; a bare int is a z start."""
    if isinstance(first, int | np.integer):
        return (0, 0, int(first))
    return tuple(int(v) for v in first)


class _NumpyRunner:
    """The float64 numpy reference over one slab, in chunks of planes."""

    def src_dtype(self, dtype, order):
        return np.dtype(np.float64) if order == 3 else np.dtype(dtype)

    def cubic_coefficients(self, source: np.ndarray, pad=CUBIC_PAD) -> np.ndarray:
        return cubic_coefficients(source, np.float64, pad)

    def run(self, src, offset, wmap, dst, first, *, stats, order, mode, cval,
            mass_preserving, channels, full):
        """`dst` is the output box starting at `first` `(x, y, z)` (or a z start)."""
        x_first, y_first, z_first = _first_xyz(first)
        nz, ny, nx = dst.shape[:3]
        per_chunk = max(1, NUMPY_CHUNK_POINTS // (ny * nx))
        pad = CUBIC_PAD if order == 3 else 0
        for z0 in range(0, nz, per_chunk):
            z1 = min(nz, z0 + per_chunk)
            values = reference.warp_planes(
                src, offset, full, wmap, (nz, ny, nx), (z_first + z0, z_first + z1),
                order=order, mode=mode, cval=cval, mass_preserving=mass_preserving,
                cubic_pad=pad, y0=y_first, x0=x_first)
            dst[z0:z1] = to_dtype(values, dst.dtype)


class _OpenCLRunner:
    """The warp kernels over one slab on an OpenCL device."""

    def __init__(self, device, variant):
        from .opencl import get_runtime, reported

        self.reported = reported
        if variant not in launch.VARIANTS:
            raise ValueError(f"variant must be one of {launch.VARIANTS}, got {variant!r}")
        self.rt = get_runtime(device)
        self.variant = variant

    def src_dtype(self, dtype, order):
        return np.dtype(np.float32) if order == 3 else launch.device_dtype(self.rt, dtype)

    def cubic_coefficients(self, source: np.ndarray, pad=CUBIC_PAD) -> np.ndarray:
        """float32 coefficients from the device prefilter, which also reports non-finite
        ones: from NaN or inf input (refused as `_check_finite` does) or from overflow."""
        with self.reported(self.rt, "prefiltering the input for order 3"):
            coeffs, finite = launch.cubic_coefficients(self.rt, source, pad)
        if not finite:
            bad = _count_non_finite(source)
            if bad:
                raise _non_finite_error(bad)
            raise ValueError("the cubic B-spline coefficients of this input overflow float32 "
                             "(values near the float32 limit); use backend='numpy' or order 1")
        return coeffs

    def run(self, src, offset, wmap, dst, first, *, stats, order, mode, cval,
            mass_preserving, channels, full):
        """`dst` is the output box starting at `first` `(x, y, z)` (or a z start)."""
        rt = self.rt
        dst_dtype = launch.device_dtype(rt, dst.dtype)
        direct = dst.flags.c_contiguous and dst.dtype == dst_dtype and not isinstance(
            dst, np.memmap) and not isinstance(getattr(dst, "base", None), np.memmap)
        staging = dst if direct else np.empty(dst.shape, dtype=dst_dtype)
        kblock, affine_mask = wmap.kernel_buffer()
        with np.errstate(over="ignore"):
            finite32 = np.all(np.isfinite(kblock.astype(np.float32)))
        if not finite32:
            raise ValueError("the map's coefficients on this output grid overflow float32; "
                             "use backend='numpy' (float64)")
        if max(dst.shape[:3] + src.shape[:3]) >= 2**31 - 1:
            raise ValueError("the OpenCL kernels take fewer than 2**31 - 1 voxels per axis; "
                             "use backend='numpy'")
        src = np.ascontiguousarray(src)
        z_first = _first_xyz(first)[2]
        with self.reported(rt, f"warping output planes {z_first}..{z_first + dst.shape[0] - 1}"):
            wide = max(src.size, staging.size) >= 2**31 - 1
            kernel = launch.warp_kernel(
                rt, variant=self.variant, order=order, mode=mode,
                mass_preserving=mass_preserving, channels=channels,
                quadric_axis=wmap.quadric_axis, affine_mask=affine_mask, wide_index=wide,
                src_dtype=src.dtype, dst_dtype=dst_dtype, chain=wmap.stages - 1,
                index_map=not wmap.identity_index, index_box=wmap.index_box)
            src_buf = launch.host_buffer(rt, src, write=False)
            dst_buf = launch.host_buffer(rt, staging, write=True)
            block_buf = launch.constant_buffer(rt, kblock)
            event = launch.launch_warp(
                rt, kernel, self.variant, src_buf, dst_buf, block_buf,
                src_shape=src.shape[2::-1], src_offset=offset, src_full=full,
                dst_shape=staging.shape[2::-1], dst_first=_first_xyz(first),
                n_in=tuple(wmap.scale), cval=cval, det_scale=wmap.det_scale)
            event.wait()
            stats.kernel_seconds += (event.profile.end - event.profile.start) * 1e-9
            launch.sync_to_host(rt, dst_buf, staging)
        if not direct:
            dst[...] = staging if dst.dtype == staging.dtype else staging.astype(dst.dtype)
        stats.peak_working_bytes = max(stats.peak_working_bytes,
                                       (0 if direct else staging.nbytes))


def jacobian_map(volume, ffd, *, spacing=None, origin=None, direction=None,
                 output_shape=None, output_spacing=None, output_origin=None,
                 output_direction=None, like=None, rest_box=None, cval: float = 0.0,
                 backend: str = "opencl", device=None, stats: WarpStats | None = None
                 ) -> np.ndarray:
    """Jacobian determinant of the deformation on the output grid (float32).

    The deformation maps its rest box to the deformed region; each value is its local
    volume change at the preimage of the output voxel centre (1 for the identity, > 1
    where it expands), `cval` where no input maps. `volume` is the input array, a
    `Volume`, or just its shape `(z, y, x)`; the grid options are `warp`'s.
    """
    if isinstance(volume, tuple | list) and len(volume) == 3 and all(
            isinstance(v, int | np.integer) for v in volume):
        volume = np.broadcast_to(np.zeros((), np.uint8), tuple(volume))
    _check_options(1, "constant", backend, cval)
    data, in_grid = _as_data_and_grid(volume, spacing, origin, direction)
    if rest_box is not None:
        ffd = ffd.with_rest_box(rest_box)
    ffd = resolve(ffd, in_grid)
    out_grid = output_grid(ffd, in_grid, output_shape=output_shape,
                           output_spacing=output_spacing, output_origin=output_origin,
                           output_direction=output_direction, like=like)
    wmap = warpmap.build(ffd, in_grid, out_grid)
    if stats is not None:
        stats.grid = out_grid
        stats.details.update(output_grid=out_grid, input_grid=in_grid)
    _check_memory(out_grid.shape, np.dtype(np.float32), data, 1, allocate_out=True)
    if backend == "numpy":
        out = np.empty(out_grid.shape, np.float32)
        nz, ny, nx = out_grid.shape
        per_chunk = max(1, NUMPY_CHUNK_POINTS // (ny * nx))
        for z0 in range(0, nz, per_chunk):
            z1 = min(nz, z0 + per_chunk)
            out[z0:z1] = reference.jacobian_planes(wmap, (z0, z1), cval=cval)
        return out
    from .opencl import get_runtime, reported

    rt = get_runtime(device)
    out = np.empty(out_grid.shape, np.float32)
    values, mask = wmap.kernel_buffer(unit_scale=True)
    with reported(rt, "computing the Jacobian map"):
        buf = launch.host_buffer(rt, out, write=True)
        launch.launch_jacobian(rt, wmap.quadric_axis, buf, launch.constant_buffer(rt, values),
                               dst_shape=out.shape[::-1], cval=cval,
                               det_scale=wmap.det_scale, chain=wmap.stages - 1,
                               affine_mask=mask).wait()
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
    return Volume(data, grid.spacing, grid.origin, grid.direction, meta)


def jacobian_volume(volume: Volume, ffd, **kwargs) -> Volume:
    """`jacobian_map` of a `Volume` (any direction) as a `Volume` on its output grid."""
    stats = kwargs.pop("stats", None) or WarpStats()
    data = jacobian_map(volume, ffd, stats=stats, **kwargs)
    return _result_volume(data, stats.grid, volume, kwargs.get("like"))


def warp_volume(volume: Volume, ffd, **kwargs) -> Volume:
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
