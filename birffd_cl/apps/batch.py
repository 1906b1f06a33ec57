"""Run many warps, or a keyframed animation, from one JSON or TOML jobs file.

A jobs file holds a list of warp jobs, an animation, or both::

    # jobs.toml
    [[jobs]]
    input = "brain.nii.gz"          # required: a volume (any format read_volume knows)
    lattice = "bend.json"           # required: a lattice file, or a bundled name ("figure2")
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
    output = "frames/frame_%04d.nii.gz"   # one %d field: the frame index from 0
    render = "frames/frame_%04d.png"      # optional
    render_style = "volume"               # "volume" (default), "slices" or "mip"
    render_size = [640, 480]
    keyframes = [{time = 0, lattice = "a.json"}, {time = 1, lattice = "b.json"}]
    # optional too: order, mode, cval, output_shape, output_spacing, backend, dtype,
    # mass_preserving, render_net (draw the control net, default true), name

Relative paths resolve against the jobs file's directory, and every output must stay in it
(after resolving ``..`` and symlinks) unless ``allow_outside=True``. Animation frames are
interpolated with `birffd_cl.core.keyframes` (every frame birational) and all share one output
grid, covering the union of the frames' boxes, so they line up; renders use the input's
value range for every frame.

Resuming: the manifest ``.birffd-batch.json`` next to the jobs file records, for every
output written, the hash of what produced it (job options, the input's size and mtime,
the lattice files' contents, the package version) and the output's size and mtime after
its atomic write. A rerun skips a job (or frame) whose outputs all exist with matching
entries and redoes the rest.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "MANIFEST_NAME",
    "AnimationJob",
    "BatchFileError",
    "BatchSummary",
    "JobsFile",
    "WarpJob",
    "load_jobs",
    "run_batch",
]

MANIFEST_NAME = ".birffd-batch.json"
MANIFEST_FORMAT = "birffd-batch-manifest"
HASH_VERSION = 1
ORDERS = (0, 1, 3)
MODES = ("constant", "nearest")
BACKENDS = ("opencl", "numpy")
RENDER_STYLES = ("volume", "slices", "mip")
SCREENSHOT_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
MIP_SUFFIXES = (".png", ".exr")
VOLUME_SUFFIXES = (".nii.gz", ".nii", ".vti", ".npy", ".tif", ".tiff", ".exr")
_FIELD_RE = re.compile(r"%0?\d*d")

WARP_FIELDS = {
    "input", "lattice", "output", "order", "mode", "cval", "output_shape", "output_spacing",
    "like", "jacobian", "backend", "dtype", "mass_preserving", "name",
}
WARP_REQUIRED = ("input", "lattice", "output")
ANIMATION_FIELDS = {
    "input", "keyframes", "frames", "output", "render", "render_style", "render_size",
    "render_net", "order", "mode", "cval", "output_shape", "output_spacing", "backend",
    "dtype", "mass_preserving", "name",
}
ANIMATION_REQUIRED = ("input", "keyframes", "frames", "output")
KEYFRAME_FIELDS = {"time", "lattice"}


class BatchFileError(ValueError):
    """The jobs file is missing, unreadable or invalid; the message names file and field."""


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

    def as_dict(self) -> dict:
        return {
            "order": self.order, "mode": self.mode, "cval": self.cval,
            "output_shape": self.output_shape, "output_spacing": self.output_spacing,
            "backend": self.backend, "dtype": self.dtype,
            "mass_preserving": self.mass_preserving,
        }


@dataclass(frozen=True)
class WarpJob:
    """One warp: `input` through `lattice` to `output` (paths resolved)."""

    index: int
    name: str
    input: Path
    lattice: Path
    output: Path
    options: WarpOptions
    like: Path | None = None
    jacobian: Path | None = None

    @property
    def outputs(self) -> list[Path]:
        return [self.output] + ([self.jacobian] if self.jacobian else [])


@dataclass(frozen=True)
class AnimationJob:
    """A keyframed animation: `frames` volumes (and renders) from `keyframes`."""

    name: str
    root: Path
    input: Path
    keyframes: tuple[tuple[float, Path], ...]
    frames: int
    output: str
    options: WarpOptions
    render: str | None = None
    render_style: str = "volume"
    render_size: tuple[int, int] = (640, 480)
    render_net: bool = True

    def times(self) -> np.ndarray:
        return np.linspace(self.keyframes[0][0], self.keyframes[-1][0], self.frames)

    def frame_output(self, n: int) -> Path:
        """Volume path of frame `n` (`output` is relative to `root` or absolute)."""
        return self.root / _fill(self.output, n)

    def frame_render(self, n: int) -> Path | None:
        return None if self.render is None else self.root / _fill(self.render, n)


@dataclass(frozen=True)
class JobsFile:
    """A validated jobs file: its path, its directory and what it asks for."""

    path: Path
    root: Path
    jobs: list[WarpJob]
    animation: AnimationJob | None


def _fill(pattern: str, n: int) -> str:
    match = _FIELD_RE.search(pattern)
    return pattern[: match.start()] + match.group() % n + pattern[match.end():]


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
            self.fail(where, f"unknown field(s) {', '.join(map(repr, unknown))}; allowed: "
                      + ", ".join(sorted(allowed)))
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
                self.fail(where, f"must be a number or a list of 3 numbers (x, y, z), "
                          f"got {len(value)} values")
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
            self.fail(where, f"must name a numeric dtype such as 'float32' or 'uint8', "
                      f"got {text!r}")
        return dt.name

    def volume_path(self, value, where: str, pattern_ok: bool) -> Path:
        text = self.string(value, where)
        name = os.path.basename(text).lower()
        if pattern_ok and _is_slice_pattern(text):
            return self.path_of(text, where)
        if not name.endswith(VOLUME_SUFFIXES):
            self.fail(where, f"{text!r} is not a volume file name; use one of "
                      + ", ".join(VOLUME_SUFFIXES)
                      + (" or a slice pattern like DIR/%04d.png" if pattern_ok else ""))
        return self.path_of(text, where)

    def frame_pattern(self, value, where: str, suffixes: tuple) -> str:
        text = self.string(value, where)
        fields = _FIELD_RE.findall(text)
        if len(fields) != 1:
            self.fail(where, f"must hold exactly one %d-style field for the frame index "
                      f"(e.g. frames/frame_%04d{suffixes[0]}), got {text!r}")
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
            kw["mass_preserving"] = self.boolean(doc["mass_preserving"],
                                                 f"{where}.mass_preserving")
        return WarpOptions(**kw)


def _type(value) -> str:
    return {dict: "a table", list: "a list", str: "a string", bool: "a boolean",
            type(None): "null"}.get(type(value), type(value).__name__)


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
    name = (check.string(name, f"{where}.name") if name is not None
            else f"jobs[{index}] {doc['output']}")
    return WarpJob(
        index=index, name=name, input=check.path_of(doc["input"], f"{where}.input"),
        lattice=check.lattice(doc["lattice"], f"{where}.lattice"), output=output,
        options=options, like=like, jacobian=jacobian,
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
            check.fail(f"{kw}.time", f"keyframe times must increase strictly, got {t:g} "
                       f"after {keys[-1][0]:g}")
        keys.append((t, check.lattice(key["lattice"], f"{kw}.lattice")))
    style = check.choice(doc.get("render_style", "volume"), f"{where}.render_style",
                         RENDER_STYLES)
    render = None
    if "render" in doc:
        suffixes = MIP_SUFFIXES if style == "mip" else SCREENSHOT_SUFFIXES
        render = check.frame_pattern(doc["render"], f"{where}.render", suffixes)
    size = (640, 480)
    if "render_size" in doc:
        size = check.int_list(doc["render_size"], f"{where}.render_size", 2)
    render_net = check.boolean(doc.get("render_net", True), f"{where}.render_net")
    name = check.string(doc.get("name", "animation"), f"{where}.name")
    return AnimationJob(
        name=name, root=check.root, input=check.path_of(doc["input"], f"{where}.input"),
        keyframes=tuple(keys),
        frames=check.integer(doc["frames"], f"{where}.frames"),
        output=check.frame_pattern(doc["output"], f"{where}.output", VOLUME_SUFFIXES),
        options=options, render=render, render_style=style, render_size=tuple(size),
        render_net=render_net,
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
        raise BatchFileError(f"{path}: unknown top-level field(s) "
                             f"{', '.join(map(repr, unknown))}; allowed: animation, jobs")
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
            places.append((f"animation frame {n} output", animation.frame_output(n)))
            if animation.render:
                places.append((f"animation frame {n} render", animation.frame_render(n)))
    for where, p in places:
        key = os.path.normcase(os.path.normpath(os.fspath(p)))
        if key in seen:
            raise BatchFileError(f"{path}: {where} writes the same file as {seen[key]} ({p})")
        seen[key] = where
    return JobsFile(path=path, root=path.parent, jobs=jobs, animation=animation)


# --------------------------------------------------------------------------- manifest


def _signature(path: Path) -> dict | None:
    """Size and mtime of an output (a slice pattern: its directory; .npy: with sidecar)."""
    p = os.fspath(path)
    if _is_slice_pattern(p):
        d = os.path.dirname(p) or "."
        if not os.path.isdir(d):
            return None
        entries = [e.stat() for e in os.scandir(d) if e.is_file()]
        if not entries:
            return None
        return {"size": sum(s.st_size for s in entries),
                "mtime_ns": max(s.st_mtime_ns for s in entries), "files": len(entries)}
    try:
        st = os.stat(p)
    except OSError:
        return None
    if not os.path.isfile(p):
        return None
    sig = {"size": st.st_size, "mtime_ns": st.st_mtime_ns}
    if p.lower().endswith(".npy"):
        side = _signature(Path(p + ".json"))
        if side is None:
            return None
        sig["sidecar"] = side
    return sig


def _input_signature(path: Path) -> dict | None:
    p = os.fspath(path)
    if os.path.isdir(p) or _is_slice_pattern(p):
        d = p if os.path.isdir(p) else (os.path.dirname(p) or ".")
        if not os.path.isdir(d):
            return None
        entries = sorted((e.name, e.stat().st_size, e.stat().st_mtime_ns)
                         for e in os.scandir(d) if e.is_file())
        return {"files": hashlib.sha256(repr(entries).encode()).hexdigest()}
    return _signature(path)


class _Manifest:
    def __init__(self, jobs: JobsFile, warn):
        self.path = jobs.root / MANIFEST_NAME
        self.root = jobs.root
        self.warn = warn
        self.entries: dict[str, dict] = {}
        self.write_failed = False
        if self.path.exists():
            try:
                doc = json.loads(self.path.read_text(encoding="utf-8"))
                if doc.get("format") != MANIFEST_FORMAT or not isinstance(doc["outputs"], dict):
                    raise ValueError("not a batch manifest")
                self.entries = {k: v for k, v in doc["outputs"].items() if isinstance(v, dict)}
            except (OSError, ValueError, KeyError, AttributeError) as exc:
                warn(f"ignoring unreadable manifest {self.path} ({exc}); redoing every job")

    def key(self, output: Path) -> str:
        """`output` relative to the jobs file's directory (POSIX), or absolute outside it."""
        rel = os.path.relpath(os.path.normpath(os.fspath(output)), self.root)
        outside = rel == os.pardir or rel.startswith(os.pardir + os.sep)
        return os.fspath(output) if outside else Path(rel).as_posix()

    def complete(self, outputs: list[Path], digest: str) -> bool:
        for out in outputs:
            entry = self.entries.get(self.key(out))
            if entry is None or entry.get("hash") != digest:
                return False
            sig = _signature(out)
            if sig is None or entry.get("signature") != sig:
                return False
        return True

    def record(self, outputs: list[Path], digest: str, name: str) -> None:
        for out in outputs:
            sig = _signature(out)
            if sig is not None:
                self.entries[self.key(out)] = {"hash": digest, "signature": sig, "job": name}
        self.save()

    def save(self) -> None:
        doc = {"format": MANIFEST_FORMAT, "version": 1, "outputs": self.entries}
        text = json.dumps(doc, indent=1, sort_keys=True) + "\n"
        try:
            fd, tmp = tempfile.mkstemp(prefix=f"{MANIFEST_NAME}.", suffix=".tmp",
                                       dir=self.path.parent)
            try:
                with os.fdopen(fd, "w", encoding="utf-8") as fh:
                    fh.write(text)
                os.chmod(tmp, 0o644)
                os.replace(tmp, self.path)
            except BaseException:
                Path(tmp).unlink(missing_ok=True)
                raise
        except OSError as exc:
            if not self.write_failed:
                self.warn(f"cannot write manifest {self.path} ({exc}); reruns will redo jobs")
            self.write_failed = True


def _digest(doc: dict) -> str:
    from .. import __version__

    doc = {"hash_version": HASH_VERSION, "birffd_cl": __version__, **doc}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def _lattice_path(path: Path) -> Path:
    from ..core.lattice import LatticeFileError

    if not path.is_file():
        raise LatticeFileError(f"{path}: no such lattice file")
    return path


def _file_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _lattice_digest(path: Path) -> str | list[str]:
    """Digest of a lattice file, or of every file a chain file reads (its members too)."""
    from ..core.lattice import load_lattice

    sources: list[Path] = []
    load_lattice(_lattice_path(path), sources=sources)
    digests = [_file_digest(p) for p in sources]
    return digests[0] if len(digests) == 1 else digests


# --------------------------------------------------------------------------- summary


@dataclass
class BatchSummary:
    """What a batch did: names of jobs done and skipped, failures with their messages."""

    jobs_file: Path
    ok: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    seconds: float = 0.0
    voxels: int = 0
    warp_seconds: float = 0.0

    @property
    def success(self) -> bool:
        """True when no job failed."""
        return not self.failed

    @property
    def mvoxels_per_second(self) -> float:
        """Output voxels warped per second of warp time, in millions."""
        return self.voxels / self.warp_seconds / 1e6 if self.warp_seconds > 0 else 0.0

    def __str__(self) -> str:
        line = (f"{self.jobs_file.name}: {len(self.ok)} ok, {len(self.skipped)} skipped, "
                f"{len(self.failed)} failed in {self.seconds:.2f} s")
        if self.voxels:
            line += (f"; {self.voxels / 1e6:.3g} Mvoxel warped at "
                     f"{self.mvoxels_per_second:.3g} Mvoxel/s")
        return "\n".join([line] + [f"  FAILED {name}: {msg}" for name, msg in self.failed])


# --------------------------------------------------------------------------- running


class _Skip(Exception):
    pass


def _message(exc: BaseException) -> str:
    from ..core.lattice import LatticeFileError
    from ..core.solver import NotBirationalError
    from ..io.volume_io import VolumeFileError

    known = (VolumeFileError, LatticeFileError, NotBirationalError, BatchFileError,
             FileNotFoundError)
    text = str(exc) or type(exc).__name__
    return text if isinstance(exc, known) else f"{type(exc).__name__}: {text}"


class _Runner:
    def __init__(self, jobs: JobsFile, device, quiet: bool, allow_outside: bool):
        self.jobs = jobs
        self.device = device
        self.allow_outside = allow_outside
        self.quiet = quiet
        self.bar = None
        self.manifest = _Manifest(jobs, self.warn)
        self.summary = BatchSummary(jobs.path)
        self._volumes: dict[tuple, Any] = {}

    def warn(self, text: str) -> None:
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.write(text, file=sys.stderr)
        else:
            print(text, file=sys.stderr)

    # -- helpers
    def check_outputs(self, outputs: list[Path], inputs: list[Path]) -> None:
        from ..io.volume_io import refuse_overwrite

        root = os.path.realpath(self.jobs.root)
        for out in outputs:
            footprint = os.path.dirname(out) if _is_slice_pattern(out) else os.fspath(out)
            real = os.path.realpath(footprint)
            if not self.allow_outside and os.path.commonpath([real, root]) != root:
                raise BatchFileError(
                    f"output {out} resolves to {real}, outside the jobs file's directory "
                    f"{root}; refusing (allow it with allow_outside=True / --allow-outside)"
                )
            refuse_overwrite(out, *inputs)

    @staticmethod
    def make_parents(outputs: list[Path]) -> None:
        for out in outputs:
            footprint = os.path.dirname(out) if _is_slice_pattern(out) else os.fspath(out)
            os.makedirs(os.path.dirname(footprint) or ".", exist_ok=True)

    def read(self, path: Path):
        from ..io.volume_io import read_volume

        key = (os.fspath(path), json.dumps(_input_signature(path), sort_keys=True))
        vol = self._volumes.get(key)
        if vol is None:
            vol = read_volume(path)
            self._volumes = {key: vol}  # keep only the latest input
        return vol

    def warp(self, volume, ffd, options: WarpOptions, **grid):
        from ..engine.warp import WarpStats, warp_volume

        stats = WarpStats()
        kwargs = dict(order=options.order, mode=options.mode, cval=options.cval,
                      backend=options.backend, device=self.device,
                      output_dtype=options.dtype, mass_preserving=options.mass_preserving,
                      stats=stats, **grid)
        out = warp_volume(volume, ffd, **kwargs)
        self.summary.voxels += int(np.prod(out.shape))
        self.summary.warp_seconds += stats.total_seconds
        return out, stats

    def unit(self, name: str, outputs: list[Path], inputs: list[Path], digest, work) -> None:
        """Run one unit of work unless its outputs are complete; record the outcome."""
        if self.bar is not None:
            self.bar.set_postfix_str(name[-40:], refresh=False)
        try:
            self.check_outputs(outputs, inputs)
            key = digest()
            if self.manifest.complete(outputs, key):
                raise _Skip
            self.make_parents(outputs)
            work()
            self.manifest.record(outputs, key, name)
        except _Skip:
            self.summary.skipped.append(name)
        except Exception as exc:  # one failing job must not stop the rest
            msg = _message(exc)
            self.summary.failed.append((name, msg))
            self.warn(f"FAILED {name}: {msg}")
        else:
            self.summary.ok.append(name)
        if self.bar is not None:
            self.bar.update(1)

    # -- warp jobs
    def run_job(self, job: WarpJob) -> None:
        def digest():
            return _digest({
                "kind": "warp", "input": self.manifest.key(job.input),
                "input_signature": _input_signature(job.input),
                "lattice": _lattice_digest(job.lattice),
                "like": None if job.like is None else [self.manifest.key(job.like),
                                                       _input_signature(job.like)],
                "options": job.options.as_dict(),
                "outputs": [self.manifest.key(p) for p in job.outputs],
            })

        def work():
            from ..core.lattice import load_lattice
            from ..engine.warp import jacobian_volume
            from ..io.volume_io import read_volume, write_volume

            ffd = load_lattice(_lattice_path(job.lattice))
            volume = self.read(job.input)
            grid: dict[str, Any] = {}
            if job.like is not None:
                grid["like"] = read_volume(job.like)
            else:
                if job.options.output_shape is not None:
                    grid["output_shape"] = job.options.output_shape
                if job.options.output_spacing is not None:
                    grid["output_spacing"] = job.options.output_spacing
            out, stats = self.warp(volume, ffd, job.options, **grid)
            write_volume(job.output, out)
            if job.jacobian is not None:
                jac = jacobian_volume(volume, ffd, like=stats.grid,
                                      backend=job.options.backend, device=self.device)
                write_volume(job.jacobian, jac)

        inputs = [job.input] + ([job.like] if job.like else [])
        self.unit(job.name, job.outputs, inputs, digest, work)

    # -- animation
    def run_animation(self, anim: AnimationJob) -> None:
        from ..core.keyframes import KeyframeError, frame_at
        from ..core.lattice import load_lattice

        times = anim.times()
        names = [f"{anim.name} frame {n} (t={t:g})" for n, t in enumerate(times)]
        try:
            keys = [(t, load_lattice(_lattice_path(p))) for t, p in anim.keyframes]
            key_digests = [(t, _lattice_digest(p)) for t, p in anim.keyframes]
            frame_at(keys, times[0])  # kinds of consecutive keyframes are checked here
        except Exception as exc:
            msg = _message(exc)
            self.summary.failed.append((anim.name, msg))
            self.warn(f"FAILED {anim.name}: {msg}")
            if self.bar is not None:
                self.bar.update(anim.frames)
            return
        ffds: list = []
        errors: list[str | None] = []
        for t in times:
            try:
                ffds.append(frame_at(keys, t))
                errors.append(None)
            except KeyframeError as exc:
                ffds.append(None)
                errors.append(str(exc))
        state: dict[str, Any] = {}

        def shared():
            """Input volume, common output grid and render range, computed once."""
            if not state:
                volume = self.read(anim.input)
                state["volume"] = volume
                state["grid"] = _union_grid(volume, [f for f in ffds if f is not None],
                                            anim.options)
                data = volume.data if volume.data.ndim == 3 else volume.data[..., 0]
                lo, hi = float(np.nanmin(data)), float(np.nanmax(data))
                state["clim"] = (lo, hi) if hi > lo else None
            return state

        common = {
            "kind": "animation", "input": self.manifest.key(anim.input),
            "options": anim.options.as_dict(), "frames": anim.frames,
            "render": [anim.render, anim.render_style, list(anim.render_size), anim.render_net],
        }
        for n, (t, ffd) in enumerate(zip(times, ffds, strict=True)):
            outputs = [anim.frame_output(n)]
            if anim.render:
                outputs.append(anim.frame_render(n))

            def digest(n=n, t=t, outputs=outputs):
                if errors[n] is not None:
                    raise KeyframeError(errors[n])
                return _digest({**common, "input_signature": _input_signature(anim.input),
                                "keyframes": key_digests, "frame": n, "time": float(t),
                                "outputs": [self.manifest.key(p) for p in outputs]})

            def work(n=n, ffd=ffd, outputs=outputs):
                from ..io.volume_io import write_volume

                s = shared()
                out, _ = self.warp(s["volume"], ffd, anim.options, like=s["grid"])
                write_volume(outputs[0], out)
                if anim.render:
                    from ..core.grid import Grid
                    from ..core.solver import BirationalFFD
                    from ..engine.warp import resolve
                    from .render import render_volume

                    net = None  # a chain has no single net to draw
                    if anim.render_net and anim.render_style != "mip":
                        net = resolve(ffd, Grid.of(s["volume"]))
                        net = net if isinstance(net, BirationalFFD) else None
                    render_volume(out, outputs[1], ffd=net, style=anim.render_style,
                                  window_size=anim.render_size, clim=s["clim"])

            self.unit(names[n], outputs, [anim.input], digest, work)


class _Union:
    """The union of several deformations, where only `bounds(direction)` is needed."""

    def __init__(self, maps):
        self.maps = maps

    def bounds(self, direction=None):
        boxes = [m.bounds(direction) for m in self.maps]
        return (np.min([lo for lo, _ in boxes], axis=0), np.max([hi for _, hi in boxes], axis=0))


def _union_grid(volume, ffds: list, options: WarpOptions):
    """One output grid covering every frame, along the volume's own axes."""
    from ..core.grid import Grid, output_grid
    from ..engine.warp import resolve

    in_grid = Grid.of(volume)
    if not ffds:
        return in_grid
    union = _Union([resolve(f, in_grid) for f in ffds])
    return output_grid(union, in_grid, output_shape=options.output_shape,
                       output_spacing=options.output_spacing)


def run_batch(jobs_path: str | os.PathLike, *, device=None, quiet: bool = False,
              allow_outside: bool = False) -> BatchSummary:
    """Run every job (and the animation) of a jobs file; return the summary.

    Raises `BatchFileError` when the file itself is invalid; a failing job is reported in
    `BatchSummary.failed` and the others still run. Jobs whose outputs the manifest shows
    complete and up to date are skipped. `device` picks the OpenCL device (see
    `birffd_cl.engine.opencl.get_runtime`); one context serves the whole batch.
    """
    t0 = time.perf_counter()
    jobs = load_jobs(jobs_path)
    runner = _Runner(jobs, device, quiet, allow_outside)
    total = len(jobs.jobs) + (jobs.animation.frames if jobs.animation else 0)
    from tqdm import tqdm

    with tqdm(total=total, unit="job", disable=quiet, file=sys.stderr,
              desc=f"birffd batch {jobs.path.name}") as bar:
        runner.bar = bar
        for job in jobs.jobs:
            runner.run_job(job)
        if jobs.animation is not None:
            runner.run_animation(jobs.animation)
    runner.bar = None
    summary = runner.summary
    summary.seconds = time.perf_counter() - t0
    return summary
