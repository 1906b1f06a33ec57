"""Warps through lattices of cells, in the OpenCL kernels and the numpy reference.

Truths: the world map `D⁻¹ = B ∘ φ⁻¹` from `BirationalLattice.inverse` (cells located by
`locate`, not the kernels' slab counting), the input's own affine, and an analytic volume
`h` whose exact warp is `h(D⁻¹(X))`: trilinear interpolation of `h` at unit spacing errs by
at most the sum over axes of max|h''|/8 (`TRILINEAR_H`).
"""

from __future__ import annotations

import dask.array as da
import numpy as np
import pytest

import birffd_cl as bf
from birffd_cl.apps.distributed import warp_dask
from birffd_cl.core.chain import compose
from birffd_cl.core.grid import Grid
from birffd_cl.engine.warp import PARAM_ERROR_BOUND, WarpStats, jacobian_map, warp
from tests.test_chain import h
from tests.test_lattice_cells import HI, LO, bumped_column, radial_column, tilted_planes

GRID = Grid((48, 44, 40), (1, 1, 1), (0.5, 0.5, 0.5))  # its world box is the lattices' (LO, HI)
BIG = Grid((60, 56, 52), (1, 1, 1), (-5.5, -5.5, -5.5))  # 6 voxels around it
TRILINEAR_H = (1 / 1.7**2 + 1 / 1.3**2 + 1 / 1.1**2) / 8
LATTICES = {"plane": tilted_planes, "column": bumped_column, "apex": radial_column}


def volume(grid=GRID):
    return bf.Volume(h(grid.world_points()).astype(np.float32), grid.spacing, grid.origin)


def face_band(lat, grid, band):
    """Output voxels within `band` (global parameters) of a cell face or the cube's faces:
    float32 may put them in either cell, or either side of the region."""
    p = lat.with_rest_box((LO, HI)).inverse(grid.world_points().reshape(-1, 3))
    scaled = p * np.array(lat.cells)
    near = np.any(np.abs(scaled - np.rint(scaled)) < band * np.array(lat.cells), axis=1)
    return near.reshape(grid.shape)


@pytest.mark.parametrize("kind", LATTICES)
@pytest.mark.parametrize("order", [0, 1, 3])
@pytest.mark.parametrize("mode", ["constant", "nearest"])
def test_lattice_opencl_matches_reference(kind, order, mode):
    lat = LATTICES[kind]()
    vol = volume()
    kw = dict(order=order, mode=mode, like=GRID)
    ref = warp(vol, lat, backend="numpy", **kw)
    band = face_band(lat, GRID, 4 * PARAM_ERROR_BOUND)
    for variant in ("row", "voxel"):
        cl = warp(vol, lat, variant=variant, **kw)
        diff = np.abs(cl - ref)[~band]
        if order == 0:  # a rounding flip moves a sample by one voxel: at most 0.2% of them
            assert np.mean(diff > 1e-6) < 2e-3
        else:
            # the parameters' float32 error, PARAM_ERROR_BOUND * n voxels, times h's slope
            # (at most 1.5 per voxel), on each axis; cubic stencils sum to 1.5x that
            tol = 3 * PARAM_ERROR_BOUND * 48 * 1.5 * (1.5 if order == 3 else 1)
            assert diff.max() <= tol, diff.max()


@pytest.mark.parametrize("kind", LATTICES)
def test_lattice_warp_is_the_world_map_without_seams(kind):
    """Every voxel (cell faces included: no seam) is h(D⁻¹(X)) within trilinear error."""
    lat = LATTICES[kind]()
    out = warp(volume(), lat, like=GRID)
    x = GRID.world_points().reshape(-1, 3)
    y = lat.with_rest_box((LO, HI)).deform_inverse(x)
    idx = y - np.asarray(GRID.origin)
    inner = np.all(np.isfinite(y), axis=1) & np.all((idx >= 0) & (idx <= GRID.size_xyz - 1), axis=1)
    assert inner.mean() > 0.8
    err = np.abs(out.reshape(-1)[inner] - h(y[inner]))
    assert err.max() < TRILINEAR_H + 1e-4, err.max()


@pytest.mark.parametrize("order", [0, 1])
def test_column_lattice_is_the_identity_outside(order):
    """A column lattice with interior vertices moved, on a volume 6 voxels larger on every
    side: outside the lattice every voxel is bitwise the input's (orders 0 and 1; order 3
    reproduces its samples only to float32 coefficient rounding), and across the lattice's
    faces there is no jump."""
    lat = bumped_column()
    vol = volume(BIG)
    for variant in ("row", "voxel"):
        out = warp(vol, lat, like=BIG, order=order, variant=variant)
        x = BIG.world_points()
        outside = ~np.all((x >= LO) & (x <= HI), axis=-1)
        np.testing.assert_array_equal(out[outside], vol.data[outside])
    if order == 1:
        # No jump at the faces: neighbouring outputs differ by at most the input's largest
        # step times the inverse map's largest stretch (row sums of d D⁻¹ / dx).
        x_in = x[~outside].reshape(-1, 3)
        jac = lat.with_rest_box((LO, HI)).inverse_jacobian(x_in) * (HI - LO)[None, :, None]
        stretch = float(np.abs(jac).sum(axis=2).max())
        step = max(float(np.abs(np.diff(vol.data, axis=a)).max()) for a in range(3))
        jumps = max(float(np.abs(np.diff(out, axis=a)).max()) for a in range(3))
        assert jumps <= step * stretch + 1e-5, (jumps, step, stretch)
    ref = warp(vol, lat, like=BIG, order=order, backend="numpy")
    assert np.abs(out - ref).max() <= (1e-5 if order else 1.5)


def test_lattice_jacobian_map():
    """The Jacobian map of a lattice, device and reference, against the determinant of the
    located cells' inverse Jacobian (BirationalLattice.inverse_jacobian)."""
    lat = tilted_planes()
    stats = WarpStats()
    jac = jacobian_map(
        GRID.shape, lat, spacing=GRID.spacing, origin=GRID.origin, like=GRID, stats=stats
    )
    ref = jacobian_map(
        GRID.shape, lat, spacing=GRID.spacing, origin=GRID.origin, like=GRID, backend="numpy"
    )
    x = GRID.world_points().reshape(-1, 3)
    p = lat.with_rest_box((LO, HI)).inverse(x)
    band = face_band(lat, GRID, 1e-4).reshape(-1)
    inside = np.all((p > 1e-4) & (p < 1 - 1e-4), axis=1) & ~band
    want = 1.0 / (np.linalg.det(lat.inverse_jacobian(x[inside])) * np.prod(HI - LO))
    np.testing.assert_allclose(ref.reshape(-1)[inside], want, rtol=2**-23)
    np.testing.assert_allclose(jac.reshape(-1)[inside], want, rtol=1e-4)


def test_chain_of_lattice_and_map_on_the_device():
    """A lattice then a single bend, one interpolation: device against reference."""
    from tests.test_chain import bends

    d1, _ = bends()
    chain = compose(bumped_column(), d1)
    vol = volume()
    ref = warp(vol, chain, backend="numpy", output_shape=(30, 31, 33))
    for variant in ("row", "voxel"):
        cl = warp(vol, chain, variant=variant, output_shape=(30, 31, 33))
        diff = np.abs(cl - ref)
        assert np.quantile(diff, 0.999) <= 6 * PARAM_ERROR_BOUND * 48 * 1.5
    chain2 = compose(d1, tilted_planes())  # a lattice as a later stage
    ref = warp(vol, chain2, backend="numpy", output_shape=(30, 31, 33))
    cl = warp(vol, chain2, output_shape=(30, 31, 33))
    assert np.quantile(np.abs(cl - ref), 0.999) <= 6 * PARAM_ERROR_BOUND * 48 * 1.5
    assert np.count_nonzero(ref) > 0.3 * ref.size
    # a bend, then a column lattice that is the identity outside: on a grid larger than the
    # lattice, the bend's voxels off the lattice go through the lattice's identity
    chain3 = compose(d1, bumped_column())
    ref = warp(vol, chain3, backend="numpy", like=BIG)
    cl = warp(vol, chain3, like=BIG)
    x = BIG.world_points()
    off_lattice = ~np.all((x >= LO) & (x <= HI), axis=-1)
    assert np.count_nonzero(ref[off_lattice]) > 500
    assert np.quantile(np.abs(cl - ref), 0.999) <= 6 * PARAM_ERROR_BOUND * 48 * 1.5


def test_lattice_dask_blocks_equal_warp():
    lat = bumped_column()
    vol = volume(BIG)
    kw = dict(spacing=BIG.spacing, origin=BIG.origin, order=1)
    ref = warp(vol.data, lat, like=BIG, **kw)
    out = warp_dask(
        da.from_array(vol.data, chunks=20), lat, chunks=(16, -1, 24), like=BIG, **kw
    ).compute(scheduler="synchronous")
    np.testing.assert_array_equal(out, ref)
    slabbed = warp(vol.data, lat, like=BIG, slab_depth=7, **kw)
    np.testing.assert_array_equal(slabbed, ref)


def test_identity_outside_bitwise_on_coarse_grids():
    """Spacing 5 mm, origin 2.5 mm: the output-index -> input-index rows come out of float64
    with 3e-17 offsets; they are snapped, so voxels outside stay bitwise the input's."""
    g = Grid((20, 20, 20), (5, 5, 5), (2.5, 2.5, 2.5))
    lo, hi = g.world_box()
    off = np.zeros((5, 5, 5))
    off[2, 2, 2] = -10.0
    lat = bf.column_lattice((lo + 25, hi - 25), (4, 4, 4), offsets=off)
    vol = bf.Volume(
        np.random.default_rng(0).random(g.shape).astype(np.float32), g.spacing, g.origin
    )
    x = g.world_points()
    rlo, rhi = lat.rest_box
    outside = ~np.all((x >= rlo) & (x <= rhi), axis=-1)
    for backend in ("opencl", "numpy"):
        out = bf.warp_volume(vol, lat, like=vol, backend=backend)
        np.testing.assert_array_equal(out.data[outside], vol.data[outside])


def crossing_planes():
    """A 6x2x3 plane lattice whose s planes lean along y by different amounts and whose
    slabs have uneven multipliers (the slope of s jumps at each face): along the rows (x)
    it is crossed at columns of every residue mod 8, up to 5 times per row."""
    xs = [0, 6.3, 13.1, 19.6, 26.2, 33.4, 40]
    lean = [0, 0.11, -0.07, 0.19, 0.05, -0.13, 0]
    sp = [(-x0 + k * 22, 1, -k, 0) for x0, k in zip(xs, lean, strict=True)]
    tp = [(-y0, 0.03 * i, 1, 0) for i, y0 in enumerate([0, 23, 44])]
    up = [(-z0, -0.05 * i, 0.02 * i, 1) for i, z0 in enumerate([0, 15, 31, 48])]
    mult = ([1, 1.6, 0.7, 1.4, 0.8, 1.3], [1, 1.3], [1, 0.8, 1.2])
    return bf.plane_lattice(sp, tp, up, mult, free_weights=(1, 1.2, 0.9, 1.1))


def deep_column():
    """A 4x4x8 column lattice whose interior columns rise by up to 10 (cells are 6 high):
    a launch that starts inside it starts its u search (from the rest position) two cells
    above a voxel's cell."""
    off = np.zeros((5, 5, 9))
    off[1:4, 1:4, :] = [0, 10, 10, 10, 6, 3, 3, 3, 0]
    return bf.column_lattice((LO, HI), (4, 4, 8), offsets=off)


def test_rows_crossing_slabs_between_chunks():
    """The row kernel splits each row at its slab crossings (lattice.cl, lat_row_axis):
    rows that cross several s slabs at columns off the 8-voxel chunks, and a column
    lattice whose rows cross u faces inside chunks, match the float64 reference as
    test_lattice_opencl_matches_reference; and each voxel's cell does not depend on the
    chunk it falls in: launches split at x blocks of 13 give bitwise the one-pass result."""
    lat, column = crossing_planes(), bumped_column(seed=3, amount=4.5)
    for lattice, axis, most in ((lat, 0, 5), (lat, 2, 1), (column, 2, 2)):
        p = lattice.with_rest_box((LO, HI)).inverse(GRID.world_points().reshape(-1, 3))
        n = lattice.cells[axis]
        cell = np.clip(np.floor(p[:, axis] * n), 0, n - 1).reshape(GRID.shape)
        change = np.diff(cell, axis=2) != 0
        cols = np.nonzero(change)[2] + 1  # first column of the new cell
        assert len(np.unique(cols % 8)) == 8
        assert np.count_nonzero(change, axis=2).max() >= most
    vol = volume()
    tol = 3 * PARAM_ERROR_BOUND * 48 * 1.5
    for lattice in (lat, column, deep_column()):
        band = face_band(lattice, GRID, 4 * PARAM_ERROR_BOUND)
        for mode in ("constant", "nearest"):
            ref = warp(vol, lattice, backend="numpy", like=GRID, mode=mode)
            cl = warp(vol, lattice, like=GRID, mode=mode)
            diff = np.abs(cl - ref)[~band]
            assert diff.max() <= tol, (mode, diff.max())
        kw = dict(spacing=GRID.spacing, origin=GRID.origin, order=1)
        split = warp_dask(
            da.from_array(vol.data, chunks=24), lattice, chunks=(-1, 11, 13), like=GRID, **kw
        ).compute(scheduler="synchronous")
        np.testing.assert_array_equal(split, warp(vol.data, lattice, like=GRID, **kw))
