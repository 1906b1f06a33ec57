"""Helpers shared by the format modules: byte order, channel layout, geometry metadata,
:class:`~birffd_cl.io.volume.Volume` construction and atomic single-file writes."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..core.units import UnitError, canonical_unit
from .atomic import atomic_path
from .errors import PathArg, VolumeFileError
from .volume import Volume

_GEOM_KEYS = ("birffd:spacing", "birffd:origin", "birffd:direction", "birffd:shape")


def _native(arr: np.ndarray) -> np.ndarray:
    if not arr.dtype.isnative:
        arr = arr.astype(arr.dtype.newbyteorder("="))
    return arr


def _channels_last(data: np.ndarray) -> np.ndarray:
    """View `(z, y, x[, c])` as `(z, y, x, c)`."""
    return data if data.ndim == 4 else data[..., None]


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
    unit = raw.get("birffd:unit")
    if isinstance(unit, str) and (unit.startswith('"') or unit == "null"):  # JSON-encoded
        unit = json.loads(unit)
    if unit is not None:
        try:
            out["unit"] = canonical_unit(unit)
        except UnitError as exc:
            raise VolumeFileError(path, f"birffd:unit: {exc.message}") from None
    return out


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
            unit=geom.get("unit"),
        )
    except ValueError as exc:
        raise VolumeFileError(path, f"invalid geometry: {exc}") from exc
