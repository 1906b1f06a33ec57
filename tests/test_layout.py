"""The bricked input layout of orders 0 and 1 (engine/layout.py, kernels/brick.cl).

Bricks change only the addresses of the samplers' gathers, not which elements they read,
their weights or their sums, so a bricked warp is bitwise the C-order warp; both are also
held to independent truth: scipy's affine transform (an affine net) and the float64 numpy
reference (bends), with test_warp's derived tolerance. Sizes are not multiples of the
bricks, so the rounded-up bricks and the bricks across block borders are exercised.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from nets import parallelepiped
from scipy import ndimage
from test_warp import (
    NETS,
    SHAPE,
    affine_index_map,
    as_dtype,
    assert_matches_reference,
    place,
    reference_params,
    smooth_volume,
)

from birffd_cl import BirationalFFD, solve
from birffd_cl.core.grid import Grid
from birffd_cl.engine import launch, layout
from birffd_cl.engine.opencl import get_runtime
from birffd_cl.engine.warp import PARAM_ERROR_BOUND, WarpStats, warp

OUT = (20, 23, 26)
BRICKS = [(3, 2, 2), (2, 3, 1)]


@pytest.fixture(params=BRICKS, ids=lambda b: "x".join(str(1 << v) for v in b))
def brick(request, monkeypatch):
    """Each test runs with 8 x 4 x 4 bricks and with 4 x 8 x 2 ones."""
    monkeypatch.setattr(layout, "BRICK_LOG2", request.param)
    return request.param


def both(vol, ffd, **kw):
    """`(C order, bricks)` results of the same warp; the bricked one checked to be bricked."""
    c = warp(vol, ffd, input_layout="c", **kw)
    stats = WarpStats()
    b = warp(vol, ffd, input_layout="bricks", stats=stats, **kw)
    assert stats.details["input_layout"] == "bricks"
    return c, b


def numpy_bricks(data: np.ndarray, log2) -> np.ndarray:
    """The bricked layout built independently: pad to whole bricks, split, transpose."""
    bx, by, bz = (1 << b for b in log2)
    nz, ny, nx, nc = data.shape
    pz, py, px = -(-nz // bz) * bz, -(-ny // by) * by, -(-nx // bx) * bx
    padded = np.zeros((pz, py, px, nc), data.dtype)
    padded[:nz, :ny, :nx] = data
    b = padded.reshape(pz // bz, bz, py // by, by, px // bx, bx, nc)
    return np.ascontiguousarray(b.transpose(0, 2, 4, 1, 3, 5, 6)).ravel()


@pytest.mark.parametrize("dtype", ["float32", "uint16", "uint8"])
@pytest.mark.parametrize("channels", [1, 3])
def test_brick_copy_is_the_bricked_layout(brick, dtype, channels):
    """The device copy holds each voxel where the layout puts it (the padding aside)."""
    rng = np.random.default_rng(3)
    data = as_dtype(rng.random((7, 11, 13, channels)), dtype)
    rt = get_runtime()
    out, _, ev = layout.brick_copy(rt, data, launch.host_buffer(rt, data, write=False))
    ev.wait()
    assert out.size == layout.bricked_size(data.shape[:3]) * channels
    want = numpy_bricks(data, brick)
    real = numpy_bricks(np.ones(data.shape, bool), brick)
    np.testing.assert_array_equal(out[real], want[real])


@pytest.mark.parametrize("kind", sorted(NETS))
@pytest.mark.parametrize("order", [0, 1])
@pytest.mark.parametrize("mode", ["constant", "nearest"])
def test_bricked_equals_c_order_and_reference(brick, kind, order, mode):
    ffd = NETS[kind]
    vol = smooth_volume(SHAPE, seed=1).astype(np.float32)
    geom = place(ffd)
    kw = dict(order=order, mode=mode, cval=-1.0, output_shape=OUT, **geom)
    c, b = both(vol, ffd, **kw)
    np.testing.assert_array_equal(b, c)
    ref = warp(vol, ffd, backend="numpy", **kw)
    pn, n = reference_params(ffd, SHAPE, geom, output_shape=OUT)
    assert_matches_reference(b, ref, vol, pn, n, order, mode, np.float32)


@pytest.mark.parametrize("dtype", ["uint8", "uint16"])
@pytest.mark.parametrize("variant", ["row", "voxel"])
def test_bricked_integer_input_and_voxel_variant(brick, dtype, variant):
    ffd = NETS["112"]
    vol = as_dtype(smooth_volume(SHAPE, seed=2), dtype)
    geom = place(ffd)
    kw = dict(order=1, cval=7.0, output_shape=OUT, variant=variant, **geom)
    c, b = both(vol, ffd, **kw)
    np.testing.assert_array_equal(b, c)
    ref = warp(vol, ffd, backend="numpy", **{k: v for k, v in kw.items() if k != "variant"})
    pn, n = reference_params(ffd, SHAPE, geom, output_shape=OUT)
    assert_matches_reference(b, ref, vol, pn, n, 1, "constant", dtype)


@pytest.mark.parametrize("order", [0, 1])
def test_bricked_channels_and_slabs(brick, order):
    """Three channels (the scalar samplers' brick offsets), and slabs, each reading its own
    input block at an offset in the full input."""
    ffd = NETS["211"]
    vol = smooth_volume(SHAPE, seed=3, channels=3).astype(np.float32)
    geom = place(ffd)
    kw = dict(order=order, cval=-1.0, output_shape=OUT, **geom)
    c, b = both(vol, ffd, **kw)
    np.testing.assert_array_equal(b, c)
    ref = warp(vol, ffd, backend="numpy", **kw)
    pn, n = reference_params(ffd, SHAPE, geom, output_shape=OUT)
    assert_matches_reference(b, ref, vol, pn, n, order, "constant", np.float32)
    one = smooth_volume(SHAPE, seed=4).astype(np.float32)
    stats = WarpStats()
    slabbed = warp(one, ffd, input_layout="bricks", slab_depth=3, stats=stats, **kw)
    assert stats.slabs == 7 and stats.details["input_layout"] == "bricks"
    np.testing.assert_array_equal(slabbed, warp(one, ffd, input_layout="c", **kw))


def test_bricked_affine_equals_scipy_affine_transform(brick):
    """A parallelepiped net (an affine map) against scipy, order 1, both edge modes."""
    ffd = solve(parallelepiped(np.random.default_rng(9)))
    vol = smooth_volume((19, 22, 25), seed=5).astype(np.float32)
    geom = place(ffd, vol.shape)
    out_shape = (26, 21, 27)
    matrix, offset = affine_index_map(ffd, vol.shape, geom, out_shape)
    pn, nn = reference_params(ffd, vol.shape, geom, output_shape=out_shape)
    inside = np.all((pn >= 0) & (pn <= nn), axis=-1)
    assert inside.mean() > 0.05
    lip = sum(np.abs(np.diff(vol, axis=a)).max() for a in range(3))
    tol = lip * PARAM_ERROR_BOUND * nn.max() + 16 * np.finfo(np.float32).eps
    for mode in ("nearest", "constant"):
        c, ours = both(vol, ffd, order=1, mode=mode, cval=-2.0, output_shape=out_shape, **geom)
        np.testing.assert_array_equal(ours, c)
        theirs = ndimage.affine_transform(
            vol.astype(float), matrix, offset, output_shape=out_shape, order=1, mode="nearest"
        )
        np.testing.assert_allclose(ours[inside], theirs[inside], atol=tol, rtol=0)
        if mode == "constant":
            far = np.abs(pn - nn / 2).max(-1) > nn.max()
            assert np.all(ours[far] == -2.0)


def _spec(ffd, shape, order=1, **kw):
    from birffd_cl.engine.spec import WarpSpec

    grid = Grid(shape, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    return WarpSpec.build(ffd, grid, order=order, like=grid, **kw)


def _rotated(box_edge: float, deg: float) -> BirationalFFD:
    """The rotation of the box [-0.5, box_edge - 0.5]³ by `deg` about its z axis."""
    t = np.radians(deg)
    r = np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1]])
    c = (box_edge - 1) / 2
    cp = np.zeros((2, 2, 2, 3))
    for i, j, k in np.ndindex(2, 2, 2):
        p = np.array([i, j, k], float) * box_edge - 0.5
        cp[i, j, k] = r @ (p - c) + c
    return solve(cp)


def test_off_row_speed_and_the_choice():
    """A rotation by t about z moves the input position sin(t) rows per output voxel along
    a row (its inverse's first column); the identity none. Bricks at and above the
    threshold, C order below it and for the identity; order 3 keeps C order."""
    shape = (24, 24, 24)
    box = ((-0.5,) * 3, (23.5,) * 3)
    ident = BirationalFFD.identity(box)
    assert layout.off_row_speed(_spec(ident, shape)) == 0.0
    assert layout.sampled_share(_spec(ident, shape)) == 1.0
    assert layout.choose(_spec(ident, shape)) == "c"
    for deg in (2.0, 20.0):
        spec = _spec(_rotated(24.0, deg), shape)
        assert layout.off_row_speed(spec) == pytest.approx(np.sin(np.radians(deg)), rel=1e-6)
    slow = np.degrees(np.arcsin(layout.OFF_ROW_THRESHOLD))
    assert layout.choose(_spec(_rotated(24.0, 0.9 * slow), shape)) == "c"
    assert layout.choose(_spec(_rotated(24.0, 1.1 * slow), shape)) == "bricks"
    bend = _spec(_rotated(24.0, 20.0), shape)
    assert layout.choose(bend, "c") == "c" and layout.choose(bend, "bricks") == "bricks"
    assert layout.choose(_spec(_rotated(24.0, 20.0), shape, order=3), "bricks") == "c"
    with pytest.raises(ValueError, match="input_layout"):
        layout.choose(bend, "morton")


def test_little_sampled_input_keeps_c_order():
    """The rotation on the input's grid samples most of the input; on a grid of twice the
    spacing, one output voxel per 8 input voxels, and the copy, a cost per input voxel, is
    not worth it: C order below `SAMPLED_THRESHOLD`, bricks above."""
    from birffd_cl.engine.spec import WarpSpec

    ffd = _rotated(24.0, 20.0)
    grid = Grid((24, 24, 24))
    spec = _spec(ffd, (24, 24, 24))
    share = layout.sampled_share(spec)
    assert 0.7 < share <= 1.0 and layout.choose(spec) == "bricks"
    coarse = WarpSpec.build(
        ffd, grid, output_shape=(12, 12, 12), output_spacing=(2.0,) * 3,
        output_origin=(0.5,) * 3,
    )  # fmt: skip
    assert layout.sampled_share(coarse) == pytest.approx(share / 8, rel=0.3)
    assert layout.off_row_speed(coarse) == pytest.approx(2 * np.sin(np.radians(20.0)), rel=1e-6)
    assert layout.choose(coarse) == "c"
    assert layout.choose(coarse, "bricks") == "bricks"


def test_auto_layout_order3_and_bad_names():
    """The paper's nets sample a quarter of their box: C order; a rotation filling its
    grid: bricks; either way the same result as forced C order."""
    ffd = NETS["112"]
    vol = smooth_volume(SHAPE, seed=6).astype(np.float32)
    kw = dict(output_shape=OUT, **place(ffd))
    stats = WarpStats()
    auto = warp(vol, ffd, order=1, stats=stats, **kw)
    assert stats.details["input_layout"] == "c"
    np.testing.assert_array_equal(auto, warp(vol, ffd, order=1, input_layout="bricks", **kw))
    rot = smooth_volume((24, 24, 24), seed=7).astype(np.float32)
    stats = WarpStats()
    auto = warp(rot, _rotated(24.0, 20.0), like=Grid((24, 24, 24)), stats=stats)
    assert stats.details["input_layout"] == "bricks"
    same = warp(rot, _rotated(24.0, 20.0), like=Grid((24, 24, 24)), input_layout="c")
    np.testing.assert_array_equal(auto, same)
    stats = WarpStats()
    cubic = warp(vol, ffd, order=3, input_layout="bricks", stats=stats, **kw)
    assert stats.details["input_layout"] == "c"
    np.testing.assert_array_equal(cubic, warp(vol, ffd, order=3, **kw))
    for backend in ("opencl", "numpy"):
        with pytest.raises(ValueError, match="input_layout"):
            warp(vol, ffd, input_layout="morton", backend=backend, **kw)


def test_peak_working_bytes_holds_the_bricked_copy_and_the_staging_together(tmp_path, monkeypatch):
    """Into a memory-mapped output the runner stages each slab; the bricked copy is live
    during the same kernel, so the peak is their sum (the copy's size as allocated)."""
    copies = []

    def spy(*args, **kwargs):
        made = real_copy(*args, **kwargs)
        copies.append(made[0].nbytes)
        return made

    real_copy = layout.brick_copy
    monkeypatch.setattr(layout, "brick_copy", spy)
    vol = smooth_volume((24, 24, 24), seed=8).astype(np.float32)
    out = np.lib.format.open_memmap(tmp_path / "out.npy", "w+", np.float32, vol.shape)
    stats = WarpStats()
    grid = Grid((24, 24, 24))
    warp(vol, _rotated(24.0, 20.0), like=grid, input_layout="bricks", out=out, stats=stats)
    assert stats.slabs == 1 and len(copies) == 1
    assert stats.peak_working_bytes == copies[0] + out.nbytes
    np.testing.assert_array_equal(out, warp(vol, _rotated(24.0, 20.0), like=grid, input_layout="c"))


def test_dask_block_budget_counts_the_bricked_copy():
    """A block task bricks its input region where "auto" would (the rotation filling its
    grid): the region and its bricked copy are live at once, so a budget that holds the
    region alone splits the block into z slabs, each within the budget with its copy; on
    the numpy backend (no bricks) the same budget keeps the block whole."""
    from birffd_cl.apps.dask_plan import _make_settings, _read_cost, plan_blocks

    def settings(backend):
        return _make_settings(
            (24, 24, 24), "float32", _rotated(24.0, 20.0), spacing=None, origin=None,
            backend=backend, device=None, order=1, mode="constant", cval=0.0, like=None,
            output_shape=None, output_spacing=None, output_origin=None, output_dtype=None,
        )  # fmt: skip

    cl, ref = settings("opencl"), settings("numpy")
    assert cl.input_layout == "bricks" and ref.input_layout == "c"
    chunks = ((24,), (24,), (24,))
    (whole,) = plan_blocks(ref, chunks)
    box = tuple(int(v) for v in np.subtract(whole.read_hi, whole.read_lo)[::-1])
    region = int(np.prod(box)) * 4
    assert _read_cost(ref, whole) == region
    assert _read_cost(cl, whole) == region + layout.bricked_size(box) * 4
    # a read box of 10 x 18 x 21 (x, y, z) voxels: its copy rounds x up to 16 (bricks of
    # 8), y to 20 and z to 24 (bricks of 4), counted by hand
    odd = dataclasses.replace(whole, read_lo=(0, 0, 0), read_hi=(10, 18, 21))
    assert _read_cost(ref, odd) == 10 * 18 * 21 * 4
    assert _read_cost(cl, odd) == (10 * 18 * 21 + 16 * 20 * 24) * 4
    budget = region + region // 4
    (kept,) = plan_blocks(ref, chunks, budget)
    assert not kept.parts
    (split,) = plan_blocks(cl, chunks, budget)
    assert len(split.parts) > 1
    assert all(_read_cost(cl, p) <= budget for p in split.parts)
    assert sum(p.shape[0] for p in split.parts) == 24


@pytest.mark.parametrize("backend", ["opencl", "numpy"])
def test_a_bad_input_layout_is_refused_first(backend):
    """Checked at `warp()`'s entry, before the volume or the output (a wrong `out=`) is
    looked at, naming the value and the allowed ones; the numpy backend accepts the three names and
    reads C order (its float64 reference has no device copy), as `stats` says."""
    vol = smooth_volume((12, 12, 12), seed=9).astype(np.float32)
    ffd, grid = _rotated(12.0, 20.0), Grid((12, 12, 12))
    wrong = np.empty((1, 1, 1), np.float32)
    named = r"input_layout must be one of \('auto', 'c', 'bricks'\), got 'morton'"
    with pytest.raises(ValueError, match=named):
        warp(vol, ffd, like=grid, input_layout="morton", out=wrong, backend=backend)
    with pytest.raises(ValueError, match=named):  # before the volume is read
        warp(vol[0], ffd, like=grid, input_layout="morton", backend=backend)
    if backend == "numpy":
        stats = WarpStats()
        bricks = warp(vol, ffd, like=grid, input_layout="bricks", backend="numpy", stats=stats)
        assert stats.details["input_layout"] == "c"
        np.testing.assert_array_equal(bricks, warp(vol, ffd, like=grid, backend="numpy"))
