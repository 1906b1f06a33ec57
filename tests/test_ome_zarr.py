"""OME-Zarr in and out (issue 16): NGFF images written by `ome-zarr` and `ngff-zarr`
themselves are read with their voxel size, unit and level, warped in world space (in
memory and on Dask), and written back with a pyramid that `ome-zarr`'s own Reader opens
with the right physical size per level; `birffd info` reads every Zarr."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import zarr
from ome_zarr.format import FormatV04
from ome_zarr.io import parse_url
from ome_zarr.reader import Reader
from ome_zarr.writer import write_image

import birffd_cl as bf
from birffd_cl.apps.cli import main
from birffd_cl.core.grid import Grid
from tests.microscopy import ORIGIN, SHAPE, SPACING, box_um, bump_document, bump_um, ramp, tolerance
from tests.microscopy import truth as world_truth

logging.getLogger("ome_zarr").setLevel(logging.ERROR)  # "version mismatch" chatter
UM = {a: "micrometer" for a in "zyx"}
ZERO = (0.0, 0.0, 0.0)


def write_with_ome_zarr(path, data, spacing=SPACING, levels=2):
    """An NGFF 0.4 image as ome-zarr's `write_image` writes it (its origin is 0)."""
    group = zarr.open_group(str(path), mode="w", zarr_format=2)
    sx, sy, sz = spacing
    write_image(
        data,
        group,
        axes=["z", "y", "x"],
        fmt=FormatV04(),
        scale={"z": sz, "y": sy, "x": sx},
        axes_units=UM,
        scale_factors=[{a: 2**k for a in "zyx"} for k in range(1, levels)],
    )
    return path


def ome_read(path) -> tuple[list, list, list]:
    """(arrays, coordinateTransformations, axes) through ome-zarr's own Reader."""
    node = next(iter(Reader(parse_url(str(path)))()))
    data = [np.asarray(d) for d in node.data]
    return data, node.metadata["coordinateTransformations"], node.metadata["axes"]


def test_image_written_by_ome_zarr_is_read_with_its_geometry(tmp_path):
    """The issue's failure: "No array found in store" before."""
    data = ramp(origin=ZERO)
    path = write_with_ome_zarr(tmp_path / "cells.zarr", data)
    vol = bf.read_volume(path)
    assert vol.spacing == pytest.approx(SPACING)
    assert vol.origin == (0.0, 0.0, 0.0)
    assert vol.unit == "um"
    np.testing.assert_array_equal(vol.data, data)
    lv1 = bf.read_volume(path, level=1)
    assert lv1.spacing == pytest.approx(np.array(SPACING) * 2)
    assert lv1.shape == tuple(n // 2 for n in data.shape)
    assert lv1.origin == pytest.approx(np.array(SPACING) / 2)  # ome-zarr's half-voxel shift
    with pytest.raises(bf.VolumeFileError, match=r"2 level\(s\) \(0\.\.1\), level 2 asked"):
        bf.read_volume(path, level=2)


def test_image_written_by_ngff_zarr(tmp_path):
    import ngff_zarr

    data = ramp()
    sx, sy, sz = SPACING
    img = ngff_zarr.to_ngff_image(
        data,
        dims=["z", "y", "x"],
        scale={"z": sz, "y": sy, "x": sx},
        translation={"z": ORIGIN[2], "y": ORIGIN[1], "x": ORIGIN[0]},
        axes_units={"z": "micrometer", "y": "micrometer", "x": "nanometer"},
    )
    ngff_zarr.to_ngff_zarr(tmp_path / "n.zarr", ngff_zarr.to_multiscales(img, [2]), version="0.4")
    vol = bf.read_volume(tmp_path / "n.zarr")
    # x in nm, y and z in µm: all in x's unit
    assert vol.unit == "nm"
    assert vol.spacing == pytest.approx((sx, sy * 1e3, sz * 1e3))
    assert vol.origin == pytest.approx((ORIGIN[0], ORIGIN[1] * 1e3, ORIGIN[2] * 1e3))


def block_mean(data: np.ndarray) -> np.ndarray:
    """2x2x2 means (numpy, float64), an odd length's last voxel dropped."""
    z, y, x = (n // 2 * 2 for n in data.shape)
    blocks = data[:z, :y, :x].reshape(z // 2, 2, y // 2, 2, x // 2, 2).astype(float)
    return blocks.mean(axis=(1, 3, 5))


def test_written_pyramid_read_by_ome_zarr(tmp_path):
    data = (ramp() * 10).astype(np.uint16)
    vol = bf.Volume(data, SPACING, ORIGIN, unit="um")
    bf.write_volume(tmp_path / "out.zarr", vol, pyramid=2)
    arrays, transforms, axes = ome_read(tmp_path / "out.zarr")
    assert [a["unit"] for a in axes] == ["micrometer"] * 3
    assert len(arrays) == 3
    np.testing.assert_array_equal(arrays[0], data)
    # level 1 = 2x2x2 block means of level 0 (numpy here, independently)
    np.testing.assert_array_equal(arrays[1], np.rint(block_mean(data)))
    for k, t in enumerate(transforms):
        scale = next(v["scale"] for v in t if v["type"] == "scale")
        shift = next(v["translation"] for v in t if v["type"] == "translation")
        f = 2**k
        assert scale == pytest.approx(np.array(SPACING[::-1]) * f)
        # voxel 0 of level k is the centre of the level-0 block it averages
        centre = np.array(ORIGIN[::-1]) + np.array(SPACING[::-1]) * (f - 1) / 2
        assert shift == pytest.approx(centre)
    back = bf.read_volume(tmp_path / "out.zarr")
    assert (back.spacing, back.origin, back.unit) == (vol.spacing, vol.origin, "um")


def test_channels_and_refusals(tmp_path):
    data = np.stack([ramp(), -ramp()], axis=-1)
    vol = bf.Volume(data, SPACING, ORIGIN, unit="mm")
    bf.write_volume(tmp_path / "rgb.zarr", vol)
    arrays, _, axes = ome_read(tmp_path / "rgb.zarr")
    assert [a["name"] for a in axes] == ["c", "z", "y", "x"]
    np.testing.assert_array_equal(arrays[0], np.moveaxis(data, 3, 0))
    np.testing.assert_array_equal(bf.read_volume(tmp_path / "rgb.zarr").data, data)
    turned = bf.Volume(ramp(), SPACING, ORIGIN, np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]))
    with pytest.raises(bf.VolumeFileError, match="rotated grid"):
        bf.write_volume(tmp_path / "turned.zarr", turned)
    assert not (tmp_path / "turned.zarr").exists()


def _mm_lattice(tmp_path, box) -> str:
    path = tmp_path / "bump_mm.json"
    path.write_text(json.dumps(bump_document(box, "mm", 1e-3)))
    return str(path)


def test_dask_warp_of_ome_zarr_in_world_space(tmp_path, capsys):
    """`birffd warp in.zarr out.zarr --pyramid 2`: on Dask, OME input (µm) through a
    lattice in mm; the output, read by ome-zarr, is g(D⁻¹(X)) with D the lattice in µm,
    and its levels have the right physical size."""
    data = ramp(origin=ZERO)
    src = write_with_ome_zarr(tmp_path / "in.zarr", data, levels=1)
    box = box_um(origin=ZERO)
    out = tmp_path / "out.zarr"
    args = ["warp", str(src), str(out), "-l", _mm_lattice(tmp_path, box), "--pyramid", "2"]
    rc = main(args + ["--scheduler", "synchronous", "--chunks", "8", "-q"])
    assert rc == 0, capsys.readouterr().err
    arrays, transforms, axes = ome_read(out)
    assert [a.get("unit") for a in axes] == ["micrometer"] * 3
    scale0 = next(v["scale"] for v in transforms[0] if v["type"] == "scale")
    shift0 = next(v["translation"] for v in transforms[0] if v["type"] == "translation")
    grid = Grid(arrays[0].shape, scale0[::-1], shift0[::-1])
    in_grid = Grid(data.shape, SPACING, ZERO)
    want, mask = world_truth(bump_um(box), grid, in_grid)
    assert mask.sum() > arrays[0].size // 2
    err = np.abs(arrays[0][mask] - want[mask]).max()
    assert err <= tolerance(in_grid, want), err
    np.testing.assert_allclose(arrays[1], block_mean(arrays[0]), rtol=1e-6)
    for k in (1, 2):
        scale = next(v["scale"] for v in transforms[k] if v["type"] == "scale")
        assert scale == pytest.approx(np.array(scale0) * 2**k)
        assert arrays[k].shape == tuple(max(1, n // 2**k) for n in arrays[0].shape)
    # the in-memory path gives the same voxels
    ref = bf.warp(bf.read_volume(src), bf.load_lattice(_mm_lattice(tmp_path, box)))
    np.testing.assert_array_equal(arrays[0], ref)
    rc = main(["info", str(out), "--level", "2", "--json"])
    info = json.loads(capsys.readouterr().out)
    assert rc == 0 and info["format"] == "ome-zarr" and info["levels"] == 3
    assert info["spacing"] == pytest.approx(np.array(SPACING) * 4)
    assert info["unit"] == "um"


def test_project_layout_still_works_and_info_reads_it(tmp_path, capsys):
    data = ramp()
    arr = zarr.create_array(
        str(tmp_path / "in.zarr"), shape=data.shape, chunks=(8, 8, 8), dtype=data.dtype
    )
    arr[:] = data
    arr.attrs.update({"spacing": list(SPACING), "origin": list(ORIGIN)})
    out = tmp_path / "out.zarr"
    rc = main(
        [
            "warp",
            str(tmp_path / "in.zarr"),
            str(out),
            "-l",
            "bump",
            "--scheduler",
            "synchronous",
            "-q",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    assert isinstance(zarr.open(str(out), mode="r"), zarr.Array)  # not turned into OME
    ref = bf.warp(bf.Volume(data, SPACING, ORIGIN), bf.load_lattice("bump"))
    np.testing.assert_array_equal(zarr.open_array(str(out), mode="r")[...], ref)
    for path in (tmp_path / "in.zarr", out):
        rc = main(["info", str(path)])
        text = capsys.readouterr().out
        assert rc == 0 and "volume (zarr)" in text, text
        assert "spacing (x, y, z): (0.25, 0.3, 1.5)" in text
    rc = main(["info", str(out), "--json"])
    assert json.loads(capsys.readouterr().out)["written_by"].startswith("birffd warp")


def test_bad_level_is_a_clean_cli_error(tmp_path, capsys):
    src = write_with_ome_zarr(tmp_path / "in.zarr", ramp(), levels=1)
    rc = main(["warp", str(src), str(tmp_path / "o.zarr"), "-l", "bump", "--level", "3"])
    err = capsys.readouterr().err
    assert rc == 2 and "level 3 asked" in err and "Traceback" not in err
    assert not (tmp_path / "o.zarr").exists()


@pytest.mark.parametrize("lead", ["t", "c"])
def test_dask_warp_of_tczyx_input(tmp_path, lead):
    """ome-zarr images with a leading time (length 1) or channel axis: the Dask path reads
    them as (z, y, x[, c]) and gives warp()'s voxels."""
    from birffd_cl.apps.distributed import warp_zarr

    base = ramp(origin=ZERO)
    data = np.stack([base, 2 * base]) if lead == "c" else base[None]
    group = zarr.open_group(str(tmp_path / "in.zarr"), mode="w", zarr_format=2)
    sx, sy, sz = SPACING
    write_image(
        data,
        group,
        axes=[lead, "z", "y", "x"],
        fmt=FormatV04(),
        scale={lead: 1.0, "z": sz, "y": sy, "x": sx},
        axes_units=UM,
        scale_factors=[],
    )
    vol = bf.read_volume(tmp_path / "in.zarr")
    assert vol.data.shape == SHAPE + ((2,) if lead == "c" else ())
    ffd = bf.load_lattice("bump")
    out = tmp_path / "out.zarr"
    warp_zarr(tmp_path / "in.zarr", out, ffd, chunks=8, scheduler="synchronous", ome=lead == "t")
    got = bf.read_volume(out)
    np.testing.assert_array_equal(got.data, bf.warp(vol, ffd))
    assert got.spacing == pytest.approx(SPACING) and got.unit == "um"
    if lead == "c":  # NGFF wants c before z: the Dask path refuses to write it
        with pytest.raises(ValueError, match="2-channel"):
            warp_zarr(tmp_path / "in.zarr", tmp_path / "o2.zarr", ffd, scheduler="synchronous")
        assert not (tmp_path / "o2.zarr").exists()


def test_multiscale_wide_transformations_apply_after_the_dataset_ones(tmp_path):
    """NGFF 0.4: `multiscales[0].coordinateTransformations` act after each dataset's."""
    bf.write_volume(tmp_path / "m.zarr", bf.Volume(ramp(), SPACING, ORIGIN, unit="um"))
    group = zarr.open_group(str(tmp_path / "m.zarr"), mode="r+")
    attrs = dict(group.attrs)
    attrs["multiscales"][0]["coordinateTransformations"] = [
        {"type": "scale", "scale": [2.0, 3.0, 4.0]},
        {"type": "translation", "translation": [1.0, -1.0, 0.5]},
    ]
    group.attrs.put(attrs)
    vol = bf.read_volume(tmp_path / "m.zarr")
    factor = np.array([4.0, 3.0, 2.0])  # x, y, z
    assert vol.spacing == pytest.approx(np.array(SPACING) * factor)
    assert vol.origin == pytest.approx(np.array(ORIGIN) * factor + [0.5, -1.0, 1.0])
