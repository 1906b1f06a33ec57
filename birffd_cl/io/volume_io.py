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
* ``.zarr`` -- read: an OME-NGFF image group (0.4/0.5, any level) or the project's own
  Zarr array; write: an OME-NGFF 0.4 image group with an optional pyramid
  (:mod:`.ome_zarr`, through ``ome-zarr``).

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

This module detects the format and dispatches; each format has its own module:
:mod:`.oiio_stack` (TIFF, EXR), :mod:`.slices` (slice sequences), :mod:`.nifti`,
:mod:`.vti` and :mod:`.npy`, with :mod:`.oiio_common`, :mod:`.common` and :mod:`.errors`
shared by them.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from .common import _atomic_file
from .errors import PathArg, VolumeFileError, _check_readable_file
from .nifti import _read_nifti, _write_nifti
from .npy import SIDECAR_SUFFIX, _read_npy, _write_npy
from .oiio_common import _oiio_extensions
from .oiio_stack import _read_oiio_stack, _write_oiio_stack
from .ome_zarr import _read_zarr, _write_zarr
from .slices import _PATTERN_RE, _read_directory, _read_pattern, _write_pattern
from .volume import Volume
from .vti import _read_vti, _write_vti

__all__ = [
    "SUPPORTED_FORMATS",
    "VolumeFileError",
    "describe_volume",
    "read_volume",
    "refuse_overwrite",
    "same_file",
    "write_volume",
]

SUPPORTED_FORMATS = (
    ".tif",
    ".tiff",
    ".exr",
    ".nii",
    ".nii.gz",
    ".vti",
    ".npy",
    ".zarr (OME-NGFF)",
    "slice pattern such as slices/%04d.png",
    "directory of 2D images (read only)",
)


# --------------------------------------------------------------------------- format dispatch

_ZARR_MARKERS = ("zarr.json", ".zgroup", ".zarray")  # a Zarr v3 or v2 store, whatever its name


def _is_pattern(path: PathArg) -> bool:
    return bool(_PATTERN_RE.search(os.path.basename(os.fspath(path))))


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
                p,
                f"slice pattern extension {ext or '(none)'!r} is not an image format "
                "OpenImageIO knows (e.g. .png, .tif, .exr)",
            )
        return "pattern"
    if os.path.basename(p.rstrip("/" + os.sep)).lower().endswith(".zarr") or (
        os.path.isdir(p) and any(os.path.exists(os.path.join(p, m)) for m in _ZARR_MARKERS)
    ):
        return "zarr"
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
            p,
            f"{ext} holds a single 2D image, not a volume; use a slice pattern such as "
            f"DIR/%04d{ext} or a directory of slices ({_supported_text()})",
        )
    raise VolumeFileError(p, f"unknown volume extension {ext or '(none)'!r}; {_supported_text()}")


# --------------------------------------------------------------------------- public API


def read_volume(path: PathArg, *, level: int = 0) -> Volume:
    """Read a volume, dispatching on the extension (or pattern / directory).

    `level`: the pyramid level of an OME-Zarr image (0, the default, is the finest).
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
    if level != 0 and kind != "zarr":
        raise VolumeFileError(p, f"level={level}: only OME-Zarr images have pyramid levels")
    if kind not in ("pattern", "directory", "zarr"):
        _check_readable_file(Path(p))
    try:
        return _read_zarr(p, level) if kind == "zarr" else readers[kind](p)
    except VolumeFileError:
        raise
    except MemoryError:
        raise
    except Exception as exc:  # library errors must not escape raw
        raise VolumeFileError(p, f"cannot read volume ({type(exc).__name__}: {exc})") from exc


def write_volume(
    path: PathArg, volume: Volume, *, overwrite: bool = True, pyramid: int = 0
) -> Path:
    """Write `volume` to `path` atomically and return the path written.

    `pyramid`: for ``.zarr`` (OME-NGFF), how many coarser levels to add (each half the
    size of the one before, with its physical voxel size in the metadata).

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
    if pyramid and kind != "zarr":
        raise VolumeFileError(p, "pyramid levels are written to OME-Zarr (.zarr) only")
    try:
        if kind == "pattern":
            return _write_pattern(p, volume, overwrite=overwrite)
        if kind == "zarr":
            return _write_zarr(Path(p), volume, overwrite=overwrite, pyramid=pyramid)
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
        "unit": volume.unit,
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
