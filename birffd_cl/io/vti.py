"""VTK XML image data (``.vti``) through pyvista, with the header and block-layout checks
that keep a hostile file from making VTK allocate what it claims."""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .common import _make_volume, _native
from .errors import VolumeFileError, _check_claimed_size
from .volume import Volume

_VTK_DTYPES = (
    "uint8",
    "int8",
    "uint16",
    "int16",
    "uint32",
    "int32",
    "uint64",
    "int64",
    "float32",
    "float64",
)


@contextlib.contextmanager
def _quiet_vtk() -> Iterator[Any]:
    import pyvista as pv

    try:
        from vtkmodules.vtkCommonCore import vtkLogger
    except ImportError:  # pragma: no cover
        vtkLogger = None  # noqa: N806
    old = vtkLogger.GetCurrentVerbosityCutoff() if vtkLogger else None
    if vtkLogger:
        vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)
    root = logging.getLogger()
    root.addFilter(_drop_pyvista_observer_logs)  # errors are raised as VolumeFileError instead
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with pv.VtkErrorCatcher(raise_errors=True, send_to_logging=False) as catcher:
                yield catcher
    finally:
        root.removeFilter(_drop_pyvista_observer_logs)
        if vtkLogger:
            vtkLogger.SetStderrVerbosity(old)


def _drop_pyvista_observer_logs(record: logging.LogRecord) -> bool:
    path = record.pathname.replace("\\", "/")
    return not ("pyvista" in path and path.endswith("observers.py"))


def _check_vti_envelope(path: str) -> None:
    with open(path, "rb") as fh:
        head = fh.read(256).lstrip()
        fh.seek(0, os.SEEK_END)
        size = fh.tell()
        fh.seek(max(0, size - 256))
        tail = fh.read()
    if not (head.startswith(b"<?xml") or head.startswith(b"<VTKFile")):
        raise VolumeFileError(path, "not a VTK XML file (bad header)")
    if b"ImageData" not in head:
        raise VolumeFileError(path, "VTK XML file does not hold ImageData")
    if b"</VTKFile>" not in tail:
        raise VolumeFileError(path, "VTK XML file is truncated (no closing </VTKFile>)")


_VTK_TYPE_SIZES = {
    "Int8": 1,
    "UInt8": 1,
    "Char": 1,
    "Int16": 2,
    "UInt16": 2,
    "Int32": 4,
    "UInt32": 4,
    "Int64": 8,
    "UInt64": 8,
    "Float32": 4,
    "Float64": 8,
}
_VTI_TAG_RE = re.compile(
    rb"<(VTKFile|ImageData|Piece|PointData|CellData|DataArray|AppendedData)"
    rb"\b([^>]*)>"
)
_XML_ATTR_RE = re.compile(rb'([A-Za-z_][\w:.-]*)\s*=\s*"([^"]*)"')


def _vti_extent(text: str | None, path: str, what: str) -> list[int]:
    try:
        ext = [int(v) for v in (text or "").split()]
    except ValueError:
        ext = []
    if len(ext) != 6:
        raise VolumeFileError(path, f"VTK {what} {text!r} is not 6 integers")
    dims = [ext[2 * a + 1] - ext[2 * a] + 1 for a in range(3)]
    if min(dims) < 1:
        raise VolumeFileError(path, f"VTK {what} {text!r} is empty or negative")
    return dims


def _vti_header_ints(mm, pos: int, count: int, isz: int, order: str, base64: bool) -> list:
    """`count` header integers of `isz` bytes at `pos` (raw bytes or base64 text)."""
    import base64 as b64
    import binascii

    nbytes = count * isz
    if base64:
        while pos < len(mm) and mm[pos : pos + 1].isspace():
            pos += 1
        chars = -(-nbytes // 3) * 4
        try:
            raw = b64.b64decode(bytes(mm[pos : pos + chars]), validate=True)[:nbytes]
        except (binascii.Error, ValueError):
            raw = b""
    else:
        raw = bytes(mm[pos : pos + nbytes])
    if len(raw) != nbytes:
        return []
    return list(np.frombuffer(raw, dtype=f"{order}u{isz}").astype(object))


def _check_vti_layout(path: str) -> None:  # noqa: C901
    """Check the sizes a VTK XML image file declares before VTK reads it.

    VTK allocates what the extents and the compressed-block headers say; a corrupt or
    hostile header can make it throw `std::bad_alloc`, which aborts the whole process.
    """
    import mmap

    size = os.path.getsize(path)
    with open(path, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        app = mm.find(b"<AppendedData")
        top: dict[str, str] = {}
        count = {"PointData": None, "CellData": None}
        section = None
        arrays = []
        for m in _VTI_TAG_RE.finditer(mm, 0, size if app < 0 else app):
            tag = m.group(1).decode()
            attrs = {k.decode(): v.decode("latin-1") for k, v in _XML_ATTR_RE.findall(m.group(2))}
            if tag == "VTKFile":
                top = attrs
            elif tag == "ImageData":
                _vti_extent(attrs.get("WholeExtent"), path, "WholeExtent")
            elif tag == "Piece":
                dims = _vti_extent(attrs.get("Extent"), path, "piece Extent")
                count = {
                    "PointData": math.prod(dims),
                    "CellData": math.prod(max(d - 1, 1) for d in dims),
                }
            elif tag in count:
                section = tag
            elif tag == "DataArray" and section is not None and count[section] is not None:
                tsize = _VTK_TYPE_SIZES.get(attrs.get("type", ""))
                try:
                    comps = int(attrs.get("NumberOfComponents", "1"))
                    offset = int(attrs.get("offset", "0"))
                except ValueError:
                    raise VolumeFileError(path, "VTK DataArray has a malformed attribute") from None
                if tsize is None:
                    continue
                if comps < 1 or offset < 0:
                    raise VolumeFileError(
                        path,
                        f"VTK DataArray {attrs.get('Name')!r} has "
                        f"{comps} components at offset {offset}",
                    )
                arrays.append(
                    (
                        attrs.get("Name"),
                        count[section] * comps * tsize,
                        attrs.get("format", "ascii"),
                        m.end(),
                        offset,
                    )
                )
        compressed = bool(top.get("compressor"))
        total = sum(a[1] for a in arrays)
        _check_claimed_size(
            path,
            total,
            "the VTK header",
            stored=None if compressed else size,
            compressed=compressed,
        )
        isz = 8 if top.get("header_type") == "UInt64" else 4
        order = ">" if top.get("byte_order") == "BigEndian" else "<"
        data_start, app_base64 = None, False
        if app >= 0:
            m = _VTI_TAG_RE.match(mm, app)
            under = mm.find(b"_", m.end() if m else app)
            if m is None or under < 0:
                raise VolumeFileError(path, "VTK AppendedData section is malformed")
            data_start = under + 1
            app_base64 = b'encoding="base64"' in m.group(2)
        for name, expected, fmt, content, offset in arrays:
            if fmt == "binary":
                pos, base64 = content, True
            elif fmt == "appended" and data_start is not None:
                pos, base64 = data_start + offset, app_base64
            else:
                continue  # ascii: VTK parses the text it finds
            if compressed:
                head = _vti_header_ints(mm, pos, 3, isz, order, base64)
                ok = len(head) == 3 and head[0] >= 1 and head[1] >= 1 and head[2] <= head[1]
                got = (head[0] - 1) * head[1] + (head[2] or head[1]) if ok else None
                ok = ok and (3 + head[0]) * isz <= size
            else:
                head = _vti_header_ints(mm, pos, 1, isz, order, base64)
                got = head[0] if head else None
                ok = got is not None
            if not ok or got != expected:
                said = "an inconsistent block layout" if got is None else f"{got} bytes"
                raise VolumeFileError(
                    path,
                    f"VTK array {name!r}: its data header gives {said}, the extent and "
                    f"type need {expected}: corrupt file",
                )


def _read_vti(path: str) -> Volume:
    import pyvista as pv

    _check_vti_envelope(path)
    _check_vti_layout(path)
    try:
        with _quiet_vtk():
            ds = pv.read(path)
    except Exception as exc:
        raise VolumeFileError(path, f"VTK could not read the file: {exc}") from exc
    if not isinstance(ds, pv.ImageData):
        raise VolumeFileError(path, f"expected VTK image data, got {type(ds).__name__}")
    names = list(ds.point_data.keys())
    if not names:
        raise VolumeFileError(path, "VTK image has no point data arrays")
    name = ds.point_data.active_scalars_name or names[0]
    arr = np.asarray(ds.point_data[name])
    nx, ny, nz = (int(d) for d in ds.dimensions)
    if arr.shape[0] != nx * ny * nz or nx * ny * nz == 0:
        raise VolumeFileError(
            path, f"array {name!r} has {arr.shape[0]} values for {nx}x{ny}x{nz} points"
        )
    shape = (nz, ny, nx) if arr.ndim == 1 else (nz, ny, nx, arr.shape[1])
    data = np.ascontiguousarray(_native(arr).reshape(shape))
    spacing = np.asarray(ds.spacing, dtype=float)
    direction = np.asarray(getattr(ds, "direction_matrix", np.eye(3)), dtype=float).copy()
    origin = np.asarray(ds.origin, dtype=float)
    ext_min = np.asarray(ds.extent, dtype=float)[0::2]
    origin = origin + direction @ (ext_min * spacing)
    flip = spacing < 0
    direction[:, flip] *= -1
    spacing = np.abs(spacing)
    meta = {"format": "vti", "source": path, "array_name": name}
    geom = {"spacing": spacing, "origin": origin, "direction": direction}
    return _make_volume(data, geom, path, meta)


def _write_vti(tmp: Path, volume: Volume, target: Path) -> None:
    import pyvista as pv

    data = _native(volume.data)
    if data.dtype == np.float16:
        data = data.astype(np.float32)  # VTK has no half type; widening is lossless
    dtype = str(data.dtype)
    if dtype not in _VTK_DTYPES:
        raise VolumeFileError(
            target,
            f"VTK image data cannot store dtype {dtype}; supported: "
            f"{', '.join(_VTK_DTYPES)}, float16 (stored as float32)",
        )
    nz, ny, nx = data.shape[:3]
    img = pv.ImageData(dimensions=(nx, ny, nz), spacing=volume.spacing, origin=volume.origin)
    if hasattr(img, "direction_matrix"):
        img.direction_matrix = np.asarray(volume.direction, dtype=float)
    elif not volume.is_axis_aligned:  # pragma: no cover - old pyvista
        raise VolumeFileError(target, "this pyvista cannot store a direction matrix")
    name = volume.metadata.get("array_name") if isinstance(volume.metadata, dict) else None
    name = name if isinstance(name, str) and name else "values"
    flat = data.reshape(nz * ny * nx, -1) if data.ndim == 4 else data.reshape(-1)
    img.point_data[name] = np.ascontiguousarray(flat)
    img.point_data.active_scalars_name = name
    with _quiet_vtk():
        img.save(str(tmp), binary=True)
