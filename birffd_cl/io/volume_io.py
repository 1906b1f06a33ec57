"""Read and write :class:`~birffd_cl.io.volume.Volume` files.

Formats (chosen by extension, see :data:`SUPPORTED_FORMATS`):

* ``.tif`` / ``.tiff`` -- multi-page TIFF through OpenImageIO, one page per z slice.
* ``.exr`` -- multi-part OpenEXR through OpenImageIO, one part per z slice.
* slice sequences through OpenImageIO -- a printf pattern such as ``slices/%04d.png``
  (files sorted by index, indices must be consecutive; writes start at 0) or, for
  reading, a directory of 2D images (sorted by name, digits compared numerically).
* ``.nii`` / ``.nii.gz`` -- NIfTI through nibabel; the affine is kept exactly.
* ``.vti`` -- VTK XML image data through pyvista.
* ``.npy`` -- NumPy array plus an optional JSON sidecar ``<name>.npy.json``.

Geometry conventions for OpenImageIO files: every page/part/slice carries the string
attributes ``birffd:spacing``, ``birffd:origin``, ``birffd:direction`` and
``birffd:shape`` (JSON lists). TIFF drops custom attributes, so there the same keys are
stored as one JSON object in ``ImageDescription``; TIFF and PNG also get
``XResolution``/``YResolution`` in pixels per cm (world units taken as mm). On read,
missing geometry defaults to spacing 1, origin 0, identity direction; a file without
``birffd`` metadata but with ``ResolutionUnit`` "cm" gets x/y spacing ``10 / resolution``.

World coordinates are passed through unchanged (NIfTI: RAS+ as in the file).

Dtype conversions: NIfTI data is returned in native byte order (same kind and size);
scaled NIfTI data (``scl_slope``) is returned as float. ``.vti`` cannot hold float16, so
float16 is widened to float32 on write. Everything else is stored as-is or refused with
:class:`VolumeFileError` (e.g. int16 to EXR, float16 to TIFF).

Writes are atomic: data goes to a hidden temporary file (or directory for slice
sequences) next to the target, is fsynced, and is moved into place with
:func:`os.replace`; on error the temporary is removed and the old target is untouched. A
writer killed outright leaves its hidden temporary behind; the next successful write of the
same target removes those older than an hour (:mod:`birffd_cl.io.atomic`).

Reads check what a header claims (array shape, NIfTI dimensions, VTK extents and block
headers, TIFF page sizes) against the file size and the available memory before allocating
anything; see ``docs/reliability.md``.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import os
import re
import shutil
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..engine import memory
from .atomic import atomic_path, fsync_path, remove_stale_temps, temp_sibling
from .volume import Volume

__all__ = [
    "SUPPORTED_FORMATS",
    "VolumeFileError",
    "describe_volume",
    "read_volume",
    "refuse_overwrite",
    "same_file",
    "write_volume",
]

PathArg = str | os.PathLike

SUPPORTED_FORMATS = (
    ".tif",
    ".tiff",
    ".exr",
    ".nii",
    ".nii.gz",
    ".vti",
    ".npy",
    "slice pattern such as slices/%04d.png",
    "directory of 2D images (read only)",
)

SIDECAR_SUFFIX = ".json"  # appended to the full .npy name: vol.npy -> vol.npy.json

_PATTERN_RE = re.compile(r"%0?\d*d")
_GEOM_KEYS = ("birffd:spacing", "birffd:origin", "birffd:direction", "birffd:shape")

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

_VTK_DTYPES = ("uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
               "float32", "float64")
_NIFTI_DTYPES = _VTK_DTYPES + ("complex64", "complex128")


class VolumeFileError(ValueError):
    """A volume file is missing, unsupported, corrupt or cannot be written.

    The message always starts with the offending path; ``.path`` holds it.
    """

    def __init__(self, path: PathArg, problem: str) -> None:
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


# --------------------------------------------------------------------------- format dispatch


def _is_pattern(path: PathArg) -> bool:
    return bool(_PATTERN_RE.search(os.path.basename(os.fspath(path))))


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


def _supported_text() -> str:
    return "supported: " + ", ".join(SUPPORTED_FORMATS)


def _detect(path: PathArg, *, for_write: bool) -> str:
    """Return one of 'tiff', 'exr', 'nifti', 'vti', 'npy', 'pattern', 'directory'."""
    p = os.fspath(path)
    if _is_pattern(p):
        if len(_PATTERN_RE.findall(os.path.basename(p))) != 1:
            raise VolumeFileError(p, "a slice pattern needs exactly one %d-style field")
        ext = os.path.splitext(p)[1].lower()
        if ext not in _oiio_extensions():
            raise VolumeFileError(
                p, f"slice pattern extension {ext or '(none)'!r} is not an image format "
                "OpenImageIO knows (e.g. .png, .tif, .exr)"
            )
        return "pattern"
    if not for_write and os.path.isdir(p):
        return "directory"
    name = os.path.basename(p).lower()
    if name.endswith(".nii.gz") or name.endswith(".nii"):
        return "nifti"
    ext = os.path.splitext(name)[1]
    kind = {".tif": "tiff", ".tiff": "tiff", ".exr": "exr", ".vti": "vti", ".npy": "npy"}.get(ext)
    if kind:
        return kind
    if for_write and (os.path.isdir(p) or p.endswith(os.sep)):
        raise VolumeFileError(
            p, "is a directory; to write a slice sequence give a pattern like DIR/%04d.png"
        )
    if ext in _oiio_extensions():
        raise VolumeFileError(
            p, f"{ext} holds a single 2D image, not a volume; use a slice pattern such as "
            f"DIR/%04d{ext} or a directory of slices ({_supported_text()})"
        )
    raise VolumeFileError(p, f"unknown volume extension {ext or '(none)'!r}; {_supported_text()}")


def _check_readable_file(path: Path) -> None:
    if not path.exists():
        raise VolumeFileError(path, "file does not exist")
    if not path.is_file():
        raise VolumeFileError(path, "is not a regular file")
    if path.stat().st_size == 0:
        raise VolumeFileError(path, "file is empty (0 bytes)")


_MAX_COMPRESSION_RATIO = 1100
"""Upper bound on uncompressed / compressed size (deflate cannot exceed about 1032:1)."""


def _check_claimed_size(path: PathArg, nbytes: int, what: str, *, stored: int | None = None,
                        compressed: bool = False) -> None:
    """Refuse, before allocating, a header whose data cannot be in the file or in memory.

    `stored` is how many bytes of an uncompressed file can hold the data; `compressed`
    bounds the data by `_MAX_COMPRESSION_RATIO` times the file size.
    """
    size = os.path.getsize(path)
    fmt = memory.format_bytes
    if stored is not None and nbytes > stored:
        raise VolumeFileError(
            path, f"{what} needs {fmt(nbytes)} of voxel data but the file holds only "
            f"{fmt(max(stored, 0))}: truncated file or corrupt header"
        )
    if compressed and nbytes > _MAX_COMPRESSION_RATIO * size + (1 << 20):
        raise VolumeFileError(
            path, f"{what} claims {fmt(nbytes)} of voxel data, more than a compressed file "
            f"of {fmt(size)} can hold: corrupt header"
        )
    avail = memory.available_memory()
    if avail is not None and nbytes > avail:
        raise VolumeFileError(
            path, f"{what} needs {fmt(nbytes)}, more than the {fmt(avail)} of memory available"
        )


def _native(arr: np.ndarray) -> np.ndarray:
    if not arr.dtype.isnative:
        arr = arr.astype(arr.dtype.newbyteorder("="))
    return arr


def _channels_last(data: np.ndarray) -> np.ndarray:
    """View `(z, y, x[, c])` as `(z, y, x, c)`."""
    return data if data.ndim == 4 else data[..., None]


# --------------------------------------------------------------------------- public API


def read_volume(path: PathArg) -> Volume:
    """Read a volume, dispatching on the extension (or pattern / directory).

    Raises :class:`VolumeFileError` naming the file for any problem.
    """
    kind = _detect(path, for_write=False)
    readers = {
        "tiff": _read_oiio_stack,
        "exr": _read_oiio_stack,
        "pattern": _read_pattern,
        "directory": _read_directory,
        "nifti": _read_nifti,
        "vti": _read_vti,
        "npy": _read_npy,
    }
    p = os.fspath(path)
    if kind not in ("pattern", "directory"):
        _check_readable_file(Path(p))
    try:
        return readers[kind](p)
    except VolumeFileError:
        raise
    except MemoryError:
        raise
    except Exception as exc:  # library errors must not escape raw
        raise VolumeFileError(p, f"cannot read volume ({type(exc).__name__}: {exc})") from exc


def write_volume(path: PathArg, volume: Volume, *, overwrite: bool = True) -> Path:
    """Write `volume` to `path` atomically and return the path written.

    With ``overwrite=False`` an existing target raises :class:`VolumeFileError`.
    For a slice pattern the returned path is the directory holding the slices (indices
    from 0); an existing directory may only hold slices of the same pattern, and it is
    moved aside and deleted once the new directory is in place.
    """
    if not isinstance(volume, Volume):
        raise TypeError(f"write_volume needs a Volume, got {type(volume).__name__}")
    kind = _detect(path, for_write=True)
    p = os.fspath(path)
    if volume.data.size == 0:
        raise VolumeFileError(p, f"refusing to write an empty volume (shape {volume.data.shape})")
    try:
        if kind == "pattern":
            return _write_pattern(p, volume, overwrite=overwrite)
        target = Path(p)
        if kind == "npy":
            return _write_npy(target, volume, overwrite=overwrite)
        writers = {
            "tiff": _write_oiio_stack,
            "exr": _write_oiio_stack,
            "nifti": _write_nifti,
            "vti": _write_vti,
        }
        with _atomic_file(target, overwrite=overwrite) as tmp:
            writers[kind](tmp, volume, target)
        return target
    except VolumeFileError:
        raise
    except MemoryError:
        raise
    except Exception as exc:
        raise VolumeFileError(p, f"cannot write volume ({type(exc).__name__}: {exc})") from exc


def same_file(a: PathArg, b: PathArg) -> bool:
    """True if `a` and `b` name the same file (or directory), existing or not."""
    a, b = os.fspath(a), os.fspath(b)
    if os.path.exists(a) and os.path.exists(b):
        return os.path.samefile(a, b)
    return os.path.normcase(os.path.realpath(a)) == os.path.normcase(os.path.realpath(b))


def _write_footprint(path: PathArg) -> str:
    """The file or directory a write (or read) of `path` touches."""
    p = os.fspath(path)
    return (os.path.dirname(p) or ".") if _is_pattern(p) else p


def _inside(child: str, parent: str) -> bool:
    child_r, parent_r = os.path.realpath(child), os.path.realpath(parent)
    return os.path.commonpath([child_r, parent_r]) == parent_r


def refuse_overwrite(output: PathArg, *inputs: PathArg) -> None:
    """Raise :class:`VolumeFileError` if writing `output` would replace any of `inputs`.

    Call it before :func:`write_volume` whenever the output may alias an input.

    Slice patterns count as their directory, so writing ``out/%04d.png`` refuses any
    input inside ``out/``; an input's ``.npy.json`` sidecar counts as the input too.
    """
    out = _write_footprint(output)
    out_is_dir = _is_pattern(output)
    for inp in inputs:
        src = _write_footprint(inp)
        clash = same_file(out, src)
        if out_is_dir and not clash:
            clash = _inside(src, out)
        if not clash and (_is_pattern(inp) or os.path.isdir(src)):
            clash = _inside(out, src)
        if not clash and os.fspath(inp).lower().endswith(".npy"):
            clash = same_file(out, os.fspath(inp) + SIDECAR_SUFFIX)
        if clash:
            raise VolumeFileError(output, f"refusing to overwrite input {os.fspath(inp)}")


def describe_volume(volume: Volume) -> dict[str, Any]:
    """Summary for ``birffd info``: shape, channels, dtype, geometry, min/max (nan-aware)."""
    data = volume.data
    vmin: float | int | None = None
    vmax: float | int | None = None
    nan_count = 0
    if data.size and data.dtype.kind in "biuf":
        arr = data.astype(np.uint8) if data.dtype.kind == "b" else data
        if arr.dtype.kind == "f":
            nan_count = int(np.count_nonzero(np.isnan(arr)))
            if nan_count < arr.size:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    vmin, vmax = float(np.nanmin(arr)), float(np.nanmax(arr))
        else:
            vmin, vmax = int(arr.min()), int(arr.max())
    info: dict[str, Any] = {
        "shape": [int(s) for s in volume.shape],
        "channels": int(volume.channels),
        "dtype": str(data.dtype),
        "spacing": list(volume.spacing),
        "origin": list(volume.origin),
        "direction": np.asarray(volume.direction).tolist(),
        "affine": volume.affine.tolist(),
        "min": vmin,
        "max": vmax,
        "nan_count": nan_count,
        "nbytes": int(data.nbytes),
    }
    if "format" in volume.metadata:
        info["format"] = volume.metadata["format"]
    return info


# --------------------------------------------------------------------------- atomic writing


def _check_target(target: Path, *, overwrite: bool) -> None:
    if not target.parent.is_dir():
        raise VolumeFileError(target, f"directory {target.parent} does not exist")
    if target.is_dir():
        raise VolumeFileError(target, "is a directory")
    if target.exists() and not overwrite:
        raise VolumeFileError(target, "already exists (overwrite=False)")


@contextlib.contextmanager
def _atomic_file(target: Path, *, overwrite: bool) -> Iterator[Path]:
    """Yield a temp path next to `target`; on success fsync and move it onto `target`."""
    _check_target(target, overwrite=overwrite)
    try:
        with atomic_path(target, overwrite=overwrite) as tmp:
            yield tmp
            if not tmp.exists() or tmp.stat().st_size == 0:
                raise VolumeFileError(target, "writer produced no data")
    except FileExistsError:
        raise VolumeFileError(target, "already exists (overwrite=False)") from None


# --------------------------------------------------------------------------- geometry metadata


def _geometry_json(volume: Volume) -> dict[str, str]:
    return {
        "birffd:spacing": json.dumps(list(volume.spacing)),
        "birffd:origin": json.dumps(list(volume.origin)),
        "birffd:direction": json.dumps(np.asarray(volume.direction).tolist()),
        "birffd:shape": json.dumps([int(s) for s in volume.data.shape]),
    }


def _parse_geometry(raw: dict[str, Any], path: PathArg) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in _GEOM_KEYS:
        if key not in raw or raw[key] is None:
            continue
        value = raw[key]
        try:
            value = json.loads(value) if isinstance(value, str) else value
            arr = np.asarray(value, dtype=float)
        except (ValueError, TypeError) as exc:
            raise VolumeFileError(path, f"malformed {key} metadata {raw[key]!r}") from exc
        expected = {"birffd:direction": (3, 3), "birffd:shape": None}.get(key, (3,))
        if expected is not None and arr.shape != expected:
            raise VolumeFileError(path, f"malformed {key} metadata {raw[key]!r}")
        out[key.split(":", 1)[1]] = arr
    return out


def _geometry_from_spec(spec, path: PathArg) -> dict[str, Any]:
    raw = {k: spec.getattribute(k) for k in _GEOM_KEYS}
    raw = {k: v for k, v in raw.items() if v is not None}
    if not raw:
        desc = spec.getattribute("ImageDescription")
        if isinstance(desc, str) and desc.lstrip().startswith("{"):
            try:
                parsed = json.loads(desc)
            except ValueError:
                parsed = None
            if isinstance(parsed, dict):
                raw = {k: parsed[k] for k in _GEOM_KEYS if k in parsed}
    geom = _parse_geometry(raw, path)
    if "spacing" not in geom and spec.getattribute("ResolutionUnit") == "cm":
        xres, yres = spec.getattribute("XResolution"), spec.getattribute("YResolution")
        if xres and yres and xres > 0 and yres > 0:
            geom["spacing"] = np.array([10.0 / xres, 10.0 / yres, 1.0])
    return geom


def _make_volume(data: np.ndarray, geom: dict[str, Any], path: PathArg, meta: dict) -> Volume:
    if data.size == 0:
        raise VolumeFileError(path, f"holds no voxels (shape {data.shape})")
    try:
        return Volume(
            data=data,
            spacing=tuple(geom.get("spacing", (1.0, 1.0, 1.0))),
            origin=tuple(geom.get("origin", (0.0, 0.0, 0.0))),
            direction=geom.get("direction", np.eye(3)),
            metadata=meta,
        )
    except ValueError as exc:
        raise VolumeFileError(path, f"invalid geometry: {exc}") from exc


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


# --------------------------------------------------------------------------- OpenImageIO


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


def _read_oiio_stack(path: str) -> Volume:
    inp = _open_input(path)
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
                first.width, first.height, first.nchannels, str(first.format)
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
    geom = _geometry_from_spec(first, path)
    _check_recorded_shape(data, geom, path)
    kind = "exr" if path.lower().endswith(".exr") else "tiff"
    return _make_volume(data, geom, path, {"format": kind, "source": path})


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


def _write_oiio_stack(tmp: Path, volume: Volume, target: Path) -> None:
    data = _channels_last(_native(volume.data))
    nz, ny, nx, nc = data.shape
    dtype = str(data.dtype)
    out, fmt_name = _oiio_output(tmp, target, dtype, nz)
    specs = [_oiio_spec(nx, ny, nc, dtype, fmt_name, volume, z) for z in range(nz)]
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


# --------------------------------------------------------------------------- slice sequences


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _pattern_files(pattern: str) -> list[Path]:
    directory = Path(os.path.dirname(pattern) or ".")
    template = os.path.basename(pattern)
    if not directory.is_dir():
        raise VolumeFileError(pattern, f"directory {directory} does not exist")
    field = _PATTERN_RE.search(template)
    head, tail = template[: field.start()], template[field.end():]
    regex = re.compile(
        re.escape(head.replace("%%", "%")) + r"(\d+)" + re.escape(tail.replace("%%", "%"))
    )
    found: dict[int, Path] = {}
    for entry in directory.iterdir():
        m = regex.fullmatch(entry.name)
        if m and entry.is_file() and (template % int(m.group(1))) == entry.name:
            found[int(m.group(1))] = entry
    if not found:
        raise VolumeFileError(pattern, "no files match this slice pattern")
    indices = sorted(found)
    missing = sorted(set(range(indices[0], indices[-1] + 1)) - set(indices))
    if missing:
        raise VolumeFileError(
            pattern, f"slice index {missing[0]} is missing ({len(missing)} gap(s) in "
            f"{indices[0]}..{indices[-1]}): {template % missing[0]}"
        )
    return [found[i] for i in indices]


def _read_slices(files: list[Path], label: str, meta: dict) -> Volume:
    slabs, first, first_spec = [], None, None
    total = 0
    for f in files:
        _check_readable_file(f)
        inp = _open_input(f)
        try:
            total += inp.spec().image_bytes()
            _check_claimed_size(f, total, f"the slices up to {f.name}")
            arr, spec = _read_subimage(inp, 0, f)
            if inp.seek_subimage(1, 0):
                raise VolumeFileError(f, "slice file holds several images; expected one 2D image")
            inp.geterror()
        finally:
            inp.close()
        if spec.depth > 1:
            raise VolumeFileError(f, "slice file is a volume; expected one 2D image")
        key = (spec.width, spec.height, spec.nchannels, str(spec.format))
        if first is None:
            first, first_spec = (f, key), spec
        elif key != first[1]:
            raise VolumeFileError(
                f, f"slice is {key[0]}x{key[1]}, {key[2]} channel(s), {key[3]}, but "
                f"{first[0].name} is {first[1][0]}x{first[1][1]}, {first[1][2]} channel(s), "
                f"{first[1][3]}; all slices must match"
            )
        slabs.append(arr)
    data = np.concatenate(slabs, axis=0)
    if data.shape[3] == 1:
        data = data[..., 0]
    geom = _geometry_from_spec(first_spec, first[0])
    _check_recorded_shape(data, geom, label)
    return _make_volume(data, geom, label, meta)


def _read_pattern(pattern: str) -> Volume:
    files = _pattern_files(pattern)
    meta = {"format": "sequence", "source": pattern, "slices": len(files)}
    return _read_slices(files, pattern, meta)


def _read_directory(path: str) -> Volume:
    exts = _oiio_extensions()
    files = sorted(
        (
            e
            for e in Path(path).iterdir()
            if e.is_file() and not e.name.startswith(".") and e.suffix.lower() in exts
        ),
        key=lambda e: _natural_key(e.name),
    )
    if not files:
        raise VolumeFileError(path, "directory holds no image files")
    meta = {"format": "sequence", "source": path, "slices": len(files)}
    return _read_slices(files, path, meta)


def _write_slice(path: Path, image: np.ndarray, volume: Volume, z: int, label: str) -> None:
    ny, nx, nc = image.shape
    dtype = str(image.dtype)
    out, fmt_name = _oiio_output(path, label, dtype, 1)
    spec = _oiio_spec(nx, ny, nc, dtype, fmt_name, volume, z)
    spec.attribute("birffd:slice", z)
    opened, closed = False, False
    try:
        _oiio_ok(out, out.open(str(path), spec), label, f"opening slice file {path.name}")
        opened = True
        _check_opened_spec(out, spec, label, fmt_name, dtype)
        _oiio_ok(out, out.write_image(np.ascontiguousarray(image)), label, f"writing {path.name}")
    finally:
        if opened:
            closed = out.close()
        del out
    if not closed:
        raise VolumeFileError(label, f"closing slice file {path.name} failed")
    fsync_path(path)


def _write_pattern(pattern: str, volume: Volume, *, overwrite: bool) -> Path:
    directory = Path(os.path.dirname(pattern) or ".")
    template = os.path.basename(pattern)
    if directory.exists() and os.path.realpath(directory) == os.path.realpath(os.getcwd()):
        raise VolumeFileError(pattern, "slice patterns must name a dedicated directory")
    if not directory.parent.is_dir():
        raise VolumeFileError(pattern, f"directory {directory.parent} does not exist")
    existing = list(directory.iterdir()) if directory.is_dir() else None
    if directory.exists() and existing is None:
        raise VolumeFileError(pattern, f"{directory} exists and is not a directory")
    if existing:
        if not overwrite:
            raise VolumeFileError(pattern, f"{directory} already holds files (overwrite=False)")
        field = _PATTERN_RE.search(template)
        regex = re.compile(re.escape(template[: field.start()]) + r"\d+"
                           + re.escape(template[field.end():]))
        strangers = [e.name for e in existing if not regex.fullmatch(e.name)]
        if strangers:
            raise VolumeFileError(
                pattern, f"{directory} holds files that are not slices of this pattern "
                f"(e.g. {strangers[0]}); refusing to replace it"
            )
    data = _channels_last(_native(volume.data))
    tmp = temp_sibling(directory, directory=True)
    tmp.mkdir()
    backup = None
    try:
        for z in range(data.shape[0]):
            _write_slice(tmp / (template % z), data[z], volume, z, pattern)
        fsync_path(tmp)
        if directory.exists():
            backup = temp_sibling(directory, directory=True)
            os.rename(directory, backup)
        try:
            os.rename(tmp, directory)
        except BaseException:
            if backup is not None:
                os.rename(backup, directory)
                backup = None
            raise
        fsync_path(directory.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if backup is not None:
            shutil.rmtree(backup, ignore_errors=True)
    remove_stale_temps(directory, directory=True)
    return directory


# --------------------------------------------------------------------------- NIfTI


_FLOAT32_STEPS = 2.0**23
"""float32 resolves steps of 1 up to this magnitude (24-bit significand)."""


def _scaled_as_float32(stored: np.dtype, slope: float, inter: float) -> bool:
    """Whether scaled integer data are read as float32 (else nibabel's float64).

    True when every integer of the stored type scales to a magnitude below 2**23 slope steps:
    each float32 value is then within 2**-24 (relative) of the exact scaled value and the
    stored integers stay distinct and recoverable. Holds for 8/16-bit data with a moderate
    intercept (|scl_inter| < about 2**22 |scl_slope|), never for 32/64-bit data.
    """
    if stored.kind not in "iu" or (slope == 1.0 and inter == 0.0):
        return False
    info = np.iinfo(stored)
    top = max(abs(info.min * slope + inter), abs(info.max * slope + inter))
    return bool(top < _FLOAT32_STEPS * abs(slope))


def _nifti_text(field: np.ndarray) -> str:
    return field.tobytes().rstrip(b"\0").decode("latin-1")


def _nifti_header_info(hdr: Any, slope: float, inter: float) -> dict[str, Any]:
    """The non-spatial header fields kept in ``Volume.metadata["nifti"]`` (JSON-able)."""
    space_unit, time_unit = hdr.get_xyzt_units()
    return {
        "sform_code": int(hdr["sform_code"]),
        "qform_code": int(hdr["qform_code"]),
        "xyzt_units": [space_unit, time_unit],
        "descrip": _nifti_text(hdr["descrip"]),
        "dim": [int(n) for n in hdr.get_data_shape()],
        "pixdim_4_7": [float(v) for v in hdr["pixdim"][4:8]],
        "intent_code": int(hdr["intent_code"]),
        "intent_params": [float(hdr[f"intent_p{i}"]) for i in (1, 2, 3)],
        "intent_name": _nifti_text(hdr["intent_name"]),
        "dim_info": int(hdr["dim_info"]),
        "slice_code": int(hdr["slice_code"]),
        "slice_start": int(hdr["slice_start"]),
        "slice_end": int(hdr["slice_end"]),
        "slice_duration": float(hdr["slice_duration"]),
        "toffset": float(hdr["toffset"]),
        "stored_dtype": hdr.get_data_dtype().name,
        "scl_slope": slope,
        "scl_inter": inter,
    }


def _read_nifti(path: str) -> Volume:
    """Read NIfTI-1/2; 4D is ``(z, y, x, c)``, 5D with dim[4] == 1 likewise (c from dim[5]).

    Unscaled data keep their stored dtype (native byte order). Scaled integer data
    (``scl_slope``/``scl_inter`` other than 1/0) are read as float32 when float32 holds them
    (see :func:`_scaled_as_float32`: every value within 2**-24 relative of the exact scaled
    value, e.g. all 8/16-bit data with a moderate intercept), else as float64; other scaled
    data as nibabel returns them. ``metadata["nifti"]`` keeps the non-spatial header fields
    (:func:`_nifti_header_info`), the stored dtype and the scaling for :func:`_write_nifti`.
    """
    import nibabel as nib

    try:
        img = nib.load(path, mmap=False)
    except Exception as exc:
        raise VolumeFileError(path, f"not a readable NIfTI file: {exc}") from exc
    if not isinstance(img, nib.Nifti1Image | nib.Nifti2Image):
        raise VolumeFileError(path, f"expected NIfTI, nibabel read {type(img).__name__}")
    hdr = img.header
    shape = tuple(int(n) for n in hdr.get_data_shape())
    if any(n < 1 for n in shape):
        raise VolumeFileError(path, f"NIfTI header has shape {shape}: no voxels")
    stored = hdr.get_data_dtype()
    nbytes = math.prod(shape) * stored.itemsize
    compressed = path.lower().endswith(".gz")
    offset = max(int(getattr(img.dataobj, "offset", 0)), int(hdr.get_data_offset()))
    stored_bytes = None if compressed else os.path.getsize(path) - offset
    what = f"NIfTI header shape {shape}"
    _check_claimed_size(path, nbytes, what, compressed=compressed, stored=stored_bytes)
    slope, inter = float(img.dataobj.slope), float(img.dataobj.inter)
    try:
        if _scaled_as_float32(stored, slope, inter):
            raw = np.asanyarray(img.dataobj.get_unscaled())
            arr = (np.multiply(raw, slope, dtype=np.float64) + inter).astype(np.float32)
        else:
            arr = np.asanyarray(img.dataobj)
    except Exception as exc:  # EOFError, zlib.error, OSError on truncated data
        raise VolumeFileError(path, f"NIfTI data is truncated or corrupt: {exc}") from exc
    if arr.ndim == 5 and arr.shape[3] == 1:
        arr = arr[:, :, :, 0, :]
    if arr.ndim not in (3, 4):
        raise VolumeFileError(path, f"NIfTI image has shape {arr.shape}; need 3D or 4D")
    arr = _native(np.asarray(arr))
    axes = (2, 1, 0) if arr.ndim == 3 else (2, 1, 0, 3)
    data = np.ascontiguousarray(arr.transpose(axes))
    affine = np.asarray(img.affine, dtype=float)
    lin = affine[:3, :3]
    spacing = np.linalg.norm(lin, axis=0)
    if np.any(spacing <= 0) or not np.all(np.isfinite(affine)):
        raise VolumeFileError(path, f"NIfTI affine is degenerate:\n{affine}")
    meta = {"format": "nifti", "source": path, "nifti": _nifti_header_info(hdr, slope, inter)}
    geom = {"spacing": spacing, "origin": affine[:3, 3], "direction": lin / spacing[None, :]}
    return _make_volume(data, geom, path, meta)


def _to_stored(data: np.ndarray, dtype: np.dtype, slope: float, inter: float) -> np.ndarray:
    """Invert ``value = stored * slope + inter``: rounded, saturated to `dtype`, NaN as 0."""
    raw = np.rint((data.astype(np.float64) - inter) / slope)
    info = np.iinfo(dtype)
    return np.nan_to_num(np.clip(raw, info.min, info.max), nan=0.0).astype(dtype)


def _set_nifti_header_info(hdr: Any, info: dict[str, Any], shape: tuple[int, ...]) -> None:
    """Copy the non-spatial fields of `info` (:func:`_nifti_header_info`) into `hdr`.

    Slice timing fields are copied only if the spatial shape is the one read; cal_min and
    cal_max are never copied (the data may have changed range).
    """
    units = info.get("xyzt_units") or ["mm", "sec"]
    with contextlib.suppress(Exception):
        hdr.set_xyzt_units(*units)
    if info.get("descrip"):
        with contextlib.suppress(Exception):
            hdr["descrip"] = info["descrip"][:79]
    pix = info.get("pixdim_4_7")
    if isinstance(pix, list | tuple) and len(pix) == 4:
        hdr["pixdim"][4:8] = [float(v) for v in pix]
    if "intent_code" in info:
        hdr["intent_code"] = int(info["intent_code"])
        for i, p in enumerate(list(info.get("intent_params") or [])[:3], start=1):
            hdr[f"intent_p{i}"] = float(p)
        hdr["intent_name"] = str(info.get("intent_name", "")).encode("latin-1", "replace")[:16]
    if "toffset" in info:
        hdr["toffset"] = float(info["toffset"])
    if list(info.get("dim", []))[:3] == list(shape[:3]):
        for key in ("dim_info", "slice_code", "slice_start", "slice_end", "slice_duration"):
            if key in info:
                hdr[key] = info[key]


def _write_nifti(tmp: Path, volume: Volume, target: Path) -> None:
    """Write NIfTI with the Volume's own affine as sform and qform (codes from metadata).

    Data are stored in their dtype (float32 stays float32) with no scaling, unless
    ``metadata["nifti"]["keep_stored_type"]`` is true, the data are float and
    ``stored_dtype`` is an integer type: then the data are stored as that type with
    ``scl_slope``/``scl_inter`` from metadata (rounded, saturated, NaN as stored 0). A
    volume read from 5D NIfTI with dim[4] == 1 is written back 5D.
    """
    import nibabel as nib

    data = _native(volume.data)
    dtype = str(data.dtype)
    if dtype not in _NIFTI_DTYPES:
        raise VolumeFileError(
            target, f"NIfTI cannot store dtype {dtype}; supported: {', '.join(_NIFTI_DTYPES)}"
        )
    info = volume.metadata.get("nifti") if isinstance(volume.metadata, dict) else None
    info = info if isinstance(info, dict) else {}
    scaling = None
    stored = info.get("stored_dtype")
    if info.get("keep_stored_type") and data.dtype.kind == "f" and stored in _NIFTI_DTYPES:
        if np.dtype(stored).kind in "iu":
            scaling = float(info.get("scl_slope", 1.0)), float(info.get("scl_inter", 0.0))
            if scaling[0] == 0 or not np.isfinite(scaling).all():
                raise VolumeFileError(target, f"cannot store with NIfTI scaling {scaling}")
            data = _to_stored(data, np.dtype(stored), *scaling)
    arr = data.transpose((2, 1, 0) if data.ndim == 3 else (2, 1, 0, 3))
    dim = list(info.get("dim", []))
    if arr.ndim == 4 and len(dim) == 5 and dim[3] == 1:
        arr = arr[:, :, :, None, :]
    affine = volume.affine
    cls = nib.Nifti2Image if max(arr.shape) > 32767 else nib.Nifti1Image
    img = cls(arr, affine)
    hdr = img.header
    hdr.set_data_dtype(data.dtype)
    if scaling is not None:
        hdr.set_slope_inter(*scaling)
    scode, qcode = int(info.get("sform_code", 0)), int(info.get("qform_code", 0))
    if scode == 0 and qcode == 0:
        scode = qcode = 1  # scanner
    img.set_sform(affine, code=scode)
    img.set_qform(affine, code=qcode)
    _set_nifti_header_info(hdr, info, arr.shape)
    nib.save(img, str(tmp))


# --------------------------------------------------------------------------- VTK image data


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


_VTK_TYPE_SIZES = {"Int8": 1, "UInt8": 1, "Char": 1, "Int16": 2, "UInt16": 2, "Int32": 4,
                   "UInt32": 4, "Int64": 8, "UInt64": 8, "Float32": 4, "Float64": 8}
_VTI_TAG_RE = re.compile(rb"<(VTKFile|ImageData|Piece|PointData|CellData|DataArray|AppendedData)"
                         rb"\b([^>]*)>")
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
        while pos < len(mm) and mm[pos:pos + 1].isspace():
            pos += 1
        chars = -(-nbytes // 3) * 4
        try:
            raw = b64.b64decode(bytes(mm[pos:pos + chars]), validate=True)[:nbytes]
        except (binascii.Error, ValueError):
            raw = b""
    else:
        raw = bytes(mm[pos:pos + nbytes])
    if len(raw) != nbytes:
        return []
    return list(np.frombuffer(raw, dtype=f"{order}u{isz}").astype(object))


def _check_vti_layout(path: str) -> None:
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
                count = {"PointData": math.prod(dims),
                         "CellData": math.prod(max(d - 1, 1) for d in dims)}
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
                    raise VolumeFileError(path, f"VTK DataArray {attrs.get('Name')!r} has "
                                                f"{comps} components at offset {offset}")
                arrays.append((attrs.get("Name"), count[section] * comps * tsize,
                               attrs.get("format", "ascii"), m.end(), offset))
        compressed = bool(top.get("compressor"))
        total = sum(a[1] for a in arrays)
        _check_claimed_size(path, total, "the VTK header", stored=None if compressed else size,
                            compressed=compressed)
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
                    path, f"VTK array {name!r}: its data header gives {said}, the extent and "
                    f"type need {expected}: corrupt file"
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
            target, f"VTK image data cannot store dtype {dtype}; supported: "
            f"{', '.join(_VTK_DTYPES)}, float16 (stored as float32)"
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


# --------------------------------------------------------------------------- NumPy


def _sidecar(path: PathArg) -> Path:
    return Path(os.fspath(path) + SIDECAR_SUFFIX)


def _check_npy_header(path: str) -> None:
    """Validate a version 1/2 `.npy` header (dtype, dimensions, size) before loading."""
    fmt = np.lib.format
    with open(path, "rb") as fh:
        try:
            version = fmt.read_magic(fh)
            readers = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}
            if version not in readers:
                return  # np.load decides
            shape, _, dtype = readers[version](fh)
        except (ValueError, EOFError, OSError, SyntaxError) as exc:
            raise VolumeFileError(path, f"bad .npy header: {exc}") from None
        offset = fh.tell()
    if dtype.hasobject or dtype.kind not in "biufc":
        raise VolumeFileError(path, f"dtype {dtype} is not numeric")
    if len(shape) not in (3, 4):
        raise VolumeFileError(path, f"array has shape {shape}; need (z, y, x[, c])")
    _check_claimed_size(path, math.prod(shape) * dtype.itemsize,
                        f".npy header shape {shape} {dtype}",
                        stored=os.path.getsize(path) - offset)


def _read_npy(path: str) -> Volume:
    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic != b"\x93NUMPY":
        raise VolumeFileError(path, "not a .npy file (bad magic bytes)")
    _check_npy_header(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise VolumeFileError(path, f".npy file is truncated or corrupt: {exc}") from exc
    if arr.dtype.kind not in "biufc":
        raise VolumeFileError(path, f"dtype {arr.dtype} is not numeric")
    if arr.ndim not in (3, 4):
        raise VolumeFileError(path, f"array has shape {arr.shape}; need (z, y, x[, c])")
    geom: dict[str, Any] = {}
    side = _sidecar(path)
    if side.exists():
        try:
            raw = json.loads(side.read_text(encoding="utf-8"))
        except (ValueError, OSError) as exc:
            raise VolumeFileError(side, f"sidecar is not valid JSON: {exc}") from exc
        if not isinstance(raw, dict):
            raise VolumeFileError(side, "sidecar must hold a JSON object")
        geom = _parse_geometry({f"birffd:{k}": v for k, v in raw.items()}, side)
        shape = geom.get("shape")
        if shape is not None and tuple(int(s) for s in shape) != arr.shape:
            raise VolumeFileError(
                side, f"sidecar records shape {tuple(int(s) for s in shape)}, "
                f"{os.path.basename(path)} has {arr.shape}"
            )
    meta = {"format": "npy", "source": path}
    return _make_volume(_native(arr), geom, path, meta)


def _write_npy(target: Path, volume: Volume, *, overwrite: bool) -> Path:
    data = volume.data
    if data.dtype.kind not in "biufc":
        raise VolumeFileError(target, f"dtype {data.dtype} is not numeric")
    side = _sidecar(target)
    sidecar = {
        "spacing": list(volume.spacing),
        "origin": list(volume.origin),
        "direction": np.asarray(volume.direction).tolist(),
        "shape": [int(s) for s in data.shape],
        "dtype": str(data.dtype),
    }
    _check_target(side, overwrite=overwrite)
    with _atomic_file(target, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.ascontiguousarray(data), allow_pickle=False)
        # The long fsync first: the sidecar is then replaced just before the array, so a
        # kill can leave a new sidecar beside the old array only for one rename.
        fsync_path(tmp)
        with _atomic_file(side, overwrite=overwrite) as tmp_side:
            tmp_side.write_text(json.dumps(sidecar, indent=2) + "\n", encoding="utf-8")
    return target
