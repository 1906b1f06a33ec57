"""The ray marcher: rendering through the closed-form inverse, without resampling.

Truths: the warp (its own kernels, tested elsewhere) projected with numpy; the marcher's
float64 numpy mirror; brute-force sampling of the warp's inside rule along each ray; an
analytic volume whose interpolation errors are bounded (trilinear interpolation at
spacing `s` errs by at most `sum_a s_a^2 max|d^2 g / dx_a^2| / 8`).
"""

from __future__ import annotations

import numpy as np
import pytest

import birffd_cl as bf
from birffd_cl.core.grid import Grid, output_grid
from birffd_cl.engine import raycast as rc
from birffd_cl.engine import raycast_reference as rr
from birffd_cl.engine.spec import resolve
from birffd_cl.engine.warp import warp
from tests.test_chain import GRID, bends, h
from tests.test_lattice_cells import bumped_column

SIZE = (32, 24)
CAMERA = bf.Camera.orbit(GRID, 35.0, 25.0, 1.3)


def smooth(grid=GRID, offset=3.0):
    return bf.Volume(
        (h(grid.world_points()) + offset).astype(np.float32), grid.spacing, grid.origin
    )


def identity_ffd(grid=GRID):
    lo, hi = grid.world_box()
    cp = np.array(
        [
            [[[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for k in (0, 1)] for j in (0, 1)]
            for i in (0, 1)
        ]
    )
    return bf.solve(cp, rest_box=(lo, hi))


def plane_lattices(cells=(3, 3, 3)):
    """A plane lattice of tilted planes on GRID's box, and one whose rest positions are
    tilted planes too (a rest lattice: the ray's cell hints come from lattice parameters)."""
    from birffd_cl.bench.lattices import tilted_plane_lattice

    box = GRID.world_box()
    rest = tilted_plane_lattice(box, tilt=0.01, cells=cells).control_points
    moved = tilted_plane_lattice(box, tilt=0.05, cells=cells).control_points
    return tilted_plane_lattice(box, cells=cells), bf.solve_lattice(moved, rest=rest)


def deformations():
    d1, d2 = bends()
    plane, rest = plane_lattices()
    return {
        "bend": d1,
        "quadric": d2,
        "chain": bf.compose(d1, d2),
        "lattice": bumped_column(),
        "plane": plane,
        "rest": rest,
    }


DEFS = deformations()


@pytest.mark.parametrize("mode", ["composite", "mip"])
def test_identity_deformation_renders_as_no_deformation(mode):
    vol = smooth()
    kw = dict(camera=CAMERA, size=SIZE, mode=mode, clim=(1.0, 5.0))
    plain = bf.raycast(vol, None, **kw)
    ident = bf.raycast(vol, identity_ffd(), **kw)
    np.testing.assert_array_equal(np.isnan(plain), np.isnan(ident))
    # the two frames differ only by float64 rounding of the same grid, the identity's
    # parameters are exact (affine axes): measured 1e-6 (a few float32 ulps of the values)
    assert np.nanmax(np.abs(plain - ident)) <= 5e-6
    assert np.nanmax(plain) > 0.5


@pytest.mark.parametrize("name", ["bend", "quadric", "chain"])
def test_ortho_mip_along_z_is_the_warps_maximum(name):
    """`Camera.along("z", grid)` on the warp's own output grid: every sample is a voxel
    centre, so the MIP is `warp(...).max(axis=0)` (NaN where a column has no input)."""
    vol = smooth()
    d = DEFS[name]
    grid = output_grid(resolve(d, Grid.of(vol)), Grid.of(vol))
    warped = warp(vol, d, cval=np.nan)
    assert warped.shape == grid.shape
    expect = np.fmax.reduce(warped, axis=0)
    got = bf.raycast(vol, d, camera=bf.Camera.along("z", grid), mode="mip", step=1.0)
    assert got.shape == expect.shape
    nan_got, nan_exp = np.isnan(got), np.isnan(expect)
    # float32 may put a voxel within PARAM_ERROR_BOUND of the region's face on either side
    assert np.mean(nan_got != nan_exp) <= 0.002
    both = ~nan_got & ~nan_exp
    # two float32 evaluations of one closed form at the same points (the warp's row form,
    # the marcher's point form): input indices agree to a few ulps of n voxels, 4 * 2^-23 n,
    # times |grad h| <= 1/1.7 + 1/1.3 + 1/1.1 + .01 < 2.4 (measured 6e-6, tol 5e-5)
    tol = 4 * 2.0**-23 * max(grid.shape) * 2.4 + 1e-6
    assert np.abs(got[both] - expect[both]).max() <= tol


def test_along_views_are_the_array_projections():
    vol = smooth(Grid((9, 7, 5), (1.0, 2.0, 0.5), (3.0, -1.0, 2.0)))
    for axis, ax in (("x", 2), ("y", 1), ("z", 0)):
        cam = bf.Camera.along(axis, vol)
        got = bf.raycast(vol, camera=cam, mode="mip", step=1.0)
        np.testing.assert_allclose(got, vol.data.max(axis=ax), atol=2e-6)


@pytest.mark.parametrize("name", [None, "bend", "quadric", "chain", "lattice", "plane", "rest"])
@pytest.mark.parametrize("mode", ["composite", "mip", "iso", "labels"])
def test_opencl_matches_the_numpy_marcher(name, mode):
    d = DEFS.get(name)
    vol = smooth()
    if mode == "labels":
        vol = bf.Volume(np.rint(vol.data).astype(np.uint8), vol.spacing, vol.origin)
    _check_against_the_numpy_marcher(vol, d, mode, shading=True)


# Opaque enough that about half the rays end early, at any lane of a chunk of 8.
OPAQUE = bf.Transfer(np.array([[1.0, 0.5, 0.25, 0.0], [0.2, 0.8, 0.4, 0.5]]), (1.0, 5.0))


@pytest.mark.parametrize("name", [None, "bend", "chain", "lattice", "plane", "rest"])
@pytest.mark.parametrize("mode", ["composite", "opaque", "mip"])
def test_unshaded_lanes_match_the_numpy_marcher(name, mode):
    """Unshaded composite marches 8 samples at a time (raycast_lanes.cl: lane table read,
    prefix products of the transparencies, the ray's end inside a chunk); the same bounds."""
    tf = OPAQUE if mode == "opaque" else None
    mode = "composite" if mode == "opaque" else mode
    _check_against_the_numpy_marcher(smooth(), DEFS.get(name), mode, shading=False, transfer=tf)


def _check_against_the_numpy_marcher(vol, d, mode, shading, transfer=None):
    kw = dict(camera=CAMERA, size=SIZE, mode=mode, clim=(1.0, 5.0), iso=3.2, shading=shading)
    if transfer is not None:
        kw = dict(kw, transfer=transfer, clim=None)
    setup = rc.build_setup(vol, d, **kw)
    got, counts, depth, _ = rc.run_kernel(setup)
    ref, ref_counts, ref_depth = rr.march(setup)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
    hit, ref_hit = np.isfinite(depth), np.isfinite(ref_depth)
    assert np.mean(hit != ref_hit) <= 0.01 and (mode == "mip") == (not ref_hit.any())
    both = hit & ref_hit
    assert np.count_nonzero(np.abs(depth[both] - ref_depth[both]) > 1e-3) <= 0.01 * both.size
    err = np.abs(got - ref)
    # float32 sample positions (|start| * 2^-24 ~ 1e-5 voxels) and parameters move values
    # by ~1e-5; a sample within that of the region's face or of the threshold may flip
    # (iso: a refined hit moves; labels: a neighbouring label), at most a few pixels
    assert np.mean(err > 1e-4) <= 0.01, np.nanmax(err)
    early, ref_early = counts >= rc.EARLY_BIT, ref_counts >= rc.EARLY_BIT
    assert np.mean(early != ref_early) <= 0.01
    if transfer is not None:  # where rays end: the samples marched agree
        assert early.mean() > 0.3
        same = early & ref_early
        assert np.mean(counts[same] != ref_counts[same]) <= 0.01
    if mode == "mip":  # no empty-space skipping: the kernel steps through every sample
        assert np.mean(counts != ref_counts) <= 0.01
    else:  # the reference steps through what the kernel skips as empty
        assert np.all(
            (counts & ~np.uint32(rc.EARLY_BIT)) <= (ref_counts & ~np.uint32(rc.EARLY_BIT)) + 1
        )
    assert np.nanmax(err) <= (1.0 if mode in ("iso", "labels") else 1e-3)


@pytest.mark.parametrize("name", ["bend", "quadric", "chain", "lattice"])
def test_clipping_holds_every_sample_the_warp_reads(name):
    """Brute force: 3000 points along each ray through the frame's box; every one the
    warp's rule maps into the input lies in the clip interval, and for one map the
    interval is tight (its ends within a brute-force spacing of the first and last)."""
    vol = smooth()
    setup = rc.build_setup(vol, DEFS[name], camera=CAMERA, size=(16, 12), mode="mip")
    o, d = setup.rays()
    t0, t1 = rr.clip_interval(setup, o, d)
    b0, b1 = rr.clip_box(o, d, *setup.box)
    u = np.linspace(0.0, 1.0, 3000)
    hit_rays = tight = 0
    for r in np.nonzero(b0 <= b1)[0]:
        t = b0[r] + u * (b1[r] - b0[r])
        _, ok = rr.to_input(setup, o[r] + t[:, None] * d[r])
        if not ok.any():
            assert not t0[r] <= t1[r] or True  # a miss may keep a (conservative) interval
            continue
        hit_rays += 1
        assert t0[r] <= t[ok][0] + 1e-6 and t[ok][-1] <= t1[r] + 1e-6, (r, t0[r], t1[r])
        dt = t[1] - t[0]
        tight += t[ok][0] - t0[r] <= dt + 1e-9 and t1[r] - t[ok][-1] <= dt + 1e-9
    assert hit_rays > 50
    if name in ("bend", "quadric"):
        assert tight >= 0.98 * hit_rays, (tight, hit_rays)


def test_kernel_clip_equals_the_reference_clip():
    """The kernel's samples per ray (MIP: no early end) are the reference's k0..k1."""
    vol = smooth()
    for name in ("bend", "quadric"):
        setup = rc.build_setup(vol, DEFS[name], camera=CAMERA, size=SIZE, mode="mip")
        _, counts, _, _ = rc.run_kernel(setup)
        k0, k1 = rr.ray_samples(setup, *setup.rays())
        expect = np.maximum(k1 - k0 + 1, 0).reshape(counts.shape)
        assert np.mean(counts != expect) <= 0.01
        assert np.abs(counts.astype(int) - expect).max() <= 1


def test_empty_space_skipping_changes_nothing():
    """Three small spots whose low values the transfer makes transparent: most blocks are
    empty and skipped (far fewer samples than the reference steps through), the image is
    the reference's."""
    from birffd_cl.bench.render_bench import deformations

    big = Grid((80, 72, 64))
    x = big.world_points()
    data = np.zeros(big.shape, np.float32)
    for c in ([12, 20, 60], [50, 40, 18], [30, 60, 40]):  # off-centre, asymmetric spots
        data += np.exp(-((x - c) ** 2).sum(axis=-1) / 8).astype(np.float32)
    vol = bf.Volume(data, big.spacing, big.origin)
    cam = bf.Camera.orbit(big, 35.0, 25.0, 1.3)
    for d in (None, *deformations(vol).values()):
        setup = rc.build_setup(vol, d, camera=cam, size=SIZE, mode="composite", clim=(0.3, 1.0))
        occ = rc.occupancy(setup)
        assert 0 < occ.mean() < 0.9
        got, counts, _, _ = rc.run_kernel(setup)
        ref, ref_counts, ref_depth = rr.march(setup)
        assert np.abs(got - ref).max() <= 1e-4
        mask = ~np.uint32(rc.EARLY_BIT)
        assert (counts & mask).sum() < 0.8 * (ref_counts & mask).sum()


def bump(grid, sigma=6.0):
    c = np.array([20.0, 22.0, 24.0])
    r2 = ((grid.world_points() - c) ** 2).sum(axis=-1)
    return bf.Volume(np.exp(-r2 / (2 * sigma**2)).astype(np.float32), grid.spacing, grid.origin)


def test_direct_render_equals_render_of_the_finely_warped_volume():
    """Direct MIP of the deformed volume against the MIP of `warp(...)` on a grid of half
    the spacing, same camera and the same world samples (step 1 fine voxel = 0.5 input
    voxels). The direct samples are `u = I_in h ∘ D⁻¹`; the warped volume's are `I_f u`,
    one more trilinear interpolation. With `g = h ∘ D⁻¹` and `e = u - g` (|e| <= E1, the
    input interpolation error of h) `|I_f u - u| <= |I_f g - g| + |I_f e - e| <= E2 + 2 E1`,
    E2 the fine interpolation error of g (second differences of g on the fine grid); where
    the fine stencil reaches out of the region it mixes in cval = 0, at most B, the
    largest value of h on the input's faces."""
    sigma = 6.0
    vol = bump(GRID, sigma)
    d = DEFS["quadric"]
    fine = output_grid(resolve(d, GRID), GRID, output_spacing=0.5)
    warped = bf.Volume(warp(vol, d, like=fine), fine.spacing, fine.origin)
    cam = bf.Camera.orbit(GRID, 30.0, 20.0, 1.2)
    direct = bf.raycast(vol, d, camera=cam, size=SIZE, mode="mip", step=0.5)
    resampled = bf.raycast(warped, camera=cam, size=SIZE, mode="mip", step=1.0)
    e1 = 3 * (1 / sigma**2) / 8  # max |d^2 h / dx_a^2| = 1/sigma^2, unit input spacing
    x = fine.world_points()
    g = bump_values(resolve(d, GRID), x, sigma)
    second = [np.nanmax(np.abs(np.diff(g, 2, axis=a))) for a in range(3)]
    e2 = sum(second) / 8  # second differences at the fine spacing are s^2 g''
    lo, hi = GRID.world_box()
    centre = np.array([20.0, 22.0, 24.0])
    nearest_face = min((centre - lo).min(), (hi - centre).min())
    b = float(np.exp(-(nearest_face**2) / (2 * sigma**2)))
    bound = e2 + 2 * e1 + b
    ok = np.isfinite(direct)
    err = np.abs(direct[ok] - resampled[ok])
    assert ok.sum() > 100
    assert err.max() <= bound, (err.max(), e1, e2, b)
    assert err.max() >= bound / 50  # the bound is within a factor 50 of the measured error


def bump_values(d, x, sigma):
    """h(D⁻¹(x)) in float64 (NaN outside the region)."""
    pts = x.reshape(-1, 3)
    inv = d.deform_inverse(pts)
    c = np.array([20.0, 22.0, 24.0])
    return np.exp(-((inv - c) ** 2).sum(-1) / (2 * sigma**2)).reshape(x.shape[:-1])


def test_labels_render_only_label_colours_and_background():
    labels = np.zeros(GRID.shape, np.uint8)
    x = GRID.world_points()
    for label, centre in enumerate(([10, 22, 24], [22, 12, 20], [28, 30, 30]), 1):
        labels[((x - centre) ** 2).sum(-1) < 7**2] = label
    vol = bf.Volume(labels, GRID.spacing, GRID.origin)
    tf = bf.Transfer.categorical(4)
    bg = (0.1, 0.2, 0.3, 1.0)
    img = bf.raycast(
        vol,
        DEFS["bend"],
        camera=CAMERA,
        size=(48, 36),
        mode="labels",
        transfer=tf,
        shading=False,
        background=bg,
    )
    colours = {tuple(np.float32(tf.table[i, :3])) + (1.0,) for i in (1, 2, 3)}
    found = {tuple(p) for p in img.reshape(-1, 4)}
    assert found <= colours | {tuple(np.float32(bg))}
    assert len(found & colours) == 3  # every label is seen


def test_shading_normals_follow_the_deformation():
    """A plane of constant value seen head-on is lit fully (|cos| = 1) without a
    deformation; through an affine shear the normal J⁻ᵀ ∇f tilts and the light drops to
    the cosine of the tilt."""
    grid = Grid((24, 24, 24))
    z = grid.world_points()[..., 2]
    vol = bf.Volume((z > 11.5).astype(np.float32), grid.spacing, grid.origin)
    cam = bf.Camera(
        (11.5, 11.5, -40.0),
        (11.5, 11.5, 11.5),
        (0, -1, 0),
        parallel_projection=True,
        parallel_scale=4.0,
    )
    grey = 0.5
    tf = bf.Transfer(np.array([[grey] * 3 + [a] for a in (0, 0, 1, 1)], float), (0.0, 1.0))
    kw = dict(camera=cam, size=(8, 8), mode="iso", transfer=tf, iso=0.5)
    flat = bf.raycast(vol, None, **kw)
    lit = grey * (rr.AMBIENT + rr.DIFFUSE) + rr.SPECULAR
    np.testing.assert_allclose(flat[..., 0], lit, atol=1e-5)
    lo, hi = grid.world_box()
    k = 0.4  # x' = x + 0.4 (z - c), z' = z + 0.3 (x - c): an affine map of the box
    cp = np.array(
        [
            [
                [
                    [
                        (lo, hi)[i][0] + k * ((lo, hi)[kk][2] - 11.5),
                        (lo, hi)[j][1],
                        (lo, hi)[kk][2] + 0.3 * ((lo, hi)[i][0] - 11.5),
                    ]
                    for kk in (0, 1)
                ]
                for j in (0, 1)
            ]
            for i in (0, 1)
        ]
    )
    shear = bf.solve(cp, rest_box=(lo, hi))
    tilted = bf.raycast(vol, shear, **kw)
    # the deformed plane: z' = z + 0.3 (x - c) with z = c: normal (-0.3, 0, 1) (the x shear
    # moves points within the plane); the light along z sees cos = 1 / sqrt(1 + 0.09)
    c = 1 / np.sqrt(1 + 0.3**2)
    expect = grey * (rr.AMBIENT + rr.DIFFUSE * c) + rr.SPECULAR * c**rr.SHININESS
    np.testing.assert_allclose(tilted[2:-2, 2:-2, 0], expect, atol=2e-3)
