"""Zarr input and output of `warp_zarr`: opening the input, creating or checking the
output, writing one block and its done-marker.

A block task gets everything it writes to as an `OutputTarget` (path, shape, chunks,
dtype and the run's token) and opens the output array itself, every time: a worker that
outlives a run keeps nothing keyed by the path, so a rerun with `--force` (a new array,
maybe of another shape) or two warps at once never write through an array opened for
another run. A task whose output was replaced meanwhile (another token) refuses to
write rather than corrupt the new one.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import HintedError
from ..engine.runners import to_dtype
from ..io.zarr_geometry import geometry_attrs
from .dask_blocks import _block_from_zarr
from .dask_plan import BlockPlan, Settings

DONE_DIR = ".birffd-done"
"""Folder, inside the output Zarr array, of one marker file per finished block."""
ATTRS_KEY = "birffd"
RUN_KEY = "run"
"""Key, in the output's `birffd` attributes, of the token of the run that created it."""


class ZarrOutputExistsError(HintedError, FileExistsError):
    """`warp_zarr`'s output exists and neither `overwrite` nor `resume` was given."""

    hint = "pass overwrite=True to replace it or resume=True to finish an interrupted run"
    cli_hint = "pass --force to replace it or --resume to finish an interrupted run"


class OutputReplacedError(RuntimeError):
    """A block task found its output array replaced by another run (or changed)."""


def open_input_array(path, level: int = 0) -> tuple[object, dict]:
    """The input at `path` (read-only; the project's Zarr array or level `level` of an
    OME-NGFF image, `io.zarr_store.open_input`) and its geometry: `spacing`, `origin`,
    `direction` and `unit` (None: not stated)."""
    from ..io import zarr_store

    arr, geom, unit = zarr_store.open_input(path, level)
    return arr, {**geom, "unit": unit}


@dataclass(frozen=True)
class OutputTarget:
    """What one block task writes into: the output array's path, shape, chunk shape and
    dtype, and the token of the run that created it (`RUN_KEY` in its attributes)."""

    path: str
    shape: tuple[int, ...]
    chunks: tuple[int, ...]
    dtype: str
    run: str | None

    def open(self):
        """The output array, opened now; refused if it is not the one of this run."""
        import zarr

        try:
            arr = zarr.open_array(self.path, mode="r+")
        except FileNotFoundError as exc:
            raise OutputReplacedError(f"{self.path}: the output is gone") from exc
        run = dict(arr.attrs).get(ATTRS_KEY, {}).get(RUN_KEY)
        found = (tuple(arr.shape), tuple(arr.chunks), arr.dtype.str, run)
        want = (self.shape, self.chunks, self.dtype, self.run)
        if found != want:
            raise OutputReplacedError(
                f"{self.path}: the output was replaced while this run wrote it "
                f"(shape, chunks, dtype, run {found} instead of {want})"
            )
        return arr


def _done_dir(output_path) -> Path:
    return Path(output_path) / DONE_DIR


def _marker(index) -> str:
    return ".".join(str(int(i)) for i in index)


def done_blocks(output_path) -> set[tuple[int, int, int]]:
    """Indices of the blocks recorded as written in a `warp_zarr` output."""
    d = _done_dir(output_path)
    if not d.is_dir():
        return set()
    return {
        tuple(int(v) for v in p.name.split("."))
        for p in d.iterdir()
        if p.name.count(".") == 2 and not p.name.startswith(".")
    }


def _warp_store(settings: Settings, plan: BlockPlan, source, target: OutputTarget) -> dict:
    """Warp one block, write it into the output array, then record it as done."""
    t0 = time.perf_counter()
    timing = {"read": 0.0, "warp": 0.0}
    block = _block_from_zarr(settings, plan, source, timing)
    t1 = time.perf_counter()
    target.open()[plan.slices] = block
    d = _done_dir(target.path)
    tmp = d / f".{_marker(plan.index)}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    tmp.write_text(json.dumps({"start": plan.start, "shape": plan.shape, "run": target.run}))
    os.replace(tmp, d / _marker(plan.index))
    return {
        "index": plan.index,
        "seconds": time.perf_counter() - t0,
        "pid": os.getpid(),
        "voxels": int(np.prod(plan.shape)),
        "write": time.perf_counter() - t1,
        **timing,
    }


def _run_config(settings: Settings, input_path, chunks) -> dict:
    from ..core.lattice import lattice_document

    return {
        "version": 1,
        "lattice": lattice_document(settings.ffd),
        "order": settings.order,
        "mode": settings.mode,
        "cval": settings.cval,
        "input": str(input_path),
        "input_shape": list(settings.in_grid.shape),
        "chunks": list(chunks),
        "output_dtype": np.dtype(settings.out_dtype).name,
    }


def prepare_output(
    settings: Settings,
    input_path,
    output_path,
    chunk_shape: tuple[int, ...],
    *,
    resume: bool,
    overwrite: bool,
    compressors="auto",
    ome: bool = False,
    unit: str | None = None,
) -> tuple[OutputTarget, set]:
    """Create the output (or check an existing one for `resume`): the project's array, or
    level 0 of an OME-NGFF group when `ome` (`io.zarr_store.create_output`); returns the
    target the block tasks write into and the blocks already done."""
    import zarr

    from ..io import zarr_store

    config = _run_config(settings, input_path, chunk_shape)
    out_shape = settings.out_grid.shape + ((settings.channels,) if settings.channels > 1 else ())
    out_dtype = np.dtype(settings.out_dtype)
    chunks = tuple(chunk_shape) + tuple(out_shape[3:])
    root, output_path = str(output_path), zarr_store.output_array(output_path, ome)
    exists = Path(root).exists()
    done: set = set()
    if exists and resume:
        out = zarr.open_array(output_path, mode="r")
        old = dict(dict(out.attrs).get(ATTRS_KEY) or {})
        run = old.pop(RUN_KEY, None)
        if (
            tuple(out.shape) != out_shape
            or out.dtype != out_dtype
            or tuple(out.chunks) != chunks
            or json.loads(json.dumps(config)) != old
        ):
            raise ValueError(
                f"{output_path}: cannot resume, it was written with other "
                "settings (shape, dtype, lattice, options or chunks differ)"
            )
        done = done_blocks(output_path)
    elif exists and not overwrite:
        raise ZarrOutputExistsError(f"{output_path} exists")
    else:
        if exists:
            shutil.rmtree(root)
        run = uuid.uuid4().hex
        grid = settings.out_grid
        attrs = {
            **geometry_attrs(grid.spacing, grid.origin, grid.direction),
            ATTRS_KEY: {**config, RUN_KEY: run},
        }
        fill = to_dtype(np.asarray(float(settings.cval)), out_dtype).item()
        zarr_store.create_output(
            root,
            ome=ome,
            grid=grid,
            unit=unit,
            shape=out_shape,
            chunks=chunks,
            dtype=out_dtype,
            fill_value=fill,
            attributes=attrs,
            compressors=compressors,
        )
    _done_dir(output_path).mkdir(exist_ok=True)
    target = OutputTarget(output_path, out_shape, chunks, out_dtype.str, run)
    return target, done
