"""The input block's layout for the order 0 and 1 samplers: C order or bricks.

A bend whose output rows cross input rows and planes makes the samplers' 8 gathers per
voxel land on many cache lines; stored in small bricks (kernels/brick.cl) the same
neighbourhood spans fewer lines. The bricked copy is built on the device per input block
(`brick_copy`, its cost inside the warp's time) and used only where the map asks for it:
`choose` reads how fast the input position leaves its input row per output voxel along a
row (the map's Jacobian by finite differences at a few points, float64) and how many output
voxels sample the input per input voxel (the copy's cost is per input voxel, its gain per
sampled output voxel), so the identity, maps that keep their rows and maps that sample
little of their input (the paper's nets: a quarter of their box) keep C order. Results are
bitwise those of C order: the same elements, weights and sums, only their addresses differ.
"""

from __future__ import annotations

import numpy as np

from . import launch, pool
from .spec import WarpSpec

LAYOUTS = ("auto", "c", "bricks")
"""`warp(..., input_layout=)`: chosen from the map, C order always, bricks always."""
BRICK_LOG2 = (3, 2, 2)
"""log2 of a brick's edges (x, y, z): 8 x 4 x 4 voxels (512 bytes of float32)."""
OFF_ROW_THRESHOLD = 0.06
"""Bricks when the median number of input rows and planes an output row crosses per
output voxel, `off_row_speed`, is at least this (the identity: 0; measured at 256³, one
process: bricks ÷ C order end to end 0.78 at 0.013, 0.90 at 0.026, 1.04 at 0.05, 1.15 at
0.10), ..."""
SAMPLED_THRESHOLD = 0.5
"""... and `sampled_share` is at least this: the copy costs about 1 ns per input voxel and
saves about 3 ns per sampled output voxel at 0.1 (256³, load 3.5), so 0.5 leaves a margin
(figure3: 0.26, bricks 0.95-0.98x of C order end to end; tilted_net: 0.86, 1.1x)."""
SAMPLES = 7
"""Points per axis of the output grid at which `off_row_speed` differentiates the map."""


def _points(spec: WarpSpec, samples: int) -> np.ndarray:
    """`samples`³ output-index points `(n, 3)`, at the centres of a regular split."""
    shape = np.asarray(spec.out_grid.size_xyz, float)
    axes = [(np.arange(samples) + 0.5) * n / samples - 0.5 for n in shape]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def off_row_speed(spec: WarpSpec, samples: int = SAMPLES) -> float:
    """Median over sample points that sample the input of `hypot(df_y/dx, df_z/dx)`: input
    rows and planes crossed per output voxel along an output row (`f` the continuous input
    index, `x` the output index; float64 finite differences of one voxel). 0 where no
    sample point samples the input."""
    x = _points(spec, samples)
    _, f0, ok0 = spec.map.params(x, spec.mode)
    _, f1, ok1 = spec.map.params(x + [1.0, 0.0, 0.0], spec.mode)
    ok = ok0 & ok1 & np.all(np.isfinite(f0) & np.isfinite(f1), axis=1)
    if not np.any(ok):
        return 0.0
    d = f1[ok] - f0[ok]
    return float(np.median(np.hypot(d[:, 1], d[:, 2])))


def sampled_share(spec: WarpSpec, samples: int = SAMPLES) -> float:
    """Output voxels that sample the input per input voxel: the share of `samples`³ output
    points that do, times output voxels over input voxels."""
    x = _points(spec, samples)
    ok = spec.map.params(x, spec.mode)[2]
    out_voxels = np.prod(spec.out_grid.size_xyz.astype(float))
    return float(np.mean(ok) * out_voxels / np.prod(spec.in_grid.size_xyz.astype(float)))


def check_layout(layout: str) -> None:
    """Refuse an unknown `input_layout`."""
    if layout not in LAYOUTS:
        raise ValueError(f"input_layout must be one of {LAYOUTS}, got {layout!r}")


def choose(spec: WarpSpec, layout: str = "auto") -> str:
    """`"c"` or `"bricks"` for this spec: `layout` itself unless it is `"auto"` (then bricks
    where both `off_row_speed` and `sampled_share` reach their thresholds); bricks only
    for orders 0 and 1 (order 3's stencil reads its coefficients at fixed C-order offsets)."""
    check_layout(layout)
    if spec.order == 3:
        return "c"
    if layout != "auto":
        return layout
    if off_row_speed(spec) < OFF_ROW_THRESHOLD or sampled_share(spec) < SAMPLED_THRESHOLD:
        return "c"
    return "bricks"


def brick_defines(log2=None) -> dict:
    """The -D defines of the bricked layout (kernels/brick.cl; `log2` default `BRICK_LOG2`)."""
    log2 = BRICK_LOG2 if log2 is None else log2
    return dict(zip(("BRICK_X", "BRICK_Y", "BRICK_Z"), (int(b) for b in log2), strict=True))


def bricked_size(shape_zyx, log2=None) -> int:
    """Voxels of the bricked copy of a block `(z, y, x)`: each axis rounded up to whole
    bricks (the memory cost over C order; no halo: each trilinear corner is addressed on its
    own, across brick borders too)."""
    log2 = BRICK_LOG2 if log2 is None else log2
    bx, by, bz = (1 << b for b in log2)
    nz, ny, nx = shape_zyx
    return (-(-nx // bx) * bx) * (-(-ny // by) * by) * (-(-nz // bz) * bz)


def brick_copy(rt, src: np.ndarray, src_buf, log2=None):
    """The bricked copy of the C-order block `src` `(z, y, x, c)` (in the device buffer
    `src_buf`), built on the device: `(host array, buffer, event)`."""
    log2 = BRICK_LOG2 if log2 is None else log2
    nz, ny, nx, nc = src.shape
    dst = pool.empty((bricked_size((nz, ny, nx), log2) * nc,), src.dtype)
    dst_buf = launch.scratch_buffer(rt, dst)  # written here, read by the warp
    elem = {1: "uchar", 2: "ushort", 4: "uint", 8: "ulong"}[src.dtype.itemsize]
    kernel = rt.kernel(
        "brick",
        "brick_copy",
        {"BRICK_COPY": 1, "ELEM_T": elem, "CHANNELS": nc, **brick_defines(log2)},
    )
    event = kernel(rt.queue, (ny, nz), None, src_buf, dst_buf, launch.cl_int4(nx, ny, nz))
    return dst, dst_buf, event
