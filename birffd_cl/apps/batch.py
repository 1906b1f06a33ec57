"""Run many warps, or a keyframed animation, from one JSON or TOML jobs file.

The jobs file's format and its validation are `birffd_cl.apps.jobs` (`load_jobs`); each
warp job runs through `run_warp_job`, as `birffd warp` does. Relative paths resolve against
the jobs file's directory, and every output must stay in it (after resolving ``..`` and
symlinks) unless ``allow_outside=True``. Animation frames are interpolated with
`birffd_cl.core.keyframes` (every frame birational) and all share one output grid,
covering the union of the frames' boxes, so they line up; renders use the input's value
range for every frame.

Resuming: the manifest ``.birffd-batch.json`` next to the jobs file records, for every
output written, the hash of what produced it (job options, the input's size and mtime,
the lattice files' contents, the package version) and the output's size and mtime after
its atomic write. A rerun skips a job (or frame) whose outputs all exist with matching
entries and redoes the rest.

An animation's render table can put its frames on a Dask cluster (`scheduler`, or
`run_batch(scheduler=...)`): `birffd_cl.apps.anim_dask`, one task per frame, each frame
written by its worker (`anim_frames.write_frame`, the code of the serial path) and
recorded here.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.errors import HintedError
from .anim_dask import RenderClusterError, scheduler_problem
from .anim_frames import _interpolate, _shared_state, write_frame
from .jobs import (
    AnimationJob,
    BatchFileError,
    JobsFile,
    WarpJob,
    _is_slice_pattern,
    load_jobs,
    run_warp_job,
)

if TYPE_CHECKING:
    from distributed import Client

__all__ = [
    "MANIFEST_NAME",
    "AnimationJob",
    "BatchFileError",
    "BatchSummary",
    "JobsFile",
    "RenderClusterError",
    "WarpJob",
    "load_jobs",
    "run_batch",
    "write_frame",
]

MANIFEST_NAME = ".birffd-batch.json"
MANIFEST_FORMAT = "birffd-batch-manifest"
HASH_VERSION = 1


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
        return {
            "size": sum(s.st_size for s in entries),
            "mtime_ns": max(s.st_mtime_ns for s in entries),
            "files": len(entries),
        }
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
        entries = sorted(
            (e.name, e.stat().st_size, e.stat().st_mtime_ns) for e in os.scandir(d) if e.is_file()
        )
        return {"files": hashlib.sha256(repr(entries).encode()).hexdigest()}
    return _signature(path)


class OutputMissingError(HintedError, RuntimeError):
    """A unit of work finished, but one of its outputs is not on disk."""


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
        """Record a finished unit's outputs; one that is not there fails the unit (nothing
        of it recorded), so the summary never counts it done and a rerun redoes it."""
        sigs = [_signature(out) for out in outputs]
        for out, sig in zip(outputs, sigs, strict=True):
            if sig is None:
                raise OutputMissingError(
                    f"{out}: job {name!r} finished but this output is not there",
                    hint="check that nothing else removes or moves it; rerun to redo the job",
                )
        for out, sig in zip(outputs, sigs, strict=True):
            self.entries[self.key(out)] = {"hash": digest, "signature": sig, "job": name}
        self.save()

    def save(self) -> None:
        doc = {"format": MANIFEST_FORMAT, "version": 1, "outputs": self.entries}
        text = json.dumps(doc, indent=1, sort_keys=True) + "\n"
        try:
            fd, tmp = tempfile.mkstemp(
                prefix=f"{MANIFEST_NAME}.", suffix=".tmp", dir=self.path.parent
            )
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
        line = (
            f"{self.jobs_file.name}: {len(self.ok)} ok, {len(self.skipped)} skipped, "
            f"{len(self.failed)} failed in {self.seconds:.2f} s"
        )
        if self.voxels:
            line += (
                f"; {self.voxels / 1e6:.3g} Mvoxel warped at {self.mvoxels_per_second:.3g} Mvoxel/s"
            )
        return "\n".join([line] + [f"  FAILED {name}: {msg}" for name, msg in self.failed])


# --------------------------------------------------------------------------- running


def _message(exc: BaseException) -> str:
    from ..core.lattice import LatticeFileError
    from ..core.solver import NotBirationalError
    from ..io.volume_io import VolumeFileError

    known = (
        VolumeFileError,
        LatticeFileError,
        NotBirationalError,
        BatchFileError,
        RenderClusterError,
        FileNotFoundError,
    )
    text = str(exc) or type(exc).__name__
    return text if isinstance(exc, known) else f"{type(exc).__name__}: {text}"


class _Runner:
    def __init__(self, jobs: JobsFile, device, quiet: bool, allow_outside: bool):
        self.jobs = jobs
        self.device = device
        self.scheduler = None
        """Where the animation's frames run: None here, else a Dask cluster (`anim_dask`)."""
        self.n_workers = 2
        self.stack = contextlib.ExitStack()
        self._client = None
        self.allow_outside = allow_outside
        self.quiet = quiet
        self.bar = None
        self.manifest = _Manifest(jobs, self.warn)
        self.summary = BatchSummary(jobs.path)
        self._volumes: dict[tuple, Any] = {}

    def client(self, first: bool = False):
        """The Dask client of `scheduler`, connected (or its LocalCluster started) once
        (`first`: before any job ran)."""
        if self._client is None:
            from .anim_dask import open_cluster

            self._client = open_cluster(self.stack, self.scheduler, self.n_workers, first)
        return self._client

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

    def count(self, voxels: int, seconds: float) -> None:
        """Add a warp's output voxels and seconds to the summary."""
        self.summary.voxels += voxels
        self.summary.warp_seconds += seconds

    def unit(self, name: str, outputs: list[Path], inputs: list[Path], digest, work) -> None:
        """Run one unit of work unless its outputs are complete; record the outcome."""
        key = self.begin(name, outputs, inputs, digest)
        if key is None:
            return
        try:
            counts = work()
        except Exception as exc:  # one failing job must not stop the rest
            self.end(name, outputs, key, exc)
        else:
            self.end(name, outputs, key, counts=counts)

    def begin(self, name: str, outputs: list[Path], inputs: list[Path], digest) -> str | None:
        """A unit's digest when it has work to do (its outputs' folders made); None when
        its outputs are complete (skipped) or it cannot run (failed), both recorded."""
        if self.bar is not None:
            self.bar.set_postfix_str(name[-40:], refresh=False)
        try:
            self.check_outputs(outputs, inputs)
            key = digest()
            if self.manifest.complete(outputs, key):
                self.summary.skipped.append(name)
                self.tick()
                return None
            self.make_parents(outputs)
        except Exception as exc:
            self.end(name, outputs, None, exc)
            return None
        return key

    def end(
        self,
        name: str,
        outputs: list[Path],
        key,
        exc: BaseException | None = None,
        counts: tuple[int, float] | None = None,
    ):
        """A unit's outcome: its outputs recorded under `key` (and its warp's `counts`,
        voxels and seconds, added to the summary), or its failure."""
        if exc is None:
            try:
                self.manifest.record(outputs, key, name)
            except Exception as record_exc:
                exc = record_exc
        if exc is None:
            self.summary.ok.append(name)
            if counts is not None:
                self.count(*counts)
        else:
            msg = _message(exc)
            self.summary.failed.append((name, msg))
            self.warn(f"FAILED {name}: {msg}")
        self.tick()

    def tick(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    # -- warp jobs
    def run_job(self, job: WarpJob) -> None:
        def digest():
            return _digest(
                {
                    "kind": "warp",
                    "input": self.manifest.key(job.input),
                    "input_signature": _input_signature(job.input),
                    "lattice": _lattice_digest(job.lattice),
                    "like": None
                    if job.like is None
                    else [self.manifest.key(job.like), _input_signature(job.like)],
                    "options": job.options.as_dict(),
                    "outputs": [self.manifest.key(p) for p in job.outputs],
                }
            )

        def work():
            result = run_warp_job(job, device=self.device, read=self.read)
            return int(np.prod(result.output.shape)), result.stats.total_seconds

        inputs = [job.input] + ([job.like] if job.like else [])
        self.unit(job.name, job.outputs, inputs, digest, work)

    # -- animation
    def run_animation(self, anim: AnimationJob) -> None:
        from ..core.keyframes import KeyframeError, frame_at
        from ..core.lattice import load_lattice

        times = anim.times()
        names = self._frame_names(anim)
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
        ffds, errors = _interpolate(keys, times)
        state: dict[str, Any] = {}

        def shared():
            """Input volume, common output grid, render range and box, computed once."""
            if not state:
                state.update(_shared_state(self.read(anim.input), ffds, anim.options))
            return state

        common = {
            "kind": "animation",
            "input": self.manifest.key(anim.input),
            "options": anim.options.as_dict(),
            "frames": anim.frames,
            "render": [anim.render, anim.render_style, list(anim.render_size), anim.render_net],
        }
        if anim.direct is not None:
            common["direct"] = anim.direct.as_dict()
        frame_digests: list = []
        pending: dict[int, tuple] = {}
        for n, (t, ffd) in enumerate(zip(times, ffds, strict=True)):
            outputs = [p for p in (anim.frame_output(n), anim.frame_render(n)) if p is not None]

            def digest(n=n, t=t, outputs=outputs):
                if errors[n] is not None:
                    raise KeyframeError(errors[n])
                key = _digest(
                    {
                        **common,
                        "input_signature": _input_signature(anim.input),
                        "keyframes": key_digests,
                        "frame": n,
                        "time": float(t),
                        "outputs": [self.manifest.key(p) for p in outputs],
                    }
                )
                frame_digests.append(key)
                return key

            def work(n=n, ffd=ffd, outputs=outputs):
                return self.frame(anim, shared(), n, ffd, outputs)

            if self.scheduler is None:
                self.unit(names[n], outputs, [anim.input], digest, work)
            else:  # on the cluster, below: here only what is missing
                key = self.begin(names[n], outputs, [anim.input], digest)
                if key is not None:
                    pending[n] = (ffd, outputs, key)
        if pending:
            self.run_on_cluster(anim, shared, names, pending)
        if anim.video_path() is not None:
            self.run_video(anim, frame_digests)

    def frame(
        self, anim: AnimationJob, s: dict, n: int, ffd, outputs: list[Path]
    ) -> tuple[int, float]:
        """Write frame `n` here (`write_frame`): its warp's voxels and seconds."""
        return write_frame(anim, s, n, ffd, outputs, self.device)

    def run_on_cluster(self, anim: AnimationJob, shared, names: list, pending: dict) -> None:
        """The frames `pending` (`n: (deformation, outputs, digest)`) as tasks on the
        cluster (`shared()`: what they all use); each is recorded as it finishes."""
        from .anim_dask import run_frames

        try:
            state = shared()
            client = self.client()
        except Exception as exc:  # the input unreadable, a local cluster that cannot start
            for n, (_, outputs, key) in pending.items():
                self.end(names[n], outputs, key, exc)
            return

        def done(n, result, exc):
            _, outputs, key = pending[n]
            missing = [p for p in outputs if _signature(p) is None]
            if exc is None and missing:
                exc = RenderClusterError(
                    f"{missing[0]}: its worker wrote it, but it is not here",
                    hint="workers need the jobs file's directory at the same path "
                    "(a shared file system)",
                )
            self.end(names[n], outputs, key, exc, counts=result)

        frames = [(n, ffd, outputs) for n, (ffd, outputs, _) in sorted(pending.items())]
        run_frames(client, anim, state, frames, self.device, done)

    def run_video(self, anim: AnimationJob, frame_digests: list) -> None:
        """The render table's MP4 from the frames, once all of them are written."""
        from .anim_render import write_video

        video = anim.video_path()
        images = [anim.frame_render(n) for n in range(anim.frames)]
        name = f"{anim.name} video"

        def digest():
            done = set(self.summary.ok) | set(self.summary.skipped)
            if len(frame_digests) != anim.frames or not done.issuperset(self._frame_names(anim)):
                raise BatchFileError(f"{video}: not written, some frames failed")
            return _digest({"kind": "video", "frames": frame_digests, "fps": anim.direct.fps})

        def work():
            write_video(video, images, anim.direct.fps)

        self.unit(name, [video], [anim.input], digest, work)

    @staticmethod
    def _frame_names(anim: AnimationJob) -> list[str]:
        return [f"{anim.name} frame {n} (t={t:g})" for n, t in enumerate(anim.times())]


def run_batch(
    jobs_path: str | os.PathLike,
    *,
    device=None,
    quiet: bool = False,
    allow_outside: bool = False,
    scheduler: str | Client | None = None,
    n_workers: int | None = None,
) -> BatchSummary:
    """Run every job (and the animation) of a jobs file; return the summary.

    Raises `BatchFileError` when the file itself is invalid; a failing job is reported in
    `BatchSummary.failed` and the others still run. Jobs whose outputs the manifest shows
    complete and up to date are skipped. `device` picks the OpenCL device (see
    `birffd_cl.engine.opencl.get_runtime`); one context serves the whole batch.

    `scheduler` ("local", a scheduler address or a `distributed.Client`; default the
    render table's `scheduler`) renders the animation's frames on that Dask cluster, one
    task per frame (`birffd_cl.apps.anim_dask`), `n_workers` (default the table's
    `workers`, 2) the processes of a local one. A scheduler address is connected before
    any job runs: one that cannot be reached raises `RenderClusterError`, nothing written.
    """
    t0 = time.perf_counter()
    jobs = load_jobs(jobs_path)
    runner = _Runner(jobs, device, quiet, allow_outside)
    anim = jobs.animation
    direct = anim.direct if anim is not None else None
    if isinstance(scheduler, str) and (problem := scheduler_problem(scheduler)):
        raise BatchFileError(f"scheduler: {problem}")
    if scheduler is not None and direct is None:
        raise BatchFileError(
            f"{jobs.path}: a Dask scheduler renders an animation's frames, and this jobs "
            "file has no [animation.render] table"
        )
    if direct is not None:
        runner.scheduler = scheduler if scheduler is not None else direct.scheduler
        runner.n_workers = n_workers or direct.workers
    total = len(jobs.jobs) + (anim.frames + (anim.video_path() is not None) if anim else 0)
    from tqdm import tqdm

    with runner.stack:
        if runner.scheduler not in (None, "local"):
            runner.client(first=True)  # an unreachable scheduler stops it before any write
        with tqdm(
            total=total,
            unit="job",
            disable=quiet,
            file=sys.stderr,
            desc=f"birffd batch {jobs.path.name}",
        ) as bar:
            runner.bar = bar
            for job in jobs.jobs:
                runner.run_job(job)
            if jobs.animation is not None:
                runner.run_animation(jobs.animation)
    runner.bar = None
    summary = runner.summary
    summary.seconds = time.perf_counter() - t0
    return summary
