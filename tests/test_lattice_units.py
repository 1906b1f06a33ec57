"""A lattice's "units" against the volume's unit (issue 16): converted when both are
known, applied as numbers when the volume's unit is unknown, refused when the lattice's
unit is no length."""

from __future__ import annotations

import json

import numpy as np
import pytest

import birffd_cl as bf
from birffd_cl.apps.cli import main
from birffd_cl.core.grid import Grid
from birffd_cl.core.lattice import parse_lattice
from birffd_cl.core.lattice_units import in_unit, lattice_unit
from birffd_cl.core.units import UnitError
from tests.microscopy import ORIGIN, SPACING, box_um, bump_document, bump_um, ramp, tolerance
from tests.microscopy import truth as world_truth


def volume_um():
    return bf.Volume(ramp(), SPACING, ORIGIN, unit="um")


@pytest.mark.parametrize(("unit", "factor"), [("mm", 1e-3), ("nm", 1e3), ("um", 1.0)])
def test_lattice_in_other_unit_is_converted(unit, factor):
    vol = volume_um()
    box = box_um()
    ffd = parse_lattice(bump_document(box, unit, factor))
    assert lattice_unit(ffd) == unit
    out = bf.warp(vol, ffd, like=vol)
    grid = Grid.of(vol)
    want, mask = world_truth(bump_um(box), grid, grid)
    assert mask.sum() > out.size // 2
    assert np.abs(out[mask] - want[mask]).max() <= tolerance(grid, want)
    converted = in_unit(ffd, "um")
    np.testing.assert_allclose(converted.rest_box, box, rtol=1e-12)


def test_chain_members_are_converted_one_by_one():
    box = box_um()
    a = parse_lattice(bump_document(box, "mm", 1e-3))
    b = parse_lattice(bump_document(box, "um"))
    chain = in_unit(bf.compose(a, b), "um")
    np.testing.assert_allclose(chain.maps[0].rest_box, box, rtol=1e-12)
    assert chain.maps[1] is b


def test_unknown_volume_unit_takes_the_numbers_as_they_are():
    box = box_um()
    ffd = parse_lattice(bump_document(box, "mm"))  # µm numbers labelled mm
    vol = bf.Volume(ramp(), SPACING, ORIGIN)  # unit None
    out = bf.warp(vol, ffd, like=vol)
    grid = Grid.of(vol)
    want, mask = world_truth(bump_um(box), grid, grid)
    assert np.abs(out[mask] - want[mask]).max() <= tolerance(grid, want)
    assert in_unit(ffd, None) is ffd
    assert in_unit(bf.load_lattice("figure2"), "um").details == bf.load_lattice("figure2").details


def test_non_length_unit_is_refused(tmp_path, capsys):
    doc = bump_document(box_um(), "furlongs")
    with pytest.raises(UnitError, match="'furlongs' are not a length unit") as info:
        bf.warp(volume_um(), parse_lattice(doc))
    assert "box" in info.value.hint
    lattice = tmp_path / "bad.json"
    lattice.write_text(json.dumps(doc))
    bf.write_volume(tmp_path / "in.nii.gz", bf.Volume(ramp(), SPACING, ORIGIN, unit="mm"))
    rc = main(["warp", str(tmp_path / "in.nii.gz"), str(tmp_path / "o.nii.gz"), "-l", str(lattice)])
    err = capsys.readouterr().err
    assert rc == 2 and "furlongs" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o.nii.gz").exists()


@pytest.mark.parametrize(
    ("name", "unit", "stored", "factor"),
    [
        ("v.nii.gz", "um", "um", 1.0),
        ("v.nii.gz", "nm", "um", 1e-3),  # NIfTI has no nm: the nearest unit, same lengths
        ("v.npy", "nm", "nm", 1.0),
        ("v.exr", "cm", "cm", 1.0),
        ("v.tif", "mm", "mm", 1.0),
        ("v.ome.tif", "nm", "nm", 1.0),
        ("v.zarr", "um", "um", 1.0),
        ("s/%02d.png", "um", "um", 1.0),
    ],
)
def test_writers_keep_the_unit(tmp_path, name, unit, stored, factor):
    dtype = np.uint16 if name.endswith("png") else np.float32
    vol = bf.Volume(ramp().astype(dtype), SPACING, ORIGIN, unit=unit)
    bf.write_volume(tmp_path / name, vol)
    back = bf.read_volume(tmp_path / name)
    assert back.unit == stored
    np.testing.assert_allclose(back.spacing, np.array(SPACING) * factor, rtol=1e-6)
    np.testing.assert_allclose(back.origin, np.array(ORIGIN) * factor, rtol=1e-6)
