"""What a benchmark run is measured with: the environment record (CPU, library versions,
PoCL and LLVM, the OpenCL device), the memory probe and the timing loop.

(Named `measure`, not `environment`, so that the package's re-exported `environment()`
does not hide a submodule of the same name.)
"""

from __future__ import annotations

import os
import platform
import re
import statistics
import sys
import threading
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ..engine import launch
from ..engine.pool import POOL
from ..engine.warp import env_summary

SLOW_SECONDS = 10.0
MIN_TIMED_SECONDS = 0.5
"""Fast methods get more timed runs (up to `MAX_REPEATS`) until this much was timed: a
128³ warp takes a few ms, and on a shared machine five such runs can all be disturbed."""
MAX_REPEATS = 40
DEFAULT_LOCAL = {"row": launch.ROW_LOCAL, "voxel": launch.VOXEL_LOCAL}
"""Work-group sizes `launch.launch_warp` uses when given none (row: a (4, 8) tile of rows
over (y, z); voxel: (16, 1, 1) over (x, y, z))."""


def environment(rt=None) -> dict:
    """CPU, library versions, OpenCL device, `POCL_*` variables and work-group sizes."""
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(line.split(":", 1)[1].strip() for line in fh if "model name" in line)
    except (OSError, StopIteration):
        pass
    import scipy

    env = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "env": env_summary(),
    }
    if rt is not None:
        d = rt.description
        version = d["platform_version"]
        pocl = re.search(r"PoCL\s+(\S+)", version)
        llvm = re.search(r"LLVM\s+([\d.]+)", version)
        env.update(
            {
                "opencl_platform": version,
                "pocl": pocl.group(1) if pocl else None,
                "llvm": llvm.group(1) if llvm else None,
                "device": d["device"],
                "device_version": d["device_version"],
                "compute_units": d["compute_units"],
                "max_work_group_size": d["max_work_group_size"],
                "work_group": {
                    "row": f"{DEFAULT_LOCAL['row']} over (y, z): one output row "
                    "per work-item, 8-wide chunks, a tile of rows per group",
                    "voxel": f"({DEFAULT_LOCAL['voxel']}, 1, 1) over (x, y, z): one "
                    "voxel per work-item",
                },
            }
        )
    try:
        import vtk

        env["vtk"] = vtk.vtkVersion.GetVTKVersion()
        env["vtk_threads"] = vtk.vtkMultiThreader.GetGlobalDefaultNumberOfThreads()
        env["vtk_smp_backend"] = vtk.vtkSMPTools.GetBackend()
    except ImportError:
        env["vtk"] = None
    return env


def _rss_kib(field_name: str) -> int | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field_name + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


class MemoryProbe:
    """Peak memory of a block: tracemalloc peak (numpy and Python allocations) and the RSS
    high-water mark above the RSS at entry (everything: OpenCL buffers, VTK, numpy).

    The high-water mark is reset through `/proc/self/clear_refs` (exact); where that is
    not writable an RSS sampler thread polls every 5 ms instead (`rss_method` says which).
    """

    def __init__(self, traced: bool = True):
        self.traced = traced
        self.traced_peak: int | None = None
        self.rss_peak: int | None = None
        self.rss_method = "VmHWM"

    def __enter__(self) -> MemoryProbe:
        self._start_rss = _rss_kib("VmRSS")
        self._sampler = None
        try:
            with open("/proc/self/clear_refs", "w") as fh:
                fh.write("5")
        except OSError:
            self.rss_method = "sampled"
            self._stop = threading.Event()
            self._max = self._start_rss or 0

            def sample():
                while not self._stop.wait(0.005):
                    self._max = max(self._max, _rss_kib("VmRSS") or 0)

            self._sampler = threading.Thread(target=sample, daemon=True)
            self._sampler.start()
        if self.traced:
            tracemalloc.start()
            tracemalloc.reset_peak()
        return self

    def __exit__(self, *exc) -> None:
        if self.traced:
            self.traced_peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        if self._sampler is not None:
            self._stop.set()
            self._sampler.join()
            peak = max(self._max, _rss_kib("VmRSS") or 0)
        else:
            peak = _rss_kib("VmHWM")
        if peak is not None and self._start_rss is not None:
            self.rss_peak = max(0, peak - self._start_rss) * 1024


@dataclass
class Timing:
    """Seconds per timed run for each clock a method reports, plus warm-up and memory."""

    times: dict = field(default_factory=dict)
    warmup_s: float = 0.0
    traced_peak: int | None = None
    rss_peak: int | None = None
    slow: bool = False
    output: object = None
    info: dict = field(default_factory=dict)

    @property
    def runs(self) -> int:
        return len(next(iter(self.times.values()))) if self.times else 0

    def figures(self, clock: str, n_voxels: int) -> dict:
        t = self.times[clock]
        return {
            "best_mvox_s": n_voxels / min(t) / 1e6,
            "median_mvox_s": n_voxels / statistics.median(t) / 1e6,
            "best_s": min(t),
            "median_s": statistics.median(t),
            "runs": len(t),
        }


def timed(
    run: Callable[..., tuple],
    *,
    repeats: int,
    slow_repeats: int,
    warmup: Callable[[], object] | None = None,
    slow_seconds: float = SLOW_SECONDS,
    min_seconds: float = MIN_TIMED_SECONDS,
) -> Timing:
    """Warm up, then time `run(first)` `repeats` times (`slow_repeats` if a run is slow), or
    more, up to `MAX_REPEATS`, until `min_seconds` were timed.

    `run(first: bool) -> (output, {clock: seconds})`; `first` is true for the first timed
    run, which also measures peak memory (the host pool is emptied first, so memory
    recycled from earlier runs does not hide what the method allocates). A method is slow
    when its first timed run (its first clock) takes more than `slow_seconds`.
    """
    timing = Timing()
    t0 = time.perf_counter()
    (warmup or (lambda: run(False)))()
    timing.warmup_s = time.perf_counter() - t0
    total = repeats
    i = 0

    def more() -> bool:
        if i < total:
            return True
        timed_s = sum(next(iter(timing.times.values()), [0.0]))
        return not timing.slow and i < max(total, MAX_REPEATS) and timed_s < min_seconds

    while more():
        timing.output = None
        if i == 0:
            POOL.clear()  # the probed run allocates what it needs, as in a fresh process
            with MemoryProbe() as probe:
                out, secs = run(True)
            timing.traced_peak, timing.rss_peak = probe.traced_peak, probe.rss_peak
            if next(iter(secs.values())) > slow_seconds:
                timing.slow = True
                total = max(1, min(repeats, slow_repeats))
        else:
            out, secs = run(False)
        timing.output = out
        for k, v in secs.items():
            timing.times.setdefault(k, []).append(v)
        i += 1
    return timing
