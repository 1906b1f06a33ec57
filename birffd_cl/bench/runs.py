"""Benchmark cases and the timed runs of birffd_cl's own methods.

A `Case` is one net and size: its input, its output grid and the `WarpSpec` that `warp()`
builds for them. Each method here returns a timed-run function `run(first) -> (output,
{clock: seconds})` (see `measure.timed`): OpenCL `warp`, the numpy reference backend, the
memory floors (OpenCL copy kernel, numpy memcpy), and the work-group sweep, which launches
the kernel `OpenCLRunner.kernel` gives for the case's spec (the one `warp()` launches) at
chosen work-group sizes. Errors are measured against the exact image without the voxels
on the faces of the deformed region (`face_band`).
"""

from __future__ import annotations

import contextlib
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..core import closed_form
from ..core.grid import Grid
from ..engine import coeff_cache, launch
from ..engine.runners import OpenCLRunner
from ..engine.spec import WarpSpec
from ..engine.warp import PARAM_ERROR_BOUND, WarpStats, warp
from ..engine.warpmap import WarpMap
from .measure import DEFAULT_LOCAL

WARMUP_EDGE = 16
SWEEP_LOCAL = {
    "row": ((1, 1), (8, 1), (32, 1), (4, 4), (4, 8), (8, 4), (8, 8), (4, 16), (16, 8)),
    "voxel": (4, 8, 16, 32, 64, 128, 256),
}
OFF_THRESHOLD = 1e-3
"""An output voxel is "off" when it differs from the exact image by more than this."""


@dataclass
class Case:
    """One net and size: the input (its box = the net's bounding box) and the output grid."""

    net: str
    ffd: object
    size: int
    out_size: int
    volumes: dict = field(default_factory=dict)

    def __post_init__(self):
        lo, hi = self.ffd.bounds()
        self.lo, self.hi = lo, hi
        self.spacing = (hi - lo) / self.size
        self.origin = lo + self.spacing / 2
        self.out_grid = self.grid(self.out_size)
        self.warm_grid = self.grid(min(WARMUP_EDGE, self.out_size))
        rng = np.random.default_rng(self.size)
        self.volumes["float32"] = rng.random((self.size,) * 3, dtype=np.float32)

    def grid(self, n: int) -> Grid:
        sp = (self.hi - self.lo) / n
        return Grid((n, n, n), tuple(sp), tuple(self.lo + sp / 2))

    @property
    def in_grid(self) -> Grid:
        """The input's grid, as `warp()` builds it from `warp_kwargs()`."""
        return Grid((self.size,) * 3, tuple(self.spacing), tuple(self.origin))

    @property
    def n_out(self) -> int:
        return int(np.prod(self.out_grid.shape))

    def volume(self, dtype: str) -> np.ndarray:
        if dtype not in self.volumes:
            f = self.volumes["float32"]
            if np.dtype(dtype).kind in "iu":
                info = np.iinfo(dtype)
                self.volumes[dtype] = np.rint(f * info.max).astype(dtype)
            else:
                self.volumes[dtype] = f.astype(dtype)
        return self.volumes[dtype]

    def warp_kwargs(self, grid: Grid | None = None) -> dict:
        return dict(
            spacing=tuple(self.spacing), origin=tuple(self.origin), like=grid or self.out_grid
        )

    def spec(self, order: int = 1, dtype: str = "float32", grid: Grid | None = None) -> WarpSpec:
        """The `WarpSpec` `warp()` builds for this case's `dtype` input at `order` on `grid`
        (default: the output grid), mode constant."""
        return WarpSpec.build(
            self.ffd,
            self.in_grid,
            order=order,
            out_dtype=np.dtype(dtype),
            like=grid or self.out_grid,
        )


def grid_params(wmap: WarpMap, z_range: tuple[int, int]) -> np.ndarray:
    """Parameters (unscaled, float64) of the map the input is sampled through (a chain's
    first) at the output voxels of the planes `z_range`, `(nz', ny, nx, 3)`, from the map's
    stage blocks; NaN where a later map of a chain is undone outside its cube."""
    nz, ny, nx = wmap.out_grid.shape
    if wmap.stages == 1 and wmap.single_maps:
        return closed_form.inverse_map_grid(wmap.blocks[0], z_range, ny, nx)
    iz, iy, ix = np.meshgrid(np.arange(*z_range), np.arange(ny), np.arange(nx), indexing="ij")
    points = np.stack([ix, iy, iz], axis=-1).reshape(-1, 3).astype(np.float64)
    return wmap.raw_params(points).reshape(z_range[1] - z_range[0], ny, nx, 3)


# --- methods ---------------------------------------------------------------------------------


def run_opencl(
    case: Case,
    order: int,
    dtype: str,
    variant: str,
    warm: bool = False,
    deformation=None,
    cached: bool = False,
    input_layout: str = "auto",
) -> Callable[[bool], tuple]:
    """birffd_cl's `warp` (OpenCL); clocks "e2e" (the call) and "kernel" (profiling events).

    `warm`: a `WARMUP_EDGE`³ input and output instead, which builds the same kernel.
    `deformation`: warp through it instead of the case's net (a lattice on the case's box).
    `cached`: order 3 may take the coefficients of its earlier runs from
    `engine.coeff_cache` (repeated frames of one input); by default every run filters
    afresh, as a single warp does.
    `input_layout`: `warp`'s; the run function keeps its last `WarpStats` as `.stats`
    (`stats.details["input_layout"]`: the layout used).
    """
    deformation = case.ffd if deformation is None else deformation
    vol = case.volume(dtype)
    kwargs = case.warp_kwargs()
    if warm:
        e = min(WARMUP_EDGE, case.size)
        vol = np.ascontiguousarray(vol[:e, :e, :e])
        sp = (case.hi - case.lo) / e
        kwargs = dict(spacing=tuple(sp), origin=tuple(case.lo + sp / 2), like=case.warm_grid)

    def run(first=False):
        stats = WarpStats()
        t = time.perf_counter()
        with contextlib.nullcontext() if cached else coeff_cache.disabled():
            out = warp(
                vol,
                deformation,
                order=order,
                variant=variant,
                stats=stats,
                input_layout=input_layout,
                **kwargs,
            )
        total = time.perf_counter() - t
        run.stats = stats
        return out, {"e2e": total, "kernel": stats.kernel_seconds}

    run.stats = WarpStats()
    return run


def run_numpy_reference(case: Case, grid: Grid | None = None) -> Callable[[bool], tuple]:
    vol = case.volume("float32")

    def run(first=False):
        t = time.perf_counter()
        out = warp(vol, case.ffd, order=1, backend="numpy", **case.warp_kwargs(grid))
        return out, {"e2e": time.perf_counter() - t}

    return run


def copy_kernel(rt, n_voxels: int) -> Callable[[bool], tuple]:
    """A timed-run function for the OpenCL copy kernel over `n_voxels` float32."""
    src = np.ones(n_voxels, np.float32)
    dst = np.empty(n_voxels, np.float32)
    sbuf = launch.host_buffer(rt, src, write=False)
    dbuf = launch.host_buffer(rt, dst, write=True)

    def run(first=False):
        t = time.perf_counter()
        ev = launch.launch_copy(rt, sbuf, dbuf, n_voxels)
        ev.wait()
        total = time.perf_counter() - t
        return None, {"kernel": (ev.profile.end - ev.profile.start) * 1e-9, "e2e": total}

    return run


def memcpy(n_voxels: int) -> Callable[[bool], tuple]:
    """A timed-run function for `np.copyto` of `n_voxels` float32."""
    src = np.ones(n_voxels, np.float32)
    dst = np.empty_like(src)

    def run(first=False):
        t = time.perf_counter()
        np.copyto(dst, src)
        return None, {"e2e": time.perf_counter() - t}

    return run


# --- the work-group sweep --------------------------------------------------------------------


def kernel_launcher(rt, case: Case, variant: str, order: int = 1, dtype: str = "float32"):
    """`(launch(local_size) -> kernel seconds, output)`: one full-input warp launch of the
    case's `WarpSpec`, with the kernel and constant buffer `OpenCLRunner.kernel` gives it
    (as `warp()` runs a single slab), at a chosen work-group size."""
    spec = case.spec(order, dtype)
    runner = OpenCLRunner(rt.device, variant)
    vol = case.volume(dtype)
    src = np.ascontiguousarray(vol[..., None], dtype=runner.src_dtype(vol.dtype, order))
    if order == 3:
        src = runner.cubic_coefficients(src)
    dst = np.empty(spec.out_shape + (1,), launch.device_dtype(rt, spec.out_dtype))
    wide = max(src.size, dst.size) >= 2**31 - 1
    kernel, kblock = runner.kernel(spec, src.dtype, dst.dtype, wide)
    src_buf = launch.host_buffer(rt, src, write=False)
    dst_buf = launch.host_buffer(rt, dst, write=True)
    block_buf = launch.constant_buffer(rt, kblock)

    def run(local_size):
        ev = launch.launch_warp(
            rt,
            kernel,
            variant,
            src_buf,
            dst_buf,
            block_buf,
            src_shape=src.shape[2::-1],
            src_offset=(0, 0, 0),
            src_full=src.shape[2::-1],
            dst_shape=dst.shape[2::-1],
            n_in=tuple(spec.map.scale),
            cval=spec.cval,
            det_scale=spec.map.det_scale,
            local_size=local_size,
        )
        ev.wait()
        return (ev.profile.end - ev.profile.start) * 1e-9

    def output():
        launch.sync_to_host(rt, dst_buf, dst)
        return dst[..., 0]

    return run, output


def workgroup_sweep(rt, case: Case, repeats: int) -> list[dict]:
    """Kernel-only time of both variants (order 1, float32) per work-group size."""
    rows = []
    nx = case.out_grid.shape[2]
    for variant, sizes in SWEEP_LOCAL.items():
        run, _ = kernel_launcher(rt, case, variant)
        limit = rt.device.max_work_group_size
        for ls in sizes:
            if np.prod(ls) > limit or (variant == "voxel" and ls > 4 * nx):
                continue
            run(ls)
            times = [run(ls) for _ in range(repeats)]
            rows.append(
                {
                    "net": case.net,
                    "size": case.size,
                    "variant": variant,
                    "local_size": ls,
                    "default": ls == DEFAULT_LOCAL[variant],
                    "best_mvox_s": case.n_out / min(times) / 1e6,
                    "median_mvox_s": case.n_out / statistics.median(times) / 1e6,
                }
            )
    return rows


# --- errors against the exact image ----------------------------------------------------------


def face_band(case: Case, band: float = PARAM_ERROR_BOUND, planes: int = 16) -> np.ndarray:
    """Output voxels within `band` (parameter space) of a face of the deformed region.

    Their centres lie on the region's boundary to within the kernels' accuracy, so any
    method may put them either side (sample or `cval`): errors are measured without them.
    """
    wmap = case.spec().map
    nz = case.out_grid.shape[0]
    mask = np.empty(case.out_grid.shape, bool)
    for z0 in range(0, nz, planes):
        z1 = min(nz, z0 + planes)
        p = grid_params(wmap, (z0, z1))
        with np.errstate(invalid="ignore"):
            loose = np.all((p >= -band) & (p <= 1 + band), axis=-1)
            strict = np.all((p >= band) & (p <= 1 - band), axis=-1)
        mask[z0:z1] = loose & ~strict
    return mask


def image_error(out, exact, band=None) -> dict:
    """Max abs difference from the exact image and the fraction of voxels off by more than
    `OFF_THRESHOLD`, over the voxels outside the face `band`."""
    if out is None or exact is None:
        return {}
    diff = np.abs(np.asarray(out, np.float64) - exact)
    if band is not None:
        diff = diff[~band]
    return {
        "max_abs_error": float(diff.max()) if diff.size else 0.0,
        "fraction_off": float((diff > OFF_THRESHOLD).mean()) if diff.size else 0.0,
        "fraction_off_0.1": float((diff > 0.1).mean()) if diff.size else 0.0,
    }
