"""Round trips and error handling of birffd_cl.io.volume_io on real files."""

from __future__ import annotations

import os
from pathlib import Path

import nibabel as nib
import numpy as np
import OpenImageIO as oiio
import pytest

from birffd_cl.io.volume import Volume
from birffd_cl.io.volume_io import (
    VolumeFileError,
    describe_volume,
    read_volume,
    refuse_overwrite,
    same_file,
    write_volume,
)

NIB_DATA = Path(nib.__file__).parent / "tests" / "data"
RNG = np.random.default_rng(1234)


def rotation(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    axis /= np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    t = np.deg2rad(degrees)
    return np.eye(3) + np.sin(t) * k + (1 - np.cos(t)) * (k @ k)


ROT = rotation((1, 2, 3), 25.0)
SPACING = (0.5, 0.75, 2.5)
ORIGIN = (-12.5, 3.25, 40.0)


def random_data(shape, dtype) -> np.ndarray:
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return RNG.normal(0, 100, shape).astype(dtype)
    if dtype.kind == "c":
        return (RNG.normal(size=shape) + 1j * RNG.normal(size=shape)).astype(dtype)
    if dtype.kind == "b":
        return RNG.random(shape) > 0.5
    info = np.iinfo(dtype)
    return RNG.integers(info.min, info.max, shape, endpoint=True, dtype=dtype)


def make_volume(shape=(4, 6, 5), dtype=np.float32, direction=ROT) -> Volume:
    return Volume(random_data(shape, dtype), SPACING, ORIGIN, direction)


def assert_same_volume(a: Volume, b: Volume, *, dtype=None, tol: float = 1e-12) -> None:
    assert b.data.dtype == (dtype or a.data.dtype)
    assert b.data.shape == a.data.shape
    np.testing.assert_array_equal(b.data, a.data.astype(b.data.dtype))
    np.testing.assert_allclose(b.spacing, a.spacing, rtol=tol)
    np.testing.assert_allclose(b.origin, a.origin, rtol=tol, atol=tol)
    np.testing.assert_allclose(b.direction, a.direction, atol=tol)


def only_files(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


def expect_error(path, match=None):
    """Context manager: VolumeFileError whose message names `path`'s file."""

    class _Ctx:
        def __enter__(self):
            self.cm = pytest.raises(VolumeFileError)
            self.info = self.cm.__enter__()
            return self.info

        def __exit__(self, *exc):
            handled = self.cm.__exit__(*exc)
            msg = str(self.info.value)
            assert os.path.basename(os.fspath(path).rstrip("/")) in msg, msg
            if match:
                assert match.lower() in msg.lower(), msg
            return handled

    return _Ctx()


# --------------------------------------------------------------------------- TIFF / EXR


@pytest.mark.parametrize("dtype", ["uint8", "int8", "uint16", "int16", "float32", "float64"])
def test_tiff_round_trip(tmp_path, dtype):
    vol = make_volume((5, 7, 6), dtype)
    out = write_volume(tmp_path / "stack.tif", vol)
    assert out == tmp_path / "stack.tif"
    assert only_files(tmp_path) == ["stack.tif"]
    back = read_volume(out)
    assert_same_volume(vol, back)
    assert back.metadata["format"] == "tiff"
    inp = oiio.ImageInput.open(str(out))  # really one page per slice
    pages = 0
    while inp.seek_subimage(pages, 0):
        pages += 1
    inp.close()
    assert pages == 5
    inp = oiio.ImageInput.open(str(out))
    res = [inp.spec().getattribute(k) for k in ("XResolution", "YResolution", "ResolutionUnit")]
    inp.close()
    assert res == [pytest.approx(10 / SPACING[0]), pytest.approx(10 / SPACING[1]), "cm"]


@pytest.mark.parametrize("channels", [2, 3, 4])
def test_tiff_multichannel(tmp_path, channels):
    vol = make_volume((3, 8, 9, channels), np.uint16)
    back = read_volume(write_volume(tmp_path / "rgb.tiff", vol))
    assert back.channels == channels
    assert_same_volume(vol, back)


def test_tiff_resolution_fallback_for_foreign_files(tmp_path):
    # A plain 2-page TIFF written without birffd metadata, 20 px/cm resolution.
    path = tmp_path / "foreign.tif"
    out = oiio.ImageOutput.create(str(path))
    spec = oiio.ImageSpec(4, 3, 1, "uint8")
    spec.attribute("XResolution", 20.0)
    spec.attribute("YResolution", 40.0)
    spec.attribute("ResolutionUnit", "cm")
    spec.attribute("PixelAspectRatio", 2.0)  # OIIO writes YResolution = XResolution * this
    assert out.open(str(path), [spec, spec])
    img = np.arange(12, dtype=np.uint8).reshape(3, 4, 1)
    assert out.write_image(img)
    assert out.open(str(path), spec, "AppendSubimage")
    assert out.write_image(img + 1)
    out.close()
    back = read_volume(path)
    assert back.shape == (2, 3, 4)
    np.testing.assert_array_equal(back.data[1], img[..., 0] + 1)
    np.testing.assert_allclose(back.spacing, (0.5, 0.25, 1.0))
    assert back.origin == (0.0, 0.0, 0.0)


@pytest.mark.parametrize("dtype", ["float16", "float32"])
@pytest.mark.parametrize("channels", [1, 2, 3, 5])
def test_exr_round_trip(tmp_path, dtype, channels):
    shape = (4, 6, 7) if channels == 1 else (4, 6, 7, channels)
    vol = make_volume(shape, dtype)
    back = read_volume(write_volume(tmp_path / "parts.exr", vol))
    assert back.metadata["format"] == "exr"
    assert_same_volume(vol, back)  # float16 stays float16


@pytest.mark.parametrize(
    ("name", "dtype", "what"),
    [
        ("bad.exr", "int16", "int16"),
        ("bad.exr", "float64", "float64"),
        ("bad.tif", "float16", "float16"),
        ("bad.tif", "uint32", "uint32"),
        ("bad.tif", "complex64", "complex64"),
    ],
)
def test_oiio_unsupported_dtype(tmp_path, name, dtype, what):
    with expect_error(name, what):
        write_volume(tmp_path / name, make_volume(dtype=dtype))
    assert only_files(tmp_path) == []


# --------------------------------------------------------------------------- slice sequences


@pytest.mark.parametrize(
    ("ext", "dtype", "channels"),
    [
        ("png", "uint8", 1),
        ("png", "uint16", 1),
        ("png", "uint8", 3),
        ("png", "uint16", 4),
        ("tif", "float32", 1),
        ("exr", "float16", 3),
    ],
)
def test_slice_pattern_round_trip(tmp_path, ext, dtype, channels):
    shape = (6, 5, 4) if channels == 1 else (6, 5, 4, channels)
    vol = make_volume(shape, dtype)
    pattern = tmp_path / "slices" / f"%04d.{ext}"
    out = write_volume(pattern, vol)
    assert out == tmp_path / "slices"
    assert only_files(tmp_path) == ["slices"]
    assert only_files(out) == [f"{i:04d}.{ext}" for i in range(6)]
    back = read_volume(str(pattern))
    assert back.metadata["format"] == "sequence"
    assert_same_volume(vol, back)
    # the directory form reads the same slices in the same order
    assert_same_volume(vol, read_volume(out))


def test_slice_directory_natural_order_and_defaults(tmp_path):
    """A directory of foreign PNGs (no birffd metadata), names not zero padded."""
    slices = tmp_path / "dir"
    slices.mkdir()
    images = [np.full((3, 4, 1), i, np.uint8) for i in range(12)]
    for i, img in enumerate(images):
        path = slices / f"img{i}.png"
        out = oiio.ImageOutput.create(str(path))
        assert out.open(str(path), oiio.ImageSpec(4, 3, 1, "uint8"))
        assert out.write_image(img)
        out.close()
    (slices / "notes.txt").write_text("ignored")
    (slices / ".hidden.png").write_bytes(b"")
    vol = read_volume(slices)
    assert vol.shape == (12, 3, 4)
    np.testing.assert_array_equal(vol.data[:, 0, 0], np.arange(12))
    assert vol.spacing == (1.0, 1.0, 1.0)
    assert vol.origin == (0.0, 0.0, 0.0)
    np.testing.assert_array_equal(vol.direction, np.eye(3))
    # a printf pattern without zero padding reads the same order
    vol2 = read_volume(str(slices / "img%d.png"))
    np.testing.assert_array_equal(vol2.data, vol.data)


def test_slice_sequence_inconsistent_sizes(tmp_path):
    write_volume(tmp_path / "s" / "%03d.png", make_volume((3, 5, 4), np.uint8))
    odd = tmp_path / "s" / "001.png"
    out = oiio.ImageOutput.create(str(odd))
    assert out.open(str(odd), oiio.ImageSpec(7, 5, 1, "uint8"))
    assert out.write_image(np.zeros((5, 7, 1), np.uint8))
    out.close()
    with expect_error(odd, "must match"):
        read_volume(str(tmp_path / "s" / "%03d.png"))
    with expect_error(odd, "must match"):
        read_volume(tmp_path / "s")


def test_slice_sequence_missing_and_truncated_slices(tmp_path):
    pattern = tmp_path / "s" / "%03d.png"
    write_volume(pattern, make_volume((5, 5, 4), np.uint8))
    (tmp_path / "s" / "002.png").unlink()
    with expect_error(pattern, "missing"):
        read_volume(str(pattern))
    (tmp_path / "s" / "004.png").unlink()
    (tmp_path / "s" / "003.png").unlink()
    with expect_error(pattern, "records shape"):  # slices 3..4 gone from the tail
        read_volume(str(pattern))
    with expect_error("nothing_%03d.png", "no files match"):
        read_volume(str(tmp_path / "s" / "nothing_%03d.png"))
    empty = tmp_path / "s" / "001.png"
    empty.write_bytes(b"")
    with expect_error(empty, "0 bytes"):
        read_volume(str(pattern))


def test_slice_pattern_write_failure_is_atomic(tmp_path):
    pattern = tmp_path / "s" / "%02d.png"
    write_volume(pattern, make_volume((3, 4, 4), np.uint8))
    before = {p.name: p.read_bytes() for p in (tmp_path / "s").iterdir()}
    with expect_error(pattern, "channel"):  # PNG holds at most 4 channels
        write_volume(pattern, make_volume((3, 4, 4, 5), np.uint8))
    with expect_error(pattern, "overwrite=False"):
        write_volume(pattern, make_volume((3, 4, 4), np.uint8), overwrite=False)
    assert only_files(tmp_path) == ["s"]
    assert {p.name: p.read_bytes() for p in (tmp_path / "s").iterdir()} == before
    # a real overwrite replaces the whole set of slices
    write_volume(pattern, make_volume((2, 4, 4), np.uint8))
    assert only_files(tmp_path / "s") == ["00.png", "01.png"]
    assert only_files(tmp_path) == ["s"]


def test_slice_pattern_refuses_directory_with_other_files(tmp_path):
    target = tmp_path / "mixed"
    target.mkdir()
    (target / "keep.txt").write_text("precious")
    with expect_error("%04d.png", "not slices"):
        write_volume(target / "%04d.png", make_volume((2, 3, 3), np.uint8))
    assert only_files(target) == ["keep.txt"]


# --------------------------------------------------------------------------- NIfTI


@pytest.mark.parametrize("dtype", ["uint8", "int16", "uint16", "float32", "float64"])
@pytest.mark.parametrize("ext", [".nii", ".nii.gz"])
def test_nifti_round_trip_rotated(tmp_path, dtype, ext):
    vol = make_volume((5, 6, 7), dtype, direction=ROT)
    path = write_volume(tmp_path / f"vol{ext}", vol)
    assert only_files(tmp_path) == [f"vol{ext}"]
    img = nib.load(path)
    np.testing.assert_allclose(img.affine, vol.affine, atol=1e-6)
    assert img.get_data_dtype() == np.dtype(dtype)
    assert img.shape == (7, 6, 5)  # nibabel order (x, y, z)
    np.testing.assert_array_equal(np.asarray(img.dataobj)[6, 2, 1], vol.data[1, 2, 6])
    back = read_volume(path)
    assert_same_volume(vol, back, tol=1e-6)  # NIfTI stores the affine as float32
    np.testing.assert_allclose(back.affine, vol.affine, atol=1e-6)


def test_nifti_axis_order_and_affine_meaning(tmp_path):
    """Voxel (ix, iy, iz) of the file is data[iz, iy, ix] and lands on the same world point."""
    x, y, z = np.meshgrid(np.arange(4), np.arange(5), np.arange(6), indexing="ij")
    arr = (x + 10 * y + 100 * z).astype(np.int16)
    affine = np.eye(4)
    affine[:3, :3] = rotation((0, 0, 1), 90) @ np.diag([1.5, 2.0, 3.0])
    affine[:3, 3] = (10, -20, 30)
    nib.save(nib.Nifti1Image(arr, affine), tmp_path / "grid.nii")
    vol = read_volume(tmp_path / "grid.nii")
    assert vol.shape == (6, 5, 4)
    assert vol.data[3, 2, 1] == 1 + 20 + 300
    np.testing.assert_allclose(vol.spacing, (1.5, 2.0, 3.0))
    np.testing.assert_allclose(vol.origin, (10, -20, 30))
    np.testing.assert_allclose(vol.affine @ [1, 2, 3, 1], affine @ [1, 2, 3, 1])


@pytest.mark.parametrize("name", ["example4d.nii.gz", "anatomical.nii"])
def test_nifti_real_mri_round_trip(tmp_path, name):
    src = NIB_DATA / name
    orig = nib.load(src)
    vol = read_volume(src)
    assert vol.data.dtype == orig.get_data_dtype().newbyteorder("=")
    expected = np.asarray(orig.dataobj)
    axes = (2, 1, 0) if expected.ndim == 3 else (2, 1, 0, 3)
    np.testing.assert_array_equal(vol.data, expected.transpose(axes))
    np.testing.assert_allclose(vol.affine, orig.affine, atol=1e-6)
    out = write_volume(tmp_path / name, vol)
    again = nib.load(out)
    np.testing.assert_allclose(again.affine, orig.affine, atol=1e-6)  # same scanner space
    assert again.get_data_dtype() == orig.get_data_dtype().newbyteorder("=")
    np.testing.assert_array_equal(np.asarray(again.dataobj), expected)
    assert int(again.header["sform_code"]) == int(orig.header["sform_code"])
    assert int(again.header["qform_code"]) == int(orig.header["qform_code"])
    np.testing.assert_allclose(again.header.get_qform(), orig.header.get_qform(), atol=1e-5)


def test_nifti_unsupported_dtype(tmp_path):
    with expect_error("half.nii.gz", "float16"):
        write_volume(tmp_path / "half.nii.gz", make_volume(dtype=np.float16))
    assert only_files(tmp_path) == []


# --------------------------------------------------------------------------- VTK image data


@pytest.mark.parametrize(
    "dtype", ["uint8", "int8", "int16", "uint16", "int32", "uint32", "int64", "float32", "float64"]
)
def test_vti_round_trip(tmp_path, dtype):
    vol = make_volume((4, 5, 6), dtype)
    back = read_volume(write_volume(tmp_path / "img.vti", vol))
    assert back.metadata["format"] == "vti"
    assert_same_volume(vol, back)


def test_vti_multichannel_and_float16(tmp_path):
    vol = make_volume((3, 4, 5, 3), np.float32)
    assert_same_volume(vol, read_volume(write_volume(tmp_path / "vec.vti", vol)))
    half = make_volume((3, 4, 5), np.float16)
    back = read_volume(write_volume(tmp_path / "half.vti", half))
    assert_same_volume(half, back, dtype=np.float32)  # documented lossless widening


def test_vti_point_order_from_pyvista(tmp_path):
    import pyvista as pv

    nx, ny, nz = 4, 3, 2
    img = pv.ImageData(dimensions=(nx, ny, nz), spacing=(2, 3, 4), origin=(1, 2, 3))
    img.point_data["v"] = np.arange(nx * ny * nz, dtype=np.float64)
    img.save(tmp_path / "pv.vti")
    vol = read_volume(tmp_path / "pv.vti")
    assert vol.shape == (nz, ny, nx)
    assert vol.data[1, 2, 3] == 3 + nx * (2 + ny * 1)  # x fastest
    assert vol.spacing == (2.0, 3.0, 4.0)
    assert vol.origin == (1.0, 2.0, 3.0)


def test_vti_unsupported_dtype(tmp_path):
    with expect_error("c.vti", "complex64"):
        write_volume(tmp_path / "c.vti", make_volume(dtype=np.complex64))
    assert only_files(tmp_path) == []


# --------------------------------------------------------------------------- NumPy


@pytest.mark.parametrize("dtype", ["bool", "uint8", "int16", "float16", "float64", "complex64"])
def test_npy_round_trip_with_sidecar(tmp_path, dtype):
    vol = make_volume((3, 4, 5, 2), dtype)
    path = write_volume(tmp_path / "arr.npy", vol)
    assert only_files(tmp_path) == ["arr.npy", "arr.npy.json"]
    np.testing.assert_array_equal(np.load(path), vol.data)
    assert_same_volume(vol, read_volume(path))


def test_npy_without_sidecar_and_bad_sidecar(tmp_path):
    arr = random_data((2, 3, 4), np.int32)
    np.save(tmp_path / "plain.npy", arr)
    vol = read_volume(tmp_path / "plain.npy")
    np.testing.assert_array_equal(vol.data, arr)
    assert vol.spacing == (1.0, 1.0, 1.0)
    (tmp_path / "plain.npy.json").write_text("{not json")
    with expect_error("plain.npy.json", "JSON"):
        read_volume(tmp_path / "plain.npy")
    (tmp_path / "plain.npy.json").write_text('{"shape": [9, 9, 9]}')
    with expect_error("plain.npy.json", "shape"):
        read_volume(tmp_path / "plain.npy")
    np.save(tmp_path / "flat.npy", np.zeros((3, 4)))
    with expect_error("flat.npy", "shape"):
        read_volume(tmp_path / "flat.npy")


# --------------------------------------------------------------------------- atomic writes


@pytest.mark.parametrize(
    ("name", "bad_dtype"),
    [("t.tif", "uint32"), ("t.exr", "int16"), ("t.nii.gz", "float16"), ("t.vti", "complex64")],
)
def test_failed_write_keeps_old_target(tmp_path, name, bad_dtype):
    good = make_volume((3, 4, 5), np.float32)
    target = write_volume(tmp_path / name, good)
    before = target.read_bytes()
    with expect_error(name):
        write_volume(target, make_volume((3, 4, 5), bad_dtype))
    assert target.read_bytes() == before
    assert only_files(tmp_path) == [name]  # no temp file left behind
    with expect_error(name, "overwrite=False"):
        write_volume(target, good, overwrite=False)
    assert target.read_bytes() == before
    write_volume(target, make_volume((2, 2, 2), np.float32))  # overwrite=True default
    assert target.read_bytes() != before
    assert only_files(tmp_path) == [name]


def test_overwrite_false_npy_and_new_file(tmp_path):
    vol = make_volume()
    write_volume(tmp_path / "a.npy", vol, overwrite=False)
    with expect_error("a.npy", "overwrite=False"):
        write_volume(tmp_path / "a.npy", vol, overwrite=False)
    assert only_files(tmp_path) == ["a.npy", "a.npy.json"]


def test_write_into_missing_directory(tmp_path):
    with expect_error("x.tif", "does not exist"):
        write_volume(tmp_path / "nope" / "x.tif", make_volume(dtype=np.uint8))


def test_refuse_overwrite_and_same_file(tmp_path):
    src = tmp_path / "in.nii.gz"
    write_volume(src, make_volume())
    link = tmp_path / "link.nii.gz"
    link.symlink_to(src)
    assert same_file(src, link)
    assert same_file(tmp_path / "sub" / ".." / "x.tif", tmp_path / "x.tif")  # missing files
    assert not same_file(src, tmp_path / "other.nii.gz")
    with expect_error("link.nii.gz", "refusing"):
        refuse_overwrite(link, tmp_path / "other.tif", src)
    with expect_error("in.nii.gz", "refusing"):
        refuse_overwrite(str(tmp_path / "." / "in.nii.gz"), src)
    refuse_overwrite(tmp_path / "out.nii.gz", src)  # fine
    # slice sequences: the directory counts
    seq = tmp_path / "seq"
    write_volume(seq / "%03d.png", make_volume((2, 3, 3), np.uint8))
    with expect_error("%03d.png", "refusing"):
        refuse_overwrite(seq / "%03d.png", seq / "001.png")
    with expect_error("x.tif", "refusing"):
        refuse_overwrite(seq / "x.tif", seq)
    with expect_error("in.npy.json", "refusing"):
        refuse_overwrite(tmp_path / "in.npy.json", tmp_path / "in.npy")
    refuse_overwrite(tmp_path / "seq2" / "%03d.png", seq / "%03d.png")


# --------------------------------------------------------------------------- error cases


READABLE = ["v.tif", "v.tiff", "v.exr", "v.nii", "v.nii.gz", "v.vti", "v.npy"]


@pytest.mark.parametrize("name", READABLE)
def test_missing_file(tmp_path, name):
    with expect_error(name, "does not exist"):
        read_volume(tmp_path / name)


@pytest.mark.parametrize("name", READABLE)
def test_zero_byte_file(tmp_path, name):
    (tmp_path / name).write_bytes(b"")
    with expect_error(name, "0 bytes"):
        read_volume(tmp_path / name)


@pytest.mark.parametrize("name", READABLE)
def test_garbage_file(tmp_path, name):
    (tmp_path / name).write_bytes(np.random.default_rng(5).bytes(3000))
    with expect_error(name):
        read_volume(tmp_path / name)


@pytest.mark.parametrize("name", ["v.tif", "v.exr", "v.nii", "v.nii.gz", "v.vti", "v.npy"])
def test_truncated_file(tmp_path, name):
    vol = make_volume((8, 48, 40), np.float32)
    path = write_volume(tmp_path / name, vol)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with expect_error(name):
        read_volume(path)


def test_tiff_cut_at_many_points_never_escapes(tmp_path):
    path = write_volume(tmp_path / "cut.tif", make_volume((6, 16, 16), np.uint16))
    data = path.read_bytes()
    for frac in (0.05, 0.3, 0.6, 0.9, 0.99):
        path.write_bytes(data[: int(len(data) * frac)])
        with expect_error("cut.tif"):
            read_volume(path)


def test_tiff_with_pages_missing_from_the_end(tmp_path):
    """Copy only the first pages (with their birffd metadata): the recorded shape catches it."""
    full = write_volume(tmp_path / "full.tif", make_volume((5, 4, 3), np.uint8))
    inp = oiio.ImageInput.open(str(full))
    pages = []
    for i in range(2):
        assert inp.seek_subimage(i, 0)
        pages.append((inp.spec(), inp.read_image(i, 0, 0, 1, "unknown")))
    inp.close()
    short = tmp_path / "short.tif"
    out = oiio.ImageOutput.create(str(short))
    assert out.open(str(short), [spec for spec, _ in pages])
    for i, (spec, pixels) in enumerate(pages):
        if i:
            assert out.open(str(short), spec, "AppendSubimage")
        assert out.write_image(pixels)
    out.close()
    with expect_error("short.tif", "records shape"):
        read_volume(short)


def test_vti_corrupt_compressed_data(tmp_path):
    path = write_volume(tmp_path / "c.vti", make_volume((8, 48, 40), np.float32))
    data = bytearray(path.read_bytes())
    mid = len(data) // 3
    data[mid : mid + 200] = b"A" * 200
    path.write_bytes(bytes(data))
    with expect_error("c.vti"):
        read_volume(path)


def test_real_nifti_truncated_gzip(tmp_path):
    data = (NIB_DATA / "example4d.nii.gz").read_bytes()
    cut = tmp_path / "mri.nii.gz"
    cut.write_bytes(data[: len(data) // 3])
    with expect_error("mri.nii.gz", "truncated"):
        read_volume(cut)


@pytest.mark.parametrize("name", ["v.xyz", "v", "v.nii.bz2", "v.mha"])
def test_unknown_extension(tmp_path, name):
    (tmp_path / name).write_bytes(b"data")
    with expect_error(name, ".nii.gz"):  # lists the supported extensions
        read_volume(tmp_path / name)
    with expect_error(name, ".tif"):
        write_volume(tmp_path / name, make_volume())


def test_single_2d_image_is_not_a_volume(tmp_path):
    write_volume(tmp_path / "s" / "%d.png", make_volume((1, 3, 3), np.uint8))
    with expect_error("0.png", "pattern"):
        read_volume(tmp_path / "s" / "0.png")
    with expect_error("s", "pattern"):
        write_volume(tmp_path / "s", make_volume())


def test_pattern_with_unknown_image_extension(tmp_path):
    with expect_error("%03d.xyz", "extension"):
        write_volume(tmp_path / "d" / "%03d.xyz", make_volume())


# --------------------------------------------------------------------------- describe


def test_describe_volume(tmp_path):
    data = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    data[0, 0, 0] = np.nan
    vol = Volume(data, SPACING, ORIGIN, ROT, {"format": "npy"})
    info = describe_volume(vol)
    assert info["shape"] == [2, 3, 4]
    assert info["channels"] == 1
    assert info["dtype"] == "float32"
    assert info["spacing"] == list(SPACING)
    assert info["origin"] == list(ORIGIN)
    np.testing.assert_allclose(info["direction"], ROT)
    assert (info["min"], info["max"], info["nan_count"]) == (1.0, 23.0, 1)
    assert info["format"] == "npy"
    all_nan = describe_volume(Volume(np.full((1, 2, 2, 2), np.nan)))
    assert (all_nan["min"], all_nan["max"], all_nan["channels"]) == (None, None, 2)
    ints = describe_volume(Volume(np.array([[[-3, 7]]], dtype=np.int16)))
    assert (ints["min"], ints["max"]) == (-3, 7)
    import json

    json.dumps(describe_volume(read_volume(NIB_DATA / "anatomical.nii")))  # serialisable
