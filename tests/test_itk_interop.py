"""ITK interoperability, against a real client (SimpleITK): an exported displacement field,
read and applied by SimpleITK's resampler, reproduces `birffd warp` voxel by voxel.

Inputs are nibabel's real test files: `anatomical.nii` (x flipped, affine diag(-2, 2, 2))
and frame 0 of `example4d.nii.gz` (oblique). Nets bend each file's world box (a tilted
hexahedron, `from_planes`, and a type (1,1,2) frustum, `from_apex`); the output grid is the
input itself or a rotated, axis-permuted and flipped grid written as NIfTI.
"""

from __future__ import annotations

import os

import nibabel as nib
import numpy as np
import pytest
import SimpleITK as sitk
from scipy.ndimage import map_coordinates

import birffd_cl as b
from birffd_cl import field as fieldmod
from birffd_cl.apps.cli import main as cli
from birffd_cl.core.chain import compose
from birffd_cl.engine.warp import PARAM_ERROR_BOUND, resolve
from birffd_cl.io.field import displacement_field, write_displacement_field

DATA = os.path.join(os.path.dirname(nib.__file__), "tests", "data")
ANATOMICAL = os.path.join(DATA, "anatomical.nii")
LPS = np.array([-1.0, -1.0, 1.0])
GEOMETRY_TOL = 2e-5
"""mm: how far ITK's and birffd's voxel centres of one NIfTI file may be (qform vs sform)."""
MEASURED_PARAM_ERROR = 7e-7
"""Worst parameter error of the float32 kernels measured over random nets (README)."""
# Parameter-space planes (c, a, b, d): c + a s + b t + d u = 0, tilted off the cube's faces
# (coefficients chosen so that no row of voxel centres lies on a face).
BENT_PLANES = (
    (0.0, 1.0, 0.0, -0.061),
    (-1.0, 1.0, -0.083, 0.0),
    (0.031, 0.0, 1.0, 0.0),
    (-1.0, 0.052, 1.0, 0.0),
    (0.0, 0.0, -0.043, 1.0),
    (-1.053, -0.1, 0.0, 1.0),
)


def rest_affine(lo, hi) -> np.ndarray:
    """`(1, x) = H (1, p)`: the parameter cube onto the world box."""
    h = np.eye(4)
    h[1:, 0], h[1:, 1:] = lo, np.diag(hi - lo)
    return h


def bent_net(lo, hi) -> b.BirationalFFD:
    """Hexahedron: the six planes tilted off the box's faces (no rest box: the input's)."""
    h_inv = np.linalg.inv(rest_affine(lo, hi))
    return b.from_planes(*[h_inv.T @ np.asarray(p) for p in BENT_PLANES])


def apex_net(lo, hi) -> b.BirationalFFD:
    """Type (1,1,2): four lines from an apex below the box through its bottom corners (a
    frustum), two points on each at uneven distances, so the bottom and top are quadrics."""
    size = hi - lo
    v = np.array(
        [
            (lo[0] + hi[0]) / 2 + 0.1 * size[0],
            (lo[1] + hi[1]) / 2 - 0.07 * size[1],
            lo[2] - 4 * size[2],
        ]
    )
    dirs, dist = np.zeros((2, 2, 3)), np.zeros((2, 2, 2))
    near, far = (0.05, -0.04, 0.03, -0.06), (0.08, -0.05, -0.07, 0.06)
    for m, (i, j) in enumerate(np.ndindex(2, 2)):
        corner = np.array([hi[0] if i else lo[0], hi[1] if j else lo[1], lo[2]])
        dirs[i, j] = corner - v
        dist[i, j] = np.linalg.norm(corner - v) + size[2] * np.array([near[m], 1 + far[m]])
    return b.from_apex(v, dirs, dist)


NETS = {"bent": bent_net, "apex": apex_net}


@pytest.fixture(scope="module")
def oblique(tmp_path_factory) -> str:
    """Frame 0 of example4d.nii.gz as a 3D NIfTI (oblique affine, int16)."""
    img = nib.load(os.path.join(DATA, "example4d.nii.gz"))
    path = tmp_path_factory.mktemp("oblique") / "example3d.nii.gz"
    nib.save(nib.Nifti1Image(np.asarray(img.dataobj)[..., 0], img.affine, img.header), path)
    return str(path)


def outside_mask(deformation, grid) -> np.ndarray:
    """`(z, y, x)`: voxel centres of `grid` with no input point (outside the region)."""
    g = b.Grid.of(grid)
    src = deformation.deform_inverse(g.world_points().reshape(-1, 3))
    return ~np.isfinite(src).all(axis=1).reshape(g.shape)


def rotated_ref(ffd, path, spacing=(1.7, 2.3, 1.9)) -> str:
    """A REF grid rotated 25°, its index axes permuted (x→y, y→z, z→x) and y flipped, at
    `spacing`, covering the deformed region; written as NIfTI."""
    axis = np.array([1.0, 0.5, 0.3]) / np.linalg.norm([1.0, 0.5, 0.3])
    k = np.cross(np.eye(3), axis)
    rot = np.eye(3) + np.sin(0.436) * k + (1 - np.cos(0.436)) * k @ k
    perm = np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])
    direction = rot @ perm @ np.diag([1.0, -1.0, 1.0])
    grid = b.Grid.covering(*ffd.bounds(direction), spacing, direction)
    b.write_volume(
        path, b.Volume(np.zeros(grid.shape, np.uint8), grid.spacing, grid.origin, grid.direction)
    )
    return str(path)


def cell_gradient(data: np.ndarray, f: np.ndarray) -> np.ndarray:
    """`(n, 3)`: per axis, the largest |difference| of neighbouring voxels along it in the
    trilinear cell at continuous index `f` `(n, 3)` (x, y, z), clamped as the sampler is."""
    n = np.array(data.shape[::-1])
    i0 = np.minimum(np.floor(np.clip(f, 0, n - 1)).astype(int), np.maximum(n - 2, 0))
    out = np.zeros(f.shape)
    for a in range(3):
        dif = np.abs(np.diff(data, axis=2 - a))
        top = np.array(dif.shape[::-1]) - 1
        for off in np.ndindex(2, 2, 2):
            o = np.array(off[::-1])
            o[a] = 0
            ii = np.clip(i0 + o, 0, top)
            out[:, a] = np.maximum(out[:, a], dif[ii[:, 2], ii[:, 1], ii[:, 0]])
    return out


def compare(in_path: str, ref_path: str, ffd, tmp_path) -> dict:
    """`birffd warp` against SimpleITK's resampling through the exported field."""
    lattice = b.save_lattice(tmp_path / "net.json", ffd)
    out, fld = tmp_path / "out.nii.gz", tmp_path / "field.nii.gz"
    # float32 output: birffd rounds integer outputs half-even, ITK truncates them.
    assert (
        cli(
            [
                "-q",
                "warp",
                in_path,
                str(out),
                "--lattice",
                str(lattice),
                "--like",
                ref_path,
                "--order",
                "1",
                "--dtype",
                "float32",
            ]
        )
        == 0
    )
    assert (
        cli(["-q", "export-field", str(lattice), str(fld), "--like", ref_path, "--input", in_path])
        == 0
    )
    # float64 input: ITK interpolates and stores in float64 (no integer truncation).
    image = sitk.ReadImage(in_path, sitk.sitkFloat64)
    ref = sitk.ReadImage(ref_path)
    field_img = sitk.ReadImage(str(fld), sitk.sitkVectorFloat64)
    resampled = sitk.Resample(
        image, ref, sitk.DisplacementFieldTransform(field_img), sitk.sitkLinear, 0.0
    )
    ours_img = sitk.ReadImage(str(out))
    # The two frames agree: same grid (ITK's LPS is birffd's RAS with x, y negated) ...
    ours = b.read_volume(out)
    for img in (resampled, ours_img):
        assert img.GetSize() == ours.shape[::-1]
        np.testing.assert_allclose(np.array(img.GetOrigin()) * LPS, ours.origin, atol=1e-4)
        np.testing.assert_allclose(
            LPS[:, None] * np.reshape(img.GetDirection(), (3, 3)), ours.direction, atol=1e-6
        )
    # ... and arrays in the same (z, y, x) voxel order.
    itk = sitk.GetArrayFromImage(resampled)
    mine = sitk.GetArrayFromImage(ours_img).astype(float)
    np.testing.assert_array_equal(mine, ours.data)

    vol, grid = b.read_volume(in_path), b.Grid.of(b.read_volume(ref_path))
    ffd = resolve(ffd, b.Grid.of(vol))
    lo, hi = ffd.rest_box
    x = grid.world_points().reshape(-1, 3)
    p = ffd.inverse(x)
    src = ffd.deform_inverse(x)
    # Kernel parameters are within eps = PARAM_ERROR_BOUND of exact: voxels closer than
    # that to a face of the deformed region (or of the input box) are neither in nor out.
    eps = PARAM_ERROR_BOUND
    in_region = np.all((p >= eps) & (p <= 1 - eps), axis=1)
    out_region = np.any((p < -eps) | (p > 1 + eps), axis=1)
    to_index = b.Grid.of(vol).world_to_index() @ rest_affine(lo, hi)
    g = to_index[1:, 1:]  # d(input index) / d(parameter)
    f = np.nan_to_num(src) @ np.linalg.inv(vol.affine[:3, :3]).T - np.linalg.solve(
        vol.affine[:3, :3], vol.origin
    )
    e = eps * np.abs(g).sum(axis=1)  # index error per input axis: eps · Σ_b |∂f_a/∂p_b|
    n = np.array(vol.shape[::-1])
    in_box = np.all((f >= -0.5 + e) & (f <= n - 0.5 - e), axis=1)
    out_box = np.any((f < -0.5 - e) | (f > n - 0.5 + e), axis=1)
    # Bound: an index error e_a moves a trilinear value by at most e_a times the largest
    # neighbour difference along a in the cell(s) it samples (f ± e), summed over axes
    # (axis-aligned input: e_a = 2e-6 · n_a, ≥ 5e-5 voxel here), plus the float32 rounding
    # of birffd's output, |v| 2^-24 (2^-23 here). ITK is float64, but places REF's voxel
    # centres from the file's float32 qform where birffd uses its float32 sform: measured
    # up to 5e-6 mm apart (rotated and oblique files; 0 for anatomical.nii), so ITK's
    # sampling point is within GEOMETRY_TOL = 2e-5 mm (4x, for D⁻¹'s Jacobian) of exact.
    e_itk = GEOMETRY_TOL / min(vol.spacing)
    data = vol.data.astype(float)
    grad = np.maximum(cell_gradient(data, f - e - e_itk), cell_gradient(data, f + e + e_itk))
    bound_itk = grad.sum(axis=1) * e_itk
    bound = (grad * e).sum(axis=1) + np.abs(mine.ravel()) * 2.0**-23 + bound_itk
    diff = np.abs(itk.ravel() - mine.ravel())
    sel = in_region & in_box
    cval = out_region | (in_region & out_box)
    assert sel.mean() > 0.1 and cval.any()
    ratio = float((diff[sel] / np.maximum(bound[sel], 1e-300)).max())
    assert np.all(diff[sel] <= bound[sel]), ratio
    # Independently, by hand: ITK's value is the input's trilinear value at D⁻¹(X).
    hand = map_coordinates(data, f[sel][:, ::-1].T, order=1, mode="nearest")
    hand_err = np.abs(itk.ravel()[sel] - hand)
    assert np.all(hand_err <= bound_itk[sel] + 1e-9 * np.abs(hand)), hand_err.max()
    # No input point (outside the region, or outside the input box): both write cval.
    assert np.all(itk.ravel()[cval] == 0.0) and np.all(mine.ravel()[cval] == 0.0)
    moved = np.linalg.norm(src[sel] - x[sel], axis=1).max()
    assert moved > 2 * min(vol.spacing), "the net should bend the volume"
    return {
        "max_diff": float(diff[sel].max()),
        "ratio": ratio,
        "inside": int(sel.sum()),
        "cval": int(cval.sum()),
    }


@pytest.mark.parametrize("ref_kind", ["self", "rotated"])
@pytest.mark.parametrize("net", sorted(NETS))
@pytest.mark.parametrize("which", ["anatomical", "oblique"])
def test_sitk_resample_equals_birffd_warp(which, net, ref_kind, oblique, tmp_path):
    in_path = ANATOMICAL if which == "anatomical" else oblique
    vol = b.read_volume(in_path)
    ffd = NETS[net](*b.Grid.of(vol).world_box())
    assert ffd.kind == ("111" if net == "bent" else "112") and ffd.rest_box is None
    spacing = (1.7, 2.3, 1.9) if which == "anatomical" else (2.9, 3.7, 3.1)
    ref = (
        in_path
        if ref_kind == "self"
        else rotated_ref(resolve(ffd, b.Grid.of(vol)), tmp_path / "ref.nii.gz", spacing)
    )
    stats = compare(in_path, ref, ffd, tmp_path)
    # `compare` holds every voxel to its bound (PARAM_ERROR_BOUND = 2e-6, guaranteed).
    # Measured (PoCL, x86 CPU): max |ITK - birffd| is 3.6-6.1 % of it (anatomical, values to
    # 3e4: <= 0.073; oblique, values to 1.2e3: <= 0.0096), so the tolerance asserted is
    # the bound at the worst parameter error ever measured, 7e-7: 35 % of it.
    assert stats["ratio"] <= MEASURED_PARAM_ERROR / PARAM_ERROR_BOUND, stats


def test_field_is_the_inverse_map(oblique):
    """Field alone: X + field(X) is D⁻¹(X), and φ(B⁻¹(X + field(X))) = X (forward map)."""
    vol = b.read_volume(oblique)
    for make in NETS.values():
        ffd = resolve(make(*b.Grid.of(vol).world_box()), b.Grid.of(vol))
        fld = displacement_field(ffd, vol, input=vol)
        assert fld.data.shape == vol.shape + (3,) and fld.data.dtype == np.float64
        assert b.Grid.of(fld) == b.Grid.of(vol)
        rng = np.random.default_rng(7)
        flat = fld.data.reshape(-1, 3)
        inside = np.flatnonzero(~outside_mask(ffd, vol).ravel())
        pick = rng.choice(inside, 2000, replace=False)
        x = b.Grid.of(vol).world_points().reshape(-1, 3)[pick]
        src = x + flat[pick]
        np.testing.assert_allclose(src, ffd.deform_inverse(x), rtol=0, atol=1e-12)
        lo, hi = ffd.rest_box
        back = ffd.forward((src - lo) / (hi - lo))
        np.testing.assert_allclose(back, x, rtol=0, atol=1e-9)
        # Outside the region: the far displacement, never NaN.
        far = fieldmod.outside_displacement(ffd, b.Grid.of(vol), b.Grid.of(vol))
        outside = outside_mask(ffd, vol).ravel()
        assert outside.any() and np.all(flat[outside] == far)
        assert far > 2 * np.abs(b.Grid.of(vol).corners()).max()


def test_field_on_rotated_grid_in_chunks(monkeypatch, tmp_path):
    vol = b.read_volume(ANATOMICAL)
    ffd = resolve(bent_net(*b.Grid.of(vol).world_box()), b.Grid.of(vol))
    grid = b.Grid.of(b.read_volume(rotated_ref(ffd, tmp_path / "ref.nii.gz")))
    whole = displacement_field(ffd, grid)
    monkeypatch.setattr(fieldmod, "CHUNK_POINTS", 1000)  # one plane per chunk
    np.testing.assert_array_equal(displacement_field(ffd, grid).data, whole.data)
    x = grid.world_points((3, 4))[0]
    expected = ffd.deform_inverse(x.reshape(-1, 3)) - x.reshape(-1, 3)
    got = whole.data[3].reshape(-1, 3)
    ok = np.isfinite(expected).all(axis=1)
    np.testing.assert_allclose(got[ok], expected[ok], atol=1e-12)


def test_chain_field(tmp_path):
    vol = b.read_volume(ANATOMICAL)
    lo, hi = b.Grid.of(vol).world_box()
    chain = compose(bent_net(lo, hi), apex_net(lo, hi)).with_rest_box((lo, hi))
    fld = displacement_field(chain, vol)
    flat = fld.data.reshape(-1, 3)
    x = b.Grid.of(vol).world_points().reshape(-1, 3)
    ok = ~outside_mask(chain, vol).ravel()
    assert ok.mean() > 0.3
    np.testing.assert_allclose(chain.deform(x[ok] + flat[ok]), x[ok], atol=1e-9)


def test_missing_rest_box_needs_input():
    vol = b.read_volume(ANATOMICAL)
    ffd = bent_net(*b.Grid.of(vol).world_box())
    with pytest.raises(ValueError, match="input="):
        displacement_field(ffd, vol)
    np.testing.assert_array_equal(
        displacement_field(ffd, vol, input=b.Grid.of(vol)).data,
        displacement_field(ffd, vol, input=vol).data,
    )


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_written_field_is_read_by_sitk_as_lps(dtype, oblique, tmp_path):
    """Intent 1006, (x, y, z, 1, 3), the grid's affine; SimpleITK (ITK 5.4) negates x and
    y on reading (RAS → LPS), so the file holds birffd's RAS-frame components as they are."""
    vol = b.read_volume(oblique)
    ffd = bent_net(*b.Grid.of(vol).world_box())
    fld = displacement_field(ffd, vol, input=vol)
    path = write_displacement_field(tmp_path / "f.nii.gz", fld, dtype=dtype)
    img = nib.load(path)
    assert img.header["intent_code"] == 1006 and img.shape == vol.shape[::-1] + (1, 3)
    assert img.get_data_dtype() == dtype
    np.testing.assert_allclose(img.affine, vol.affine, atol=1e-5)
    np.testing.assert_array_equal(
        np.asarray(img.dataobj)[:, :, :, 0].transpose(2, 1, 0, 3), fld.data.astype(dtype)
    )
    itk = sitk.ReadImage(str(path), sitk.sitkVectorFloat64)
    assert itk.GetNumberOfComponentsPerPixel() == 3
    np.testing.assert_array_equal(sitk.GetArrayFromImage(itk), fld.data.astype(dtype) * LPS)
    with pytest.raises(b.VolumeFileError):
        write_displacement_field(tmp_path / "f.tif", fld)
    bad = b.Volume(np.full(vol.shape + (3,), np.nan), vol.spacing, vol.origin, vol.direction)
    with pytest.raises(ValueError, match="non-finite"):
        write_displacement_field(tmp_path / "g.nii.gz", bad)


def test_field_file_has_the_reference_grid_bit_for_bit(tmp_path):
    """ITK takes voxel sizes from the qform's pixdim, birffd from the sform: a field whose
    pixdim is recomputed from birffd's reading of REF can differ from REF's in the last
    float32 bit (1.7 → 1.70000005 in REF, 1.69999993 recomputed), another grid to ITK, which
    then blends the outside displacement into edge voxels (measured: 170 voxels off by up
    to 5e3). The writer copies REF's qform and sform (auto, from the grid's source file)."""
    vol = b.read_volume(ANATOMICAL)
    ffd = resolve(bent_net(*b.Grid.of(vol).world_box()), b.Grid.of(vol))
    ref = rotated_ref(ffd, tmp_path / "ref.nii.gz")
    fld = displacement_field(ffd, b.read_volume(ref))
    assert fld.metadata["grid_source"] == ref
    bare = b.Volume(fld.data, fld.spacing, fld.origin, fld.direction)
    paths = {
        "auto": write_displacement_field(tmp_path / "a.nii.gz", fld),
        "like": write_displacement_field(tmp_path / "l.nii.gz", bare, like=ref),
        "bare": write_displacement_field(tmp_path / "b.nii.gz", bare),
    }
    want = nib.load(ref).header
    spacing = sitk.ReadImage(ref).GetSpacing()
    for kind, path in paths.items():
        hdr = nib.load(path).header
        same = all(np.array_equal(hdr[k], want[k]) for k in fieldmod._GEOMETRY_FIELDS)
        same &= np.array_equal(hdr["pixdim"][:4], want["pixdim"][:4])
        itk_same = sitk.ReadImage(str(path)).GetSpacing() == spacing
        assert same == itk_same == (kind != "bare"), kind
    with pytest.raises(ValueError, match="not on the field's grid"):
        write_displacement_field(tmp_path / "x.nii.gz", bare, like=ANATOMICAL)


@pytest.mark.skipif(sitk.Version.ITKMajorVersion() != 5, reason="measures ITK 5's reader")
def test_why_not_nan(tmp_path):
    """ITK 5.4's NIfTI reader replaces NaN by 0: a NaN field would be the identity outside
    the deformed region and ITK would sample the input there instead of writing cval."""
    vol = b.read_volume(ANATOMICAL)
    ffd = resolve(bent_net(*b.Grid.of(vol).world_box()), b.Grid.of(vol))
    fld = displacement_field(ffd, vol)
    outside = outside_mask(ffd, vol)
    arr = np.where(outside[..., None], np.nan, fld.data)
    img = nib.Nifti1Image(arr.transpose(2, 1, 0, 3)[:, :, :, None, :], vol.affine)
    img.header["intent_code"] = 1006
    nib.save(img, tmp_path / "nan.nii.gz")
    read = sitk.GetArrayFromImage(
        sitk.ReadImage(str(tmp_path / "nan.nii.gz"), sitk.sitkVectorFloat64)
    )
    assert np.all(read[outside] == 0.0)
    image = sitk.ReadImage(ANATOMICAL, sitk.sitkFloat64)
    for path, expect_cval in (
        (tmp_path / "nan.nii.gz", False),
        (write_displacement_field(tmp_path / "far.nii.gz", fld), True),
    ):
        tx = sitk.DisplacementFieldTransform(sitk.ReadImage(str(path), sitk.sitkVectorFloat64))
        res = sitk.GetArrayFromImage(sitk.Resample(image, image, tx, sitk.sitkLinear, -1.0))
        assert np.all(res[outside] == -1.0) == expect_cval
        if not expect_cval:  # the identity: the input's own voxels
            np.testing.assert_allclose(res[outside], vol.data[outside], rtol=1e-9, atol=1e-6)


def test_cli_export_field(oblique, tmp_path, capsys):
    vol = b.read_volume(oblique)
    lattice = b.save_lattice(tmp_path / "net.json", bent_net(*b.Grid.of(vol).world_box()))
    out = tmp_path / "field.nii.gz"
    assert cli(["export-field", str(lattice), str(out), "--like", oblique]) == 0
    assert "intent 1006" in capsys.readouterr().out
    expected = displacement_field(b.load_lattice(lattice), vol, input=vol)
    np.testing.assert_array_equal(b.read_volume(out).data, expected.data)
    assert (
        cli(
            [
                "-q",
                "export-field",
                "figure2",
                str(tmp_path / "f32.nii"),
                "--like",
                oblique,
                "--input",
                ANATOMICAL,
                "--dtype",
                "float32",
            ]
        )
        == 0
    )
    f32 = nib.load(tmp_path / "f32.nii")
    assert f32.get_data_dtype() == np.float32 and f32.header["intent_code"] == 1006


@pytest.mark.parametrize(
    "case",
    [
        "like_is_out",
        "input_is_out",
        "lattice_is_out",
        "not_nifti",
        "no_such_ref",
        "bad_lattice",
        "no_dir",
    ],
)
def test_cli_export_field_errors(case, oblique, tmp_path, capsys):
    ref = tmp_path / "ref.nii.gz"
    b.write_volume(ref, b.read_volume(oblique))
    lattice = b.save_lattice(tmp_path / "net.json", b.load_lattice("figure2"))
    before = {p: p.read_bytes() for p in (ref, lattice)}
    out, args = str(tmp_path / "f.nii.gz"), []
    if case == "like_is_out":
        out = str(ref)
    elif case == "input_is_out":
        args = ["--input", out]
        b.write_volume(out, b.read_volume(oblique))
        before[tmp_path / "f.nii.gz"] = (tmp_path / "f.nii.gz").read_bytes()
    elif case == "lattice_is_out":
        out = str(lattice)
    elif case == "not_nifti":
        out = str(tmp_path / "f.tif")
    elif case == "no_such_ref":
        ref = tmp_path / "missing.nii.gz"
    elif case == "bad_lattice":
        lattice.write_text("{}")
        before[lattice] = lattice.read_bytes()
    elif case == "no_dir":
        out = str(tmp_path / "nodir" / "f.nii.gz")
    rc = cli(["export-field", str(lattice), out, "--like", str(ref), *args])
    err = capsys.readouterr().err
    assert rc == 2 and "birffd export-field: error:" in err and "Traceback" not in err, err
    for path, data in before.items():
        assert path.read_bytes() == data
    if case not in ("input_is_out", "like_is_out", "lattice_is_out"):
        assert not (tmp_path / "f.nii.gz").exists()
