"""One small launcher per kernel: buffers in, arguments set, event out."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import pool
from .opencl import Runtime

CL_TYPES = {
    np.dtype(np.uint8): "uchar",
    np.dtype(np.int8): "char",
    np.dtype(np.uint16): "ushort",
    np.dtype(np.int16): "short",
    np.dtype(np.uint32): "uint",
    np.dtype(np.int32): "int",
    np.dtype(np.float16): "half",
    np.dtype(np.float32): "float",
    np.dtype(np.float64): "double",
}
CUBIC_PAD = 12
"""Edge voxels padding order 3's B-spline coefficients on each side (`CUBIC_PAD` in warp.cl)."""
CUBIC_REACH = 2
"""Coefficients beyond the input the cubic sampler can read, per side: the input box rule
keeps the continuous index f in [-1/2, n - 1/2] (warp.cl, `BOX_RULE`: constant mode tests
it, nearest clamps into it, and without `INDEX_BOX` the cube maps inside it), and the
stencil's taps are floor(f) - 1 .. floor(f) + 2, so indices -2 .. n + 1."""
VARIANTS = ("row", "voxel")
ROW_LANES = 8
"""Output voxels per step of the row kernel, its float8 lanes (`VW` in warp.cl)."""
PREFILTER_LANES = 16
"""Lines per prefilter work-item, its 16-wide vectors (`PREFILTER_LANES` in prefilter.cl).
`CUBIC_PAD`, `ROW_LANES` and `PREFILTER_LANES` reach every kernel build as `-D` defines
(`opencl.shared_defines`); the .cl files hold the same values as fallbacks."""
PREFILTER_RUN = 128
"""Adjacent lines per work-item of the prefilter's z pass (`PREFILTER_RUN` in prefilter.cl):
each recursion step reads and writes 128 contiguous values of a plane (measured A/B against
64: the z pass 1.1-1.5x at 128³-384³; 256: no faster, fewer work-items)."""
PREFILTER_STREAM_BYTES = 32 << 20
"""Coefficient volumes of at least this many bytes are streamed to memory by the prefilter's
yx pass (`PREFILTER_NT_STORES` in prefilter.cl: no read of the lines for ownership first);
smaller ones are stored plainly and stay in the cache for the sampler. Measured A/B, order 3
`warp()` (figure3) streamed against plain, interleaved: 0.90x at 128³ (14 MB), 0.94x at 96³,
1.0x at 144³-160³ (19-25 MB), 1.02-1.04x at 192³ (40 MB), 1.03-1.09x at 256³ (88 MB),
1.05-1.07x at 320³."""
PREFILTER_GROUP = 4
"""Prefilter work-items per work-group: PoCL's default puts a 128³ volume's 1,520 lines in
one group, run by one core (37 ms; with 4: 19 ms)."""
ROW_LOCAL = (4, 8)
"""Row variant work-group: a tile of 4 x 8 output rows (y, z), run by one thread, so that
neighbouring rows, which read neighbouring input, share the cache (measured by
`birffd bench`'s work-group sweep: 1.3-1.6x faster than single rows)."""
VOXEL_LOCAL = 16


def device_dtype(rt: Runtime, dtype) -> np.dtype:
    """The dtype a buffer of `dtype` uses on the device (float64 -> float32 without fp64)."""
    dtype = np.dtype(dtype)
    if dtype == np.bool_:
        return np.dtype(np.uint8)
    if dtype not in CL_TYPES:
        raise TypeError(
            f"unsupported dtype {dtype}; use one of " + ", ".join(str(d) for d in CL_TYPES)
        )
    if dtype == np.float64 and not rt.device.double_fp_config:
        return np.dtype(np.float32)
    return dtype


def type_defines(src: np.dtype, dst: np.dtype) -> dict:
    return {
        "SRC_T": CL_TYPES[src],
        "DST_T": CL_TYPES[dst],
        "SRC_HALF": int(src == np.float16),
        "DST_HALF": int(dst == np.float16),
        "SRC_FLOAT32": int(src == np.float32),
        "DST_FLOAT": int(dst.kind == "f" and dst != np.float16),
        "USE_FP64": int(np.dtype(np.float64) in (src, dst)),
    }


def cl_int4(*v: int) -> np.ndarray:
    """A pyopencl `int4` kernel argument of up to 4 ints (the rest 0)."""
    import pyopencl.cltypes as clt

    return clt.make_int4(*(list(v) + [0] * (4 - len(v))))


def _int2(x, y):
    import pyopencl.cltypes as clt

    return clt.make_int2(int(x), int(y))


def cl_float4(*v: float) -> np.ndarray:
    """A pyopencl `float4` kernel argument of up to 4 floats (the rest 0)."""
    import pyopencl.cltypes as clt

    return clt.make_float4(*(list(v) + [0.0] * (4 - len(v))))


def host_buffer(rt: Runtime, array: np.ndarray, write: bool):
    """A buffer over a C-contiguous host array, used in place by CPU devices."""
    import pyopencl as cl

    flags = cl.mem_flags.WRITE_ONLY if write else cl.mem_flags.READ_ONLY
    return cl.Buffer(rt.context, flags | cl.mem_flags.USE_HOST_PTR, hostbuf=array)


def scratch_buffer(rt: Runtime, array: np.ndarray):
    """A buffer over a C-contiguous host array that one kernel writes and the next reads."""
    import pyopencl as cl

    flags = cl.mem_flags.READ_WRITE | cl.mem_flags.USE_HOST_PTR
    return cl.Buffer(rt.context, flags, hostbuf=array)


def constant_buffer(rt: Runtime, values: np.ndarray):
    import pyopencl as cl

    arr = np.ascontiguousarray(values, dtype=np.float32)
    return cl.Buffer(rt.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=arr)


def sync_to_host(rt: Runtime, buf, array: np.ndarray) -> None:
    """Make a USE_HOST_PTR buffer's contents visible in `array` (a no-copy map on CPUs)."""
    import pyopencl as cl

    mapped, _ = cl.enqueue_map_buffer(
        rt.queue, buf, cl.map_flags.READ, 0, array.shape, array.dtype, is_blocking=True
    )
    if mapped.ctypes.data != array.ctypes.data:
        array[...] = mapped
    del mapped


def warp_kernel(
    rt: Runtime,
    *,
    variant: str,
    order: int,
    mode: str,
    mass_preserving: bool,
    channels: int,
    quadric_axis: int,
    affine_mask: int,
    wide_index: bool,
    src_dtype,
    dst_dtype,
    chain: int = 0,
    index_map: bool = False,
    index_box: bool = False,
    stage_defines: dict | None = None,
):
    """The warp kernel for these options; `chain`, `index_map`, `index_box` and
    `stage_defines` come from the `WarpMap` (stages after the first, general index map,
    input-box test, stage 0's kind and cells: `WarpMap.stage_defines()`)."""
    defines = {
        "AFFINE_MASK": affine_mask,
        "WIDE_INDEX": int(wide_index),
        "ORDER": order,
        "MODE_NEAREST": int(mode == "nearest"),
        "MASS_PRESERVING": int(mass_preserving),
        "CHANNELS": channels,
        "QUADRIC_AXIS": quadric_axis,
        "CHAIN": int(chain),
        "INDEX_MAP": int(index_map),
        "INDEX_BOX": int(index_box),
        **(stage_defines or {}),
        **type_defines(np.dtype(src_dtype), np.dtype(dst_dtype)),
    }
    return rt.kernel("warp", f"warp_{variant}", defines)


def launch_warp(
    rt: Runtime,
    kernel,
    variant: str,
    src_buf,
    dst_buf,
    block_buf,
    *,
    src_shape,
    src_offset,
    src_full,
    dst_shape,
    dst_first=(0, 0, 0),
    n_in,
    cval: float,
    det_scale: float,
    local_size=None,
):
    """Enqueue one warp over an output box of `dst_shape` voxels starting at `dst_first` in
    the block's output-index frame. All shapes and offsets are `(x, y, z)`. `local_size`:
    the voxel variant's work-group along x, or the row variant's `(y, z)` tile of rows (an
    int: rows along y)."""
    nx, ny, nz = dst_shape[:3]
    if variant == "voxel":
        lx = local_size or VOXEL_LOCAL
        gsize = (-(-nx // lx) * lx, ny, nz)
        lsize = (lx, 1, 1)
    else:
        local = local_size or ROW_LOCAL
        ly, lz = (local, 1) if isinstance(local, int | np.integer) else local
        ly, lz = max(1, min(ly, ny)), max(1, min(lz, nz))
        gsize, lsize = (-(-ny // ly) * ly, -(-nz // lz) * lz), (ly, lz)
    return kernel(
        rt.queue,
        gsize,
        lsize,
        src_buf,
        dst_buf,
        block_buf,
        cl_int4(*src_shape),
        cl_int4(*src_offset),
        cl_int4(*src_full),
        cl_int4(*dst_shape[:3]),
        cl_int4(*dst_first),
        cl_float4(*n_in),
        np.float32(cval),
        np.float32(det_scale),
    )


def launch_jacobian(
    rt: Runtime,
    quadric_axis: int,
    dst_buf,
    block_buf,
    *,
    dst_shape,
    cval: float,
    det_scale: float,
    chain: int = 0,
    affine_mask: int = 0,
    stage_defines: dict | None = None,
):
    kernel = rt.kernel(
        "warp",
        "jacobian_voxel",
        {
            "QUADRIC_AXIS": quadric_axis,
            "ORDER": 1,
            "DST_FLOAT": 1,
            "MASS_PRESERVING": 1,
            "CHAIN": int(chain),
            "AFFINE_MASK": affine_mask,
            **(stage_defines or {}),
        },
    )
    nx, ny, nz = dst_shape
    return kernel(
        rt.queue,
        (nx, ny, nz),
        None,
        dst_buf,
        block_buf,
        cl_int4(*dst_shape),
        np.float32(cval),
        np.float32(det_scale),
    )


def launch_points(
    rt: Runtime, name: str, quadric_axis: int, src: np.ndarray, coeffs: np.ndarray
) -> np.ndarray:
    """Run `inverse_points` or `forward_points` on float32 `(n, 3)` points."""
    src = np.ascontiguousarray(src, dtype=np.float32)
    dst = np.empty_like(src)
    n = len(src)
    if n == 0:
        return dst
    kernel = rt.kernel("points", name, {"QUADRIC_AXIS": quadric_axis})
    src_buf = host_buffer(rt, src, write=False)
    dst_buf = host_buffer(rt, dst, write=True)
    coeff_buf = constant_buffer(rt, coeffs)
    kernel(rt.queue, (n,), None, src_buf, dst_buf, coeff_buf, np.int32(n))
    sync_to_host(rt, dst_buf, dst)
    return dst


def launch_lattice_points(
    rt: Runtime, name: str, src: np.ndarray, coeffs: np.ndarray, cells, kind: int | None = None
) -> np.ndarray:
    """Run `lattice_inverse_points` (`kind` given) or `lattice_forward_points` on float32
    `(n, 3)` points, 8 a work-item."""
    src = np.ascontiguousarray(src, dtype=np.float32)
    dst = np.empty_like(src)
    n = len(src)
    if n == 0:
        return dst
    kernel = rt.kernel("points", name, {})
    src_buf = host_buffer(rt, src, write=False)
    dst_buf = host_buffer(rt, dst, write=True)
    coeff_buf = constant_buffer(rt, coeffs)
    head = () if kind is None else (np.int32(kind),)
    sizes = tuple(np.int32(c) for c in cells)
    kernel(rt.queue, ((n + 7) // 8,), None, src_buf, dst_buf, coeff_buf, *head, *sizes, np.int32(n))
    sync_to_host(rt, dst_buf, dst)
    return dst


PREFILTER_FLOAT32_ERROR = 284.0
"""Largest error of the float32 prefilter passes' coefficients, in float32 epsilons of
max|input| (against exact arithmetic; the double passes: 0.5 eps32 |c| + 1e-12 max|c|).
Derived with u = eps32 / 2, r = |z| = 2 - sqrt(3), X the pass's largest input: the
causal values are at most 6X / (1 - r) = 8.2X, each step's roundings (6x, z y, the sum)
at most u (6X + r 8.2X + 8.2X) = 16.4uX, carried on by the recursion's geometric series
1 / (1 - r): 22.4uX, the initial value's 24-term sum 27.6uX (the larger); the
anticausal values are at most 3X (the line gain), a step's roundings u (r 11.2X + 3X) =
6uX, 8.2uX carried on, plus r / (1 - r) = 0.37 of the causal errors, 10.1uX: 20uX per
pass (18.3, rounded up). The passes' inputs grow by the line gain 3 (X, 3X, 9X) and
every later pass carries an earlier one's error times 3: 20u (9 + 3 * 3 + 9) X = 270
eps32 X, and the final rounding to float32 0.5 eps32 27X: 284. Measured against
scipy: 75 for a checkerboard (the gains' worst case), 12 for uniform noise."""


def needed_box(shape, pads, reach: int | None) -> tuple[tuple[int, int], ...]:
    """Per padded axis (z, y, x) of `shape`, the `[lo, hi)` range of coefficients within
    `reach` voxels of the input (`pads` its `(lo, hi)` padding per axis); all of it for
    `reach` None."""
    if reach is None:
        return tuple((0, n) for n in shape)
    if reach < 0:
        raise ValueError(f"reach must be >= 0, got {reach}")
    return tuple(
        (max(0, lo - reach), min(n, n - hi + reach))
        for n, (lo, hi) in zip(shape, pads, strict=True)
    )


class PrefilterGrid(NamedTuple):
    """Where the prefilter's passes run (`prefilter_grid`), in padded indices: the input's
    `(nz, ny, nx, nc)` shape, its `(lo, hi)` padding per axis (z, y, x), the padded
    `(nzp, nyp, nxp, nc)` shape, the columns the z pass filters `(x0, x1, y0, y1)` and the
    coefficients computed `(y_lo, y_hi, z_lo, z_hi)` (`needed_box`)."""

    src_shape: tuple
    pads: tuple
    shape: tuple
    cols: tuple
    need: tuple


def prefilter_grid(src_shape, pad=CUBIC_PAD, reach: int | None = None) -> PrefilterGrid:
    """The prefilter's grid for `(z, y, x, c)` input of `src_shape`, `pad` and `reach` as
    for `cubic_coefficients`."""
    nz, ny, nx, nc = (int(n) for n in src_shape)
    pads = tuple((pad, pad) for _ in range(3)) if np.ndim(pad) == 0 else tuple(map(tuple, pad))
    shape = tuple(n + lo + hi for n, (lo, hi) in zip((nz, ny, nx), pads, strict=True)) + (nc,)
    (zlo, zhi), (ylo, yhi), _ = needed_box(shape[:3], pads, reach)
    if reach is None:  # every column computed: no copies
        cols = (0, shape[2], 0, shape[1])
    else:
        cols = (pads[2][0], pads[2][0] + nx, pads[1][0], pads[1][0] + ny)
    return PrefilterGrid((nz, ny, nx, nc), pads, shape, cols, (ylo, yhi, zlo, zhi))


def prefilter_defines(
    rt: Runtime, src_dtype, float32_passes: bool = False, shape: tuple | None = None
) -> dict:
    """The prefilter's build defines for input of `src_dtype` (a device dtype): double work
    and arithmetic where the device has fp64, unless `float32_passes`; streaming output
    stores for a coefficient volume of `shape` (the padded shape; None: any) of at least
    `PREFILTER_STREAM_BYTES`."""
    fp64 = bool(rt.device.double_fp_config) and not float32_passes
    stream = shape is None or 4 * int(np.prod(shape)) >= PREFILTER_STREAM_BYTES
    return {
        **type_defines(np.dtype(src_dtype), np.dtype(np.float32)),
        "USE_FP64": int(fp64),
        "PREFILTER_NT_STORES": int(stream),
    }


def launch_prefilter_z(rt: Runtime, kernel, grid: PrefilterGrid, src_buf, work_buf, *extra):
    """Enqueue `prefilter_z` (or a kernel with its grid and arguments, `extra` after them)
    over `grid`: one work-item per `PREFILTER_RUN` columns, `PREFILTER_GROUP` a group."""
    nzp, nyp, nxp, nc = grid.shape
    cols, lines = grid.cols, PREFILTER_GROUP
    nx, ny, nz = grid.src_shape[2], grid.src_shape[1], grid.src_shape[0]
    return kernel(
        rt.queue,
        (-(-(cols[1] - cols[0]) * nc // PREFILTER_RUN), -(-(cols[3] - cols[2]) // lines) * lines),
        (1, lines),
        src_buf,
        work_buf,
        cl_int4(nx, ny, nz, nc),
        cl_int4(nxp, nyp, nzp, nc),
        cl_int4(grid.pads[2][0], grid.pads[1][0], grid.pads[0][0]),
        cl_int4(*cols),
        np.int32(grid.need[2]),
        *extra,
    )


def launch_prefilter_yx(
    rt: Runtime, kernel, grid: PrefilterGrid, work_buf, dst_buf, status_buf, *extra
):
    """Enqueue `prefilter_yx` (or a kernel with its grid and arguments, `extra` after them)
    over `grid`: one work-item per padded z plane."""
    nzp, nyp, nxp, nc = grid.shape
    return kernel(
        rt.queue,
        (nzp,),
        (1,),
        work_buf,
        dst_buf,
        cl_int4(nxp, nyp, nzp, nc),
        status_buf,
        cl_int4(*grid.cols),
        cl_int4(*grid.need),
        *extra,
    )


def cubic_coefficients(
    rt: Runtime,
    data: np.ndarray,
    pad=CUBIC_PAD,
    reach: int | None = None,
    float32_passes: bool = False,
) -> tuple[np.ndarray, bool]:
    """Cubic B-spline coefficients of `(z, y, x, c)` data on the device, padded with edge
    values: float32. `pad` is voxels per side, or `((z_lo, z_hi), (y_lo, y_hi), (x_lo,
    x_hi))` as for `numpy.pad`. With `reach` (`CUBIC_REACH` for `warp()`), only the
    coefficients within `reach` voxels of the input (`needed_box`) are computed, bitwise
    the same as without it; the planes and rows beyond it are zero (x rows are filtered
    whole, so their padding holds its true values). The passes then skip the lines nothing
    reads: the z pass filters the input's columns only (the padding's are copies of the
    edge's), the y pass the needed planes, the x pass their needed rows. With
    `float32_passes` (as on a device without fp64) the work volume and arithmetic are
    float32, within `PREFILTER_FLOAT32_ERROR` float32 epsilons of max|input| (1.1-1.13x
    faster end to end for an order 3 warp at 256³; `warp()` keeps the double passes, whose
    coefficients Dask blocks and the benchmark's launcher reproduce bitwise); where the
    float32 intermediates (up to 74 max|input|) overflow, the passes run again in double.

    Three line-filter passes (z from the input, y in place, x into the output) over a
    work volume in double where the device supports it (8 bytes per padded voxel, else
    in place in float32); `warp.cubic_coefficients` is the float64 mirror. Returns the
    coefficients and whether all of them are finite (false for NaN or inf input, or
    coefficients beyond the float32 range)."""
    import pyopencl as cl

    src = np.ascontiguousarray(data, dtype=device_dtype(rt, data.dtype))
    grid = prefilter_grid(src.shape, pad, reach)
    out = pool.empty(grid.shape, np.float32)
    defines = prefilter_defines(rt, src.dtype, float32_passes, grid.shape)
    src_buf = host_buffer(rt, src, write=False)
    dst_buf = host_buffer(rt, out, write=True)
    scratch = pool.empty(out.shape, np.float64 if defines["USE_FP64"] else np.float32)
    work = scratch_buffer(rt, scratch)
    kz = rt.kernel("prefilter", "prefilter_z", defines)
    kyx = rt.kernel("prefilter", "prefilter_yx", defines)
    launch_prefilter_z(rt, kz, grid, src_buf, work)
    status = np.zeros(1, np.int32)
    status_buf = cl.Buffer(
        rt.context, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR, hostbuf=status
    )
    launch_prefilter_yx(rt, kyx, grid, work, dst_buf, status_buf)
    cl.enqueue_copy(rt.queue, status, status_buf)
    work.release()
    sync_to_host(rt, dst_buf, out)
    if status[0] and float32_passes and rt.device.double_fp_config:
        # a float32 intermediate overflowed (or the input is not finite): in double
        return cubic_coefficients(rt, data, pad, reach)
    return out, not status[0]


def launch_copy(rt: Runtime, src_buf, dst_buf, n: int):
    kernel = rt.kernel("copy", "copy_elements")
    return kernel(rt.queue, (n,), None, src_buf, dst_buf)


def launch_gather_probe(
    rt: Runtime, src_buf, dst_buf, n: int, m: np.ndarray, scatter: bool, brick: int = 1
):
    """The gather probe (kernels/probe.cl) over an `n`³ float32 volume, `n` a power of
    two; `m` the 16 floats of its affine map (see the kernel); the input stored in bricks
    of edge `brick` (a power of two; 1: C order)."""
    import pyopencl.cltypes as clt

    if n < 8 or n & (n - 1):
        raise ValueError(f"the gather probe needs a power of two >= 8, got {n}")
    if brick < 1 or brick > n or brick & (brick - 1):
        raise ValueError(f"the probe's bricks need a power-of-two edge <= {n}, got {brick}")
    kernel = rt.kernel("probe", "gather_probe")
    vec = clt.make_float16(*[float(v) for v in np.asarray(m, np.float32).ravel()])
    lz = 4
    return kernel(
        rt.queue,
        (n, n),
        (1, lz),
        src_buf,
        dst_buf,
        np.int32(n.bit_length() - 1),
        vec,
        np.int32(bool(scatter)),
        np.int32(brick.bit_length() - 1),
    )


YX_FLOOR_STAGES = ("conversion", "y round trip", "x transposes")
"""What `prefilter_yx_floor`'s stages 0, 1, 2 add (kernels/probe.cl): the needed rows
converted to float32, then the y pass's round trip before it, then the x pass's transposes."""


def launch_prefilter_z_floor(
    rt: Runtime, defines: dict, grid: PrefilterGrid, src_buf, work_buf, back: bool = False
):
    """The z pass's floor (`prefilter_z_floor`, kernels/probe.cl) over `grid`, enqueued as
    `prefilter_z` is (`defines`: `prefilter_defines`); with `back`, the anticausal sweep's
    round trip too."""
    kernel = rt.kernel("probe", "prefilter_z_floor", defines)
    return launch_prefilter_z(rt, kernel, grid, src_buf, work_buf, np.int32(bool(back)))


def launch_prefilter_yx_floor(
    rt: Runtime, defines: dict, grid: PrefilterGrid, work_buf, dst_buf, status_buf, stage: int
):
    """The yx pass's floor (`prefilter_yx_floor`, kernels/probe.cl) over `grid`, enqueued as
    `prefilter_yx` is, at `stage` (an index of `YX_FLOOR_STAGES`)."""
    if stage not in range(len(YX_FLOOR_STAGES)):
        raise ValueError(f"the yx floor's stage is 0 to {len(YX_FLOOR_STAGES) - 1}, got {stage}")
    kernel = rt.kernel("probe", "prefilter_yx_floor", defines)
    return launch_prefilter_yx(rt, kernel, grid, work_buf, dst_buf, status_buf, np.int32(stage))


def launch_raycast(rt: Runtime, kernel, bufs, occ, setup, src_full, local=(8, 8)):
    """Enqueue the marcher (raycast.cl) over the image: `bufs` are the source, image,
    sample counts, depths, constant block, transfer table, input and frame empty-space flags;
    `occ` is `(input flags' (x, y, z) dims, frame flags' dims, frame flags' origin)`;
    `setup` an `engine.raycast.RenderSetup` (rays in frame-index coordinates); `src_full`
    the source's `(x, y, z)` shape."""
    w, h = setup.size
    r = setup.to_frame
    ri = np.linalg.inv(r)
    lo, scale, n = setup.transfer.range_args()
    sign = setup.face_sign if setup.face_sign is not None else np.ones(3)
    vectors = [
        (*setup.eye, float(setup.parallel)),
        setup.p00 if setup.parallel else setup.p00 - setup.eye,
        setup.du,
        setup.dv,
        setup.forward,
        *r,  # rows: world gradient = R^T g
        *ri.T,  # columns of R^-1: world direction = R^-1 d
        setup.box[0],
        setup.box[1],
        sign,
        setup.n_in,
        (lo, scale, n, setup.transfer.iso_value),
        setup.background,
    ]
    lx, ly = local
    return kernel(
        rt.queue,
        (-(-w // lx) * lx, -(-h // ly) * ly),
        (lx, ly),
        *bufs[:7],
        cl_int4(*occ[0]),
        bufs[7],
        cl_int4(*occ[1]),
        cl_float4(*(float(v) for v in occ[2])),
        cl_int4(*src_full),
        _int2(w, h),
        *(cl_float4(*(float(x) for x in v)) for v in vectors),
        np.float32(setup.step),
        np.float32(setup.ert_alpha),
    )
