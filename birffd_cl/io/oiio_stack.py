"""Multi-page TIFF and multi-part OpenEXR volumes through OpenImageIO, one page or part
per z slice."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .common import _channels_last, _make_volume, _native, _parse_geometry
from .errors import PathArg, VolumeFileError, _check_claimed_size
from .oiio_common import (
    _check_opened_spec,
    _check_recorded_shape,
    _geometry_from_spec,
    _oiio_ok,
    _oiio_output,
    _oiio_spec,
    _open_input,
    _read_subimage,
)
from .tiff_geometry import read_tiff_geometry, tiff_tags
from .volume import Volume


def _tiff_geometry(path: str) -> dict:
    """A TIFF's geometry: the project's JSON, else OME, ImageJ or resolution tags."""
    doc, geom = read_tiff_geometry(path)
    return _parse_geometry(doc, path) if doc is not None else geom


def _set_tiff_tags(specs, tags: dict) -> None:
    """Page 0 carries the description (JSON, ImageJ or OME-XML); every page the resolution."""
    for z, spec in enumerate(specs):
        if z == 0:
            spec.attribute("ImageDescription", tags["ImageDescription"])
        elif not tags["ImageDescription"].startswith("{"):
            spec.erase_attribute("ImageDescription")
        for key in ("XResolution", "YResolution", "ResolutionUnit", "PixelAspectRatio"):
            spec.erase_attribute(key)
        if "res" in tags:
            xres, yres, unit = tags["res"]
            spec.attribute("XResolution", float(xres))
            spec.attribute("YResolution", float(yres))
            spec.attribute("ResolutionUnit", unit)
            spec.attribute("PixelAspectRatio", float(yres / xres))


def _read_oiio_stack(path: str) -> Volume:
    inp = _open_input(path)
    is_tiff = inp.format_name() == "tiff"  # by content: OpenImageIO reads an EXR named .tif
    try:
        slabs, first = [], None
        index = 0
        total = 0
        while inp.seek_subimage(index, 0):
            total += inp.spec().image_bytes()
            _check_claimed_size(path, total, f"slices 0..{index}")
            arr, spec = _read_subimage(inp, index, path)
            if first is None:
                first = spec
            elif (spec.width, spec.height, spec.nchannels, str(spec.format)) != (
                first.width,
                first.height,
                first.nchannels,
                str(first.format),
            ):
                raise VolumeFileError(
                    path,
                    f"slice {index} is {spec.width}x{spec.height}x{spec.nchannels} "
                    f"{spec.format}, slice 0 is {first.width}x{first.height}x"
                    f"{first.nchannels} {first.format}; all slices must match",
                )
            slabs.append(arr)
            index += 1
        inp.geterror()  # clear the "could not seek" message of the final probe
    finally:
        inp.close()
    data = np.concatenate(slabs, axis=0)
    if data.shape[3] == 1:
        data = data[..., 0]
    kind = "exr" if path.lower().endswith(".exr") else "tiff"
    geom = _tiff_geometry(path) if is_tiff else _geometry_from_spec(first, path)
    _check_recorded_shape(data, geom, path)
    return _make_volume(data, geom, path, {"format": kind, "source": path})


def _write_oiio_stack(tmp: Path, volume: Volume, target: Path) -> None:
    data = _channels_last(_native(volume.data))
    nz, ny, nx, nc = data.shape
    dtype = str(data.dtype)
    out, fmt_name = _oiio_output(tmp, target, dtype, nz)
    specs = [_oiio_spec(nx, ny, nc, dtype, fmt_name, volume, z) for z in range(nz)]
    if fmt_name == "tiff":
        _set_tiff_tags(specs, tiff_tags(volume, target, dtype))
    opened, closed = False, False
    try:
        _oiio_ok(out, out.open(str(tmp), specs), target, "opening output")
        opened = True
        _check_opened_spec(out, specs[0], target, fmt_name, dtype)
        for z in range(nz):
            if z:
                ok = out.open(str(tmp), specs[z], "AppendSubimage")
                _oiio_ok(out, ok, target, f"starting slice {z}")
            _oiio_ok(out, out.write_image(np.ascontiguousarray(data[z])), target, f"slice {z}")
    finally:
        if opened:
            closed = out.close()
        del out
    if not closed:
        raise VolumeFileError(target, "closing output failed")
    _verify_oiio_file(tmp, target, nz, nx, ny, nc)


def _verify_oiio_file(tmp: Path, target: PathArg, nz: int, nx: int, ny: int, nc: int) -> None:
    """Re-open a freshly written file and check its page count and size."""
    inp = _open_input(tmp)
    try:
        count = 0
        while inp.seek_subimage(count, 0):
            spec = inp.spec()
            if (spec.width, spec.height, spec.nchannels) != (nx, ny, nc):
                raise VolumeFileError(target, f"written slice {count} has the wrong size")
            count += 1
        inp.geterror()
    finally:
        inp.close()
    if count != nz:
        raise VolumeFileError(target, f"wrote {count} slices instead of {nz}")
