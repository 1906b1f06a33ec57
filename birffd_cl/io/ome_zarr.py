"""Zarr volumes: OME-NGFF image groups (read 0.4 and 0.5, write 0.4 through ``ome-zarr``)
and the project's own layout (one array, geometry in its attributes, see
:mod:`.zarr_geometry`).

An NGFF image is a group whose ``multiscales`` metadata lists its levels (``datasets``),
each with a ``scale`` and an optional ``translation``; the world position of voxel index
``i`` on a spatial axis is ``scale * i + translation`` (the pixel centre), then the
multiscale-wide transformations if any. Spatial axes ``z, y, x`` carry a unit
("micrometer", ...), kept as :attr:`Volume.unit`. A channel axis ``c`` becomes the last
axis of the volume; a time axis must have length 1. NGFF 0.4 has no rotation, so a volume
whose direction is not the identity is refused on write.

Pyramid levels are 2x2x2 block means of the level below (an axis of length 1 is left
alone, an odd length drops its last voxel; integers rounded and saturated), so level `k`
has ``scale_k = spacing * f`` and ``translation_k = origin + spacing * (f - 1) / 2`` with
``f`` the axis' total factor (``2**k`` until it stops): its voxel centres are the centres
of the level-0 blocks they average.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.units import MM_PER_UNIT, UnitError, canonical_unit, unit_scale
from .errors import PathArg, VolumeFileError, _check_claimed_size
from .volume import Volume
from .zarr_geometry import read_geometry

NGFF_VERSION = "0.4"
NGFF_UNITS = {
    "um": "micrometer",
    "mm": "millimeter",
    "nm": "nanometer",
    "cm": "centimeter",
    "m": "meter",
    "pm": "picometer",
    "km": "kilometer",
    "in": "inch",
}
assert set(NGFF_UNITS) == set(MM_PER_UNIT), "every unit birffd knows has an NGFF name"
_SPATIAL = ("z", "y", "x")


@dataclass
class ZarrImage:
    """One level of a Zarr volume, opened (not read): `array` is the zarr array, its axes
    `(z, y, x[, c])` once `array_axes` are moved (see :meth:`read`)."""

    array: Any
    spacing: tuple[float, float, float]
    origin: tuple[float, float, float]
    direction: np.ndarray
    unit: str | None
    kind: str  # "ome-zarr" or "zarr"
    level: int = 0
    levels: int = 1
    array_axes: tuple[str, ...] = ("z", "y", "x")
    version: str | None = None

    @property
    def shape(self) -> tuple[int, ...]:
        """`(z, y, x[, c])`."""
        sizes = dict(zip(self.array_axes, self.array.shape, strict=True))
        return tuple(sizes[a] for a in _SPATIAL) + ((sizes["c"],) if "c" in sizes else ())

    def read(self, path: PathArg) -> np.ndarray:
        """The level's voxels as `(z, y, x[, c])`."""
        nbytes = int(np.prod(self.array.shape)) * np.dtype(self.array.dtype).itemsize
        _check_claimed_size(path, nbytes, f"level {self.level} {tuple(self.array.shape)}")
        data = np.asarray(self.array[...])
        order = [self.array_axes.index(a) for a in _SPATIAL]
        if "c" in self.array_axes:
            order.append(self.array_axes.index("c"))
        squeeze = [i for i, a in enumerate(self.array_axes) if a == "t"]
        data = np.transpose(data, squeeze + order)
        return data.reshape(data.shape[len(squeeze) :])


# --------------------------------------------------------------------------- reading


def _zarr():
    try:
        import zarr
    except ImportError as exc:  # pragma: no cover - zarr is a dependency
        raise VolumeFileError("<zarr>", "reading Zarr needs zarr: pip install zarr") from exc
    return zarr


def _multiscales(attrs: dict) -> tuple[list | None, str | None]:
    """`(multiscales, version)` of NGFF 0.4 (top level) or 0.5 (under ``"ome"``)."""
    if isinstance(attrs.get("ome"), dict) and "multiscales" in attrs["ome"]:
        ome = attrs["ome"]
        return ome["multiscales"], str(ome.get("version", "0.5"))
    if "multiscales" in attrs:
        ms = attrs["multiscales"]
        version = ms[0].get("version") if isinstance(ms, list) and ms else None
        return ms, None if version is None else str(version)
    return None, None


def zarr_kind(path: PathArg) -> str | None:
    """``"ome-zarr"`` (an NGFF image group), ``"zarr"`` (one array) or None."""
    zarr = _zarr()
    p = os.fspath(path)
    if not os.path.isdir(p):
        return None
    try:
        node = zarr.open(p, mode="r")
    except Exception:
        return None
    if isinstance(node, zarr.Group):
        return "ome-zarr" if _multiscales(dict(node.attrs))[0] is not None else None
    return "zarr"


def _axis_names(axes, ndim: int, path: PathArg) -> tuple[tuple[str, ...], list]:
    """Names (``t``, ``c``, ``z``, ``y``, ``x``) of the array axes and the axis entries."""
    if axes is None:  # NGFF 0.1/0.2: always t, c, z, y, x
        axes = ["t", "c", "z", "y", "x"][-ndim:]
    entries = [a if isinstance(a, dict) else {"name": a} for a in axes]
    if len(entries) != ndim:
        raise VolumeFileError(path, f"multiscales lists {len(entries)} axes for a {ndim}-D array")
    names, spatial = [], 0
    for e in entries:
        kind = e.get("type") or (
            "space" if e["name"] in _SPATIAL else {"c": "channel", "t": "time"}.get(e["name"])
        )
        if kind == "space":
            names.append(e["name"])
            spatial += 1
        elif kind == "channel":
            names.append("c")
        elif kind == "time":
            names.append("t")
        else:
            raise VolumeFileError(path, f"axis {e['name']!r} of type {kind!r} is not supported")
    if spatial != 3:
        raise VolumeFileError(
            path, f"has {spatial} spatial axes ({', '.join(map(str, axes))}); a volume needs 3"
        )
    space = [n for n in names if n not in ("c", "t")]
    if sorted(space) != sorted(_SPATIAL):  # other names: in file order, the last one is x
        it = iter(_SPATIAL)
        names = [n if n in ("c", "t") else next(it) for n in names]
    return tuple(names), entries


def _transform(transforms, ndim: int, path: PathArg) -> tuple[np.ndarray, np.ndarray]:
    """`(scale, translation)` of a list of NGFF coordinate transformations."""
    scale, shift = np.ones(ndim), np.zeros(ndim)
    for t in transforms or []:
        kind = t.get("type")
        if kind == "identity":
            continue
        if kind not in ("scale", "translation"):
            raise VolumeFileError(path, f"coordinate transformation {kind!r} is not supported")
        if kind in t:
            values = np.asarray(t[kind], float)
        else:
            raise VolumeFileError(
                path, f"{kind} given by path ({t.get('path')!r}) is not supported"
            )
        if values.shape != (ndim,):
            raise VolumeFileError(path, f"{kind} {values.tolist()} does not have {ndim} values")
        if kind == "scale":
            scale, shift = scale * values, shift * values
        else:
            shift = shift + values
    return scale, shift


def _spatial_unit(entries, names, path: PathArg) -> tuple[str | None, np.ndarray]:
    """The common unit of the spatial axes and each axis' factor into it (x, y, z)."""
    units = {}
    for e, n in zip(entries, names, strict=True):
        if n in _SPATIAL:
            try:
                units[n] = canonical_unit(e.get("unit"))
            except UnitError as exc:
                raise VolumeFileError(path, f"axis {e['name']!r}: {exc.message}") from None
    known = [u for u in units.values() if u is not None]
    if not known:
        return None, np.ones(3)
    if len(known) != 3:
        raise VolumeFileError(path, f"some spatial axes have a unit and some not: {units}")
    unit = units["x"]
    return unit, np.array([unit_scale(units[a], unit) for a in ("x", "y", "z")])


def _open_ome(group, path: PathArg, level: int) -> ZarrImage:
    zarr = _zarr()
    multiscales, version = _multiscales(dict(group.attrs))
    if not isinstance(multiscales, list) or not multiscales:
        raise VolumeFileError(path, "multiscales metadata is empty")
    ms = multiscales[0]
    datasets = ms.get("datasets") or []
    if not 0 <= level < len(datasets):
        raise VolumeFileError(
            path,
            f"has {len(datasets)} level(s) (0..{len(datasets) - 1}), level {level} asked",
        )
    arr = zarr.open_array(os.path.join(os.fspath(path), datasets[level]["path"]), mode="r")
    names, entries = _axis_names(ms.get("axes"), arr.ndim, path)
    scale, shift = _transform(datasets[level].get("coordinateTransformations"), arr.ndim, path)
    s2, t2 = _transform(ms.get("coordinateTransformations"), arr.ndim, path)
    scale, shift = scale * s2, shift * s2 + t2
    for n, size in zip(names, arr.shape, strict=True):
        if n == "t" and size != 1:
            raise VolumeFileError(path, f"has {size} time points; a volume needs one")
    unit, factor = _spatial_unit(entries, names, path)
    idx = [names.index(a) for a in ("x", "y", "z")]
    spacing = scale[idx] * factor
    if np.any(spacing <= 0):
        raise VolumeFileError(path, f"level {level} has a non-positive scale {scale.tolist()}")
    return ZarrImage(
        array=arr,
        spacing=tuple(float(v) for v in spacing),
        origin=tuple(float(v) for v in shift[idx] * factor),
        direction=np.eye(3),
        unit=unit,
        kind="ome-zarr",
        level=level,
        levels=len(datasets),
        array_axes=names,
        version=version or NGFF_VERSION,
    )


def open_zarr(path: PathArg, level: int = 0) -> ZarrImage:
    """Open a Zarr volume: an NGFF image group (level `level`) or a project array."""
    zarr = _zarr()
    p = os.fspath(path)
    if not os.path.isdir(p):
        raise VolumeFileError(p, "no such Zarr store (not a directory)")
    try:
        node = zarr.open(p, mode="r")
    except Exception as exc:
        raise VolumeFileError(p, f"is not a Zarr store ({type(exc).__name__}: {exc})") from None
    if isinstance(node, zarr.Group):
        if _multiscales(dict(node.attrs))[0] is None:
            raise VolumeFileError(
                p,
                "is a Zarr group without OME-NGFF 'multiscales' metadata; give the path of "
                f"its array (arrays in it: {', '.join(sorted(node.array_keys())) or 'none'})",
            )
        return _open_ome(node, p, level)
    if level != 0:
        raise VolumeFileError(p, f"is a single Zarr array (level 0 only), level {level} asked")
    if node.ndim not in (3, 4):
        raise VolumeFileError(p, f"array of shape {node.shape} is not (z, y, x[, c])")
    geom = read_geometry(node.attrs)
    return ZarrImage(
        array=node,
        spacing=geom["spacing"],
        origin=geom["origin"],
        direction=geom["direction"],
        unit=canonical_unit(dict(node.attrs).get("unit")),
        kind="zarr",
        array_axes=("z", "y", "x", "c")[: node.ndim],
    )


def _read_zarr(path: str, level: int = 0) -> Volume:
    img = open_zarr(path, level)
    data = img.read(path)
    meta = {"format": img.kind, "source": path, "level": img.level, "levels": img.levels}
    if img.version:
        meta["ngff_version"] = img.version
    return Volume(data, img.spacing, img.origin, img.direction, meta, unit=img.unit)


# --------------------------------------------------------------------------- writing


def pyramid_factors(shape, levels: int) -> list[np.ndarray]:
    """Per level, the total downsampling factor of each spatial axis `(x, y, z)` for a
    level-0 shape `(z, y, x)`."""
    size = np.array(shape[:3][::-1], dtype=np.int64)
    factor = np.ones(3, dtype=np.int64)
    out = [factor.copy()]
    for _ in range(levels - 1):
        step = np.where(size >= 2, 2, 1)
        size, factor = size // step, factor * step
        out.append(factor.copy())
    return out


def level_transform(spacing, origin, factor) -> tuple[list[float], list[float]]:
    """`(scale, translation)` `(x, y, z)` of a level `factor` times coarser than level 0."""
    s, f = np.asarray(spacing, float), np.asarray(factor, float)
    return (s * f).tolist(), (np.asarray(origin, float) + s * (f - 1) / 2).tolist()


def halve(data, step_xyz, dtype):
    """One 2x block mean of a `(z, y, x[, c])` numpy or dask array (steps per axis x, y, z),
    cast back to `dtype` (integers rounded and saturated)."""
    from ..engine.runners import to_dtype

    steps = {2 - i: int(s) for i, s in enumerate(step_xyz)}
    if hasattr(data, "dask"):
        import dask.array as da

        mean = da.coarsen(np.mean, data.astype(np.float64), steps, trim_excess=True)
        return mean.map_blocks(to_dtype, np.dtype(dtype), dtype=dtype)
    shape = data.shape
    cut = tuple(slice(0, (shape[a] // steps[a]) * steps[a]) for a in range(3))
    view = data[cut].astype(np.float64)
    new = []
    for a in range(3):
        new += [view.shape[a] // steps[a], steps[a]]
    mean = view.reshape(tuple(new) + view.shape[3:]).mean(axis=(1, 3, 5))
    return to_dtype(mean, np.dtype(dtype))


def ngff_metadata(volume_like, levels: int, paths=None) -> dict:
    """``axes`` and per-level ``coordinate_transformations`` for ``ome_zarr.writer``,
    ``(c,) z, y, x`` order. `volume_like` has shape, channels, spacing, origin, direction,
    unit."""
    if not np.allclose(volume_like.direction, np.eye(3), atol=1e-9):
        raise ValueError(
            "OME-NGFF 0.4 cannot store a rotated grid (direction is not the identity); "
            "write NIfTI or the project's Zarr layout (a .zarr array) instead"
        )
    unit = NGFF_UNITS.get(volume_like.unit) if volume_like.unit else None
    axes = [{"name": "c", "type": "channel"}] if volume_like.channels > 1 else []
    for a in _SPATIAL:
        axes.append({"name": a, "type": "space", **({"unit": unit} if unit else {})})
    transforms = []
    for f in pyramid_factors(volume_like.shape, levels):
        scale, shift = level_transform(volume_like.spacing, volume_like.origin, f)
        lead = [1.0] if volume_like.channels > 1 else []
        transforms.append(
            [
                {"type": "scale", "scale": lead + scale[::-1]},
                {"type": "translation", "translation": [0.0] * len(lead) + shift[::-1]},
            ]
        )
    return {"axes": axes, "coordinate_transformations": transforms}


def write_ngff_metadata(group, volume_like, levels: int, paths) -> None:
    """Write the group's ``multiscales`` (NGFF 0.4) for level arrays at `paths`."""
    from ome_zarr.format import FormatV04
    from ome_zarr.writer import write_multiscales_metadata

    meta = ngff_metadata(volume_like, levels)
    datasets = [
        {"path": p, "coordinateTransformations": t}
        for p, t in zip(paths, meta["coordinate_transformations"], strict=True)
    ]
    write_multiscales_metadata(group, datasets, fmt=FormatV04(), axes=meta["axes"], name="image")


def _chw(data: np.ndarray) -> np.ndarray:
    """`(z, y, x[, c])` as NGFF's `([c,] z, y, x)`."""
    return np.moveaxis(data, 3, 0) if data.ndim == 4 else data


def write_ome_zarr_into(directory: Path, volume: Volume, pyramid: int = 0) -> None:
    """Write `volume` as an NGFF 0.4 image group (levels ``"0"``..``"pyramid"``) into the
    (new, empty) `directory`."""
    from ome_zarr.format import FormatV04
    from ome_zarr.writer import write_multiscale

    zarr = _zarr()
    levels = [volume.data]
    factors = pyramid_factors(volume.shape, pyramid + 1)
    for k in range(1, pyramid + 1):
        levels.append(halve(levels[-1], factors[k] // factors[k - 1], volume.data.dtype))
    meta = ngff_metadata(volume, pyramid + 1)
    group = zarr.open_group(str(directory), mode="w", zarr_format=2)
    chunks = [tuple(min(s, 128) for s in _chw(lv).shape) for lv in levels]
    write_multiscale(  # the arrays, and metadata without translations (ome-zarr's API) ...
        [_chw(lv) for lv in levels],
        group,
        fmt=FormatV04(),
        axes=meta["axes"],
        storage_options=[{"chunks": c} for c in chunks],
        name="image",
    )
    paths = [d["path"] for d in _multiscales(dict(group.attrs))[0][0]["datasets"]]
    write_ngff_metadata(group, volume, pyramid + 1, paths)  # ... then the whole geometry


def describe_zarr(path: PathArg, level: int = 0) -> dict:
    """What ``birffd info`` reports about a Zarr store (at `level`) without reading its
    voxels."""
    img = open_zarr(path, level)
    info = {
        "format": img.kind,
        "shape": list(img.shape[:3]),
        "channels": img.shape[3] if len(img.shape) > 3 else 1,
        "dtype": str(img.array.dtype),
        "chunks": list(img.array.chunks),
        "spacing": list(img.spacing),
        "origin": list(img.origin),
        "direction": np.asarray(img.direction).tolist(),
        "unit": img.unit,
        "level": img.level,
        "levels": img.levels,
        "nbytes": int(np.prod(img.array.shape)) * np.dtype(img.array.dtype).itemsize,
    }
    if img.kind == "ome-zarr":
        info["ngff_version"] = img.version
        info["level_shapes"] = [list(open_zarr(path, k).shape[:3]) for k in range(img.levels)]
        info["level_spacings"] = [list(open_zarr(path, k).spacing) for k in range(img.levels)]
    birffd = dict(img.array.attrs).get("birffd")
    if isinstance(birffd, dict):
        info["written_by"] = "birffd warp" + (
            f" of {birffd['input']}" if birffd.get("input") else ""
        )
    return json.loads(json.dumps(info))


def _write_zarr(target: Path, volume: Volume, *, overwrite: bool, pyramid: int = 0) -> Path:
    """`write_volume` of a ``.zarr`` path: an NGFF 0.4 image group, swapped in atomically."""
    from .atomic import atomic_directory

    if not target.parent.is_dir():
        raise VolumeFileError(target, f"directory {target.parent} does not exist")
    if pyramid < 0:
        raise VolumeFileError(target, f"pyramid must be >= 0 levels, got {pyramid}")
    if target.exists():
        if not overwrite:
            raise VolumeFileError(target, "already exists (overwrite=False)")
        if not target.is_dir() or (any(target.iterdir()) and zarr_kind(target) is None):
            raise VolumeFileError(target, "exists and is not a Zarr store; refusing to replace it")
    try:
        ngff_metadata(volume, 1)
    except ValueError as exc:
        raise VolumeFileError(target, str(exc)) from None
    with atomic_directory(target) as tmp:
        write_ome_zarr_into(tmp, volume, pyramid)
    return target
