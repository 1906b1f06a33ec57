"""NIfTI-1/2 volumes through nibabel: the affine exactly, the non-spatial header fields
kept in ``Volume.metadata["nifti"]`` and written back."""

from __future__ import annotations

import contextlib
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..core.units import unit_scale
from .common import _make_volume, _native
from .errors import VolumeFileError, _check_claimed_size
from .volume import Volume
from .vti import _VTK_DTYPES

_NIFTI_DTYPES = _VTK_DTYPES + ("complex64", "complex128")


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
    geom["unit"] = meta["nifti"]["xyzt_units"][0]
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


_NIFTI_UNITS = {"m": "meter", "mm": "mm", "um": "micron"}
_NIFTI_NEAREST = {"km": "m", "cm": "mm", "in": "mm", "nm": "um", "pm": "um"}


def _nifti_affine_and_unit(volume: Volume) -> tuple[np.ndarray, str | None]:
    """The affine and NIfTI unit name for `volume.unit` (None: unknown, header unchanged);
    units NIfTI has no code for are converted to the nearest one (nm -> micron, cm -> mm)."""
    unit = volume.unit
    if unit is None:
        return volume.affine, None
    affine = volume.affine
    if unit in _NIFTI_NEAREST:
        target = _NIFTI_NEAREST[unit]
        affine = affine.copy()
        affine[:3, :] *= unit_scale(unit, target)
        unit = target
    return affine, _NIFTI_UNITS[unit]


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
    affine, unit = _nifti_affine_and_unit(volume)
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
    if unit is not None:  # the volume's own unit wins over the one it was read with
        hdr.set_xyzt_units(unit, (info.get("xyzt_units") or [None, "sec"])[1] or "sec")
    nib.save(img, str(tmp))
