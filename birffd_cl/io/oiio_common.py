"""OpenImageIO plumbing shared by image stacks (:mod:`.oiio_stack`) and slice sequences
(:mod:`.slices`): type tables, geometry attributes, opening, reading and checked writing."""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from .common import _GEOM_KEYS, _parse_geometry
from .errors import PathArg, VolumeFileError
from .volume import Volume

# numpy dtype name -> OpenImageIO type name
_OIIO_TYPES = {
    "uint8": "uint8",
    "int8": "int8",
    "uint16": "uint16",
    "int16": "int16",
    "uint32": "uint32",
    "int32": "int32",
    "float16": "half",
    "float32": "float",
    "float64": "double",
}
_OIIO_TO_NUMPY = {v: k for k, v in _OIIO_TYPES.items()}

# dtypes each OpenImageIO writer stores unchanged (by ImageOutput.format_name()).
# Formats not listed are checked against the spec the writer reports after open().
_OIIO_WRITE_DTYPES = {
    "tiff": ("uint8", "int8", "uint16", "int16", "float32", "float64"),
    "openexr": ("float16", "float32"),
    "png": ("uint8", "uint16"),
    "pnm": ("uint8", "uint16"),
    "sgi": ("uint8", "uint16"),
    "jpeg": ("uint8",),
    "bmp": ("uint8",),
    "targa": ("uint8",),
}


def _oiio():
    import OpenImageIO as oiio

    return oiio


@functools.cache
def _oiio_extensions() -> frozenset[str]:
    oiio = _oiio()
    exts: set[str] = set()
    for entry in oiio.get_string_attribute("extension_list").split(";"):
        _, _, names = entry.partition(":")
        exts.update("." + e.lower() for e in names.split(",") if e)
    exts.discard(".null")
    exts.discard(".nul")
    exts.discard(".term")
    return frozenset(exts)


# --------------------------------------------------------------------------- geometry metadata


def _geometry_json(volume: Volume) -> dict[str, str]:
    return {
        "birffd:spacing": json.dumps(list(volume.spacing)),
        "birffd:origin": json.dumps(list(volume.origin)),
        "birffd:direction": json.dumps(np.asarray(volume.direction).tolist()),
        "birffd:shape": json.dumps([int(s) for s in volume.data.shape]),
        "birffd:unit": json.dumps(volume.unit),
    }


def _geometry_from_spec(spec, path: PathArg) -> dict[str, Any]:
    raw = {k: spec.getattribute(k) for k in _GEOM_KEYS + ("birffd:unit",)}
    raw = {k: v for k, v in raw.items() if v is not None}
    if not raw:
        desc = spec.getattribute("ImageDescription")
        if isinstance(desc, str) and desc.lstrip().startswith("{"):
            try:
                parsed = json.loads(desc)
            except ValueError:
                parsed = None
            if isinstance(parsed, dict):
                raw = {k: parsed[k] for k in _GEOM_KEYS + ("birffd:unit",) if k in parsed}
    geom = _parse_geometry(raw, path)
    if "spacing" not in geom and spec.getattribute("ResolutionUnit") == "cm":
        xres, yres = spec.getattribute("XResolution"), spec.getattribute("YResolution")
        if xres and yres and xres > 0 and yres > 0:
            geom["spacing"] = np.array([10.0 / xres, 10.0 / yres, 1.0])
    return geom


def _check_recorded_shape(data: np.ndarray, geom: dict[str, Any], path: PathArg) -> None:
    shape = geom.get("shape")
    if shape is None:
        return
    recorded = tuple(int(s) for s in shape)
    if recorded[:3] != data.shape[:3]:
        raise VolumeFileError(
            path,
            f"has {data.shape[0]} slices of {data.shape[2]}x{data.shape[1]} but its metadata "
            f"records shape {recorded} (z, y, x); file truncated or slices missing?",
        )


# --------------------------------------------------------------------------- reading and writing


def _oiio_fail(obj, target: PathArg, what: str) -> None:
    msg = obj.geterror() if obj is not None else _oiio().geterror()
    raise VolumeFileError(target, f"{what} failed: {msg or 'unknown OpenImageIO error'}")


def _oiio_ok(obj, ok: bool, target: PathArg, what: str) -> None:
    """Check an OIIO call result and its pending error message."""
    if not ok:
        _oiio_fail(obj, target, what)
    msg = obj.geterror()
    # libtiff reports a spurious Exif-directory failure when OIIO appends TIFF pages;
    # the pages themselves are written correctly (verified by re-reading after close).
    if msg and "Exif" not in msg:
        raise VolumeFileError(target, f"{what} failed: {msg}")


def _open_input(path: PathArg):
    oiio = _oiio()
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # raw channel values, no premultiplication
    inp = oiio.ImageInput.open(os.fspath(path), config)
    if inp is None:
        msg = oiio.geterror()
        raise VolumeFileError(path, f"cannot open as an image (corrupt or wrong format?): {msg}")
    return inp


def _read_subimage(inp, index: int, path: PathArg) -> tuple[np.ndarray, Any]:
    spec = inp.spec()
    fmt = str(spec.format)
    if fmt not in _OIIO_TO_NUMPY:
        raise VolumeFileError(path, f"unsupported pixel type {fmt} in slice {index}")
    arr = inp.read_image(index, 0, 0, spec.nchannels, "unknown")
    if arr is None:
        raise VolumeFileError(
            path, f"slice {index} is unreadable (truncated or corrupt?): {inp.geterror()}"
        )
    arr = np.asarray(arr).reshape(max(spec.depth, 1), spec.height, spec.width, spec.nchannels)
    return arr, spec


def _oiio_spec(nx: int, ny: int, nc: int, dtype: str, fmt_name: str, volume: Volume, z: int):
    oiio = _oiio()
    spec = oiio.ImageSpec(nx, ny, nc, _OIIO_TYPES[dtype])
    spec.attribute("oiio:UnassociatedAlpha", 1)  # store a 4th channel as-is, not un-premultiplied
    geom = _geometry_json(volume)
    if fmt_name == "tiff":
        spec.attribute("ImageDescription", json.dumps({k: json.loads(v) for k, v in geom.items()}))
    else:
        for key, value in geom.items():
            spec.attribute(key, value)
    if fmt_name == "openexr":
        if nc == 1:
            spec.channelnames = ("Y",)
        elif nc not in (3, 4):  # zero-padded names keep EXR's alphabetical order = index order
            spec.channelnames = tuple(f"c{i:03d}" for i in range(nc))
        spec.attribute("oiio:subimagename", f"z{z:05d}")
    elif fmt_name in ("tiff", "png") and max(volume.spacing[:2]) <= 10.0:
        spec.attribute("XResolution", float(10.0 / volume.spacing[0]))
        spec.attribute("YResolution", float(10.0 / volume.spacing[1]))
        spec.attribute("ResolutionUnit", "cm")
        # OIIO derives the stored YResolution as XResolution * PixelAspectRatio
        spec.attribute("PixelAspectRatio", float(volume.spacing[0] / volume.spacing[1]))
    return spec


def _oiio_output(tmp: Path, target: PathArg, dtype: str, nslices: int):
    oiio = _oiio()
    out = oiio.ImageOutput.create(str(tmp))
    if out is None:
        raise VolumeFileError(target, f"OpenImageIO has no writer: {oiio.geterror()}")
    fmt_name = out.format_name()
    allowed = _OIIO_WRITE_DTYPES.get(fmt_name)
    if dtype not in _OIIO_TYPES or (allowed is not None and dtype not in allowed):
        ok = ", ".join(allowed) if allowed else ", ".join(_OIIO_TYPES)
        raise VolumeFileError(
            target, f"{fmt_name} cannot store dtype {dtype}; supported: {ok} (convert first)"
        )
    if nslices > 1 and not out.supports("multiimage"):
        raise VolumeFileError(target, f"{fmt_name} cannot hold several slices in one file")
    return out, fmt_name


def _check_opened_spec(out, spec, target: PathArg, fmt_name: str, dtype: str) -> None:
    got = out.spec()
    if str(got.format) != str(spec.format) or got.nchannels != spec.nchannels:
        raise VolumeFileError(
            target,
            f"{fmt_name} cannot store {spec.nchannels}-channel {dtype} images "
            f"(writer would store {got.nchannels}-channel {_OIIO_TO_NUMPY.get(str(got.format))})",
        )
