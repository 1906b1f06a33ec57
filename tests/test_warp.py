"""The OpenCL engine against the numpy reference and against scipy.ndimage.

Tolerance (float32 kernels vs float64 reference), derived, not tuned:
- The kernels' parameters are within `PARAM_ERROR_BOUND` of the exact ones inside the
  deformed region (checked below with ramp volumes), so the continuous input index is
  within `df = PARAM_ERROR_BOUND * n` voxels.
- A trilinear (or nearest-free) interpolant moves by at most `L * df`, L being the sum
  over axes of the largest neighbour difference of the input; cubic B-splines by at
  most 2 L df (their derivative is bounded by twice the largest coefficient step).
- float32 arithmetic adds a few ulps of the largest value: 16 eps32 max|v|.
- Integer outputs are rounded: one unit more where the exact value sits near .5.
- Voxels whose exact parameters lie within df of the cube's faces may fall on either
  side, and nearest-neighbour voxels within df of a half-integer may pick either
  neighbour: those are excluded, and the test checks that they are rare.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from nets import PERMUTATIONS, fig2, fig3, parallelepiped, permute_net, random_apex_net
from scipy import ndimage

from birffd_cl import BirationalFFD, solve
from birffd_cl.core.closed_form import compose_affine, inverse_map
from birffd_cl.core.grid import Grid, output_grid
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


def assert_matches_reference(cl, ref, src, pn, n, order, mode, dtype):
    df = PARAM_ERROR_BOUND * n.max()
    data = src.astype(float) if src.ndim == 4 else src.astype(float)[..., None]
    lip = sum(np.abs(np.diff(data, axis=a)).max() for a in range(3))
    lip *= 2.0 if order == 3 else 1.0
    tol = lip * df + 16 * np.finfo(np.float32).eps * np.abs(data).max()
    if np.dtype(dtype).kind in "iu":
        tol += 1.0
    elif np.dtype(dtype) == np.float16:
        tol += np.abs(data).max() * 2.0**-10
    excluded = np.zeros(pn.shape[:3], bool)
    if mode == "constant":
        with np.errstate(invalid="ignore"):
            excluded |= np.any((np.abs(pn) < df) | (np.abs(pn - n) < df), axis=-1)
    if order == 0:
        pnc = np.clip(np.nan_to_num(pn), 0, n)
        frac = (pnc - 0.5) - np.floor(pnc - 0.5)
        excluded |= np.any(np.abs(frac - 0.5) > 0.5 - df, axis=-1) & np.all(pnc > 1e-9, -1)
    keep = ~excluded
    diff = np.abs(cl.astype(float) - ref.astype(float))
    if diff.ndim == 4:
        diff = diff.max(axis=-1)
    assert diff[keep].max(initial=0.0) <= tol, (diff[keep].max(), tol)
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
            ours = warp(src, ffd, order=order, mode="nearest",
                        output_shape=out_shape, backend=backend, **geom)
            in_grid = Grid(vol.shape, geom["spacing"], geom["origin"])
            out_grid = output_grid(ffd, in_grid, output_shape=out_shape)
            # Output index (z, y, x) -> input index (z, y, x): affine, from the exact inverse.
            block = compose_affine(ffd.inverse_coefficients(), out_grid.index_to_world())
            n = in_grid.size_xyz
            base = inverse_map(block, np.zeros((1, 3)))[0] * n - 0.5
            cols = [inverse_map(block, e[None])[0] * n - 0.5 - base for e in np.eye(3)]
            m_xyz = np.stack(cols, axis=1)
            matrix = m_xyz[::-1, ::-1]
            offset = base[::-1]
            theirs = ndimage.affine_transform(vol, matrix, offset, output_shape=out_shape,
                                              order=order, mode="nearest")
            pn, nn = reference_params(ffd, vol.shape, geom, output_shape=out_shape)
            inside = np.all((pn >= 0) & (pn <= nn), axis=-1)
            if backend == "opencl":  # float32: the module docstring's bound
                lip = sum(np.abs(np.diff(vol, axis=a)).max() for a in range(3))
                tol = ((2 if order == 3 else 1) * lip * PARAM_ERROR_BOUND * nn.max()
                       + 16 * np.finfo(np.float32).eps)
            else:  # float64 on both sides; cubic: scipy's padded prefilter vs ours
                tol = 1e-9 if order == 1 else 1e-7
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
    np.testing.assert_allclose(ref[inside], theirs, atol=1e-7, rtol=0)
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


def test_memory_limit_slabs_and_memmap(tmp_path):
    ffd = NETS["111"]
    vol = smooth_volume((30, 32, 34), seed=8).astype(np.float32)
    path = tmp_path / "in.npy"
    np.save(path, vol)
    mm = np.load(path, mmap_mode="r")
    geom = place(ffd, vol.shape)
    kw = dict(order=1, output_shape=(40, 36, 38), **geom)
    one = warp(vol, ffd, **kw)
    out = np.lib.format.open_memmap(tmp_path / "out.npy", mode="w+", dtype=np.float32,
                                    shape=(40, 36, 38))
    stats = WarpStats()
    done = []
    warp(mm, ffd, out=out, memory_limit=200_000, stats=stats,
         progress=lambda i, n: done.append((i, n)), **kw)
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
    fd = np.stack([(ffd.forward(stu[inside] + h * e) - ffd.forward(stu[inside] - h * e))
                   / (2 * h) for e in np.eye(3)], axis=-1)
    expected = np.linalg.det(fd) / np.prod(box_hi - box_lo)
    got = jac.reshape(-1)[inside]
    np.testing.assert_allclose(got, expected, rtol=1e-4 if backend == "opencl" else 1e-7)
    assert np.all(jac.reshape(-1)[~inside] == 0.0)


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
    kw = dict(order=1, mode="constant", mass_preserving=True, output_spacing=geom["spacing"],
              **geom)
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


def test_points_opencl_match_numpy():
    for ffd in NETS.values():
        rng = np.random.default_rng(0)
        p = rng.random((100_000, 3))
        x = ffd.forward(p)
        np.testing.assert_allclose(ffd.forward(p, backend="opencl"), x,
                                   atol=1e-5 * np.ptp(x, axis=0).max())
        np.testing.assert_allclose(ffd.inverse(x, backend="opencl"), p, atol=PARAM_ERROR_BOUND)
