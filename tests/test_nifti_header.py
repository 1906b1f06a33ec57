"""NIfTI header fields and scaled data through read_volume / write_volume, checked by nibabel."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from birffd_cl.io.volume_io import read_volume, write_volume

NIB_DATA = Path(nib.__file__).parent / "tests" / "data"
EXAMPLE4D = NIB_DATA / "example4d.nii.gz"
ANATOMICAL = NIB_DATA / "anatomical.nii"
F32_REL = 2.0**-24  # one float32 rounding of the exact scaled value


def round_trip(src: Path, dst: Path, **nifti_options) -> nib.Nifti1Image:
    vol = read_volume(src)
    vol.metadata["nifti"].update(nifti_options)
    write_volume(dst, vol)
    return nib.load(dst)


def header_fields(hdr) -> dict:
    keys = ("sform_code", "qform_code", "xyzt_units", "descrip", "intent_code", "intent_name")
    keys += ("intent_p1", "intent_p2", "intent_p3", "toffset", "dim")
    return {k: hdr[k].tolist() for k in keys}


def scaled_int16(path: Path, slope: float, inter: float) -> nib.Nifti1Image:
    """int16 file holding every int16 value (plus a few repeats) with the given scaling."""
    raw = np.resize(np.arange(-32768, 32768).astype(np.int16), (16, 17, 15, 18))
    img = nib.Nifti1Image(raw, np.diag([1.5, 2.0, 2.5, 1.0]))
    img.header.set_data_dtype(np.int16)
    img.header.set_slope_inter(slope, inter)
    img.header.set_xyzt_units("mm", "sec")
    nib.save(img, path)
    back = nib.load(path)
    assert back.get_data_dtype() == np.int16 and back.dataobj.slope == np.float32(slope)
    return back


def test_example4d_keeps_time_step_and_header(tmp_path):
    orig = nib.load(EXAMPLE4D)
    out = round_trip(EXAMPLE4D, tmp_path / "out.nii.gz")
    ohdr, hdr = orig.header, out.header
    assert ohdr["pixdim"][4] == 2000  # TR as nibabel reports it (xyzt_units say sec)
    np.testing.assert_array_equal(hdr["pixdim"][4:], ohdr["pixdim"][4:])
    assert hdr.get_zooms() == ohdr.get_zooms()
    assert hdr.get_xyzt_units() == ohdr.get_xyzt_units() == ("mm", "sec")
    assert header_fields(hdr) == header_fields(ohdr)
    assert (hdr["dim_info"], hdr["slice_end"]) == (ohdr["dim_info"], ohdr["slice_end"]) == (57, 23)
    assert hdr["cal_max"] == 0 and ohdr["cal_max"] == 1162  # dropped: data may change range
    assert out.shape == orig.shape == (128, 96, 24, 2)
    assert out.get_data_dtype() == orig.get_data_dtype()
    np.testing.assert_array_equal(np.asanyarray(out.dataobj), np.asanyarray(orig.dataobj))
    np.testing.assert_array_equal(out.affine, orig.affine)  # the sform
    # the qform is rebuilt from the sform; the file's own quaternion differs by ~1e-26
    np.testing.assert_allclose(out.get_qform(), orig.get_qform(), rtol=0, atol=1e-6)


def test_header_survives_processing_that_keeps_metadata(tmp_path):
    vol = read_volume(EXAMPLE4D)
    cropped = dataclasses.replace(vol, data=vol.data[2:-2, :, :, :1] * 2)
    write_volume(tmp_path / "crop.nii", cropped)
    out = nib.load(tmp_path / "crop.nii")
    assert out.shape == (128, 96, 20, 1)  # still 4D: one time point
    assert out.header["pixdim"][4] == 2000
    assert out.header["slice_end"] == 0 and out.header["dim_info"] == 0  # shape changed
    assert out.header["descrip"] == nib.load(EXAMPLE4D).header["descrip"]


def test_intent_slice_timing_and_time_units(tmp_path):
    data = np.arange(4 * 5 * 6 * 3, dtype=np.float32).reshape(4, 5, 6, 3)
    img = nib.Nifti1Image(data, np.diag([-1.0, 2.0, 3.0, 1.0]))
    hdr = img.header
    hdr.set_intent("t test", (12.0,), name="tstat maps")
    hdr.set_xyzt_units("micron", "msec")
    hdr.set_dim_info(freq=0, phase=1, slice=2)
    hdr["pixdim"][4] = 1500.0
    hdr["slice_code"], hdr["slice_start"], hdr["slice_end"] = 1, 1, 4
    hdr["slice_duration"], hdr["toffset"], hdr["descrip"] = 0.25, -3.5, "intent test"
    nib.save(img, tmp_path / "in.nii")
    orig = nib.load(tmp_path / "in.nii").header
    out = round_trip(tmp_path / "in.nii", tmp_path / "out.nii").header
    assert header_fields(out) == header_fields(orig)
    assert out.get_intent() == orig.get_intent() == ("t test", (12.0,), "tstat maps")
    assert out.get_xyzt_units() == ("micron", "msec")
    assert out["pixdim"][4] == 1500.0
    for key in ("dim_info", "slice_code", "slice_start", "slice_end", "slice_duration"):
        assert out[key] == orig[key], key


def test_5d_vector_stays_5d(tmp_path):
    data = np.random.default_rng(0).normal(size=(4, 5, 6, 1, 3)).astype(np.float32)
    img = nib.Nifti1Image(data, np.eye(4))
    img.header.set_intent("vector")
    nib.save(img, tmp_path / "vec.nii.gz")
    vol = read_volume(tmp_path / "vec.nii.gz")
    assert vol.data.shape == (6, 5, 4, 3)
    write_volume(tmp_path / "out.nii.gz", vol)
    out = nib.load(tmp_path / "out.nii.gz")
    assert out.shape == (4, 5, 6, 1, 3)
    assert out.header.get_intent()[0] == "vector"
    np.testing.assert_array_equal(out.get_fdata(dtype=np.float32), data)


def test_anatomical_flipped_x_affine_exact(tmp_path):
    orig = nib.load(ANATOMICAL)
    assert orig.affine[0, 0] < 0  # flipped x
    out = round_trip(ANATOMICAL, tmp_path / "anat.nii")
    np.testing.assert_array_equal(out.affine, orig.affine)
    np.testing.assert_array_equal(out.get_qform(), orig.get_qform())
    assert header_fields(out.header) == header_fields(orig.header)
    assert out.get_data_dtype() == np.int16  # native order, same kind and size
    np.testing.assert_array_equal(np.asanyarray(out.dataobj), np.asanyarray(orig.dataobj))


@pytest.mark.parametrize(("slope", "inter"), [(0.5, 10.0), (0.1234567, -3.3), (-2.5e-3, 7.0)])
def test_scaled_int16_reads_float32(tmp_path, slope, inter):
    orig = scaled_int16(tmp_path / "scaled.nii", slope, inter)
    vol = read_volume(tmp_path / "scaled.nii")
    assert vol.data.dtype == np.float32
    truth = orig.get_fdata().transpose(2, 1, 0, 3)  # float64, nibabel's scaling
    # bound: one float32 rounding of nibabel's float64 value
    np.testing.assert_allclose(vol.data, truth, rtol=F32_REL, atol=0)
    if (slope, inter) == (0.5, 10.0):
        np.testing.assert_array_equal(vol.data, truth)  # exact in float32
    info = vol.metadata["nifti"]
    assert info["stored_dtype"] == "int16"
    assert (info["scl_slope"], info["scl_inter"]) == (orig.dataobj.slope, orig.dataobj.inter)


def test_scaled_int16_writes_float32_by_default(tmp_path):
    orig = scaled_int16(tmp_path / "scaled.nii", 0.5, 10.0)
    out = round_trip(tmp_path / "scaled.nii", tmp_path / "out.nii")
    assert out.get_data_dtype() == np.float32
    assert out.dataobj.slope == 1.0 and out.dataobj.inter == 0.0
    np.testing.assert_array_equal(out.get_fdata(), orig.get_fdata())


@pytest.mark.parametrize(("slope", "inter"), [(0.5, 10.0), (0.1234567, -3.3)])
def test_scaled_int16_keep_stored_type(tmp_path, slope, inter):
    orig = scaled_int16(tmp_path / "scaled.nii", slope, inter)
    out = round_trip(tmp_path / "scaled.nii", tmp_path / "out.nii.gz", keep_stored_type=True)
    assert out.get_data_dtype() == np.int16
    assert (out.dataobj.slope, out.dataobj.inter) == (orig.dataobj.slope, orig.dataobj.inter)
    np.testing.assert_array_equal(out.dataobj.get_unscaled(), orig.dataobj.get_unscaled())
    np.testing.assert_array_equal(out.get_fdata(), orig.get_fdata())


def test_keep_stored_type_rounds_and_saturates(tmp_path):
    scaled_int16(tmp_path / "scaled.nii", 0.5, 10.0)
    vol = read_volume(tmp_path / "scaled.nii")
    data = vol.data.copy()
    data[0, 0, 0, :4] = [1e9, -1e9, np.nan, 10.26]  # saturate, saturate, NaN -> 0, round
    vol = dataclasses.replace(vol, data=data)
    vol.metadata["nifti"]["keep_stored_type"] = True
    write_volume(tmp_path / "out.nii", vol)
    raw = nib.load(tmp_path / "out.nii").dataobj.get_unscaled()
    assert raw[0, 0, 0, :4].tolist() == [32767, -32768, 0, 1]


def test_scaling_too_fine_for_float32_reads_float64(tmp_path):
    scaled_int16(tmp_path / "scaled.nii", 1e-3, 1e5)  # float32 cannot resolve 1e-3 at 1e5
    vol = read_volume(tmp_path / "scaled.nii")
    assert vol.data.dtype == np.float64
    np.testing.assert_array_equal(
        vol.data, nib.load(tmp_path / "scaled.nii").get_fdata().transpose(2, 1, 0, 3)
    )


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.float64])
def test_unscaled_keeps_dtype(tmp_path, dtype):
    data = (np.arange(3 * 4 * 5) % 200).astype(dtype).reshape(3, 4, 5)
    img = nib.Nifti1Image(data, np.eye(4))
    img.header.set_slope_inter(1.0, 0.0)
    nib.save(img, tmp_path / "plain.nii")
    vol = read_volume(tmp_path / "plain.nii")
    assert vol.data.dtype == dtype
    write_volume(tmp_path / "out.nii", vol)
    out = nib.load(tmp_path / "out.nii")
    assert out.get_data_dtype() == dtype
    np.testing.assert_array_equal(np.asanyarray(out.dataobj), data)
