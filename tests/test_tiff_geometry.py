"""Microscope TIFF geometry (issue 16): ImageJ hyperstacks, OME-TIFF and resolution tags
written by `tifffile` itself are read with their voxel size and unit, warped in world
space, and written back so that `tifffile` (ImageJ's and OME's readers) sees the size."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import tifffile

import birffd_cl as bf
from birffd_cl.apps.cli import main
from birffd_cl.core.grid import Grid
from tests.microscopy import SPACING, box_um, bump_document, bump_um, ramp, tolerance
from tests.microscopy import truth as world_truth


def write_imagej(path, data, spacing=(0.25, 0.25, 1.5), unit="um"):
    sx, sy, sz = spacing
    tifffile.imwrite(
        path,
        data,
        imagej=True,
        resolution=(1 / sx, 1 / sy),
        metadata={"spacing": sz, "unit": unit, "axes": "ZYX"},
    )


def test_imagej_hyperstack_spacing_and_unit(tmp_path):
    """The issue's file: xy 0.25 µm, z 1.5 µm. Read with spacing (1, 1, 1) before."""
    data = np.arange(5 * 6 * 7, dtype=np.uint16).reshape(5, 6, 7)
    write_imagej(tmp_path / "stack.tif", data)
    vol = bf.read_volume(tmp_path / "stack.tif")
    assert vol.spacing == pytest.approx((0.25, 0.25, 1.5))
    assert vol.unit == "um"
    np.testing.assert_array_equal(vol.data, data)


@pytest.mark.parametrize(
    ("units", "spacing", "unit"),
    [
        (("µm", "µm", "µm"), (0.2, 0.3, 1.25), "um"),
        (("nm", "nm", "µm"), (200.0, 300.0, 1.25), "nm"),  # mixed units: into x's unit
    ],
)
def test_ome_tiff_physical_size(tmp_path, units, spacing, unit):
    data = np.zeros((4, 5, 6), np.float32)
    meta = {"axes": "ZYX"}
    sizes = (200.0, 300.0, 1.25) if units[0] == "nm" else (0.2, 0.3, 1.25)
    for axis, size, u in zip("XYZ", sizes, units, strict=True):
        meta[f"PhysicalSize{axis}"] = size
        meta[f"PhysicalSize{axis}Unit"] = u
    tifffile.imwrite(tmp_path / "cells.ome.tif", data, ome=True, metadata=meta)
    vol = bf.read_volume(tmp_path / "cells.ome.tif")
    expect = spacing if units[2] == units[0] else (200.0, 300.0, 1250.0)
    assert vol.spacing == pytest.approx(expect)
    assert vol.unit == unit


@pytest.mark.parametrize(("resunit", "mm_per_unit"), [("INCH", 25.4), ("CENTIMETER", 10.0)])
def test_resolution_tags(tmp_path, resunit, mm_per_unit):
    tifffile.imwrite(
        tmp_path / "scan.tif",
        np.zeros((3, 4, 5), np.uint8),
        resolution=(100.0, 50.0),
        resolutionunit=resunit,
        photometric="minisblack",
    )
    vol = bf.read_volume(tmp_path / "scan.tif")
    assert vol.spacing == pytest.approx((mm_per_unit / 100, mm_per_unit / 50, 1.0))
    assert vol.unit == "mm"


def _ome_sizes(path) -> dict:
    with tifffile.TiffFile(path) as tf:
        assert tf.is_ome
        root = ET.fromstring(tf.ome_metadata)
    pixels = next(e for e in root.iter() if e.tag.endswith("Pixels"))
    return {k: pixels.get(k) for k in pixels.attrib if k.startswith("PhysicalSize")}


@pytest.mark.parametrize("dtype", [np.uint16, np.float32, np.int16])
def test_written_tiff_spacing_is_read_by_tifffile(tmp_path, dtype):
    data = (np.arange(4 * 5 * 6) % 200).reshape(4, 5, 6).astype(dtype)
    vol = bf.Volume(data, (0.25, 0.5, 1.5), (1.0, 2.0, 3.0), unit="um")
    bf.write_volume(tmp_path / "out.tif", vol)
    with tifffile.TiffFile(tmp_path / "out.tif") as tf:
        xres, yres = tf.pages.first.resolution
        if np.dtype(dtype).name in ("uint16", "float32"):  # an ImageJ hyperstack
            assert tf.is_imagej
            assert tf.imagej_metadata["spacing"] == pytest.approx(1.5)
            assert tf.imagej_metadata["unit"] == "micron"
            assert (1 / xres, 1 / yres) == pytest.approx((0.25, 0.5))
        else:  # int16 is not ImageJ's: resolution tags in pixels per cm
            assert tf.pages.first.resolutionunit == tifffile.RESUNIT.CENTIMETER
            assert (1e4 / xres, 1e4 / yres) == pytest.approx((0.25, 0.5))
        if data.dtype.kind in "iu":  # OpenImageIO's float predictor needs imagecodecs
            np.testing.assert_array_equal(tf.asarray(), data)
    back = bf.read_volume(tmp_path / "out.tif")
    assert (back.spacing, back.origin, back.unit) == (vol.spacing, vol.origin, "um")
    bf.write_volume(tmp_path / "out.ome.tif", vol)
    sizes = _ome_sizes(tmp_path / "out.ome.tif")
    assert [float(sizes[f"PhysicalSize{a}"]) for a in "XYZ"] == pytest.approx([0.25, 0.5, 1.5])
    assert {sizes[f"PhysicalSize{a}Unit"] for a in "XYZ"} == {"µm"}
    back = bf.read_volume(tmp_path / "out.ome.tif")
    assert (back.spacing, back.origin, back.unit) == (vol.spacing, vol.origin, "um")


def test_imagej_stack_warped_in_world_space(tmp_path, capsys):
    """A tifffile ImageJ stack (µm) through a lattice in mm: the output, read by tifffile,
    is g(D⁻¹(X)) for the lattice in µm, with the input's voxel size."""
    data = ramp(origin=(0.0, 0.0, 0.0))
    tifffile.imwrite(
        tmp_path / "in.tif",
        data,
        imagej=True,
        resolution=(1 / SPACING[0], 1 / SPACING[1]),
        metadata={"spacing": SPACING[2], "unit": "micron", "axes": "ZYX"},
    )
    in_grid = Grid(data.shape, SPACING, (0.0, 0.0, 0.0))  # ImageJ has no origin
    box = box_um(origin=(0.0, 0.0, 0.0))
    lattice = tmp_path / "bump_mm.json"
    lattice.write_text(json.dumps(bump_document(box, "mm", 1e-3)))
    rc = main(["warp", str(tmp_path / "in.tif"), str(tmp_path / "out.tif"), "-l", str(lattice)])
    assert rc == 0, capsys.readouterr().err
    with tifffile.TiffFile(tmp_path / "out.tif") as tf:
        assert tf.imagej_metadata["spacing"] == pytest.approx(SPACING[2])
        assert 1 / tf.pages.first.resolution[0] == pytest.approx(SPACING[0])
    back = bf.read_volume(tmp_path / "out.tif")
    out = back.data
    out_grid = Grid(out.shape, back.spacing, back.origin)
    want, mask = world_truth(bump_um(box), out_grid, in_grid)
    assert mask.sum() > out.size // 2
    err = np.abs(out[mask] - want[mask]).max()
    assert err <= tolerance(in_grid, want), err
    # the bump moved voxels: a warp with the lattice read as µm numbers would not match
    assert np.abs(want[mask] - ramp(out.shape, back.spacing, back.origin)[mask]).max() > 0.1
