"""The OpenCL engine against the numpy reference and against scipy.ndimage.

Tolerance (float32 kernels vs float64 reference), derived, not tuned:
- The kernels' parameters are within `PARAM_ERROR_BOUND` of the exact ones inside the
  deformed region (checked below with ramp volumes), so the continuous input index is
  within `df = PARAM_ERROR_BOUND * n` voxels.
- A trilinear (or nearest-free) interpolant moves by at most `L * df`, L being the sum
  over axes of the largest neighbour difference of the input; cubic B-splines by at
  most 2 L df (their derivative is bounded by twice the largest coefficient step).
- float32 arithmetic adds a few ulps of the largest value: 16 eps32 max|v|.
- Integer outputs are rounded half to even: half a unit more against the float64
  reference's float result, one unit against its integer result.
- Voxels whose exact parameters lie within df of the cube's faces may fall on either
  side, and nearest-neighbour voxels whose index is within df of a half-integer (a
  rounding flip) may pick either neighbour: those are excluded, and the test checks that
  they are rare. Every other order-0 voxel copies the same input voxel: exact.
"""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
from nets import PERMUTATIONS, fig2, fig3, parallelepiped, permute_net, random_apex_net
from scipy import ndimage

from birffd_cl import BirationalFFD, solve
from birffd_cl.core.closed_form import compose_affine, fit_float32, inverse_jacobian, inverse_map
from birffd_cl.core.grid import Grid, output_grid
from birffd_cl.engine import warpmap
from birffd_cl.engine.warp import PARAM_ERROR_BOUND, WarpStats, jacobian_map, warp

SHAPE = (18, 21, 24)  # input (z, y, x)


def smooth_volume(shape, seed=0, channels=None):
    rng = np.random.default_rng(seed)
    full = shape + ((channels,) if channels else ())
    noise = rng.normal(size=full)
    sigma = (2.0, 2.0, 2.0) + ((0,) if channels else ())
    vol = ndimage.gaussian_filter(noise, sigma)
    vol = (vol - vol.min()) / (vol.max() - vol.min())
    return vol


def as_dtype(vol, dtype):
    dtype = np.dtype(dtype)
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        lo, hi = (max(info.min, -20000), min(info.max, 40000))
        return np.rint(lo + vol * (hi - lo)).astype(dtype)
    return vol.astype(dtype)


def nets_by_kind():
    out = {"111": solve(fig2(), [1, 1, 2 / 3, 1])}
    for perm in PERMUTATIONS:
        ffd = solve(permute_net(fig3(), perm))
        out.setdefault(ffd.kind, ffd)
    return out


NETS = nets_by_kind()


def place(ffd, shape=SHAPE):
    """Input geometry whose box is the net's bounding box (a deformation of comparable size)."""
    lo, hi = ffd.bounds()
    spacing = (hi - lo) / np.array(shape[::-1])
    return dict(spacing=spacing, origin=lo + spacing / 2)


def reference_params(ffd, shape, geometry, **grid_kw):
    in_grid = Grid(shape, geometry["spacing"], geometry["origin"])
    out_grid = output_grid(ffd, in_grid, **grid_kw)
    block = compose_affine(ffd.inverse_coefficients(), out_grid.index_to_world())
    nz, ny, nx = out_grid.shape
    iz, iy, ix = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    pts = np.stack([ix.ravel(), iy.ravel(), iz.ravel()], -1).astype(float)
    pn = inverse_map(block, pts) * in_grid.size_xyz
    return pn.reshape(out_grid.shape + (3,)), in_grid.size_xyz


def nearest_flip_band(pn, n, df):
    """Voxels whose exact continuous index is within `df` of a nearest-neighbour rounding
    boundary: order 0 picks voxel floor(f + 1/2) of f = pn - 1/2, which flips where pn is an
    integer. The boundaries at pn = 0 and pn = n are not counted: beyond them `nearest`
    clamps to the same edge voxel and `constant` gives cval (excluded separately)."""
    with np.errstate(invalid="ignore"):
        near = (np.abs(pn - np.rint(pn)) < df) & (pn > df) & (pn < n - df)
    return np.any(near, axis=-1)


def assert_matches_reference(cl, ref, src, pn, n, order, mode, dtype, scale=1.0, rel=0.0):
    """`cl` within the module docstring's bound of `ref`; `scale`, `rel`: outputs are the
    samples times factors `scale` (per voxel), each within `rel` of the reference's."""
    df = PARAM_ERROR_BOUND * n.max()
    data = src.astype(float) if src.ndim == 4 else src.astype(float)[..., None]
    big = np.abs(data).max()
    if order == 0:
        # Away from a rounding flip both pick the same input voxel and copy it: exact, but
        # for a float64 input, which the kernels read as float32 (half an ulp).
        tol = big * np.finfo(np.float32).eps / 2 if np.dtype(dtype) == np.float64 else 0.0
    else:
        lip = sum(np.abs(np.diff(data, axis=a)).max() for a in range(3))
        lip *= 2.0 if order == 3 else 1.0
        tol = lip * df + 16 * np.finfo(np.float32).eps * big
        if np.dtype(dtype).kind in "iu":
            # rounded half to even: half a unit from the float value, one unit between two
            # roundings of values within tol of each other
            tol += 0.5 if ref.dtype.kind == "f" else 1.0
        elif np.dtype(dtype) == np.float16:
            tol += big * 2.0**-10
    tol = np.broadcast_to((tol + big * rel) * np.asarray(scale, float), pn.shape[:3])
    excluded = np.zeros(pn.shape[:3], bool)
    if mode == "constant":
        with np.errstate(invalid="ignore"):
            excluded |= np.any((np.abs(pn) < df) | (np.abs(pn - n) < df), axis=-1)
    if order == 0:
        excluded |= nearest_flip_band(pn, n, df)
    keep = ~excluded
    diff = np.abs(cl.astype(float) - ref.astype(float))
    if diff.ndim == 4:
        diff = diff.max(axis=-1)
    worst = np.argmax(np.where(keep, diff - tol, -np.inf))
    assert np.all(diff[keep] <= tol[keep]), (diff.flat[worst], tol.flat[worst])
    assert excluded.mean() < 0.03, excluded.mean()


@pytest.mark.parametrize("kind", sorted(NETS))
@pytest.mark.parametrize("order", [0, 1, 3])
@pytest.mark.parametrize("mode", ["constant", "nearest"])
def test_opencl_matches_reference_kinds_orders_modes(kind, order, mode):
    ffd = NETS[kind]
    vol = smooth_volume(SHAPE, seed=1).astype(np.float32)
    geom = place(ffd)
    kw = dict(order=order, mode=mode, cval=-1.0, output_shape=(20, 23, 26), **geom)
    cl = warp(vol, ffd, **kw)
    ref = warp(vol, ffd, backend="numpy", **kw)
    pn, n = reference_params(ffd, SHAPE, geom, output_shape=(20, 23, 26))
    assert_matches_reference(cl, ref, vol, pn, n, order, mode, np.float32)
    inside = np.all((pn >= 0) & (pn <= n), axis=-1)
    if mode == "constant":
        assert np.all(cl[~inside & (np.abs(pn - n / 2).max(-1) > n.max())] == -1.0)
    assert 0.1 < inside.mean() < 0.9


@pytest.mark.parametrize("kind", sorted(NETS))
@pytest.mark.parametrize("order", [0, 1, 3])
def test_voxel_variant_matches_reference(kind, order):
    ffd = NETS[kind]
    vol = smooth_volume(SHAPE, seed=11).astype(np.float32)
    geom = place(ffd)
    kw = dict(order=order, output_shape=(17, 18, 19), **geom)
    cl = warp(vol, ffd, variant="voxel", **kw)
    ref = warp(vol, ffd, backend="numpy", **kw)
    pn, n = reference_params(ffd, SHAPE, geom, output_shape=(17, 18, 19))
    assert_matches_reference(cl, ref, vol, pn, n, order, "constant", np.float32)


@pytest.mark.parametrize("kind", sorted(NETS))
@pytest.mark.parametrize("order", [0, 1, 3])
def test_voxel_variant_nearest_mode(kind, order):
    ffd = NETS[kind]
    vol = smooth_volume(SHAPE, seed=12).astype(np.float32)
    geom = place(ffd)
    kw = dict(order=order, mode="nearest", cval=-1.0, output_shape=(20, 23, 26), **geom)
    cl = warp(vol, ffd, variant="voxel", **kw)
    ref = warp(vol, ffd, backend="numpy", **kw)
    pn, n = reference_params(ffd, SHAPE, geom, output_shape=(20, 23, 26))
    assert_matches_reference(cl, ref, vol, pn, n, order, "nearest", np.float32)
    assert not np.any(cl == -1.0)  # nearest: no voxel is cval
    inside = np.all((pn >= 0) & (pn <= n), axis=-1)
    assert 0.1 < inside.mean() < 0.9  # and many voxels are clamped


@pytest.mark.parametrize("mode", ["constant", "nearest"])
@pytest.mark.parametrize("order", [0, 1, 3])
def test_voxel_variant_channels(order, mode):
    ffd = NETS["111"]
    vol = smooth_volume(SHAPE, seed=13, channels=3).astype(np.float32)
    geom = place(ffd)
    kw = dict(order=order, mode=mode, cval=-1.0, output_shape=(15, 16, 17), **geom)
    cl = warp(vol, ffd, variant="voxel", **kw)
    ref = warp(vol, ffd, backend="numpy", **kw)
    assert cl.shape == (15, 16, 17, 3)
    pn, n = reference_params(ffd, SHAPE, geom, output_shape=(15, 16, 17))
    assert_matches_reference(cl, ref, vol, pn, n, order, mode, np.float32)
    for c in range(3):  # channels are warped independently, each as the volume alone
        alone = warp(np.ascontiguousarray(vol[..., c]), ffd, variant="voxel", **kw)
        np.testing.assert_array_equal(cl[..., c], alone)


@pytest.mark.parametrize("kind", ["111", "211"])
def test_voxel_variant_mass_preservation(kind):
    ffd = NETS[kind]
    shape = (30, 30, 30)
    vol = smooth_volume(shape, seed=10).astype(np.float32)
    geom = place(ffd, shape)
    kw = dict(
        order=1, mode="constant", mass_preserving=True, output_spacing=geom["spacing"], **geom
    )
    cl = warp(vol, ffd, variant="voxel", **kw)
    ref = warp(vol, ffd, backend="numpy", **kw)
    # As the row variant's test: sums within 1%, and far from it without the factor.
    assert abs(cl.sum(dtype=np.float64) / vol.sum(dtype=np.float64) - 1) < 0.01
    plain = warp(vol, ffd, variant="voxel", **{**kw, "mass_preserving": False})
    assert abs(plain.sum(dtype=np.float64) / vol.sum(dtype=np.float64) - 1) > 0.05
    # Voxel by voxel: samples times the volume factor F = |det d(param)/d(index)| det_scale
    # (det_scale = prod(n): output spacing = input spacing), exact here in float64; the
    # kernels' float32 F is within 16 kappa eps32 of it (kappa <= 3 for these nets, 2.5
    # measured: test_jacobian_map_against_finite_differences): 48 eps32. Measured: 1/40 of
    # the bound (whose L df term is the module docstring's contract, as everywhere here).
    in_grid = Grid(shape, geom["spacing"], geom["origin"])
    out_grid = output_grid(ffd, in_grid, output_spacing=geom["spacing"])
    block = compose_affine(ffd.inverse_coefficients(), out_grid.index_to_world())
    iz, iy, ix = np.meshgrid(*[np.arange(k) for k in out_grid.shape], indexing="ij")
    pts = np.stack([ix.ravel(), iy.ravel(), iz.ravel()], -1).astype(float)
    det = np.linalg.det(inverse_jacobian(block, pts)).reshape(out_grid.shape)
    factor = np.abs(det) * np.prod(in_grid.size_xyz)
    pn, n = reference_params(ffd, shape, geom, output_spacing=geom["spacing"])
    inside = np.all((pn >= 0) & (pn <= n), axis=-1)
    assert np.ptp(factor[inside]) > 0.5  # a real, varying volume change
    assert_matches_reference(
        cl,
        ref,
        vol,
        pn,
        n,
        1,
        "constant",
        np.float32,
        scale=factor,
        rel=48 * np.finfo(np.float32).eps,
    )


@pytest.mark.parametrize("dtype", ["uint8", "uint16", "int16", "float16", "float32", "float64"])
@pytest.mark.parametrize("order", [0, 1, 3])
def test_opencl_matches_reference_dtypes(dtype, order):
    ffd = NETS["121"]
    vol = as_dtype(smooth_volume(SHAPE, seed=2), dtype)
    geom = place(ffd)
    kw = dict(order=order, output_shape=(17, 19, 22), **geom)
    cl = warp(vol, ffd, **kw)
    ref = warp(vol, ffd, backend="numpy", **kw)
    assert cl.dtype == vol.dtype and ref.dtype == vol.dtype
    pn, n = reference_params(ffd, SHAPE, geom, output_shape=(17, 19, 22))
    assert_matches_reference(cl, ref, vol, pn, n, order, "constant", dtype)
    if np.dtype(dtype).kind in "iu":
        # Integer outputs are the float result saturated and rounded half to even: the
        # reference's exactly that of its float64 result, the kernels' within half a unit
        # of it (plus the float32 tolerance; saturation is 1-Lipschitz).
        info = np.iinfo(dtype)
        exact = np.clip(
            warp(vol, ffd, backend="numpy", output_dtype=np.float64, **kw), info.min, info.max
        )
        np.testing.assert_array_equal(ref, np.rint(exact).astype(dtype))
        assert_matches_reference(cl, exact, vol, pn, n, order, "constant", dtype)


@pytest.mark.parametrize("channels", [1, 2, 3])
@pytest.mark.parametrize("order", [0, 1, 3])
def test_opencl_matches_reference_channels(channels, order):
    ffd = NETS["111"]
    vol = smooth_volume(SHAPE, seed=3, channels=channels).astype(np.float32)
    geom = place(ffd)
    kw = dict(order=order, mode="nearest", output_shape=(15, 16, 17), **geom)
    cl = warp(vol, ffd, **kw)
    ref = warp(vol, ffd, backend="numpy", **kw)
    assert cl.shape == (15, 16, 17, channels)
    pn, n = reference_params(ffd, SHAPE, geom, output_shape=(15, 16, 17))
    assert_matches_reference(cl, ref, vol, pn, n, order, "nearest", np.float32)
    # Channels are warped independently: channel c equals warping channel c alone.
    single = warp(np.ascontiguousarray(vol[..., -1]), ffd, **kw)
    np.testing.assert_array_equal(cl[..., -1], single)


@pytest.mark.parametrize("seed", range(6))
def test_random_nets_and_grids(seed):
    rng = np.random.default_rng(100 + seed)
    cp = random_apex_net(rng, at_infinity=seed % 3 == 0)
    ffd = solve(permute_net(cp, PERMUTATIONS[seed]), rng.uniform(0.5, 2, 4))
    shape = tuple(int(v) for v in rng.integers(8, 30, size=3))
    out_shape = tuple(int(v) for v in rng.integers(8, 30, size=3))
    vol = smooth_volume(shape, seed=seed).astype(np.float32)
    geom = place(ffd, shape)
    order = (0, 1, 3)[seed % 3]
    kw = dict(order=order, output_shape=out_shape, **geom)
    cl = warp(vol, ffd, **kw)
    ref = warp(vol, ffd, backend="numpy", **kw)
    pn, n = reference_params(ffd, shape, geom, output_shape=out_shape)
    assert_matches_reference(cl, ref, vol, pn, n, order, "constant", np.float32)


@pytest.mark.parametrize("kind", sorted(NETS))
def test_parameter_error_bound(kind):
    """Linear interpolation of a ramp returns the continuous index the kernel computed."""
    ffd = NETS[kind]
    shape = (40, 50, 60)
    iz, iy, ix = np.meshgrid(*[np.arange(k) for k in shape], indexing="ij")
    ramp = np.stack([ix, iy, iz], -1).astype(np.float32)
    geom = place(ffd, shape)
    kw = dict(order=1, mode="nearest", output_shape=(48, 52, 56), **geom)
    cl = warp(ramp, ffd, **kw)
    pn, n = reference_params(ffd, shape, geom, output_shape=(48, 52, 56))
    exact = np.clip(pn - 0.5, 0, n - 1)
    err = np.abs(cl - exact).max(axis=(0, 1, 2))
    assert np.all(err <= PARAM_ERROR_BOUND * n + 8 * np.finfo(np.float32).eps * n), err


@pytest.mark.parametrize("order", [0, 1, 3])
@pytest.mark.parametrize("backend", ["opencl", "numpy"])
@pytest.mark.parametrize("dtype", ["uint8", "float32"])
def test_identity_reproduces_input(order, backend, dtype):
    vol = as_dtype(smooth_volume((12, 13, 14), seed=4), dtype)
    spacing, origin = (0.5, 2.0, 1.25), (-3.0, 4.0, 10.0)
    grid = Grid(vol.shape, spacing, origin)
    ffd = BirationalFFD.identity(grid.box())
    out = warp(vol, ffd, order=order, spacing=spacing, origin=origin, backend=backend)
    assert out.shape == vol.shape
    if order == 3 and dtype == "float32":
        # The interpolating spline reproduces its samples up to float32 coefficient rounding.
        np.testing.assert_allclose(out, vol, rtol=0, atol=1e-6)
    else:
        np.testing.assert_array_equal(out, vol)


def affine_index_map(ffd, shape, geom, out_shape):
    """`(matrix, offset)` of scipy's `affine_transform` for an affine net: output index
    (z, y, x) -> input index (z, y, x), from the exact inverse."""
    in_grid = Grid(shape, geom["spacing"], geom["origin"])
    out_grid = output_grid(ffd, in_grid, output_shape=out_shape)
    block = compose_affine(ffd.inverse_coefficients(), out_grid.index_to_world())
    n = in_grid.size_xyz
    base = inverse_map(block, np.zeros((1, 3)))[0] * n - 0.5
    cols = [inverse_map(block, e[None])[0] * n - 0.5 - base for e in np.eye(3)]
    return np.stack(cols, axis=1)[::-1, ::-1], base[::-1]


def test_parallelepiped_equals_scipy_affine_transform():
    rng = np.random.default_rng(9)
    cp = parallelepiped(rng)
    ffd = solve(cp)
    vol = smooth_volume((20, 22, 24), seed=5)
    geom = place(ffd, vol.shape)
    out_shape = (26, 25, 27)
    for order in (1, 3):
        for backend in ("opencl", "numpy"):
            src = vol if backend == "numpy" else vol.astype(np.float32)
            ours = warp(
                src,
                ffd,
                order=order,
                mode="nearest",
                output_shape=out_shape,
                backend=backend,
                **geom,
            )
            matrix, offset = affine_index_map(ffd, vol.shape, geom, out_shape)
            theirs = ndimage.affine_transform(
                vol, matrix, offset, output_shape=out_shape, order=order, mode="nearest"
            )
            pn, nn = reference_params(ffd, vol.shape, geom, output_shape=out_shape)
            inside = np.all((pn >= 0) & (pn <= nn), axis=-1)
            # float32: the module docstring's bound. float64 (ours and scipy's): the same
            # operations, whose rounding errors all scale with the unit roundoff, so the same
            # bound times eps64 / eps32, twice (our closed form, and scipy's affine
            # coordinates built from it). Measured: 1.1e-14 (orders 1 and 3) vs 8e-14, 1.6e-13.
            eps32 = np.finfo(np.float32).eps
            lip = sum(np.abs(np.diff(vol, axis=a)).max() for a in range(3))
            tol = (2 if order == 3 else 1) * lip * PARAM_ERROR_BOUND * nn.max() + 16 * eps32
            if backend == "numpy":
                tol *= 2 * np.finfo(np.float64).eps / eps32
            np.testing.assert_allclose(ours[inside], theirs[inside], atol=tol, rtol=0)
            assert inside.mean() > 0.05


def test_cubic_matches_scipy_map_coordinates():
    ffd = NETS["112"]
    vol = smooth_volume(SHAPE, seed=6)
    geom = place(ffd)
    out_shape = (19, 20, 21)
    pn, n = reference_params(ffd, SHAPE, geom, output_shape=out_shape)
    inside = np.all((pn >= 0) & (pn <= n), axis=-1)
    coords = (pn[inside] - 0.5)[:, ::-1].T  # (z, y, x) index rows
    theirs = ndimage.map_coordinates(vol, coords, order=3, mode="nearest")
    ref = warp(vol, ffd, order=3, output_shape=out_shape, backend="numpy", **geom)
    # Same coordinates, both float64: they differ by the rounding of the prefilter's three
    # passes and of the 64-tap sum, a few ulps of the largest coefficient each: 16 eps64
    # max|c|. Measured 5.6e-16, bound 3.6e-15.
    coef = ndimage.spline_filter(vol, order=3, mode="nearest")
    tol64 = 16 * np.finfo(np.float64).eps * np.abs(coef).max()
    np.testing.assert_allclose(ref[inside], theirs, atol=tol64, rtol=0)
    cl = warp(vol.astype(np.float32), ffd, order=3, output_shape=out_shape, **geom)
    lip = sum(np.abs(np.diff(vol, axis=a)).max() for a in range(3))
    tol = 2 * lip * PARAM_ERROR_BOUND * n.max() + 1e-6
    keep = np.all((pn[inside] > 1e-3) & (pn[inside] < n - 1e-3), axis=-1)
    np.testing.assert_allclose(cl[inside][keep], theirs[keep], atol=tol, rtol=0)


def test_nearest_preserves_frog_labels():
    import pyvista as pv
    from pyvista import examples

    path = examples.dir_path + "/frog_tissues.vti"
    image = pv.read(path)
    labels = np.asarray(image.point_data[image.array_names[0]])
    nx, ny, nz = image.dimensions
    vol = labels.reshape(nz, ny, nx)[::3, ::3, ::3].copy()
    geom = dict(spacing=np.asarray(image.spacing) * 3, origin=np.asarray(image.origin))
    grid = Grid(vol.shape, geom["spacing"], geom["origin"])
    lo, hi = grid.box()
    size = hi - lo
    cp = np.zeros((2, 2, 2, 3))
    for i, j, k in itertools.product(range(2), repeat=3):
        cp[i, j, k] = lo + size * np.array([i, j, k])
    cp[1, :, :, 0] += 0.15 * size[0]  # stretch Σ1
    cp[:, 1, 1] += [0.1 * size[0], 0.05 * size[1], 0.1 * size[2]]
    ffd = solve(cp)
    out = warp(vol, ffd, order=0, cval=0, **geom)
    assert out.dtype == vol.dtype
    assert set(np.unique(out)) <= set(np.unique(vol)) | {0}
    assert len(np.unique(out)) >= len(np.unique(vol)) - 2
    ref = warp(vol, ffd, order=0, cval=0, backend="numpy", **geom)
    assert (out != ref).mean() < 1e-3


@pytest.mark.parametrize("order", [0, 1, 3])
def test_slabs_equal_one_pass(order):
    ffd = NETS["211"]
    vol = smooth_volume(SHAPE, seed=7).astype(np.float32)
    geom = place(ffd)
    kw = dict(order=order, output_shape=(23, 20, 19), **geom)
    one = warp(vol, ffd, **kw)
    for depth in (1, 4, 7):
        stats = WarpStats()
        slabbed = warp(vol, ffd, slab_depth=depth, stats=stats, **kw)
        assert stats.slabs == -(-23 // depth)
        np.testing.assert_array_equal(slabbed, one)
    ref_one = warp(vol, ffd, backend="numpy", **kw)
    np.testing.assert_array_equal(warp(vol, ffd, backend="numpy", slab_depth=5, **kw), ref_one)


@pytest.mark.parametrize("backend", ["opencl", "numpy"])
def test_stats_hold_the_prefilter_time_of_order_3(backend):
    """Order 3 records its prefilter's wall time (the benchmark splits order 3 by it),
    summed over warps given the same stats; orders 0 and 1 have none to record."""
    ffd = NETS["111"]
    vol = smooth_volume(SHAPE, seed=9).astype(np.float32)
    kw = dict(output_shape=(12, 11, 10), backend=backend, **place(ffd))
    stats = WarpStats()
    t = time.perf_counter()
    warp(vol, ffd, order=3, stats=stats, **kw)
    first = stats.details["prefilter_seconds"]
    assert 0 < first <= time.perf_counter() - t
    warp(vol, ffd, order=3, stats=stats, **kw)  # the same stats: the seconds add up
    assert stats.details["prefilter_seconds"] > first
    stats = WarpStats()
    warp(vol, ffd, order=1, stats=stats, **kw)
    assert "prefilter_seconds" not in stats.details


def test_memory_limit_slabs_and_memmap(tmp_path):
    ffd = NETS["111"]
    vol = smooth_volume((30, 32, 34), seed=8).astype(np.float32)
    path = tmp_path / "in.npy"
    np.save(path, vol)
    mm = np.load(path, mmap_mode="r")
    geom = place(ffd, vol.shape)
    kw = dict(order=1, output_shape=(40, 36, 38), **geom)
    one = warp(vol, ffd, **kw)
    out = np.lib.format.open_memmap(
        tmp_path / "out.npy", mode="w+", dtype=np.float32, shape=(40, 36, 38)
    )
    stats = WarpStats()
    done = []
    warp(
        mm,
        ffd,
        out=out,
        memory_limit=200_000,
        stats=stats,
        progress=lambda i, n: done.append((i, n)),
        **kw,
    )
    assert stats.slabs >= 3 and done[-1] == (stats.slabs, stats.slabs)
    assert 0 < stats.copied_input_bytes < stats.slabs * vol.nbytes
    np.testing.assert_array_equal(np.asarray(out), one)


def test_memory_limit_too_small_is_an_error():
    ffd = NETS["111"]
    vol = smooth_volume((10, 10, 10)).astype(np.float32)
    with pytest.raises(MemoryError, match="memory limit"):
        warp(vol, ffd, memory_limit=10, **place(ffd, vol.shape))


@pytest.mark.parametrize("kind", ["111", "112"])
@pytest.mark.parametrize("backend", ["opencl", "numpy"])
def test_jacobian_map_against_finite_differences(kind, backend):
    ffd = NETS[kind]
    geom = place(ffd)
    out_shape = (16, 17, 18)
    jac = jacobian_map(SHAPE, ffd, output_shape=out_shape, backend=backend, **geom)
    in_grid = Grid(SHAPE, geom["spacing"], geom["origin"])
    out_grid = output_grid(ffd, in_grid, output_shape=out_shape)
    pts = out_grid.world_points().reshape(-1, 3)
    stu = ffd.inverse(pts)
    inside = np.all((stu >= 0) & (stu <= 1), axis=1)
    box_lo, box_hi = in_grid.box()
    h = 1e-6
    fd = np.stack(
        [
            (ffd.forward(stu[inside] + h * e) - ffd.forward(stu[inside] - h * e)) / (2 * h)
            for e in np.eye(3)
        ],
        axis=-1,
    )
    expected = np.linalg.det(fd) / np.prod(box_hi - box_lo)
    got = jac.reshape(-1)[inside]
    # Relative tolerance per voxel, derived:
    # - finite differences: each entry off by eps64 max|x| / h (rounding; the truncation,
    #   h^2 |phi'''| / 6, is ~1e-12 smaller), relative to the smallest column of d phi;
    #   the determinant multiplies relative entry errors by 3 kappa (kappa: its condition
    #   number, the sum of |terms| of its expansion over |det|).
    # - numpy: float64, then the map is stored as float32: half an ulp, eps32 / 2.
    # - OpenCL: det of the inverse's Jacobian is a triple product of float32 gradients,
    #   each component a few roundings: 16 kappa(d phi^-1) eps32.
    # Measured max relative error / bound: numpy 5.77e-8 / 6.0e-8; OpenCL (kappa ~1.3-2.5)
    # at most 5.75 kappa eps32.
    eps32, eps64 = np.finfo(np.float32).eps, np.finfo(np.float64).eps
    col = np.linalg.norm(fd, axis=1).min(axis=-1)
    fd_err = 3 * det_condition(fd) * eps64 * np.abs(pts).max() / (h * col)
    if backend == "opencl":
        rtol = 16 * det_condition(np.linalg.inv(fd)) * eps32 + fd_err
    else:
        rtol = eps32 / 2 + fd_err
    rel = np.abs(got / expected - 1)
    assert np.all(rel <= rtol), (rel.max(), rtol[np.argmax(rel / rtol)])
    assert np.all(jac.reshape(-1)[~inside] == 0.0)


def det_condition(m):
    """Condition number of 3x3 determinants `(n, 3, 3)`: sum of |terms| / |det|."""
    terms = sum(
        np.abs(m[:, 0, i] * m[:, 1, j] * m[:, 2, k]) for i, j, k in itertools.permutations(range(3))
    )
    return terms / np.abs(np.linalg.det(m))


def test_identity_jacobian_is_one():
    ffd = BirationalFFD.identity(((0, 0, 0), (10, 12, 14)))
    jac = jacobian_map((14, 12, 10), ffd, spacing=1.0, origin=0.5)
    np.testing.assert_allclose(jac, 1.0, rtol=1e-5)


@pytest.mark.parametrize("kind", ["111", "211"])
def test_mass_preservation(kind):
    ffd = NETS[kind]
    shape = (30, 30, 30)
    vol = smooth_volume(shape, seed=10).astype(np.float32)
    geom = place(ffd, shape)
    # Output at the input spacing: sums compare directly.
    kw = dict(
        order=1, mode="constant", mass_preserving=True, output_spacing=geom["spacing"], **geom
    )
    for backend in ("opencl", "numpy"):
        out = warp(vol, ffd, backend=backend, **kw)
        # Stated tolerance: 1% (resampling a smooth density at the same resolution).
        assert abs(out.sum(dtype=np.float64) / vol.sum(dtype=np.float64) - 1) < 0.01
        plain = warp(vol, ffd, backend=backend, **{**kw, "mass_preserving": False})
        assert abs(plain.sum(dtype=np.float64) / vol.sum(dtype=np.float64) - 1) > 0.05


def test_default_output_grid_covers_bounds():
    ffd = NETS["112"]
    geom = place(ffd)
    vol = smooth_volume(SHAPE).astype(np.float32)
    stats = WarpStats()
    out = warp(vol, ffd, stats=stats, **geom)
    grid = stats.details["output_grid"]
    lo, hi = grid.box()
    blo, bhi = ffd.bounds()
    assert np.all(lo <= blo + 1e-9) and np.all(hi >= bhi - 1e-9)
    np.testing.assert_allclose(grid.spacing, geom["spacing"])
    assert out.shape == grid.shape


def test_like_and_options_validation():
    ffd = NETS["111"]
    vol = smooth_volume((8, 9, 10)).astype(np.float32)
    like = Grid((5, 6, 7), 0.3, 0.0)
    assert warp(vol, ffd, like=like).shape == (5, 6, 7)
    with pytest.raises(ValueError, match="order"):
        warp(vol, ffd, order=2)
    with pytest.raises(ValueError, match="mode"):
        warp(vol, ffd, mode="wrap")
    with pytest.raises(ValueError, match="backend"):
        warp(vol, ffd, backend="cuda")
    with pytest.raises(ValueError, match="shape"):
        warp(np.zeros((3, 3)), ffd)
    with pytest.raises(ValueError, match="out must have"):
        warp(vol, ffd, like=like, out=np.zeros((5, 6, 8), np.float32))
    with pytest.raises(ValueError, match="output_shape"):
        warp(vol, ffd, output_shape=(0, 4, 5))
    assert warp(vol, ffd, output_shape=(1, 4, 5)).shape == (1, 4, 5)  # one plane is fine


def test_points_opencl_match_numpy():
    for ffd in NETS.values():
        rng = np.random.default_rng(0)
        p = rng.random((100_000, 3))
        x = ffd.forward(p)
        # φ on the device is float32 in the net's frame (centred, unit diameter): p rounded
        # (half an ulp each), the Bernstein products and the 8-term sums relative to the
        # weighted control points (|P| <= 1 there), one division: about 16 roundings of at
        # most half an ulp of 1, so 8 eps32 times the net's diameter in world units.
        # Measured: at most 1.05 eps32 diameters.
        cp = ffd.control_points.reshape(-1, 3)
        diameter = np.linalg.norm(cp[:, None] - cp[None], axis=-1).max()
        np.testing.assert_allclose(
            ffd.forward(p, backend="opencl"),
            x,
            atol=8 * np.finfo(np.float32).eps * diameter,
            rtol=0,
        )
        np.testing.assert_allclose(ffd.inverse(x, backend="opencl"), p, atol=PARAM_ERROR_BOUND)


def test_point_backends_are_named_in_the_errors():
    """A backend that is neither is refused naming it; the device entry points
    (engine.points) say they are the device's when handed the numpy backend."""
    from birffd_cl.engine import points

    ffd = NETS["111"]
    with pytest.raises(ValueError, match="got 'cuda'"):
        ffd.inverse(np.zeros((1, 3)), backend="cuda")
    with pytest.raises(ValueError, match="maps on the device"):
        points.inverse_points(ffd, np.zeros((1, 3)), backend="numpy")


@pytest.mark.parametrize("direction", ["axes", "flipped", "oblique"])
def test_voxel_box_against_world_corners(direction):
    """The input voxels a parameter box reads (`WarpMap.voxel_box`, the slab planner's
    region): from the box's 8 corners carried to world (the rest box) and to input indices
    by the input's own inverse affine: the index map is affine, so its extremes are at
    corners; then the stencil and the volume's bounds."""
    c, s = np.cos(0.4), np.sin(0.4)
    dirs = {
        "axes": np.eye(3),
        "flipped": np.diag([1.0, -1.0, -1.0]),
        "oblique": np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
    }
    in_grid = Grid(SHAPE, (0.7, 1.1, 0.9), (2.0, -3.0, 5.0), dirs[direction])
    ffd = NETS["112"]
    wmap = warpmap.build(ffd, in_grid, output_grid(ffd, in_grid, output_shape=(9, 10, 11)))
    lo_box, hi_box = wmap.chain.maps[0].rest_box
    to_index = in_grid.world_to_index()
    n = in_grid.size_xyz.astype(int)
    rng = np.random.default_rng(5)
    for _ in range(20):
        plo, phi = np.sort(rng.uniform(-0.2, 1.2, (2, 3)), axis=0)
        stencil = int(rng.integers(0, 3))
        box = np.clip([plo, phi], 0.0, 1.0)
        corners = np.array(
            [[box[i][0], box[j][1], box[k][2]] for i, j, k in itertools.product((0, 1), repeat=3)]
        )
        world = lo_box + corners * (hi_box - lo_box)
        f = world @ to_index[1:, 1:].T + to_index[1:, 0]
        want_lo = np.clip(np.floor(f.min(axis=0)).astype(int) - stencil, 0, n - 1)
        want_hi = np.clip(np.ceil(f.max(axis=0)).astype(int) + stencil + 1, 1, n)
        got_lo, got_hi = wmap.voxel_box(plo, phi, stencil)
        assert got_lo == tuple(want_lo) and got_hi == tuple(want_hi), (plo, phi, stencil)


def test_fit_float32_rescales_only_far_out_plane_groups():
    """`fit_float32` scales a plane group (P, Q together; A0, B0, A1, B1 together) by a power
    of two when its largest coefficient is outside [2^-60, 2^60], into [1/2, 1): the map is
    unchanged (N / (N + M) of exactly scaled N and M: bitwise), float32 can hold it, and
    groups inside the range, bounds included, are left alone."""
    base = compose_affine(
        NETS["112"].inverse_coefficients(),
        output_grid(NETS["112"], Grid(SHAPE), output_shape=(9, 10, 11)).index_to_world(),
    )
    pts = np.random.default_rng(6).uniform(0, 10, (500, 3))
    groups = ([0, 1], [2, 3, 4, 5])
    for exponent, moved in (
        (60, False),
        (61, True),
        (-60, False),
        (-61, True),
        (100, True),
        (-100, True),
    ):
        planes = base.reshape(3, 6, 4).copy()
        for axis in range(3):
            for g in groups:
                big = np.abs(planes[axis, g]).max()
                planes[axis, g] *= 2.0 ** (exponent - np.frexp(big)[1])  # max < 2^e
        for axis in range(3):  # then the largest coefficient exactly 2^e
            for g in groups:
                sub = planes[axis, g]
                i = np.unravel_index(np.argmax(np.abs(sub)), sub.shape)
                sub[i] = np.sign(sub[i]) * 2.0**exponent
                planes[axis, g] = sub
        block = planes.reshape(-1)
        fitted = fit_float32(block)
        for axis in range(3):
            for g in groups:
                big = np.abs(fitted.reshape(3, 6, 4)[axis, g]).max()
                if moved:
                    assert 0.5 <= big < 1.0, (exponent, axis, g, big)
                else:
                    assert big == 2.0**exponent, (exponent, axis, g, big)
        np.testing.assert_array_equal(inverse_map(fitted, pts), inverse_map(block, pts))
