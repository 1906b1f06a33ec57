"""Deformations are maps of world space: a file's voxel order, flips and direction matrix
never change the world result, and `like=` is the reference's whole grid.

Independent truths used here:
- A linear function of world position, `g(x) = a·x + b`, is reproduced exactly by
  trilinear interpolation between voxel centres (and by the cubic B-spline away from the
  edges), on any grid, in any storage order. So the warp of `g` stored on any grid must be
  `g(D⁻¹(X))` at every output voxel centre `X` whose preimage lies inside the input's
  voxel centres, with `D⁻¹(X) = B(φ⁻¹(X))` evaluated here in float64 from the closed form
  and `X` from the output grid's own affine (not the engine's index maps).
- float32 tolerance: the kernels' parameters are within `PARAM_ERROR_BOUND` of exact, i.e.
  within `PARAM_ERROR_BOUND · n` input voxels along an axis of `n` voxels, so the value is
  within that times `g`'s change per voxel (summed over axes), plus float32 rounding of
  `g` itself (a few ulps of its largest magnitude).
- Order 3 reproduces `g` only away from the edges: the volume is padded with its edge
  values, and the B-spline prefilter spreads that kink inwards decaying as `z^m` after
  `m` voxels (`z = 2 - √3`, the filter's pole). Measured: `0.07 · step · z^m` (step = g's
  change per voxel); stated: `step · z^m / 6`.
"""

from __future__ import annotations

import itertools

import nibabel as nib
import numpy as np
import pytest

import birffd_cl as bf
from birffd_cl.core.grid import Grid
from birffd_cl.engine.warp import PARAM_ERROR_BOUND, WarpStats, resolve, warp, warp_volume
from tests.nets import fig2, fig3

EPS32 = float(np.finfo(np.float32).eps)
POLE = 2 - np.sqrt(3)
SLOPE = np.array([0.3, -0.7, 0.5])  # g's gradient, per world unit
OFFSET = 11.0


def g(world: np.ndarray) -> np.ndarray:
    return world @ SLOPE + OFFSET


def rotation(ax: float, ay: float, az: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


BASE = Grid((18, 20, 22), (0.9, 0.7, 1.1), (3.0, -4.0, 2.0))
FLIP = {a: np.diag([-1.0 if m == a else 1.0 for m in range(3)]) for a in range(3)}


def stored(grid: Grid, name: str) -> Grid:
    """The same world box stored another way: flipped along one axis, axes permuted (a
    permutation of the index axes), or an oblique grid about the box centre."""
    lo, hi = grid.world_box()
    centre = (lo + hi) / 2
    n, sp = grid.size_xyz, np.asarray(grid.spacing)
    if name == "canonical":
        return grid
    if name.startswith("flip"):
        d = FLIP["xyz".index(name[-1])]
    elif name == "permuted":  # index x runs along world z, index z along world y, y along x
        d = np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]])
    else:
        d = rotation(0.3, -0.2, 0.45)
    # the world extents of the box along the new index axes
    n_new = np.abs(d.T) @ n if name != "oblique" else n
    sp_new = np.abs(d.T) @ sp if name != "oblique" else sp
    origin = centre - d @ ((n_new - 1) / 2 * sp_new)
    return Grid(tuple(int(v) for v in n_new[::-1]), tuple(sp_new), tuple(origin), d)


STORAGE = ["canonical", "flip_x", "flip_y", "flip_z", "permuted", "oblique"]


def sampled(grid: Grid) -> np.ndarray:
    return g(grid.world_points()).astype(np.float32)


def fitted(cp: np.ndarray, box) -> np.ndarray:
    """A net moved per axis (scale and shift) so its control-point box is `box`."""
    lo, hi = box
    clo, chi = cp.reshape(-1, 3).min(axis=0), cp.reshape(-1, 3).max(axis=0)
    return lo + (cp - clo) / (chi - clo) * (hi - lo)


NETS = {"111": fig2(), "112": fig3()}


def expected(ffd, in_grid: Grid, out_grid: Grid, margin: float):
    """g(D⁻¹(X)) at the output voxel centres, and where it is exact: preimage inside the
    input's voxel centres by `margin` voxels (index from the input's own inverse affine)."""
    x = out_grid.world_points().reshape(-1, 3)
    lo, hi = ffd.rest_box
    p = ffd.inverse(x)
    y = lo + p * (hi - lo)
    a = in_grid.affine()
    idx = np.linalg.solve(a[:3, :3], (y - a[:3, 3]).T).T
    n = in_grid.size_xyz
    with np.errstate(invalid="ignore"):
        inside = np.all((p >= 0) & (p <= 1), axis=1)
        exact = inside & np.all((idx >= margin) & (idx <= n - 1 - margin), axis=1)
        # inside the rest box but off the input's voxels (beyond float32 rounding): cval
        off = inside & np.any((idx < -0.5 - 1e-4) | (idx > n - 0.5 + 1e-4), axis=1)
    inside = inside & ~off
    return (
        g(y).reshape(out_grid.shape),
        inside.reshape(out_grid.shape),
        exact.reshape(out_grid.shape),
    )


def step(grid: Grid) -> float:
    """g's largest change between neighbouring voxels of `grid`, summed over the axes."""
    return float(np.sum(np.abs(SLOPE @ (grid.direction * np.asarray(grid.spacing)))))


def tolerance(grid: Grid, values: np.ndarray) -> float:
    return PARAM_ERROR_BOUND * float(grid.size_xyz.max()) * step(grid) + 8 * EPS32 * float(
        np.abs(values).max()
    )


CUBIC_MARGIN = 4


@pytest.mark.parametrize("kind", ["111", "112"])
@pytest.mark.parametrize("order", [1, 3])
@pytest.mark.parametrize("backend", ["opencl", "numpy"])
def test_storage_invariance_against_world_truth(kind, order, backend):
    """One world net, one reference grid (oblique), the same linear anatomy stored six
    ways: every result is g(D⁻¹(X)), and the six agree with each other."""
    lo, hi = BASE.world_box()
    ffd = bf.solve(fitted(NETS[kind], (lo, hi)), rest_box=(lo, hi))
    ref = Grid(
        (16, 17, 19),
        (0.8, 0.8, 0.8),
        tuple((lo + hi) / 2 - rotation(0.1, 0.2, -0.3) @ (np.array([9, 8, 7.5]) * 0.8)),
        rotation(0.1, 0.2, -0.3),
    )
    results = {}
    for name in STORAGE:
        grid = stored(BASE, name)
        np.testing.assert_allclose(
            grid.world_box(), (lo, hi) if name != "oblique" else grid.world_box()
        )
        vol = bf.Volume(sampled(grid), grid.spacing, grid.origin, grid.direction)
        out = warp(vol, ffd, like=ref, order=order, backend=backend)
        if backend == "opencl":
            voxel = warp(vol, ffd, like=ref, order=order, variant="voxel")
            assert np.abs(voxel - out).max() <= 2 * tolerance(grid, out)
        want, inside, exact = expected(ffd, grid, ref, margin=0 if order == 1 else CUBIC_MARGIN)
        # numpy: float64 arithmetic, so only the float32 storage of g is left
        tol = (
            tolerance(grid, want[exact])
            if backend == "opencl"
            else 8 * EPS32 * float(np.abs(want[exact]).max())
        )
        if order == 3:
            tol += step(grid) * POLE**CUBIC_MARGIN / 6
        assert exact.sum() > 300
        err = np.abs(out[exact] - want[exact]).max()
        assert err <= tol, (name, err, tol)
        assert np.all(out[~inside] == 0)
        if name == "oblique":  # the rest box is larger than the input: some voxels are off it
            assert (~inside).sum() > exact.sum() // 10
        results[name] = (out, exact)
    # Flips and permutations hold the same samples: in float64 the same result to rounding;
    # in float32 each is within `tolerance` of the truth computed above (or of the float64
    # B-spline, whose coefficients the device rounds once: 27 ulps of the data at most).
    base, mask = results["canonical"]
    for name in STORAGE[1:5]:
        out, exact = results[name]
        np.testing.assert_array_equal(exact, mask)
        bound = 2 * tolerance(BASE, base[mask]) + (order == 3) * 27 * EPS32 * 40
        assert np.abs(out[mask] - base[mask]).max() <= (bound if backend == "opencl" else 1e-9)


@pytest.mark.parametrize("name", STORAGE)
@pytest.mark.parametrize("order", [0, 1, 3])
def test_identity_on_rest_box_reproduces_input(name, order):
    """The identity net on the rest box, onto the input's own grid, returns the input:
    bitwise for axis-aligned storage (flips, permutations), within float32 index rounding
    times the data's largest step between neighbours for an oblique grid."""
    grid = stored(BASE, name)
    data = np.random.default_rng(3).random(grid.shape).astype(np.float32)
    vol = bf.Volume(data, grid.spacing, grid.origin, grid.direction)
    ident = bf.BirationalFFD.identity(grid.world_box())
    for variant in ("row", "voxel"):
        out = warp_volume(vol, ident, like=vol, order=order, variant=variant)
        np.testing.assert_allclose(out.affine, vol.affine)
        if (name != "oblique" or order == 0) and order != 3:
            np.testing.assert_array_equal(out.data, data)
        elif order == 3:
            # The spline reproduces its samples up to the rounding of its float32
            # coefficients and of the 64-tap sum (weights >= 0, sum 1): <= 33 eps max|c|.
            from birffd_cl.engine.runners import cubic_coefficients

            big = float(np.abs(cubic_coefficients(data[..., None])).max())
            tol = 33 * EPS32 * big if name != "oblique" else 33 * EPS32 * big + 64 * EPS32 * 22
            np.testing.assert_allclose(out.data, data, rtol=0, atol=tol)
        elif order == 1:
            # |Δf| <= a few float32 ulps of the largest index; a neighbour differs by <= 1
            np.testing.assert_allclose(out.data, data, rtol=0, atol=64 * EPS32 * 22)
    # The rest box defaults to the input's box: same result without the net's own box.
    free = ident.with_rest_box(None)
    np.testing.assert_array_equal(
        warp_volume(vol, free, like=vol, order=order).data,
        warp_volume(vol, ident, like=vol, order=order).data,
    )


@pytest.mark.parametrize("name", ["flip_x", "permuted", "oblique"])
def test_like_reference_is_the_whole_grid(name, tmp_path):
    """`like=REF` takes REF's shape, spacing, origin and direction; the written NIfTI has
    REF's affine (nibabel reads it back), and the values are g(D⁻¹(X)) on REF's voxels."""
    lo, hi = BASE.world_box()
    vol = bf.Volume(sampled(BASE), BASE.spacing, BASE.origin)
    ref_grid = stored(BASE, name)
    ref = bf.Volume(
        np.zeros(ref_grid.shape, np.float32), ref_grid.spacing, ref_grid.origin, ref_grid.direction
    )
    ffd = bf.solve(fitted(NETS["112"], (lo, hi)))
    out = warp_volume(vol, ffd, like=ref)
    assert out.shape == ref.shape
    np.testing.assert_allclose(out.affine, ref.affine, atol=1e-12)
    path = tmp_path / "out.nii.gz"
    bf.write_volume(path, out)
    np.testing.assert_allclose(nib.load(path).affine, ref.affine, atol=1e-5)
    want, _, exact = expected(ffd.with_rest_box((lo, hi)), BASE, ref_grid, margin=0)
    assert np.abs(out.data[exact] - want[exact]).max() <= tolerance(BASE, want[exact])


def test_default_output_grid_follows_the_input_direction():
    """For an oblique input the default output grid has the input's direction and covers
    the deformed region along those axes; `output_direction=` picks other axes. In world
    space both are g(D⁻¹(X))."""
    grid = stored(BASE, "oblique")
    lo, hi = grid.world_box()
    vol = bf.Volume(sampled(grid), grid.spacing, grid.origin, grid.direction)
    ffd = bf.solve(fitted(NETS["111"], (lo, hi)), rest_box=(lo, hi))
    for direction in (None, np.eye(3), FLIP[1]):
        stats = WarpStats()
        out = warp_volume(vol, ffd, output_direction=direction, stats=stats)
        got = stats.grid
        want_dir = grid.direction if direction is None else direction
        np.testing.assert_allclose(got.direction, want_dir)
        np.testing.assert_allclose(out.direction, want_dir)
        # the net's corners (the region's extremes) lie inside the output box
        corners = ffd.control_points.reshape(8, 3) @ want_dir
        blo, bhi = got.box()[0], got.box()[1]
        rel = corners - np.asarray(got.origin) @ want_dir  # along the grid's axes
        box_lo = blo - np.asarray(got.origin)
        box_hi = bhi - np.asarray(got.origin)
        assert np.all(rel >= box_lo - 1e-9) and np.all(rel <= box_hi + 1e-9)
        assert np.all(
            got.size_xyz * np.asarray(got.spacing) - (corners.max(0) - corners.min(0))
            < np.asarray(got.spacing) + 1e-9
        )
        want, _, exact = expected(ffd, grid, got, margin=0)
        assert exact.sum() > 500
        assert np.abs(out.data[exact] - want[exact]).max() <= tolerance(grid, want[exact])


def test_output_shape_grid_is_the_deformed_region_box():
    """`output_shape` alone spreads the shape over `ffd.bounds()` exactly, edge to edge."""
    lo, hi = BASE.world_box()
    ffd = bf.solve(fitted(NETS["112"], (lo, hi)))
    stats = WarpStats()
    warp(
        sampled(BASE),
        ffd,
        spacing=BASE.spacing,
        origin=BASE.origin,
        output_shape=(7, 9, 11),
        stats=stats,
    )
    blo, bhi = ffd.bounds()
    np.testing.assert_allclose(stats.grid.box()[0], blo, atol=1e-12)
    np.testing.assert_allclose(stats.grid.box()[1], bhi, atol=1e-12)
    np.testing.assert_allclose(stats.grid.spacing, (bhi - blo) / [11, 9, 7])


@pytest.mark.parametrize("backend", ["opencl", "numpy"])
def test_mass_preserved_at_another_output_spacing(backend):
    """A density blob well inside the rest box keeps its integral (sum × voxel volume) when
    warped by a bend onto a grid twice as fine along x and 1.5x coarser along z."""
    shape = (40, 40, 40)
    grid = Grid(shape, (0.5, 0.5, 0.5), (0, 0, 0))
    x = grid.world_points()
    centre = (grid.world_box()[0] + grid.world_box()[1]) / 2
    blob = np.exp(-np.sum((x - centre) ** 2, axis=-1) / (2 * 2.0**2)).astype(np.float32)
    lo, hi = grid.world_box()
    ffd = bf.solve(fitted(NETS["111"], (lo, hi)))
    out_sp = (0.25, 0.5, 0.75)
    out = warp(
        blob,
        ffd,
        spacing=grid.spacing,
        origin=(0, 0, 0),
        output_spacing=out_sp,
        mass_preserving=True,
        backend=backend,
    )
    mass_in = blob.sum(dtype=np.float64) * 0.5**3
    mass_out = out.sum(dtype=np.float64) * np.prod(out_sp)
    # Resampling a smooth blob (sigma 4-8 voxels): measured 0.1%; stated 0.5%.
    assert abs(mass_out / mass_in - 1) < 5e-3, mass_out / mass_in
    plain = warp(
        blob, ffd, spacing=grid.spacing, origin=(0, 0, 0), output_spacing=out_sp, backend=backend
    )
    assert abs(plain.sum(dtype=np.float64) * np.prod(out_sp) / mass_in - 1) > 0.05


def test_flipped_real_mri_is_not_mirrored():
    """nibabel's anatomical.nii stores x flipped (affine diag(-2, 2, 2)): the identity net on
    its world box with like= the input returns the input itself, not its mirror image."""
    import os

    path = os.path.join(os.path.dirname(nib.__file__), "tests", "data", "anatomical.nii")
    vol = bf.read_volume(path)
    assert vol.direction[0, 0] == -1
    lo, hi = Grid.of(vol).world_box()
    out = warp_volume(vol, bf.BirationalFFD.identity((lo, hi)), like=vol)
    np.testing.assert_array_equal(out.data, vol.data)
    assert not np.array_equal(out.data, vol.data[:, :, ::-1])
    np.testing.assert_allclose(out.affine, vol.affine)


def test_axis_aligned_results_unchanged_by_the_model():
    """For axis-aligned, unflipped volumes the rest box is the input's box, as before: the
    kernels take the original `f = pn - 1/2` path (INDEX_MAP 0, no input-box test)."""
    from birffd_cl import warpmap

    for sp, org in itertools.product([(1, 1, 1), (0.3, 0.7, 1.9)], [(0, 0, 0), (-5, 2, 9)]):
        grid = Grid((5, 6, 7), sp, org)
        ffd = bf.solve(fitted(NETS["112"], grid.world_box()))
        wm = warpmap.build(resolve(ffd, grid), grid, grid)
        assert wm.identity_index and not wm.index_box
        np.testing.assert_array_equal(wm.scale, grid.size_xyz)


def test_like_nifti_keeps_reference_codes_and_time_step(tmp_path):
    """`--like REF.nii.gz`: REF's affine and qform/sform codes; the input's time step stays."""
    from birffd_cl.apps.cli import main

    lo, hi = BASE.world_box()
    data = np.stack([sampled(BASE)] * 2, axis=-1)  # 4D: two frames
    img = nib.Nifti1Image(data.transpose(2, 1, 0, 3), Grid.of(BASE).affine())
    img.header.set_xyzt_units("mm", "msec")
    img.header["pixdim"][4] = 1500.0
    nib.save(img, tmp_path / "in.nii.gz")
    ref_grid = stored(BASE, "oblique")
    ref = nib.Nifti1Image(np.zeros(ref_grid.shape[::-1], np.float32), ref_grid.affine())
    ref.set_sform(ref_grid.affine(), code=4)
    ref.set_qform(ref_grid.affine(), code=2)
    nib.save(ref, tmp_path / "ref.nii.gz")
    bf.save_lattice(tmp_path / "net.json", bf.solve(fitted(NETS["111"], (lo, hi))))
    assert (
        main(
            [
                "warp",
                str(tmp_path / "in.nii.gz"),
                str(tmp_path / "out.nii.gz"),
                "--lattice",
                str(tmp_path / "net.json"),
                "--like",
                str(tmp_path / "ref.nii.gz"),
            ]
        )
        == 0
    )
    out = nib.load(tmp_path / "out.nii.gz")
    assert out.shape[:3] == ref.shape and out.shape[3] == 2
    np.testing.assert_allclose(out.affine, ref.affine, atol=1e-5)
    assert (int(out.header["sform_code"]), int(out.header["qform_code"])) == (4, 2)
    assert float(out.header["pixdim"][4]) == 1500.0


@pytest.mark.parametrize("name", ["canonical", "flip_z", "oblique"])
def test_grid_slab_is_the_grid_s_planes(name):
    """`Grid.slab(z0, z1)` is the sub-grid of planes z0:z1: the same world points."""
    grid = stored(Grid((9, 10, 11), (0.5, 1.25, 2.0), (3.0, -4.0, 1.5)), name)
    for z0, z1 in ((0, 1), (3, 5), (2, 8), (8, grid.shape[0])):  # z1 - z0 != z1 ^ z0
        sub = grid.slab(z0, z1)
        assert sub.shape == (z1 - z0,) + grid.shape[1:]
        np.testing.assert_allclose(
            sub.world_points(), grid.world_points((z0, z1)), rtol=0, atol=1e-12
        )
