"""Zarr stores as `warp_zarr` (the Dask path) opens and writes them: its input (an OME-NGFF
image at a chosen level, or the project's own array) and its output (the project's array,
or an NGFF 0.4 group whose level ``s0`` the blocks are written into, then its pyramid and
``multiscales`` metadata once they are done)."""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from .ome_zarr import (
    _SPATIAL,
    ZarrImage,
    halve,
    ngff_metadata,
    open_zarr,
    pyramid_factors,
    write_ngff_metadata,
    zarr_kind,
)

LEVEL_PATH = "s{}"  # level paths, as ome-zarr's writer names them


@dataclass
class AxesView:
    """A zarr array whose axes (``t``, ``c``, ``z``, ``y``, ``x`` in any NGFF order) read as
    `(z, y, x[, c])`: ``view[z, y, x]`` slices the array and moves the axes (picklable, for
    Dask workers)."""

    array: object
    axes: tuple[str, ...]

    @property
    def shape(self) -> tuple[int, ...]:
        sizes = dict(zip(self.axes, self.array.shape, strict=True))
        return tuple(sizes[a] for a in _SPATIAL) + ((sizes["c"],) if "c" in sizes else ())

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def dtype(self):
        return self.array.dtype

    @property
    def attrs(self):
        return self.array.attrs

    @property
    def store(self):
        return self.array.store

    @property
    def path(self) -> str:
        return getattr(self.array, "path", "")

    @property
    def chunks(self) -> tuple[int, ...]:
        sizes = dict(zip(self.axes, self.array.chunks, strict=True))
        return tuple(sizes[a] for a in _SPATIAL) + ((sizes["c"],) if "c" in sizes else ())

    def __getitem__(self, key) -> np.ndarray:
        key = key if isinstance(key, tuple) else (key,)
        spatial = dict(zip(_SPATIAL, tuple(key) + (slice(None),) * (3 - len(key)), strict=False))
        index = tuple(0 if a == "t" else spatial.get(a, slice(None)) for a in self.axes)
        kept = [a for a in self.axes if a != "t"]
        data = np.asarray(self.array[index])
        order = [kept.index(a) for a in _SPATIAL] + ([kept.index("c")] if "c" in kept else [])
        return np.transpose(data, order)


def open_input(path, level: int = 0) -> tuple[object, dict, str | None]:
    """`(array (z, y, x[, c]), geometry {spacing, origin, direction}, unit)` of a Zarr
    input: the array itself where its axes are already in that order."""
    img: ZarrImage = open_zarr(path, level)
    arr = img.array
    if tuple(img.array_axes) != ("z", "y", "x", "c")[: arr.ndim]:
        arr = AxesView(arr, tuple(img.array_axes))
    geom = {"spacing": img.spacing, "origin": img.origin, "direction": img.direction}
    return arr, geom, img.unit


def wants_ome(input_path, output_path, pyramid: int, ome: bool | None) -> bool:
    """Whether `warp_zarr` writes OME-NGFF: asked, or a pyramid, or a ``.ome.zarr`` name,
    or an OME-Zarr input (the project's array otherwise)."""
    if ome is not None:
        return bool(ome)
    name = os.fspath(output_path).rstrip("/" + os.sep).lower()
    return pyramid > 0 or name.endswith(".ome.zarr") or zarr_kind(input_path) == "ome-zarr"


def output_array(root, ome: bool) -> str:
    """Where the blocks go: the store itself, or its level-0 array."""
    return os.path.join(os.fspath(root), LEVEL_PATH.format(0)) if ome else os.fspath(root)


def _grid_like(grid, shape, unit) -> SimpleNamespace:
    channels = shape[3] if len(shape) > 3 else 1
    return SimpleNamespace(
        shape=tuple(grid.shape),
        channels=channels,
        spacing=tuple(grid.spacing),
        origin=tuple(grid.origin),
        direction=np.asarray(grid.direction),
        unit=unit,
    )


def create_output(
    root, *, ome: bool, grid, unit, shape, chunks, dtype, fill_value, attributes, compressors="auto"
):
    """Create `warp_zarr`'s empty output (level 0 of an NGFF group, with its metadata, or
    the project's array with ``unit`` beside its geometry); `compressors` as zarr's."""
    import zarr

    attributes = {**attributes, "unit": unit}
    if not ome:
        return zarr.create_array(
            store=os.fspath(root),
            shape=shape,
            chunks=chunks,
            dtype=dtype,
            fill_value=fill_value,
            attributes=attributes,
            compressors=compressors,
        )
    like = _grid_like(grid, shape, unit)
    if like.channels > 1:
        raise ValueError(
            f"{root}: OME-Zarr output of {like.channels}-channel volumes is not supported on "
            "the Dask path; write the project's layout (a .zarr name without .ome, "
            "ome=False) or use write_volume"
        )
    ngff_metadata(like, 1)  # refuses a rotated grid before anything is written
    group = zarr.open_group(os.fspath(root), mode="w", zarr_format=2)
    arr = group.create_array(
        LEVEL_PATH.format(0),
        shape=shape,
        chunks=chunks,
        dtype=dtype,
        fill_value=fill_value,
        attributes=attributes,
        chunk_key_encoding={"name": "v2", "separator": "/"},
        compressors=compressors,
    )
    write_ngff_metadata(group, like, 1, [LEVEL_PATH.format(0)])
    return arr


def finish_output(root, *, ome: bool, grid, unit, pyramid: int) -> None:
    """After the blocks: an NGFF output's pyramid levels 1..`pyramid` (block means of the
    level below) and its ``multiscales`` metadata for all of them."""
    if not ome:
        return
    import dask
    import dask.array as da
    import zarr

    group = zarr.open_group(os.fspath(root), mode="r+")
    level0 = group[LEVEL_PATH.format(0)]
    like = _grid_like(grid, level0.shape, unit)
    factors = pyramid_factors(level0.shape, pyramid + 1)
    paths = [LEVEL_PATH.format(0)]
    for k in range(1, pyramid + 1):
        prev = da.from_zarr(group[paths[-1]])
        level = halve(prev, factors[k] // factors[k - 1], level0.dtype)
        paths.append(LEVEL_PATH.format(k))
        if paths[-1] in group:
            shutil.rmtree(Path(root) / paths[-1])
        target = group.create_array(
            paths[-1],
            shape=level.shape,
            chunks=tuple(min(c, s) for c, s in zip(level0.chunks, level.shape, strict=True)),
            dtype=level0.dtype,
            chunk_key_encoding={"name": "v2", "separator": "/"},
        )
        with dask.config.set(scheduler="threads"):
            da.store(level.rechunk(target.chunks), target, lock=False)
    write_ngff_metadata(group, like, pyramid + 1, paths)
