"""Slice sequences through OpenImageIO: a printf pattern such as ``slices/%04d.png``
(read and write) or a directory of 2D images (read only)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from .atomic import atomic_directory, fsync_path
from .common import _channels_last, _make_volume, _native
from .errors import VolumeFileError, _check_claimed_size, _check_readable_file
from .oiio_common import (
    _check_opened_spec,
    _check_recorded_shape,
    _geometry_from_spec,
    _oiio_extensions,
    _oiio_ok,
    _oiio_output,
    _oiio_spec,
    _open_input,
    _read_subimage,
)
from .volume import Volume

_PATTERN_RE = re.compile(r"%0?\d*d")


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _pattern_files(pattern: str) -> list[Path]:
    directory = Path(os.path.dirname(pattern) or ".")
    template = os.path.basename(pattern)
    if not directory.is_dir():
        raise VolumeFileError(pattern, f"directory {directory} does not exist")
    field = _PATTERN_RE.search(template)
    head, tail = template[: field.start()], template[field.end() :]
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
            pattern,
            f"slice index {missing[0]} is missing ({len(missing)} gap(s) in "
            f"{indices[0]}..{indices[-1]}): {template % missing[0]}",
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
                f,
                f"slice is {key[0]}x{key[1]}, {key[2]} channel(s), {key[3]}, but "
                f"{first[0].name} is {first[1][0]}x{first[1][1]}, {first[1][2]} channel(s), "
                f"{first[1][3]}; all slices must match",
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
        regex = re.compile(
            re.escape(template[: field.start()]) + r"\d+" + re.escape(template[field.end() :])
        )
        strangers = [e.name for e in existing if not regex.fullmatch(e.name)]
        if strangers:
            raise VolumeFileError(
                pattern,
                f"{directory} holds files that are not slices of this pattern "
                f"(e.g. {strangers[0]}); refusing to replace it",
            )
    data = _channels_last(_native(volume.data))
    with atomic_directory(directory) as tmp:
        for z in range(data.shape[0]):
            _write_slice(tmp / (template % z), data[z], volume, z, pattern)
    return directory
