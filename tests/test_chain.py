"""Chains: several deformations, one interpolation.

Truths: each map's closed form (forward and inverse, checked against the paper
elsewhere) composed by hand in float64; finite differences for the chain rule; and, for
the warp, an analytic volume `h(x)` whose exact warp is `h(D⁻¹(X))`.
"""

from __future__ import annotations

import numpy as np
import pytest

import birffd_cl as bf
from birffd_cl.core.chain import compose
from birffd_cl.core.grid import Grid
from birffd_cl.engine.warp import PARAM_ERROR_BOUND, WarpStats, jacobian_map, warp
from tests.nets import central_jacobian

GRID = Grid((40, 44, 48), (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
LO, HI = GRID.world_box()


def bends():
    """Two bends of the volume's box: a hexahedral one (tilted planes, uneven free weights:
    a projective bend) and a type (1,1,2) one (lines through a far apex, quadric z faces),
    the second on a smaller rest box."""
    c = (LO + HI) / 2
    planes = [
        (-LO[0] - 0.08 * (0 - c[1]), 1, -0.08, 0),
        (-HI[0], 1, 0, 0.06),
        (-LO[1], 0, 1, 0),
        (-HI[1] + 0.05 * c[0], -0.05, 1, 0),
        (-LO[2], 0.04, 0, 1),
        (-HI[2], 0, 0, 1),
    ]
    d1 = bf.from_planes(*planes, free_weights=(1.0, 1.4, 0.8, 1.25)).with_rest_box((LO, HI))
    lo2, hi2 = LO + 2.0, HI - 2.0
    apex = np.array([c[0], c[1], lo2[2] - 300.0])
    shift = np.array([[[0.0, 1.5], [-1.0, 0.5]], [[1.0, -2.0], [0.0, 2.5]]])
    cp = np.zeros((2, 2, 2, 3))
    for i, j, k in np.ndindex(2, 2, 2):
        q = np.array([(lo2, hi2)[i][0], (lo2, hi2)[j][1], c[2]])
        z = (lo2, hi2)[k][2] + shift[i, j, k]
        cp[i, j, k] = apex + (z - apex[2]) / (q[2] - apex[2]) * (q - apex)
    d2 = bf.solve(cp, rest_box=(lo2, hi2))
    assert (d1.kind, d2.kind) == ("111", "112")
    return d1, d2


def h(x):
    """A smooth volume with detail at 6-10 voxels."""
    return (
        np.sin(x[..., 0] / 1.7) * np.cos(x[..., 1] / 1.3)
        + np.sin(x[..., 2] / 1.1 + 0.5)
        + 0.01 * x[..., 0]
    )


def test_chain_maps_compose_by_hand():
    d1, d2 = bends()
    chain = compose(d1, d2)
    rng = np.random.default_rng(0)
    p = rng.random((500, 3))
    x1 = d1.forward(p)  # d1 = φ1 on its rest box: world point after the first map
    lo, hi = d2.rest_box
    want = d2.forward((x1 - lo) / (hi - lo))
    ok = np.all((x1 >= lo) & (x1 <= hi), axis=1)
    got = chain.forward(p)
    np.testing.assert_allclose(got[ok], want[ok], atol=1e-10)
    assert np.all(np.isnan(got[~ok]))
    back = chain.inverse(got[ok])
    np.testing.assert_allclose(back, p[ok], atol=1e-9)
    # deform / deform_inverse are the world maps D and D⁻¹
    y = d1.rest_box[0] + p[ok] * (d1.rest_box[1] - d1.rest_box[0])
    np.testing.assert_allclose(chain.deform(y), got[ok], atol=1e-10)
    np.testing.assert_allclose(chain.deform_inverse(got[ok]), y, atol=1e-9)


def test_chain_jacobians_against_finite_differences():
    d1, d2 = bends()
    chain = compose(d1, d2)
    p = np.random.default_rng(1).uniform(0.3, 0.7, (50, 3))
    e = 1e-6
    fd = central_jacobian(chain.forward, p, e)
    np.testing.assert_allclose(chain.jacobian(p), fd, rtol=1e-6, atol=1e-6)
    x = chain.forward(p)
    fd_inv = central_jacobian(chain.inverse, x, e)
    np.testing.assert_allclose(chain.inverse_jacobian(x), fd_inv, rtol=1e-6, atol=1e-8)


def test_chain_bounds_hold_the_image():
    d1, d2 = bends()
    chain = compose(d1, d2)
    lo, hi = chain.bounds()
    pts = chain.forward(np.random.default_rng(2).random((20000, 3)))
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    assert np.all(pts >= lo - 1e-3) and np.all(pts <= hi + 1e-3)  # face sampling: see bounds
    # and is tight: the faces' samples are the extremes, to a small fraction of a voxel
    assert np.all(pts.min(axis=0) - lo < 0.5) and np.all(hi - pts.max(axis=0) < 0.5)


@pytest.mark.parametrize("order", [0, 1, 3])
@pytest.mark.parametrize("mode", ["constant", "nearest"])
def test_chain_opencl_matches_reference(order, mode):
    d1, d2 = bends()
    vol = h(GRID.world_points()).astype(np.float32)
    kw = dict(order=order, mode=mode, output_shape=(30, 31, 33))
    ref = warp(vol, compose(d1, d2), backend="numpy", **kw)
    for variant in ("row", "voxel"):
        cl = warp(vol, compose(d1, d2), variant=variant, **kw)
        diff = np.abs(cl - ref)
        # Each stage's float32 parameters are within PARAM_ERROR_BOUND; two stages, and h
        # changes by at most ~1.5 per voxel: a few 1e-4 where the rounding does not move a
        # voxel across a face or (order 0) a rounding boundary.
        tol = 2 * 2 * PARAM_ERROR_BOUND * 48 * 1.5 * (3 if order == 3 else 1)
        if order == 0:
            assert np.mean(diff > tol) < 0.002
        else:
            assert np.mean(diff > tol) < 0.001, np.sort(diff.ravel())[-20:]
            assert np.quantile(diff, 0.99) <= tol


def test_chain_mass_and_jacobian():
    """The chain's Jacobian is the product of the maps' (chain rule), on the device too."""
    d1, d2 = bends()
    chain = compose(d1, d2)
    stats = WarpStats()
    jac = jacobian_map(GRID.shape, chain, output_shape=(20, 21, 22), stats=stats)
    ref = jacobian_map(GRID.shape, chain, output_shape=(20, 21, 22), backend="numpy")
    x = stats.grid.world_points().reshape(-1, 3)
    p = chain.inverse(x)
    with np.errstate(invalid="ignore"):
        inside = np.all((p >= 0) & (p <= 1), axis=1)
    box = np.prod(HI - LO)
    want = 1.0 / (np.linalg.det(chain.inverse_jacobian(x[inside])) * box)
    np.testing.assert_allclose(ref.reshape(-1)[inside], want, rtol=2**-24)  # float32 out
    np.testing.assert_allclose(jac.reshape(-1)[inside], want, rtol=1e-4)


@pytest.mark.parametrize("order", [1, 3])
def test_chain_interpolates_once(order):
    """A chain of two bends against two sequential warps, both against the float64 truth
    h(D⁻¹(X)): the chain's one interpolation has the smaller error and keeps more detail."""
    d1, d2 = bends()
    chain = compose(d1, d2)
    vol = h(GRID.world_points()).astype(np.float32)
    stats = WarpStats()
    once = warp(vol, chain, order=order, stats=stats)
    grid = stats.grid
    # sequential: the first bend onto the input's grid, then the second onto the chain's grid
    mid = warp(vol, d1, order=order, like=GRID)
    twice = warp(mid, d2, order=order, like=grid)
    x = grid.world_points().reshape(-1, 3)
    y = chain.deform_inverse(x)
    idx = y - GRID.origin  # unit spacing, axis-aligned: index = world - origin
    inner = np.all(np.isfinite(y), axis=1) & np.all((idx > 3) & (idx < GRID.size_xyz - 4), axis=1)
    truth = h(y[inner])
    err_once = once.reshape(-1)[inner] - truth
    err_twice = twice.reshape(-1)[inner] - truth
    rms_once, rms_twice = (float(np.sqrt(np.mean(e**2))) for e in (err_once, err_twice))
    # detail kept: standard deviation of the result relative to the truth's
    keep_once = float(np.std(once.reshape(-1)[inner]) / np.std(truth))
    keep_twice = float(np.std(twice.reshape(-1)[inner]) / np.std(truth))
    print(
        f"order {order}: rms error chain {rms_once:.4f}, sequential {rms_twice:.4f}; "
        f"detail kept {keep_once:.3f} vs {keep_twice:.3f}"
    )
    assert inner.sum() > 10000
    assert rms_once < 0.75 * rms_twice
    assert keep_once > keep_twice


def test_chain_points_on_the_device():
    d1, d2 = bends()
    chain = compose(d1, d2)
    p = np.random.default_rng(4).uniform(0.05, 0.95, (2000, 3))
    x = chain.forward(p)
    ok = np.all(np.isfinite(x), axis=1)
    np.testing.assert_allclose(chain.forward(p[ok], backend="opencl"), x[ok], atol=2e-4)
    # each stage within PARAM_ERROR_BOUND in its parameters; two stages through a box of ~48
    np.testing.assert_allclose(
        chain.inverse(x[ok], backend="opencl"), p[ok], atol=4 * PARAM_ERROR_BOUND
    )


def test_chain_domain_thinner_than_the_region_samples():
    """A chain defined on a sliver thinner than the slab planner's parameter lattice step
    (the second map's rest box is 0.8 voxels thick): slabs still read the input there, so
    the slabbed warp equals the one-pass warp and the world truth h(D⁻¹(X))."""
    d1, _ = bends()
    thin = bf.BirationalFFD.identity((LO + (10, 10, 20), LO + (30, 30, 20.8)))
    chain = compose(d1, thin)
    vol = h(GRID.world_points()).astype(np.float32)
    stats = WarpStats()
    one = warp(vol, chain, output_spacing=0.25, stats=stats)
    slabbed = warp(vol, chain, output_spacing=0.25, slab_depth=1)
    np.testing.assert_array_equal(slabbed, one)
    x = stats.grid.world_points().reshape(-1, 3)
    y = chain.deform_inverse(x)
    inner = np.all(np.isfinite(y), axis=1)
    assert inner.sum() > 1000
    # trilinear error of h at unit spacing: sum over axes of max|h''|/8
    bound = (1 / 1.7**2 + 1 / 1.3**2 + 1 / 1.1**2) / 8
    assert np.abs(one.reshape(-1)[inner] - h(y[inner])).max() < bound


@pytest.mark.parametrize("order", [1, 3])
def test_chain_slabs_equal_one_pass(order):
    """Slabs of a two-bend chain read the input regions the chain's maps carry them to
    (`WarpMap.region_forward`): thin slabs give the one-pass warp bitwise, each from a part
    of the input."""
    d1, d2 = bends()
    chain = compose(d1, d2)
    vol = h(GRID.world_points()).astype(np.float32)
    kw = dict(order=order, output_shape=(24, 26, 28))
    one = warp(vol, chain, **kw)
    stats = WarpStats()
    slabbed = warp(vol, chain, slab_depth=3, stats=stats, **kw)
    np.testing.assert_array_equal(slabbed, one)
    assert stats.slabs == 8 and stats.copied_input_bytes < 0.6 * stats.slabs * vol.nbytes


def test_transformed_is_the_map_then_the_affine_map():
    """`transformed(h)`: the control points through the affine map h, the same weights; a
    rational trilinear map commutes with affine maps, so φ' = h ∘ φ exactly, up to float64
    rounding of coordinates of size ~100: 64 eps64 max|x|."""
    d1, _ = bends()
    rng = np.random.default_rng(7)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    h = np.eye(4)
    h[:3, :3] = q * np.array([1.5, 0.7, 1.2])
    h[:3, 3] = (10.0, -20.0, 5.0)
    moved = d1.transformed(h)
    p = rng.uniform(0, 1, (500, 3))
    want = d1.forward(p) @ h[:3, :3].T + h[:3, 3]
    np.testing.assert_allclose(
        moved.forward(p), want, rtol=0, atol=64 * np.finfo(float).eps * np.abs(want).max()
    )
    # the weights are solved again from the same free weights: affine-invariant, so equal
    # up to the solve's float64 rounding
    np.testing.assert_allclose(moved.weights, d1.weights, rtol=64 * np.finfo(float).eps)


@pytest.mark.parametrize("order", [0, 1])
def test_identity_on_a_rest_box_off_the_voxel_grid(order):
    """The identity on a rest box that is no whole number of voxels (the index map's scale K
    is not an integer) reproduces the input inside the box, against the world truth
    (tests/worldcheck.py), and gives cval outside it."""
    from tests.worldcheck import world_truth

    grid = Grid((14, 15, 16), (0.5, 0.8, 1.1), (1.0, -2.0, 3.0))
    vol = bf.Volume(h(grid.world_points()).astype(np.float32), grid.spacing, grid.origin)
    lo, hi = grid.world_box()
    box = (lo + np.array([0.37, 0.55, 0.8]), hi - np.array([0.61, 0.25, 0.9]))
    ident = bf.BirationalFFD.identity(box)
    out = warp(vol.data, ident, order=order, spacing=grid.spacing, origin=grid.origin, like=grid)
    want, valid = world_truth(vol, ident, vol.affine, grid.shape, order)
    assert valid.mean() > 0.4
    # order 0: the same voxel (ties excluded by the truth); order 1: the module's bound
    # (tests/test_warp.py), L the largest neighbour steps, index error PARAM_ERROR_BOUND n
    data = vol.data.astype(float)
    lip = sum(np.abs(np.diff(data, axis=a)).max() for a in range(3))
    eps32 = np.finfo(np.float32).eps
    tol = (
        0.0
        if order == 0
        else (lip * PARAM_ERROR_BOUND * max(grid.shape) + 16 * eps32 * np.abs(data).max())
    )
    assert np.abs(out[valid] - want[valid]).max() <= tol
    x = grid.world_points()
    outside = np.any((x < box[0] - 1e-6) | (x > box[1] + 1e-6), axis=-1)
    assert outside.any() and np.all(out[outside] == 0)


def test_chain_slab_regions_hold_what_the_voxels_read():
    """Each slab's planned input box (`RegionFinder`, from the chain's maps carried
    forward) holds the input voxels its output voxels read (their D⁻¹ from the closed forms,
    to input indices, plus the linear stencil), and thin slabs read well under the whole
    input."""
    from birffd_cl.core.grid import output_grid
    from birffd_cl.engine import warpmap
    from birffd_cl.engine.warp import RegionFinder

    d1, d2 = bends()
    chain = compose(d1, d2)
    out_grid = output_grid(chain, GRID, output_shape=(24, 26, 28))
    finder = RegionFinder(warpmap.build(chain, GRID, out_grid), stencil=1)
    n = GRID.size_xyz
    to_index = GRID.world_to_index()
    checked, read = 0, 0
    for z0 in range(0, 24, 3):
        slab = finder.slab(z0, z0 + 3)
        lo, hi = np.array(slab.lo), np.array(slab.hi)
        read += np.prod(hi - lo)
        y = chain.deform_inverse(out_grid.world_points((z0, z0 + 3)).reshape(-1, 3))
        y = y[np.all(np.isfinite(y), axis=1)]
        if not len(y):
            continue
        f = y @ to_index[1:, 1:].T + to_index[1:, 0]
        need_lo = np.clip(np.floor(f.min(axis=0)) - 1, 0, n - 1)
        need_hi = np.clip(np.ceil(f.max(axis=0)) + 2, 1, n)
        assert np.all(lo <= need_lo) and np.all(hi >= need_hi), (z0, lo, hi, need_lo, need_hi)
        checked += 1
    assert checked >= 6 and read < 0.6 * 8 * np.prod(n)
