"""Runners: one warp spec over one output box, on the OpenCL device or in float64 numpy.

`make_runner(backend, device, variant)` gives an object with `src_dtype`,
`cubic_coefficients` and `run(spec, src, offset, full, dst, first, stats)`; `warp()`, Dask
blocks and the benchmark all call it the same way.
"""

from __future__ import annotations

import numpy as np

from . import coeff_cache, launch, layout, reference
from .launch import CUBIC_PAD
from .reference import NUMPY_CHUNK_POINTS
from .spec import WarpSpec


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
    return sum(
        int(np.count_nonzero(~np.isfinite(data[z0 : z0 + step])))
        for z0 in range(0, data.shape[0], step)
    )


def _non_finite_error(bad: int) -> ValueError:
    return ValueError(
        f"order=3 needs finite input, but {bad} voxel(s) are NaN or inf: the cubic "
        "B-spline prefilter would spread them over whole lines of the volume; use "
        "order=0 or 1 (non-finite values then reach only the output voxels whose "
        "stencil holds them) or replace them first (e.g. numpy.nan_to_num)"
    )


def check_finite(data: np.ndarray) -> None:
    """Refuse non-finite input for order 3: the B-spline prefilter is a recursive filter along
    whole lines, so one NaN or inf would spread over every line through it, on all axes.
    (The OpenCL prefilter reports non-finite coefficients itself, see `OpenCLRunner`.)"""
    bad = _count_non_finite(data)
    if bad:
        raise _non_finite_error(bad)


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
        padded = ndimage.spline_filter1d(padded, 3, axis=axis, mode="mirror", output=np.float64)
    with np.errstate(over="ignore"):  # overflow to inf is refused by warp()
        return padded.astype(dtype, copy=False)


def _first_xyz(first) -> tuple[int, int, int]:
    """An output box start `(x, y, z)`; a bare int is a z start."""
    if isinstance(first, int | np.integer):
        return (0, 0, int(first))
    return tuple(int(v) for v in first)


class NumpyRunner:
    """The float64 numpy reference over one slab, in chunks of planes."""

    def src_dtype(self, dtype, order):
        return np.dtype(np.float64) if order == 3 else np.dtype(dtype)

    def cubic_coefficients(
        self, source: np.ndarray, pad=CUBIC_PAD, reach: int | None = None, cache: bool = False
    ) -> np.ndarray:
        """float64 coefficients, all of them, each time (`reach` and `cache` are the
        device's savings only)."""
        return cubic_coefficients(source, np.float64, pad)

    def layout_for(self, spec: WarpSpec) -> str:
        """The input layout of this spec: always C order (`input_layout` is accepted and
        changes nothing here: the reference reads the float64 input as it is)."""
        return "c"

    def run(self, spec: WarpSpec, src, offset, full, dst, first, stats) -> None:
        """Warp into `dst`, the output box starting at `first` `(x, y, z)` (or a z start),
        from `src`, the input block starting at `offset` in the full input `full` (x, y, z)."""
        x_first, y_first, z_first = _first_xyz(first)
        nz, ny, nx = dst.shape[:3]
        per_chunk = max(1, NUMPY_CHUNK_POINTS // (ny * nx))
        pad = CUBIC_PAD if spec.order == 3 else 0
        stats.details["input_layout"] = "c"  # any `input_layout`: the reference has one
        for z0 in range(0, nz, per_chunk):
            z1 = min(nz, z0 + per_chunk)
            values = reference.warp_planes(
                src,
                offset,
                full,
                spec.map,
                (nz, ny, nx),
                (z_first + z0, z_first + z1),
                **spec.sampling(),
                cval=spec.cval,
                cubic_pad=pad,
                y0=y_first,
                x0=x_first,
            )
            dst[z0:z1] = to_dtype(values, dst.dtype)


class OpenCLRunner:
    """The warp kernels over one slab on an OpenCL device."""

    def __init__(self, device, variant, input_layout: str = "auto"):
        from .opencl import get_runtime, reported

        self.reported = reported
        if variant not in launch.VARIANTS:
            raise ValueError(f"variant must be one of {launch.VARIANTS}, got {variant!r}")
        layout.check_layout(input_layout)
        self.rt = get_runtime(device)
        self.variant = variant
        self.input_layout = input_layout
        self._chosen: tuple = (None, "c")

    def layout_for(self, spec: WarpSpec) -> str:
        """The input layout of this spec, `"c"` or `"bricks"` (`layout.choose`, kept for
        the last spec)."""
        if self._chosen[0] is not spec:
            self._chosen = (spec, layout.choose(spec, self.input_layout))
        return self._chosen[1]

    def src_dtype(self, dtype, order):
        return np.dtype(np.float32) if order == 3 else launch.device_dtype(self.rt, dtype)

    def cubic_coefficients(
        self, source: np.ndarray, pad=CUBIC_PAD, reach: int | None = None, cache: bool = False
    ) -> np.ndarray:
        """float32 coefficients from the device prefilter (only those within `reach` of
        the input with it: `launch.cubic_coefficients`), which also reports non-finite
        ones: from NaN or inf input (refused as `check_finite` does) or from overflow.
        With `cache`, through `coeff_cache.CACHE` (read-only when served from it)."""
        if not cache:
            return self._coefficients(source, pad, reach)
        pad_key = int(pad) if np.ndim(pad) == 0 else tuple(tuple(int(v) for v in p) for p in pad)
        return coeff_cache.CACHE.get(
            source, (id(self.rt), pad_key, reach), lambda: self._coefficients(source, pad, reach)
        )

    def _coefficients(self, source: np.ndarray, pad, reach: int | None) -> np.ndarray:
        with self.reported(self.rt, "prefiltering the input for order 3"):
            coeffs, finite = launch.cubic_coefficients(self.rt, source, pad, reach)
        if not finite:
            bad = _count_non_finite(source)
            if bad:
                raise _non_finite_error(bad)
            raise ValueError(
                "the cubic B-spline coefficients of this input overflow float32 "
                "(values near the float32 limit); use backend='numpy' or order 1"
            )
        return coeffs

    def kernel(
        self, spec: WarpSpec, src_dtype, dst_dtype, wide: bool = False, bricks: bool = False
    ):
        """`(kernel, constant buffer values)` of this spec for these storage types (`bricks`:
        the input in `layout.BRICK_LOG2` bricks)."""
        wmap = spec.map
        kblock, affine_mask = wmap.kernel_buffer()
        with np.errstate(over="ignore"):
            finite32 = np.all(np.isfinite(kblock.astype(np.float32)))
        if not finite32:
            raise ValueError(
                "the map's coefficients on this output grid overflow float32; "
                "use backend='numpy' (float64)"
            )
        kernel = launch.warp_kernel(
            self.rt,
            variant=self.variant,
            **spec.sampling(),
            channels=spec.channels,
            quadric_axis=wmap.quadric_axis,
            affine_mask=affine_mask,
            wide_index=wide,
            src_dtype=src_dtype,
            dst_dtype=dst_dtype,
            chain=wmap.stages - 1,
            index_map=not wmap.identity_index,
            index_box=wmap.index_box,
            stage_defines={
                **wmap.stage_defines(),
                **(layout.brick_defines() if bricks else {}),
            },
        )
        return kernel, kblock

    def run(self, spec: WarpSpec, src, offset, full, dst, first, stats) -> None:
        """Warp into `dst`, the output box starting at `first` `(x, y, z)` (or a z start),
        from `src`, the input block starting at `offset` in the full input `full` (x, y, z)."""
        rt = self.rt
        dst_dtype = launch.device_dtype(rt, dst.dtype)
        direct = (
            dst.flags.c_contiguous
            and dst.dtype == dst_dtype
            and not isinstance(dst, np.memmap)
            and not isinstance(getattr(dst, "base", None), np.memmap)
        )
        staging = dst if direct else np.empty(dst.shape, dtype=dst_dtype)
        if max(dst.shape[:3] + src.shape[:3]) >= 2**31 - 1:
            raise ValueError(
                "the OpenCL kernels take fewer than 2**31 - 1 voxels per axis; use backend='numpy'"
            )
        src = np.ascontiguousarray(src)
        z_first = _first_xyz(first)[2]
        bricks = self.layout_for(spec) == "bricks"
        working = 0 if direct else staging.nbytes  # live with the bricked copy, not after it
        with self.reported(rt, f"warping output planes {z_first}..{z_first + dst.shape[0] - 1}"):
            src_size = (
                layout.bricked_size(src.shape[:3]) * src[0, 0, 0].size if bricks else src.size
            )
            wide = max(src_size, staging.size) >= 2**31 - 1
            kernel, kblock = self.kernel(spec, src.dtype, dst_dtype, wide, bricks)
            src_buf = launch.host_buffer(rt, src, write=False)
            if bricks:
                src4 = src.reshape(src.shape[:3] + (-1,))
                copy, src_buf, ev = layout.brick_copy(rt, src4, src_buf)
                ev.wait()
                stats.details["brick_seconds"] = (
                    stats.details.get("brick_seconds", 0.0)
                    + (ev.profile.end - ev.profile.start) * 1e-9
                )
                working += copy.nbytes
            stats.details["input_layout"] = "bricks" if bricks else "c"
            dst_buf = launch.host_buffer(rt, staging, write=True)
            block_buf = launch.constant_buffer(rt, kblock)
            event = launch.launch_warp(
                rt,
                kernel,
                self.variant,
                src_buf,
                dst_buf,
                block_buf,
                src_shape=src.shape[2::-1],
                src_offset=offset,
                src_full=full,
                dst_shape=staging.shape[2::-1],
                dst_first=_first_xyz(first),
                n_in=tuple(spec.map.scale),
                cval=spec.cval,
                det_scale=spec.map.det_scale,
            )
            event.wait()
            stats.kernel_seconds += (event.profile.end - event.profile.start) * 1e-9
            launch.sync_to_host(rt, dst_buf, staging)
        if not direct:
            dst[...] = staging if dst.dtype == staging.dtype else staging.astype(dst.dtype)
        stats.peak_working_bytes = max(stats.peak_working_bytes, working)


def make_runner(
    backend: str = "opencl", device=None, variant: str = "row", input_layout: str = "auto"
):
    """The runner of a backend: `OpenCLRunner(device, variant, input_layout)` or
    `NumpyRunner()`."""
    if backend == "opencl":
        return OpenCLRunner(device, variant, input_layout)
    layout.check_layout(input_layout)
    return NumpyRunner()
