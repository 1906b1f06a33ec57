"""NumPy ``.npy`` volumes with an optional JSON geometry sidecar ``<name>.npy.json``."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from .atomic import fsync_path
from .common import _atomic_file, _check_target, _make_volume, _native, _parse_geometry
from .errors import PathArg, VolumeFileError, _check_claimed_size
from .volume import Volume

SIDECAR_SUFFIX = ".json"  # appended to the full .npy name: vol.npy -> vol.npy.json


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
    _check_claimed_size(
        path,
        math.prod(shape) * dtype.itemsize,
        f".npy header shape {shape} {dtype}",
        stored=os.path.getsize(path) - offset,
    )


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
                side,
                f"sidecar records shape {tuple(int(s) for s in shape)}, "
                f"{os.path.basename(path)} has {arr.shape}",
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
        "unit": volume.unit,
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
