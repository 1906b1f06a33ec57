"""Render a volume directly through a deformation: rays in world space, `φ⁻¹` per sample.

`raycast` binds the deformation to a frame (the grid the warp would write, `output_grid`;
the input grid itself without a deformation) with the warp's own `WarpMap`, so the kernel
(kernels/raycast.cl) undoes the chain per sample with warp.cl's `map_point`. The camera's
pixel rays are carried into the frame's index coordinates (`RenderSetup`), clipped to the
frame's box and, for one map at stage 0, to the deformed region's faces (planes: linear
along the ray; the quadric axis: quadratic), marched at `step` input voxels, front to back
with early ray termination (`ERT_ALPHA`). `raycast_reference.march` is the float64 mirror.

Images are `(H, W, 4)` float32 RGBA with premultiplied (associated) alpha, composited over
`background` (straight RGBA, premultiplied before use): colour channels are already
multiplied by alpha, as OpenEXR stores them. `mode="mip"` returns `(H, W)` float32 values,
NaN where a ray meets no sample of the (deformed) volume.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..core.camera import Camera, check_size
from ..core.grid import Grid, output_grid
from ..core.hints import Colour, Deformation, DeviceLike, Range, Size
from ..core.transfer import PRESETS, Transfer
from ..io.volume import Volume
from . import launch, warpmap
from .launch import CUBIC_PAD
from .spec import resolve

if TYPE_CHECKING:
    from .opencl import Runtime

MODES = ("composite", "mip", "iso", "labels")
RENDER_COMPOSITE, RENDER_MIP, RENDER_ISO, RENDER_LABELS = range(4)
ISO_REFINE = 6
SKIP_BLOCK_SHIFT = 3
SHARED_NAMES = (
    "RENDER_COMPOSITE",
    "RENDER_MIP",
    "RENDER_ISO",
    "RENDER_LABELS",
    "ISO_REFINE",
    "SKIP_BLOCK_SHIFT",
    "JITTER_SHIFT",
)
"""The constants every program build gets (`opencl.shared_defines`), raycast.cl's fallbacks."""
"""Empty-space blocks are 2**3 = 8 input voxels on a side (`SKIP_BLOCK_SHIFT` in raycast.cl)."""
"""Bisection steps that refine an iso hit between two samples (`ISO_REFINE` in raycast.cl)."""
ERT_ALPHA = 0.99
"""Accumulated opacity at which a composite ray stops (early ray termination)."""
BOX_MARGIN = 1.0
"""Voxels added around the output grid's box when clipping a deformed volume's rays (the
box of a chain's image is sampled, `Chain.bounds`)."""
LOCAL = (8, 8)
"""Work-group: a tile of 8 x 8 pixels, whose rays read neighbouring input."""
DEFAULT_SIZE = (1024, 768)
SETUP_OPTIONS = {
    "camera": None,
    "size": DEFAULT_SIZE,
    "mode": "composite",
    "transfer": None,
    "step": 0.5,
    "order": 1,
    "background": (0, 0, 0, 0),
    "shading": True,
    "window": None,
    "clim": None,
    "iso": None,
    "backend": "opencl",
    "jitter": True,
}
"""`raycast`'s rendering options and their defaults (`build_setup` takes the same)."""
EARLY_BIT = 1 << 31
JITTER_SHIFT = 8
"""A pixel's jitter is the top `32 - JITTER_SHIFT` bits of its hash over `2**24`: exact in
float32, in [0, 1) (raycast.cl's `pixel_jitter`)."""


def pixel_jitter(i, j, width: int) -> np.ndarray:
    """Start offsets in [0, 1) steps of pixels `(i, j)` (rows, columns) of an image `width`
    wide: the integer hash of `i * width + j` (multiply-add, xor-shift-multiply, raycast.cl's
    `pixel_jitter`, the same uint32 arithmetic) scaled to [0, 1)."""
    x = (np.asarray(i, np.uint64) * np.uint64(width) + np.asarray(j, np.uint64)).astype(np.uint32)
    with np.errstate(over="ignore"):
        x = x * np.uint32(0x9E3779B9) + np.uint32(0x632BE5AB)  # spread neighbours apart
        x = x ^ (x >> np.uint32(16))
        x = x * np.uint32(0x7FEB352D)
        x = x ^ (x >> np.uint32(15))
        x = x * np.uint32(0x846CA68B)
        x = x ^ (x >> np.uint32(16))
    return (x >> np.uint32(JITTER_SHIFT)).astype(np.float64) * 2.0 ** (JITTER_SHIFT - 32)


@dataclass
class RenderStats:
    """What renders did (summed over the calls that were given it)."""

    frame: Grid | None = None
    rays: int = 0
    early_rays: int = 0
    """Rays that ended before leaving the region: opaque (composite), or a hit."""
    samples: int = 0
    """Samples the rays stepped through (mapped; interpolated unless in an empty block)."""
    total_seconds: float = 0.0
    """End to end: options, binding, empty-space flags, kernel, copies."""
    kernel_seconds: float = 0.0
    depth: np.ndarray | None = None
    """The last render's depths `(H, W)` (`run_kernel`), for drawing nets over it."""
    """`frame`: the grid the last render's rays were marched in (the warp's output grid)."""

    @property
    def early_share(self) -> float:
        return self.early_rays / self.rays if self.rays else 0.0

    @property
    def msamples_per_second(self) -> float:
        return self.samples / self.kernel_seconds / 1e6 if self.kernel_seconds else 0.0

    def add_counts(self, counts: np.ndarray) -> None:
        counts = np.asarray(counts, dtype=np.uint32)
        self.rays += int(counts.size)
        self.samples += int((counts & ~np.uint32(EARLY_BIT)).sum(dtype=np.int64))
        self.early_rays += int(np.count_nonzero(counts & np.uint32(EARLY_BIT)))


@dataclass(frozen=True, eq=False)
class RenderSetup:
    """Everything the marcher needs, in the frame's index coordinates (float64)."""

    data: np.ndarray
    """`(z, y, x)` input values (order 3: padded B-spline coefficients, see `pad`)."""
    in_grid: Grid
    frame: Grid
    wmap: warpmap.WarpMap | None
    mode: str
    order: int
    step: float
    shading: bool
    transfer: Transfer
    table: np.ndarray
    """float32 RGBA table, opacity corrected for `step`."""
    background: np.ndarray
    """Premultiplied RGBA."""
    size: tuple[int, int]
    eye: np.ndarray
    p00: np.ndarray
    du: np.ndarray
    dv: np.ndarray
    forward: np.ndarray
    parallel: bool
    to_frame: np.ndarray
    """3x3 `R`: frame index displacement = `R @` world displacement."""
    box: tuple[np.ndarray, np.ndarray]
    face_sign: np.ndarray | None
    """Sign of `N + M` per axis inside stage 0's region (None: no face clipping)."""
    kblock: np.ndarray = field(default_factory=lambda: np.zeros(1))
    affine_mask: int = 0
    jitter: bool = False
    """Samples at `t_k = (k + u) * step`, `u = pixel_jitter(i, j)` (False: `u = 0`)."""

    @property
    def ert_alpha(self) -> float:
        return ERT_ALPHA

    @property
    def pad(self) -> int:
        return CUBIC_PAD if self.order == 3 else 0

    @property
    def n_in(self) -> np.ndarray:
        return np.ones(3) if self.wmap is None else np.asarray(self.wmap.scale, float)

    @property
    def n_box(self) -> np.ndarray:
        return self.in_grid.size_xyz

    @property
    def stage0(self) -> np.ndarray:
        """Stage 0's block as the kernel reads it (float64 values of the buffer)."""
        start = warpmap.STAGE_HEADER * self.wmap.stages + warpmap.INDEX_MAP_FLOATS
        return self.kblock[start : start + 72]

    def offsets(self) -> np.ndarray:
        """The march's start offsets `u` in [0, 1) steps, `(H*W,)` row-major."""
        w, h = self.size
        if not self.jitter:
            return np.zeros(w * h)
        jj, ii = np.meshgrid(np.arange(w), np.arange(h))
        return pixel_jitter(ii.ravel(), jj.ravel(), w)

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Start and unit direction `(H*W, 3)` of every pixel's ray (row-major)."""
        w, h = self.size
        jj, ii = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        p = self.p00 + jj.ravel()[:, None] * self.du + ii.ravel()[:, None] * self.dv
        if self.parallel:
            o, d = p, np.broadcast_to(self.forward, p.shape)
        else:
            o, d = np.broadcast_to(self.eye, p.shape), p - self.eye
        return np.array(o), d / np.linalg.norm(d, axis=1, keepdims=True)


def _volume_data(volume) -> tuple[np.ndarray, Grid]:
    from .warp import _as_data_and_grid

    data, grid = _as_data_and_grid(volume, None, None)
    if data.ndim == 4:
        if data.shape[3] != 1:
            raise ValueError(
                f"raycast renders one channel; the volume has {data.shape[3]} (select one)"
            )
        data = data[..., 0]
    if data.dtype == np.bool_:
        data = data.astype(np.uint8)
    return data, grid


def _region_box(wmap, frame: Grid, in_grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    n = frame.size_xyz
    lo, hi = np.full(3, -0.5 - BOX_MARGIN), n - 0.5 + BOX_MARGIN
    if wmap is not None and wmap.identity_outside:
        w = frame.world_to_index()
        c = in_grid.corners() @ w[1:, 1:].T + w[1:, 0]
        lo, hi = np.minimum(lo, c.min(axis=0)), np.maximum(hi, c.max(axis=0))
    return lo, hi


def _face_sign(wmap, frame: Grid, kblock: np.ndarray) -> np.ndarray | None:
    """Sign of `N + M` per axis of stage 0 (one map) at its region's centre."""
    from ..core import closed_form

    if wmap.stage_list[0].kind != 0:
        return None
    start = warpmap.STAGE_HEADER * wmap.stages + warpmap.INDEX_MAP_FLOATS
    block = kblock[start : start + closed_form.BLOCK_SIZE]
    last = wmap.chain.maps[-1]
    centre = last.forward(np.full((1, 3), 0.5))
    w = frame.world_to_index()
    x = centre @ w[1:, 1:].T + w[1:, 0]
    n, m = closed_form.numerators(closed_form.plane_values(block, x))
    total = (n + m)[0]
    if not np.all(np.isfinite(total)) or np.any(total == 0):
        return None
    return np.sign(total)


def _transfer(transfer, mode, data, window, clim) -> Transfer:
    if isinstance(transfer, Transfer):
        return transfer.with_range(clim, window)
    if transfer is None:
        transfer = "labels" if mode == "labels" else "gray"
    if not isinstance(transfer, str):
        raise TypeError(
            f"transfer must be a Transfer, a preset or a colormap name, got {transfer!r}"
        )
    if transfer in PRESETS:
        return Transfer.preset(transfer, clim=clim, window=window, data=data)
    if mode == "labels":
        top = int(np.nanmax(data)) if data.size else 1
        return Transfer.categorical(max(top + 1, 2), cmap=transfer)
    return Transfer.from_cmap(transfer, clim=clim, window=window, data=data)


def _check(mode, order, step, background, backend):
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if order not in (0, 1, 3):
        raise ValueError(f"order must be 0, 1 or 3, got {order!r}")
    if not (isinstance(step, int | float | np.number) and 0.01 <= float(step) <= 16):
        raise ValueError(f"step must be a number of input voxels in [0.01, 16], got {step!r}")
    bg = np.asarray(background, dtype=float)
    if bg.shape != (4,) or not np.all((bg >= 0) & (bg <= 1)):
        raise ValueError(f"background must be 4 numbers in [0, 1] (RGBA), got {background!r}")
    if backend not in ("opencl", "numpy"):
        raise ValueError(f"backend must be 'opencl' or 'numpy', got {backend!r}")
    return np.concatenate([bg[:3] * bg[3], bg[3:]])


def build_setup(volume, deformation=None, **options) -> RenderSetup:
    """Check the options (`raycast`'s, `SETUP_OPTIONS`) and bind volume, deformation,
    camera and transfer."""
    unknown = sorted(set(options) - set(SETUP_OPTIONS))
    if unknown:
        raise TypeError(f"unknown render options: {', '.join(unknown)}")
    opts = {**SETUP_OPTIONS, **options}
    camera, size, mode, transfer, step, order = (
        opts[k] for k in ("camera", "size", "mode", "transfer", "step", "order")
    )
    shading, window, clim, iso = (opts[k] for k in ("shading", "window", "clim", "iso"))
    if not isinstance(opts["jitter"], bool | np.bool_):
        raise TypeError(f"jitter must be True or False, got {opts['jitter']!r}")
    bg = _check(mode, order, step, opts["background"], opts["backend"])
    data, in_grid = _volume_data(volume)
    if mode == "labels":
        order = 0
    tf = _transfer(transfer, mode, data, window, clim)
    if iso is not None:
        tf = Transfer(tf.table, tf.clim, tf.labels, float(iso))
    if deformation is None:
        wmap, frame, kblock, mask, sign = None, in_grid, np.zeros(96), 0, None
    else:
        deformation = resolve(deformation, in_grid)
        frame = output_grid(deformation, in_grid)
        wmap = warpmap.build(deformation, in_grid, frame)
        kblock, mask = wmap.kernel_buffer()
        sign = _face_sign(wmap, frame, kblock)
    if camera is None:
        lo, hi = in_grid.world_box() if deformation is None else deformation.bounds()
        camera = Camera.orbit((lo, hi), 30.0, 20.0)
    if size is DEFAULT_SIZE and camera.size is not None:
        size = camera.size
    size = check_size(size)
    eye, p00, du, dv = camera.pixel_grid(size)
    w = frame.world_to_index()
    r, c = w[1:, 1:], w[1:, 0]
    fwd = camera.basis()[0]
    if order == 3:
        from .runners import cubic_coefficients

        data = cubic_coefficients(data[..., None], np.float32)[..., 0]
    return RenderSetup(
        data=data,
        in_grid=in_grid,
        frame=frame,
        wmap=wmap,
        mode=mode,
        order=order,
        step=float(step),
        shading=bool(shading),
        transfer=tf,
        table=tf.for_step(step),
        background=bg,
        size=size,
        eye=r @ eye + c,
        p00=r @ p00 + c,
        du=r @ du,
        dv=r @ dv,
        forward=r @ fwd,
        parallel=bool(camera.parallel_projection),
        to_frame=r,
        box=_region_box(wmap, frame, in_grid),
        face_sign=sign,
        kblock=kblock,
        affine_mask=mask,
        jitter=bool(opts["jitter"]) and mode != "mip" and not camera.parallel_projection,
    )


def raycast(
    volume: Volume | np.ndarray,
    deformation: Deformation | None = None,
    *,
    camera: Camera | None = None,
    size: Size = DEFAULT_SIZE,
    mode: str = "composite",
    transfer: Transfer | str | None = None,
    step: float = 0.5,
    order: int = 1,
    background: Colour = (0, 0, 0, 0),
    shading: bool = True,
    backend: str = "opencl",
    window: Range | None = None,
    clim: Range | None = None,
    iso: float | None = None,
    jitter: bool = True,
    device: DeviceLike | None = None,
    stats: RenderStats | None = None,
) -> np.ndarray:
    """Render `volume` (a `Volume`, or an array in voxel units) deformed by `deformation`
    (a map, a lattice or a chain; None: as it is) without resampling it.

    Each pixel's ray (`camera`, default `Camera.orbit` of the region at azimuth 30,
    elevation 20; `size` `(W, H)`, default the camera's own size from `Camera.along`, else
    1024 x 768) is clipped to the deformed region and marched every `step` input voxels;
    each sample maps back through the closed-form inverse and is interpolated (`order` 0,
    1 or 3) once. Modes: "composite" (emission-absorption, front to back, early ray
    termination), "mip" (maximum), "iso" (first crossing of `iso`, default the transfer's
    middle, refined and shaded), "labels" (nearest sampling, the first labelled voxel's
    colour). `transfer`: a `Transfer`, a preset ("ct-bone", "ct-soft", "mri",
    "labels") or a matplotlib colormap name (linear opacity ramp); `window=(centre,
    width)` or `clim=(lo, hi)` set its value range. `shading`: headlight Phong with
    normals `J⁻ᵀ ∇f`. `jitter` (perspective composite, iso and labels): each pixel's
    samples start a deterministic offset in [0, step) along its ray (a hash of the pixel),
    which turns the wood-grain rings of sharp edges into fine noise; MIP and parallel
    views keep samples at `k * step`. Returns float32 `(H, W, 4)` premultiplied RGBA over
    `background`, or `(H, W)` values for "mip" (NaN where a ray meets no sample)."""
    t0 = time.perf_counter()
    options = {k: v for k, v in locals().items() if k in SETUP_OPTIONS}
    setup = build_setup(volume, deformation, **options)
    stats = stats if stats is not None else RenderStats()
    stats.frame = setup.frame
    if backend == "numpy":
        from .raycast_reference import march

        t1 = time.perf_counter()
        image, counts, depth = march(setup)
        stats.kernel_seconds += time.perf_counter() - t1
    else:
        image, counts, depth, seconds = run_kernel(setup, device)
        stats.kernel_seconds += seconds
    stats.depth = depth
    stats.add_counts(counts)
    stats.total_seconds += time.perf_counter() - t0
    return image


def kernel_defines(setup: RenderSetup, src_dtype) -> dict:
    """The -D defines of the marcher for this setup."""
    wmap = setup.wmap
    defines = {
        "ORDER": setup.order,
        "CHANNELS": 1,
        "MODE_NEAREST": 0,
        "MASS_PRESERVING": 0,
        "WIDE_INDEX": 0,
        "RENDER_MODE": MODES.index(setup.mode),
        "SHADING": int(setup.shading and setup.mode != "mip"),
        "NO_DEFORM": int(wmap is None),
        "FACE_CLIP": int(setup.face_sign is not None),
        "SKIP_EMPTY": int(setup.mode != "mip"),
        "JITTER": int(setup.jitter),
        "LAT_U_QUADRATIC": 1,  # lattice_line.cl: a column cell's u along the ray, quadratics
        **launch.type_defines(np.dtype(src_dtype), np.dtype(np.float32)),
    }
    if wmap is not None:
        defines.update(
            AFFINE_MASK=setup.affine_mask,
            QUADRIC_AXIS=wmap.quadric_axis,
            CHAIN=wmap.stages - 1,
            INDEX_MAP=int(not wmap.identity_index),
            INDEX_BOX=int(wmap.index_box),
            **wmap.stage_defines(),
        )
    return defines


def run_kernel(setup: RenderSetup, device=None):
    """The OpenCL marcher: `(image, per-pixel sample counts | EARLY_BIT, depth, kernel
    seconds)`; depth is the world distance along each ray where its opacity first reaches
    1/2 (the hit in iso and labels modes), inf where it never does."""
    from .opencl import get_runtime, reported

    rt = get_runtime(device)
    src = np.ascontiguousarray(setup.data, dtype=launch.device_dtype(rt, setup.data.dtype))
    if src.size >= 2**31 - 1:
        raise ValueError("the marcher reads fewer than 2**31 - 1 voxels; use backend='numpy'")
    with np.errstate(over="ignore"):
        blk32 = setup.kblock.astype(np.float32)
    if not np.all(np.isfinite(blk32)):
        raise ValueError(
            "the map's coefficients on this frame overflow float32; use backend='numpy'"
        )
    w, h = setup.size
    channels = 1 if setup.mode == "mip" else 4
    image = np.empty((h, w, channels) if channels > 1 else (h, w), np.float32)
    counts = np.empty((h, w), np.uint32)
    depth = np.empty((h, w), np.float32)
    with reported(rt, f"ray casting a {w}x{h} image"):
        defines = kernel_defines(setup, src.dtype)
        kernel = rt.kernel("raycast", "raycast", defines)
        src_buf = launch.host_buffer(rt, src, write=False)
        blk_buf = launch.constant_buffer(rt, blk32)
        if setup.mode == "mip":
            occ = focc = np.ones((1, 1, 1), np.uint8)
            focc_lo = np.zeros(3)
        else:
            ranges = device_block_ranges(rt, defines, src_buf, src.shape)
            occ = occupancy(setup, ranges)
            corners = None
            if setup.wmap is not None:
                corners = device_frame_corners(rt, defines, blk_buf, setup)
            focc, focc_lo = frame_occupancy(setup, occ, corners)
            focc = skip_distances(focc)
        bufs = [
            src_buf,
            launch.host_buffer(rt, image, write=True),
            launch.host_buffer(rt, counts, write=True),
            launch.host_buffer(rt, depth, write=True),
            blk_buf,
            launch.host_buffer(rt, setup.table, write=False),
            launch.host_buffer(rt, occ, write=False),
            launch.host_buffer(rt, focc, write=False),
        ]
        dims = (occ.shape[::-1], focc.shape[::-1], focc_lo)
        event = launch.launch_raycast(rt, kernel, bufs, dims, setup, src.shape[::-1], LOCAL)
        event.wait()
        seconds = (event.profile.end - event.profile.start) * 1e-9
        launch.sync_to_host(rt, bufs[1], image)
        launch.sync_to_host(rt, bufs[2], counts)
        launch.sync_to_host(rt, bufs[3], depth)
    return image, counts, depth, seconds


def _block_reduce(data: np.ndarray, ufunc) -> np.ndarray:
    """`ufunc` over blocks of `2**SKIP_BLOCK_SHIFT` voxels per axis (ragged at the ends),
    one axis at a time: the temporaries are an eighth of the input or less."""
    out = data
    edge = 1 << SKIP_BLOCK_SHIFT
    for axis in (2, 1, 0):
        out = ufunc.reduceat(out, np.arange(0, out.shape[axis], edge), axis=axis)
    return out


def block_ranges(data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 min and max `(bz, by, bx)` of the blocks of `2**SKIP_BLOCK_SHIFT` voxels of
    `data` (ragged at the ends), NaN where a block holds a NaN (raycast.cl's `block_ranges`
    on the device)."""
    lo_b = _block_reduce(data, np.minimum).astype(np.float64)
    return lo_b, _block_reduce(data, np.maximum).astype(np.float64)


def occupancy(
    setup: RenderSetup, ranges: tuple[np.ndarray, np.ndarray] | None = None
) -> np.ndarray:
    """uint8 flags `(bz, by, bx)` of the sampled array's blocks: 1 where a sample whose
    stencil starts in the block or a neighbouring one may be visible (composite, labels:
    the transfer gives some value in the block's range an opacity; iso: the range reaches
    the iso value). NaN values make their block visible. `ranges`: the blocks' (min, max)
    (default `block_ranges(setup.data)`)."""
    lo_b, hi_b = block_ranges(setup.data) if ranges is None else ranges
    nan = np.isnan(lo_b) | np.isnan(hi_b)
    tf = setup.transfer
    if setup.mode == "iso":
        vis = hi_b >= tf.iso_value
    else:
        lo, scale, n = tf.range_args()
        alpha = setup.table[:, 3] > 0
        count = np.concatenate([[0], np.cumsum(alpha)])
        if tf.labels:
            i0 = np.clip(np.floor(lo_b + 0.5), 0, n)
            i1 = np.clip(np.floor(hi_b + 0.5), -1, n - 1)
        else:
            i0 = np.clip(np.floor((lo_b - lo) * scale), 0, n - 1)
            i1 = np.clip(np.ceil((hi_b - lo) * scale), 0, n - 1)
        i0, i1 = np.nan_to_num(i0).astype(int), np.nan_to_num(i1).astype(int)
        vis = count[np.maximum(i1 + 1, i0)] - count[i0] > 0
    return np.ascontiguousarray(_dilate(vis | nan), dtype=np.uint8)


def _dilate(flags: np.ndarray) -> np.ndarray:
    """Flags or-ed with their 26 neighbours."""
    grown = np.pad(flags, 1)
    out = np.zeros_like(flags)
    nz, ny, nx = flags.shape
    for dz, dy, dx in np.ndindex(3, 3, 3):
        out |= grown[dz : dz + nz, dy : dy + ny, dx : dx + nx]
    return out


def frame_blocks(setup: RenderSetup) -> tuple[np.ndarray, np.ndarray]:
    """The empty-space grid of frame blocks: its low corner (the clip box's) and its block
    counts `(x, y, z)`, blocks of edge `2**SKIP_BLOCK_SHIFT` frame voxels."""
    lo, hi = setup.box
    return lo, np.maximum(np.ceil((hi - lo) / (1 << SKIP_BLOCK_SHIFT)).astype(int), 1)


def frame_occupancy(
    setup: RenderSetup, occ: np.ndarray, corners: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """uint8 flags `(z, y, x)` of frame blocks (edge `2**SKIP_BLOCK_SHIFT` frame voxels from
    the clip box's low corner, returned beside them): 1 where the box of the input indices
    its 8 corners map to (plus the stencil's reach) meets a flagged input block of `occ`,
    dilated by one block (the preimage of a block bulges between its corners by far less
    than the one input block and one frame block of margin). `corners`: the corners' input
    indices `(z, y, x, 3)`, NaN where unmapped (`device_frame_corners`; default the float64
    map, `WarpMap.params`)."""
    edge = 1 << SKIP_BLOCK_SHIFT
    lo, dims = frame_blocks(setup)
    axes = [lo[a] + edge * np.arange(dims[a] + 1) for a in range(3)]
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    if corners is not None:
        f = corners.reshape(*z.shape, 3).astype(np.float64) + setup.pad
    else:
        if setup.wmap is None:
            f, ok = pts, np.ones(len(pts), bool)
        else:
            _, f, ok = setup.wmap.params(pts, "constant")
        f = np.where(ok[:, None], f + setup.pad, np.nan).reshape(*z.shape, 3)
    corner = [
        f[dz : dz + dims[2], dy : dy + dims[1], dx : dx + dims[0]]
        for dz, dy, dx in np.ndindex(2, 2, 2)
    ]
    with np.errstate(invalid="ignore"):
        fmin = np.fmin.reduce(corner)
        fmax = np.fmax.reduce(corner)
    mapped = np.isfinite(fmin).all(axis=-1)
    n_occ = np.array(occ.shape[::-1])
    reach = 2
    b0 = np.clip(np.floor(np.nan_to_num(fmin - reach) / edge), 0, n_occ - 1).astype(int)
    b1 = np.clip(np.floor(np.nan_to_num(fmax + reach) / edge), 0, n_occ - 1).astype(int)
    sat = np.zeros(tuple(s + 1 for s in occ.shape), np.int64)
    sat[1:, 1:, 1:] = occ.astype(np.int64).cumsum(0).cumsum(1).cumsum(2)
    x0, y0, z0 = (b0[..., a] for a in range(3))
    x1, y1, z1 = (b1[..., a] + 1 for a in range(3))
    count = (
        sat[z1, y1, x1]
        - sat[z0, y1, x1]
        - sat[z1, y0, x1]
        - sat[z1, y1, x0]
        + sat[z0, y0, x1]
        + sat[z0, y1, x0]
        + sat[z1, y0, x0]
        - sat[z0, y0, x0]
    )
    flags = _dilate(mapped & (count > 0))
    return np.ascontiguousarray(flags, dtype=np.uint8), lo


SKIP_DISTANCE_CAP = 255
"""The largest Chebyshev distance `skip_distances` stores (uint8)."""


def skip_distances(flags: np.ndarray) -> np.ndarray:
    """uint8 Chebyshev distance, in blocks, of every block to the nearest flagged one (0 on
    flagged blocks; `SKIP_DISTANCE_CAP` at most, and where none is flagged): the marcher
    jumps over the empty cube of blocks within distance - 1 in one step."""
    from scipy import ndimage

    empty = flags == 0
    if empty.all():
        return np.full(flags.shape, SKIP_DISTANCE_CAP, np.uint8)
    dist = ndimage.distance_transform_cdt(empty, metric="chessboard")
    return np.ascontiguousarray(np.minimum(dist, SKIP_DISTANCE_CAP), dtype=np.uint8)


def device_block_ranges(
    rt: Runtime, defines: dict, src_buf: object, shape: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """`block_ranges` of the source buffer `src_buf` (`(z, y, x)` `shape`) on the device."""
    edge = 1 << SKIP_BLOCK_SHIFT
    blocks = tuple(-(-n // edge) for n in shape)
    out = np.empty((*blocks, 2), np.float32)
    buf = launch.host_buffer(rt, out, write=True)
    kernel = rt.kernel("raycast", "block_ranges", defines)
    kernel(
        rt.queue,
        blocks[::-1],
        None,
        src_buf,
        launch.cl_int4(*shape[::-1]),
        launch.cl_int4(*blocks[::-1]),
        buf,
    )
    launch.sync_to_host(rt, buf, out)
    return out[..., 0].astype(np.float64), out[..., 1].astype(np.float64)


def device_frame_corners(
    rt: Runtime, defines: dict, blk_buf: object, setup: RenderSetup
) -> np.ndarray:
    """Input indices `(z, y, x, 3)` (float32, NaN where unmapped) of the corners of the
    frame's empty-space blocks (`frame_occupancy`), through the marcher's own map."""
    edge = 1 << SKIP_BLOCK_SHIFT
    lo, blocks = frame_blocks(setup)
    dims = blocks + 1
    out = np.empty((dims[2], dims[1], dims[0], 4), np.float32)
    buf = launch.host_buffer(rt, out, write=True)
    kernel = rt.kernel("raycast", "frame_corners", defines)
    kernel(
        rt.queue,
        tuple(int(n) for n in dims),
        None,
        blk_buf,
        launch.cl_int4(*setup.data.shape[::-1]),
        launch.cl_float4(*(float(v) for v in setup.n_in)),
        launch.cl_float4(*(float(v) for v in lo)),
        launch.cl_int4(*dims),
        np.float32(edge),
        buf,
    )
    launch.sync_to_host(rt, buf, out)
    return out[..., :3]
