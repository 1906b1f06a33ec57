"""Warp jobs: what one is, read from a jobs file or built by the command line, and running
one (`run_warp_job`, which `birffd warp` and `birffd batch` both call).

A jobs file (JSON, or TOML by its ``.toml`` suffix) holds a list of warp jobs, an
animation, or both::

    # jobs.toml
    [[jobs]]
    input = "brain.nii.gz"          # required: a volume (any format read_volume knows)
    lattice = "bend.json"           # required: a lattice file (a net, a lattice of cells or
                                    # a chain), or a bundled name ("figure2", "bump")
    output = "out/brain_bent.nii.gz"  # required
    order = 1                       # 0, 1 or 3
    mode = "constant"               # or "nearest"
    cval = 0.0
    output_shape = [64, 64, 64]     # (z, y, x); or output_spacing = 1.0 / [sx, sy, sz],
                                    # or like = "ref.nii.gz" (that volume's grid)
    jacobian = "out/brain_jac.nii.gz"  # also write the Jacobian determinant (float32)
    backend = "opencl"              # or "numpy"
    dtype = "float32"               # output dtype (default: the input's)
    mass_preserving = false
    name = "brain"                  # label in the summary

    [animation]
    input = "brain.nii.gz"
    frames = 24
    output = "frames/frame_%04d.nii.gz"   # one %d field: the frame index from 0 (required,
                                          # unless render is a table)
    render = "frames/frame_%04d.png"      # optional
    render_style = "volume"               # "volume" (default), "slices" or "mip"
    render_size = [640, 480]
    keyframes = [{time = 0, lattice = "a.json"}, {time = 1, lattice = "b.json"}]
    # optional too: order, mode, cval, output_shape, output_spacing, backend, dtype,
    # mass_preserving, render_net (draw the control net, default true), name
    # Or `[animation.render]`, a table (`birffd_cl.apps.anim_render`): every frame
    # ray-marched through its deformation (net drawn over with `net = true`, on a Dask
    # cluster with `scheduler`: `anim_dask`); then `output` is optional (no volumes written).

`load_jobs` validates it (every error a `BatchFileError` naming the file and the field)
and resolves relative paths against the file's directory; `birffd_cl.apps.batch` runs it.
"""

from __future__ import annotations

import json
import math
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import HintedError

__all__ = [
    "AnimationJob",
    "BatchFileError",
    "FitError",
    "JobsFile",
    "WarpJob",
    "WarpJobResult",
    "WarpOptions",
    "load_jobs",
    "run_warp_job",
]

ORDERS = (0, 1, 3)
MODES = ("constant", "nearest")
BACKENDS = ("opencl", "numpy")
RENDER_STYLES = ("volume", "slices", "mip")
SCREENSHOT_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
MIP_SUFFIXES = (".png", ".exr")
VOLUME_SUFFIXES = (".nii.gz", ".nii", ".vti", ".npy", ".tif", ".tiff", ".exr")
_FIELD_RE = re.compile(r"%0?\d*d")

WARP_FIELDS = {
    "input",
    "lattice",
    "output",
    "order",
    "mode",
    "cval",
    "output_shape",
    "output_spacing",
    "like",
    "jacobian",
    "backend",
    "dtype",
    "mass_preserving",
    "name",
}
WARP_REQUIRED = ("input", "lattice", "output")
ANIMATION_FIELDS = {
    "input",
    "keyframes",
    "frames",
    "output",
    "render",
    "render_style",
    "render_size",
    "render_net",
    "order",
    "mode",
    "cval",
    "output_shape",
    "output_spacing",
    "backend",
    "dtype",
    "mass_preserving",
    "name",
}
ANIMATION_REQUIRED = ("input", "keyframes", "frames")
PYVISTA_RENDER_FIELDS = ("render_style", "render_size", "render_net")
KEYFRAME_FIELDS = {"time", "lattice"}


class BatchFileError(HintedError, ValueError):
    """The jobs file is missing, unreadable or invalid; the message names file and field."""


class FitError(HintedError, ValueError):
    """A job's `fit`: its lattice cannot be fitted onto the input's box (a flat net, or one
    that is not birational there); the message is the cause's."""


# --------------------------------------------------------------------------- the jobs file


@dataclass(frozen=True)
class WarpOptions:
    """Warp options shared by jobs and animations."""

    order: int = 1
    mode: str = "constant"
    cval: float = 0.0
    output_shape: tuple[int, int, int] | None = None
    output_spacing: tuple[float, float, float] | None = None
    backend: str = "opencl"
    dtype: str | None = None
    mass_preserving: bool = False
    output_origin: tuple[float, float, float] | None = None
    """World centre of output voxel 0 (the command line's `--output-origin`)."""
    output_direction: tuple[tuple[float, ...], ...] | None = None
    """Output axes, a row-major 3x3 (the command line's `--output-direction`)."""

    def as_dict(self) -> dict:
        """The options as hashed into a batch manifest: `output_origin` and
        `output_direction` only when set, so that older manifests stay valid."""
        doc = {
            "order": self.order,
            "mode": self.mode,
            "cval": self.cval,
            "output_shape": self.output_shape,
            "output_spacing": self.output_spacing,
            "backend": self.backend,
            "dtype": self.dtype,
            "mass_preserving": self.mass_preserving,
        }
        for key in ("output_origin", "output_direction"):
            if getattr(self, key) is not None:
                doc[key] = getattr(self, key)
        return doc

    def warp_options(self) -> dict:
        """The sampling and output keywords of `warp_volume` (not the grid's)."""
        return {
            "order": self.order,
            "mode": self.mode,
            "cval": self.cval,
            "backend": self.backend,
            "output_dtype": self.dtype,
            "mass_preserving": self.mass_preserving,
        }

    def grid_options(self) -> dict:
        """The output-grid keywords of `warp_volume` that are set (no `like`)."""
        return {
            key: getattr(self, key)
            for key in ("output_shape", "output_spacing", "output_origin", "output_direction")
            if getattr(self, key) is not None
        }


@dataclass(frozen=True)
class WarpJob:
    """One warp: `input` through `lattice` to `output`. A jobs file's paths are resolved
    `Path`s; the command line's are its arguments as given (and `lattice` may be a bundled
    example's bare name). `like` gives the whole output grid; `jacobian` is a second
    output, the Jacobian determinant map; `fit` first maps the lattice's control-point box
    onto the input's world box (`fit_to_box`)."""

    index: int
    name: str
    input: Path | str
    lattice: Path | str
    output: Path | str
    options: WarpOptions
    like: Path | str | None = None
    jacobian: Path | str | None = None
    fit: bool = False

    @property
    def outputs(self) -> list[Path | str]:
        return [self.output] + ([self.jacobian] if self.jacobian else [])


@dataclass(frozen=True)
class AnimationJob:
    """A keyframed animation: `frames` volumes (and renders) from `keyframes`."""

    name: str
    root: Path
    input: Path
    keyframes: tuple[tuple[float, Path], ...]
    frames: int
    output: str | None
    options: WarpOptions
    render: str | None = None
    render_style: str = "volume"
    render_size: tuple[int, int] = (640, 480)
    render_net: bool = True
    direct: Any = None
    """A `render` table: the frames ray-marched (`birffd_cl.apps.anim_render.DirectRender`)."""

    def times(self) -> np.ndarray:
        return np.linspace(self.keyframes[0][0], self.keyframes[-1][0], self.frames)

    def frame_output(self, n: int) -> Path | None:
        """Volume path of frame `n` (`output` is relative to `root` or absolute)."""
        return None if self.output is None else self.root / _fill(self.output, n)

    def frame_render(self, n: int) -> Path | None:
        """Image path of frame `n`: the pyvista `render` pattern's or the render table's."""
        if self.direct is not None:
            return self.root / _fill(self.direct.images, n)
        return None if self.render is None else self.root / _fill(self.render, n)

    def video_path(self) -> Path | None:
        """The render table's MP4, if any."""
        video = None if self.direct is None else self.direct.video
        return None if video is None else self.root / os.path.expanduser(video)


@dataclass(frozen=True)
class JobsFile:
    """A validated jobs file: its path, its directory and what it asks for."""

    path: Path
    root: Path
    jobs: list[WarpJob]
    animation: AnimationJob | None


def _fill(pattern: str, n: int) -> str:
    match = _FIELD_RE.search(pattern)
    return pattern[: match.start()] + match.group() % n + pattern[match.end() :]


def _is_slice_pattern(path: str | Path) -> bool:
    return bool(_FIELD_RE.search(os.path.basename(os.fspath(path))))


class _Checker:
    """Type checks that raise `BatchFileError` naming the file and the field."""

    def __init__(self, path: Path, root: Path):
        self.path = path
        self.root = root

    def fail(self, where: str, problem: str):
        raise BatchFileError(f"{self.path}: {where}: {problem}")

    def table(self, value, where: str, allowed: set, required: tuple) -> dict:
        if not isinstance(value, dict):
            self.fail(where, f"must be a table/object, got {_type(value)}")
        unknown = sorted(set(value) - allowed)
        if unknown:
            self.fail(
                where,
                f"unknown field(s) {', '.join(map(repr, unknown))}; allowed: "
                + ", ".join(sorted(allowed)),
            )
        missing = [k for k in required if k not in value]
        if missing:
            self.fail(where, f"missing required field(s) {', '.join(map(repr, missing))}")
        return value

    def string(self, value, where: str) -> str:
        if not isinstance(value, str) or not value.strip():
            self.fail(where, f"must be a non-empty string, got {_type(value)}")
        return value

    def path_of(self, value, where: str) -> Path:
        return self.root / os.path.expanduser(self.string(value, where))

    def number(self, value, where: str, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(where, f"must be a number, got {_type(value)}")
        if not math.isfinite(value):
            self.fail(where, f"must be finite, got {value!r}")
        if positive and value <= 0:
            self.fail(where, f"must be > 0, got {value!r}")
        return float(value)

    def integer(self, value, where: str, minimum: int = 1) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(where, f"must be an integer, got {_type(value)}")
        if value < minimum:
            self.fail(where, f"must be >= {minimum}, got {value}")
        return int(value)

    def boolean(self, value, where: str) -> bool:
        if not isinstance(value, bool):
            self.fail(where, f"must be true or false, got {_type(value)}")
        return value

    def choice(self, value, where: str, options: tuple):
        if isinstance(value, bool) or value not in options:
            self.fail(where, f"must be one of {', '.join(map(repr, options))}, got {value!r}")
        return value

    def int_list(self, value, where: str, length: int) -> tuple[int, ...]:
        if not isinstance(value, list) or len(value) != length:
            self.fail(where, f"must be a list of {length} positive integers, got {value!r}")
        return tuple(self.integer(v, f"{where}[{n}]") for n, v in enumerate(value))

    def spacing(self, value, where: str) -> tuple[float, float, float]:
        if isinstance(value, list):
            if len(value) != 3:
                self.fail(
                    where,
                    f"must be a number or a list of 3 numbers (x, y, z), got {len(value)} values",
                )
            return tuple(self.number(v, f"{where}[{n}]", True) for n, v in enumerate(value))
        s = self.number(value, where, True)
        return (s, s, s)

    def dtype(self, value, where: str) -> str:
        text = self.string(value, where)
        try:
            dt = np.dtype(text)
        except TypeError:
            dt = None
        if dt is None or dt.kind not in "biuf":
            self.fail(
                where, f"must name a numeric dtype such as 'float32' or 'uint8', got {text!r}"
            )
        return dt.name

    def volume_path(self, value, where: str, pattern_ok: bool) -> Path:
        text = self.string(value, where)
        name = os.path.basename(text).lower()
        if pattern_ok and _is_slice_pattern(text):
            return self.path_of(text, where)
        if not name.endswith(VOLUME_SUFFIXES):
            self.fail(
                where,
                f"{text!r} is not a volume file name; use one of "
                + ", ".join(VOLUME_SUFFIXES)
                + (" or a slice pattern like DIR/%04d.png" if pattern_ok else ""),
            )
        return self.path_of(text, where)

    def frame_pattern(self, value, where: str, suffixes: tuple) -> str:
        text = self.string(value, where)
        fields = _FIELD_RE.findall(text)
        if len(fields) != 1:
            self.fail(
                where,
                f"must hold exactly one %d-style field for the frame index "
                f"(e.g. frames/frame_%04d{suffixes[0]}), got {text!r}",
            )
        if not os.path.basename(_fill(text, 0)).lower().endswith(suffixes):
            self.fail(where, f"{text!r} must end in one of {', '.join(suffixes)}")
        return os.path.expanduser(text)

    def lattice(self, value, where: str) -> Path:
        """A lattice path, or the bundled example named by a bare word (`figure2`)."""
        from ..core.lattice import LatticeFileError, example_path

        text = self.string(value, where)
        path = self.path_of(text, where)
        if not path.exists() and "/" not in text and os.sep not in text and "." not in text:
            try:
                return example_path(text)
            except LatticeFileError:
                pass
        return path

    def options(self, doc: dict, where: str) -> WarpOptions:
        kw: dict[str, Any] = {}
        if "order" in doc:
            kw["order"] = self.choice(doc["order"], f"{where}.order", ORDERS)
        if "mode" in doc:
            kw["mode"] = self.choice(doc["mode"], f"{where}.mode", MODES)
        if "cval" in doc:
            kw["cval"] = self.number(doc["cval"], f"{where}.cval")
        if "output_shape" in doc:
            kw["output_shape"] = self.int_list(doc["output_shape"], f"{where}.output_shape", 3)
        if "output_spacing" in doc:
            kw["output_spacing"] = self.spacing(doc["output_spacing"], f"{where}.output_spacing")
        if "backend" in doc:
            kw["backend"] = self.choice(doc["backend"], f"{where}.backend", BACKENDS)
        if "dtype" in doc:
            kw["dtype"] = self.dtype(doc["dtype"], f"{where}.dtype")
        if "mass_preserving" in doc:
            kw["mass_preserving"] = self.boolean(doc["mass_preserving"], f"{where}.mass_preserving")
        return WarpOptions(**kw)


def _type(value) -> str:
    return {
        dict: "a table",
        list: "a list",
        str: "a string",
        bool: "a boolean",
        type(None): "null",
    }.get(type(value), type(value).__name__)


def _parse_text(path: Path, text: str) -> dict:
    suffix = path.suffix.lower()
    if suffix == ".toml":
        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise BatchFileError(f"{path}: not valid TOML ({exc})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        if suffix == ".json":
            raise BatchFileError(
                f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})"
            ) from None
        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError:
            raise BatchFileError(f"{path}: neither valid JSON nor valid TOML") from None
    except RecursionError:
        raise BatchFileError(f"{path}: JSON nested too deeply") from None
    return doc


def _warp_job(check: _Checker, doc, index: int) -> WarpJob:
    where = f"jobs[{index}]"
    doc = check.table(doc, where, WARP_FIELDS, WARP_REQUIRED)
    options = check.options(doc, where)
    like = None
    if "like" in doc:
        if "output_shape" in doc or "output_spacing" in doc:
            check.fail(where, "give either 'like' or 'output_shape'/'output_spacing', not both")
        like = check.path_of(doc["like"], f"{where}.like")
    output = check.volume_path(doc["output"], f"{where}.output", pattern_ok=True)
    jacobian = None
    if "jacobian" in doc:
        jacobian = check.volume_path(doc["jacobian"], f"{where}.jacobian", pattern_ok=False)
    name = doc.get("name")
    name = (
        check.string(name, f"{where}.name")
        if name is not None
        else f"jobs[{index}] {doc['output']}"
    )
    return WarpJob(
        index=index,
        name=name,
        input=check.path_of(doc["input"], f"{where}.input"),
        lattice=check.lattice(doc["lattice"], f"{where}.lattice"),
        output=output,
        options=options,
        like=like,
        jacobian=jacobian,
    )


def _animation(check: _Checker, doc) -> AnimationJob:
    where = "animation"
    doc = check.table(doc, where, ANIMATION_FIELDS, ANIMATION_REQUIRED)
    options = check.options(doc, where)
    if "output_shape" in doc and "output_spacing" in doc:
        check.fail(where, "give 'output_shape' or 'output_spacing', not both")
    keys_doc = doc["keyframes"]
    if not isinstance(keys_doc, list) or not keys_doc:
        check.fail(f"{where}.keyframes", "must be a non-empty list of {time, lattice} tables")
    keys: list[tuple[float, Path]] = []
    for n, key in enumerate(keys_doc):
        kw = f"{where}.keyframes[{n}]"
        key = check.table(key, kw, KEYFRAME_FIELDS, ("time", "lattice"))
        t = check.number(key["time"], f"{kw}.time")
        if keys and t <= keys[-1][0]:
            check.fail(
                f"{kw}.time",
                f"keyframe times must increase strictly, got {t:g} after {keys[-1][0]:g}",
            )
        keys.append((t, check.lattice(key["lattice"], f"{kw}.lattice")))
    style = check.choice(doc.get("render_style", "volume"), f"{where}.render_style", RENDER_STYLES)
    name = check.string(doc.get("name", "animation"), f"{where}.name")
    render, direct = None, None
    if isinstance(doc.get("render"), dict):
        from .anim_render import parse_render

        extra = [k for k in PYVISTA_RENDER_FIELDS if k in doc]
        if extra:
            check.fail(
                where,
                f"{', '.join(map(repr, extra))} belong to render = PATTERN (a render of the "
                "warped volume); a render table takes mode, size, camera, ...",
            )
        direct = parse_render(check, doc["render"], f"{where}.render", name)
    elif "output" not in doc:
        check.fail(
            where,
            "missing required field 'output' (frames without volumes need a render table: "
            "[animation.render])",
        )
    elif "render" in doc:
        suffixes = MIP_SUFFIXES if style == "mip" else SCREENSHOT_SUFFIXES
        render = check.frame_pattern(doc["render"], f"{where}.render", suffixes)
    size = (640, 480)
    if "render_size" in doc:
        size = check.int_list(doc["render_size"], f"{where}.render_size", 2)
    render_net = check.boolean(doc.get("render_net", True), f"{where}.render_net")
    output = None
    if "output" in doc:
        output = check.frame_pattern(doc["output"], f"{where}.output", VOLUME_SUFFIXES)
    return AnimationJob(
        name=name,
        root=check.root,
        input=check.path_of(doc["input"], f"{where}.input"),
        keyframes=tuple(keys),
        frames=check.integer(doc["frames"], f"{where}.frames"),
        output=output,
        options=options,
        render=render,
        render_style=style,
        render_size=tuple(size),
        render_net=render_net,
        direct=direct,
    )


def load_jobs(path: str | os.PathLike) -> JobsFile:
    """Read and validate a jobs file (JSON, or TOML by its `.toml` suffix); resolve paths."""
    path = Path(os.path.abspath(os.fspath(path)))
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BatchFileError(f"{path}: no such jobs file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BatchFileError(f"{path}: cannot read jobs file ({exc})") from None
    doc = _parse_text(path, text)
    check = _Checker(path, path.parent)
    if not isinstance(doc, dict):
        raise BatchFileError(f"{path}: the top level must be a table/object")
    unknown = sorted(set(doc) - {"jobs", "animation"})
    if unknown:
        raise BatchFileError(
            f"{path}: unknown top-level field(s) "
            f"{', '.join(map(repr, unknown))}; allowed: animation, jobs"
        )
    if "jobs" not in doc and "animation" not in doc:
        raise BatchFileError(f"{path}: nothing to do: give 'jobs' (a list) and/or 'animation'")
    jobs_doc = doc.get("jobs", [])
    if not isinstance(jobs_doc, list):
        check.fail("jobs", f"must be a list of job tables, got {_type(jobs_doc)}")
    jobs = [_warp_job(check, job, n) for n, job in enumerate(jobs_doc)]
    animation = _animation(check, doc["animation"]) if "animation" in doc else None
    if not jobs and animation is None:
        raise BatchFileError(f"{path}: 'jobs' is empty and there is no 'animation'")
    seen: dict[str, str] = {}
    places = [(f"jobs[{j.index}].output", j.output) for j in jobs]
    places += [(f"jobs[{j.index}].jacobian", j.jacobian) for j in jobs if j.jacobian]
    if animation is not None:
        for n in range(animation.frames):
            if animation.output is not None:
                places.append((f"animation frame {n} output", animation.frame_output(n)))
            if animation.frame_render(n) is not None:
                places.append((f"animation frame {n} render", animation.frame_render(n)))
        if animation.video_path() is not None:
            places.append(("animation video", animation.video_path()))
    for where, p in places:
        key = os.path.normcase(os.path.normpath(os.fspath(p)))
        if key in seen:
            raise BatchFileError(f"{path}: {where} writes the same file as {seen[key]} ({p})")
        seen[key] = where
    return JobsFile(path=path, root=path.parent, jobs=jobs, animation=animation)


# --------------------------------------------------------------------------- running one


@dataclass
class WarpJobResult:
    """What `run_warp_job` made and wrote: the warped `Volume`, the Jacobian map's `Volume`
    (None unless the job asks for it) and the warp's `WarpStats`."""

    output: Any
    jacobian: Any
    stats: Any


def run_warp_job(
    job: WarpJob,
    *,
    device=None,
    read=None,
    memory_limit: int | None = None,
    progress=None,
    write=None,
) -> WarpJobResult:
    """Run one warp job: load its lattice, read its input (with `read`, default
    `read_volume`; a batch passes its cache; `write`, default `write_volume`, writes the
    output), fit the lattice onto the input's world box
    (`job.fit`), read `like`, warp, compute the Jacobian map (`job.jacobian`, on the
    warp's output grid), then write the output and the Jacobian map.

    Nothing is written before both are computed; the caller checks the output paths first
    (`refuse_overwrite`, its own rules). `device`, `memory_limit` and `progress` go to
    `warp_volume`. A fit that fails raises `FitError`; other errors are the library's.
    """
    from ..core.grid import Grid
    from ..core.lattice import fit_to_box, load_lattice
    from ..engine.warp import WarpStats, jacobian_volume, warp_volume
    from ..io.volume_io import read_volume, write_volume

    ffd = load_lattice(job.lattice)
    volume = (read or read_volume)(job.input)
    if job.fit:
        try:
            ffd = fit_to_box(ffd, Grid.of(volume).world_box())
        except ValueError as exc:  # a flat net, or not birational on that box
            if isinstance(exc, HintedError):
                raise FitError(exc.message, hint=exc.hint, cli_hint=exc.cli_hint) from exc
            raise FitError(str(exc)) from exc
    opts = job.options
    grid = {"like": read_volume(job.like)} if job.like is not None else opts.grid_options()
    stats = WarpStats()
    out = warp_volume(
        volume,
        ffd,
        **opts.warp_options(),
        device=device,
        memory_limit=memory_limit,
        progress=progress,
        stats=stats,
        **grid,
    )
    jacobian = None
    if job.jacobian is not None:
        jacobian = jacobian_volume(
            volume, ffd, like=grid.get("like", stats.grid), backend=opts.backend, device=device
        )
    (write or write_volume)(job.output, out)
    if jacobian is not None:
        write_volume(job.jacobian, jacobian)
    return WarpJobResult(out, jacobian, stats)
