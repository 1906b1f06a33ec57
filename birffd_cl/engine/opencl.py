"""OpenCL runtime: device choice, PoCL's compile cache, programs built once, kernels kept.

Programs are built once per (source, options, device) and shared by the threads of a
process; `Kernel` objects are per thread (a kernel's arguments are state: two threads
setting them at once would launch each other's). Fork: PoCL's CPU driver runs kernels on
threads it starts when its devices are first listed, and `fork()` copies only the calling
thread, so in a child forked after that a new context's kernels never finish (measured,
PoCL 3.0: `event.wait()` hangs, whether the pthread or the basic device). The child drops
the parent's runtimes without releasing them and refuses OpenCL with `OpenCLForkError`;
a child forked before any device use, or started by spawn/forkserver, builds its own.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path

from ..core.errors import HintedError

INSTALL_HINT = 'pip install pyopencl pocl-binary-distribution  (or: pip install -e ".[test]")'
PROGRAM_FILES = {
    "warp": (
        "types.cl",
        "closed_form.cl",
        "brick.cl",
        "interpolation.cl",
        "lattice.cl",
        "lattice_line.cl",
        "warp.cl",
    ),
    "brick": ("types.cl", "brick.cl"),
    "points": ("closed_form.cl", "lattice.cl", "points.cl"),
    "copy": ("copy.cl",),
    "probe": ("types.cl", "prefilter.cl", "probe.cl"),  # the floors use the prefilter's code
    "prefilter": ("types.cl", "prefilter.cl"),
}
PROGRAM_FILES["raycast"] = (
    *PROGRAM_FILES["warp"],  # the marcher's map is the row kernel's
    "raycast_lattice.cl",
    "raycast_lanes.cl",
    "raycast_forms.cl",
    "raycast.cl",
    "raycast_tables.cl",
)
PROGRAM_FILES["raycast_probe"] = (*PROGRAM_FILES["raycast"], "raycast_probe.cl")
"""The marcher's map along given rays (tests: the ray's lattice state against float64)."""
DEFAULT_BUILD_OPTIONS = ("-cl-mad-enable", "-cl-denorms-are-zero")
NUMPY_FALLBACK = "use backend='numpy' as a fallback"
CLI_FALLBACK = "--backend numpy is the fallback"


class OpenCLUnavailableError(HintedError, RuntimeError):
    """No usable OpenCL platform/device; the message says how to get one. Its command-line
    hint names the numpy backend, the fallback."""

    cli_hint = CLI_FALLBACK


class OpenCLForkError(OpenCLUnavailableError):
    """This process was forked from one that had started OpenCL: PoCL cannot run here."""

    hint = (
        "start the worker processes with multiprocessing.get_context('forkserver') or "
        "'spawn' (or fork before the first warp), or use backend='numpy'"
    )
    cli_hint = hint


class OpenCLRuntimeError(OpenCLUnavailableError):
    """An OpenCL call failed on a working device (out of resources, allocation failure...)."""


_RESOURCE_ERRORS = (
    "OUT_OF_RESOURCES",
    "MEM_OBJECT_ALLOCATION_FAILURE",
    "OUT_OF_HOST_MEMORY",
    "INVALID_BUFFER_SIZE",
    "INVALID_WORK_GROUP_SIZE",
)


@contextlib.contextmanager
def reported(rt, what: str) -> Iterator[None]:
    """Turn a pyopencl error raised while `what` into an `OpenCLRuntimeError` that names
    the device, the failing call and the fallback."""
    import pyopencl as cl

    try:
        yield
    except cl.Error as exc:
        text = " ".join(str(exc).split())
        smaller = (
            "a smaller memory limit (memory_limit, --memory-limit) makes smaller slabs; "
            if isinstance(exc, cl.MemoryError) or any(e in text for e in _RESOURCE_ERRORS)
            else ""
        )
        raise OpenCLRuntimeError(
            f"OpenCL failed on {getattr(rt.device, 'name', 'the device')} while {what} "
            f"({type(exc).__name__}: {text})",
            hint=smaller + NUMPY_FALLBACK,
            cli_hint=smaller + CLI_FALLBACK,
        ) from exc


def default_cache_dir() -> Path:
    """Per-user, per-process-family PoCL kernel cache chosen by the project."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "birffd_cl" / f"pocl-{os.getuid() if hasattr(os, 'getuid') else 0}"


def ensure_pocl_cache_dir() -> str:
    """Set `POCL_CACHE_DIR` to a writable directory unless the user already chose one."""
    chosen = os.environ.get("POCL_CACHE_DIR")
    if chosen:
        return chosen
    path = default_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".writable"
        probe.touch()
    except OSError:
        import tempfile

        path = Path(tempfile.mkdtemp(prefix="birffd-pocl-"))
    os.environ["POCL_CACHE_DIR"] = str(path)
    return str(path)


@functools.cache
def shared_defines() -> dict[str, int]:
    """The constants the host and the kernels share, from their one home in Python, as the
    `-D` defines of every program build (`Runtime.kernel`). Each .cl file that uses one holds
    the same value as an `#ifndef` fallback, so it still builds on its own;
    `tests/test_kernel_constants.py` holds the two equal."""
    from ..core import closed_form
    from . import launch, raycast, stages, warpmap

    return {
        "PLANES_PER_AXIS": closed_form.PLANES_PER_AXIS,
        "BLOCK_SIZE": closed_form.BLOCK_SIZE,
        **{
            f"PLANE_{name}": getattr(closed_form, f"PLANE_{name}")
            for name in closed_form.PLANE_NAMES
        },
        "INDEX_MAP_FLOATS": warpmap.INDEX_MAP_FLOATS,
        "STAGE_HEADER": warpmap.STAGE_HEADER,
        "LATTICE_SINGLE": stages.SINGLE,
        "LATTICE_PLANE": stages.PLANE,
        "LATTICE_COLUMN": stages.COLUMN,
        "REST_BLOCK": stages.REST_BLOCK,
        "CUBIC_PAD": launch.CUBIC_PAD,
        "VW": launch.ROW_LANES,
        "PREFILTER_LANES": launch.PREFILTER_LANES,
        "PREFILTER_RUN": launch.PREFILTER_RUN,
        **{name: getattr(raycast, name) for name in raycast.SHARED_NAMES},
    }


def build_options(defines: dict | None = None) -> tuple[str, ...]:
    """The build options of a program with `defines`: the defaults, then every define,
    `shared_defines()` included, as `-DNAME=value` in name order. A define that gives a
    shared constant another value is refused."""
    shared = shared_defines()
    defines = dict(defines or {})
    clash = sorted(k for k, v in defines.items() if k in shared and str(v) != str(shared[k]))
    if clash:
        raise ValueError(
            f"{', '.join(clash)} are shared with the host "
            "(opencl.shared_defines) and cannot be set per build"
        )
    merged = {**shared, **defines}
    return tuple(DEFAULT_BUILD_OPTIONS) + tuple(f"-D{k}={v}" for k, v in sorted(merged.items()))


def kernel_source(name: str) -> str:
    """Text of one `.cl` file shipped in `birffd_cl.kernels`."""
    return (files("birffd_cl.kernels") / name).read_text(encoding="utf-8")


@dataclass
class Runtime:
    """One context and queue on one device, with its built programs and kernels."""

    context: object
    device: object
    queue: object
    _programs: dict = field(default_factory=dict)
    _local: threading.local = field(default_factory=threading.local)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def kernel(self, program: str, name: str, defines: dict | None = None):
        """The `Kernel` object `name` of `program` built with `defines` and the shared
        constants (`build_options`; the program built once per runtime, the kernel made
        once per thread, both kept)."""
        import pyopencl as cl

        options = build_options(defines)
        key = (program, options)
        with self._lock:
            prg = self._programs.get(key)
            if prg is None:
                source = "\n".join(kernel_source(f) for f in PROGRAM_FILES[program])
                try:
                    prg = cl.Program(self.context, source).build(options=list(options))
                except cl.RuntimeError as exc:
                    log = str(exc)
                    first = next(
                        (
                            ln.split("error:", 1)[1].strip()
                            for ln in log.splitlines()
                            if "error:" in ln
                        ),
                        log.splitlines()[0] if log else "",
                    )
                    err = OpenCLUnavailableError(
                        f"OpenCL build of {program} failed on {self.device.name} with "
                        f"{' '.join(options)}: {first}",
                        hint=NUMPY_FALLBACK,
                    )
                    err.build_log = log
                    raise err from exc
                self._programs[key] = prg
        kernels = self._local.__dict__.setdefault("kernels", {})
        kern = kernels.get((key, name))
        if kern is None:
            kern = cl.Kernel(prg, name)
            kernels[(key, name)] = kern
        return kern

    @property
    def description(self) -> dict:
        d = self.device
        return {
            "platform": d.platform.name,
            "platform_version": d.platform.version,
            "device": d.name,
            "device_version": d.version,
            "driver": d.driver_version,
            "compute_units": d.max_compute_units,
            "max_work_group_size": d.max_work_group_size,
            "pocl_cache_dir": os.environ.get("POCL_CACHE_DIR"),
        }


_RUNTIMES: dict = {}
_RUNTIMES_LOCK = threading.Lock()
_FORK = {"devices_pid": None, "forked_from": None}
"""`devices_pid`: the process that first listed the devices (PoCL started its threads
there); `forked_from`: set in a child forked after that."""


def _after_fork_in_child() -> None:
    """Drop the parent's runtimes (never released here: that would call into PoCL state
    whose threads are gone) and refuse OpenCL if the parent had started PoCL."""
    global _RUNTIMES_LOCK
    import ctypes

    for rt in _RUNTIMES.values():
        ctypes.pythonapi.Py_IncRef(ctypes.py_object(rt))  # kept for good: never released
    _RUNTIMES.clear()
    _RUNTIMES_LOCK = threading.Lock()
    if _FORK["devices_pid"] is not None and _FORK["forked_from"] is None:
        _FORK["forked_from"] = _FORK["devices_pid"]


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def _refuse_after_fork() -> None:
    if _FORK["forked_from"] is not None:
        raise OpenCLForkError(
            f"OpenCL cannot run in this process (pid {os.getpid()}): it was forked from "
            f"process {_FORK['forked_from']} after that one had started OpenCL, and PoCL's "
            "device threads do not survive fork() (its kernels would never finish)"
        )


def list_devices() -> list[tuple[int, int, object]]:
    """All OpenCL devices as `(platform index, device index, device)`."""
    _refuse_after_fork()
    ensure_pocl_cache_dir()
    try:
        import pyopencl as cl
    except ImportError as exc:
        raise OpenCLUnavailableError(f"pyopencl is not installed: {INSTALL_HINT}") from exc
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:
        raise OpenCLUnavailableError(
            f"no OpenCL platform found ({exc})",
            hint=f"install one: {INSTALL_HINT}; or use backend='numpy'",
            cli_hint=f"install one: {INSTALL_HINT}; {CLI_FALLBACK}",
        ) from exc
    out = []
    if _FORK["devices_pid"] is None:
        _FORK["devices_pid"] = os.getpid()
    for pi, platform in enumerate(platforms):
        try:
            devices = platform.get_devices()
        except cl.Error:
            continue
        out.extend((pi, di, dev) for di, dev in enumerate(devices))
    if not out:
        raise OpenCLUnavailableError(
            "no OpenCL device found",
            hint=f"install one: {INSTALL_HINT}; or use backend='numpy'",
            cli_hint=f"install one: {INSTALL_HINT}; {CLI_FALLBACK}",
        )
    return out


def _pick_device(device):
    devices = list_devices()
    if device is None:
        device = os.environ.get("BIRFFD_DEVICE") or os.environ.get("PYOPENCL_CTX") or None
    if device is None:
        cpus = [d for d in devices if d[2].type & 2]  # CL_DEVICE_TYPE_CPU
        return (cpus or devices)[0][2]
    if not isinstance(device, str):
        return device
    spec = device.strip()
    if ":" in spec or spec.isdigit():
        parts = spec.split(":")
        pi = int(parts[0] or 0)
        di = int(parts[1]) if len(parts) > 1 and parts[1] else 0
        for p, d, dev in devices:
            if p == pi and d == di:
                return dev
        raise OpenCLUnavailableError(
            f"no OpenCL device {spec!r}",
            hint="see `birffd devices`",
            cli_hint=f"see `birffd devices`; {CLI_FALLBACK}",
        )
    for _, _, dev in devices:
        if spec.lower() in dev.name.lower() or spec.lower() in dev.platform.name.lower():
            return dev
    raise OpenCLUnavailableError(
        f"no OpenCL device matching {spec!r}",
        hint="see `birffd devices`",
        cli_hint=f"see `birffd devices`; {CLI_FALLBACK}",
    )


def get_runtime(device=None) -> Runtime:
    """The process-wide runtime for `device`.

    `device` is a `pyopencl.Device`, a `"platform:device"` index string (as in
    `PYOPENCL_CTX`), or a substring of the device or platform name; by default
    `BIRFFD_DEVICE`, then `PYOPENCL_CTX`, then the first CPU device.
    """
    import pyopencl as cl

    dev = _pick_device(device)
    key = dev.int_ptr
    with _RUNTIMES_LOCK:
        rt = _RUNTIMES.get(key)
        if rt is None:
            ctx = cl.Context([dev])
            queue = cl.CommandQueue(
                ctx, dev, properties=cl.command_queue_properties.PROFILING_ENABLE
            )
            rt = Runtime(context=ctx, device=dev, queue=queue)
            _RUNTIMES[key] = rt
        return rt
