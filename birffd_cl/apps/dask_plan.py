"""Planning an out-of-core warp: the output's blocks and the input box each one reads.

The closed-form inverse makes output blocks independent, and the input box a block reads
is known before anything runs: `BlockRegionFinder` samples φ on a parameter lattice (the
slab `RegionFinder`'s rule, applied along the three output axes, then refined), mode
nearest samples the exact inverse on the block (`_nearest_box`), and order 3 reads
`CUBIC_MARGIN` voxels more for its local prefilter. `plan_blocks` turns dask-style chunks
into `BlockPlan`s, splitting a block whose region would cost too much into z slabs; the
tasks that run them are `birffd_cl.apps.distributed`'s. Nothing here needs Dask.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..core.grid import Grid
from ..engine import layout
from ..engine.launch import CUBIC_PAD
from ..engine.spec import WarpSpec
from ..engine.warp import REGION_SAMPLES, RegionFinder
from ..engine.warpmap import WarpMap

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


@dataclass(frozen=True)
class Settings:
    """What every block task of one warp shares (small and picklable: no OpenCL state):
    the `WarpSpec`, the input dtype, the backend and the device."""

    spec: WarpSpec
    in_dtype: str
    backend: str
    device: str | None

    def __getattr__(self, name):
        """`ffd`, `wmap`, `in_grid`, `out_grid`, `order`, `mode`, `cval`, `channels`: the
        spec's (`deformation`, `map` and the same names)."""
        attr = _FROM_SPEC.get(name)  # before `self.spec`: unpickling asks for names first
        if attr is None:
            raise AttributeError(name)
        return getattr(self.spec, attr)

    @property
    def out_dtype(self) -> str:
        return self.spec.out_dtype.str

    @cached_property
    def input_layout(self) -> str:
        """The layout a block task's runner stores its input in: `"bricks"` where the
        OpenCL runner's `"auto"` picks them (`layout.choose`), else `"c"`."""
        return layout.choose(self.spec) if self.backend == "opencl" else "c"


_FROM_SPEC = {
    "ffd": "deformation",
    "wmap": "map",
    **{k: k for k in ("in_grid", "out_grid", "order", "mode", "cval", "channels")},
}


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
        return tuple(
            slice(lo, hi) for lo, hi in zip(self.read_lo[::-1], self.read_hi[::-1], strict=True)
        )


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
        _, self.index, self.reaches, _ = self._lattice(np.zeros(3), np.ones(3), REGION_SAMPLES, 1.0)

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
            reaches = np.array(
                [
                    factor
                    * sum(
                        float(np.nanmax(np.abs(np.diff(idx[..., c], axis=a)), initial=0.0))
                        for a in range(3)
                    )
                    + 1.0
                    for c in range(3)
                ]
            )
        return params.reshape(-1, 3), idx.reshape(-1, 3), reaches, (phi - plo) / (m - 1)


def _nearest_box(settings: Settings, start, shape, stencil):
    """Input box of a block in mode nearest, from the exact inverse sampled on the block
    every `NEAREST_STRIDE` voxels (faces included), widened by the largest parameter
    step between samples; an axis whose samples leave [-1, 2] is read whole."""
    axes = [
        np.unique(np.r_[np.arange(s, s + k, NEAREST_STRIDE), s + k - 1])
        for s, k in zip(start, shape, strict=True)
    ]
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
    """Bytes a block task holds at once for its input: the region, plus order 3's filter
    buffers (float64 on the numpy backend) or, where the runner bricks it, the bricked
    copy (`layout.bricked_size` voxels, live with the region during the warp)."""
    if plan.read_lo is None:
        return 0
    box = np.subtract(plan.read_hi, plan.read_lo)
    item = np.dtype(settings.in_dtype).itemsize
    voxels = int(np.prod(box))
    per = item + (28 if settings.order == 3 else 0)
    bricked = 0
    if settings.input_layout == "bricks":
        bricked = layout.bricked_size(tuple(int(v) for v in box[::-1])) * item
    return (voxels * per + bricked) * settings.channels


def plan_blocks(settings: Settings, chunks, max_region_bytes: int | None = None) -> list[BlockPlan]:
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
        if settings.wmap.identity_outside:  # voxels off the lattice read their own point
            n = settings.in_grid.size_xyz.astype(int)
            box = ((0, 0, 0), tuple(int(v) for v in n))
        elif finder is not None:
            box = finder.box(start, shape)
        else:
            box = _nearest_box(settings, start, shape, stencil)
        if box is None:
            return BlockPlan(index, start, shape, None, None, None, None)
        rlo, rhi = _read_box(settings, *box)
        return BlockPlan(index, start, shape, box[0], box[1], rlo, rhi)

    def split(plan):
        if (
            max_region_bytes is None
            or plan.shape[0] < 2
            or _read_cost(settings, plan) <= max_region_bytes
        ):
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
                plan = BlockPlan(
                    plan.index,
                    start,
                    shape,
                    plan.lo,
                    plan.hi,
                    plan.read_lo,
                    plan.read_hi,
                    parts=parts,
                )
        plans.append(plan)
    return plans


def _make_settings(
    shape, dtype, ffd, *, spacing, origin, backend, device, direction=None, **options
) -> Settings:
    """The `Settings` of a warp of an input of `shape`/`dtype`; `options` are
    `WarpSpec.for_array`'s (order, mode, cval, output grid, output_dtype)."""
    if device is not None and not isinstance(device, str):
        raise TypeError(
            "device must be a device spec string such as '0:0' (a pyopencl "
            "Device cannot travel to workers)"
        )
    if len(shape) not in (3, 4):
        raise ValueError(f"volume must be (z, y, x) or (z, y, x, c), got shape {shape}")
    in_grid = Grid(
        shape[:3], 1.0 if spacing is None else spacing, 0.0 if origin is None else origin, direction
    )
    spec = WarpSpec.for_array(ffd, in_grid, shape, dtype, backend=backend, **options)
    return Settings(spec=spec, in_dtype=np.dtype(dtype).str, backend=backend, device=device)


def _pieces(plan: BlockPlan, chunks) -> tuple[list, tuple]:
    """Input chunk indices overlapping the read box, and (chunk slice, region slice) pairs."""
    idx_lists, sl_lists = [], []
    for a in range(3):
        lo, hi = plan.read_lo[2 - a], plan.read_hi[2 - a]
        b = np.r_[0, np.cumsum(chunks[a])].astype(int)
        first = int(np.searchsorted(b, lo, side="right") - 1)
        last = int(np.searchsorted(b, hi, side="left") - 1)
        idx_lists.append(list(range(first, last + 1)))
        sl_lists.append(
            [
                (
                    slice(max(lo, b[i]) - b[i], min(hi, b[i + 1]) - b[i]),
                    slice(max(lo, b[i]) - lo, min(hi, b[i + 1]) - lo),
                )
                for i in range(first, last + 1)
            ]
        )
    indices, pieces = [], []
    for k in np.ndindex(*(len(v) for v in idx_lists)):
        indices.append(tuple(idx_lists[a][k[a]] for a in range(3)))
        sls = [sl_lists[a][k[a]] for a in range(3)]
        pieces.append((tuple(s[0] for s in sls), tuple(s[1] for s in sls)))
    return indices, tuple(pieces)
