"""Kernel benchmark: birffd_cl's OpenCL warp against the iterative tools, side by side.

One run measures, on the same input data and the same output grid per net and size:

- birffd_cl OpenCL, kernel only and end to end, per order, dtype and kernel variant
  ("row": one work-item per output row, linear forms evaluated incrementally along x,
  each row clipped analytically to the deformed region; "voxel": one work-item per
  voxel), plus a work-group-size sweep;
- the numpy reference backend (float64; its output is the exact image);
- numpy closed-form inverse + `scipy.ndimage.map_coordinates(order=1)`;
- per-voxel Newton inversion of the same φ (`birffd_cl.bench.newton`, tolerance
  `PARAM_ERROR_BOUND` in parameter space) + the same `map_coordinates` sampling;
- VTK: `vtkImageReslice` through the inverse of a `vtkGridTransform` sampled from φ;
- a plain OpenCL copy kernel and numpy memcpy over the same output (memory floor).

Figures are Mvoxel/s of output: best and median of the timed runs after a warm-up.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import sys
import threading
import time
import tracemalloc
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..core import closed_form
from ..core.grid import Grid
from ..core.lattice import example_path, load_lattice
from ..engine import launch
from ..engine.pool import POOL
from ..engine.warp import PARAM_ERROR_BOUND, WarpStats, env_summary, warp
from .newton import newton_inverse

DEFAULT_SIZES = (128, 256, 384)
DEFAULT_ORDERS = (0, 1, 3)
DEFAULT_DTYPES = ("uint8", "float32")
NETS = ("figure2", "figure3")
QUICK_SIZES = (12, 20)
METHODS = ("opencl", "numpy", "scipy", "newton", "vtk", "copy")
SLOW_SECONDS = 10.0
MIN_TIMED_SECONDS = 0.5
"""Fast methods get more timed runs (up to `MAX_REPEATS`) until this much was timed: a
128³ warp takes a few ms, and on a shared machine five such runs can all be disturbed."""
MAX_REPEATS = 40
SLOW_MAX_SECONDS = 300.0
NEWTON_MAX_ITER = 20
WARMUP_EDGE = 16
DEFAULT_LOCAL = {"row": launch.ROW_LOCAL, "voxel": launch.VOXEL_LOCAL}
"""Work-group sizes `launch.launch_warp` uses when given none (row: a (4, 8) tile of rows
over (y, z); voxel: (16, 1, 1) over (x, y, z))."""
SWEEP_LOCAL = {"row": ((1, 1), (8, 1), (32, 1), (4, 4), (4, 8), (8, 4), (8, 8), (4, 16),
                       (16, 8)),
               "voxel": (4, 8, 16, 32, 64, 128, 256)}
FLAT_RATIO = 1.25
"""Cost per voxel counts as flat across sizes when its max/min ratio is at most this."""
OFF_THRESHOLD = 1e-3
"""An output voxel is "off" when it differs from the exact image by more than this."""

# --- shared helpers (benchmarks/warp.py may import these) ------------------------------------


def environment(rt=None) -> dict:
    """CPU, library versions, OpenCL device, `POCL_*` variables and work-group sizes."""
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(line.split(":", 1)[1].strip() for line in fh if "model name" in line)
    except (OSError, StopIteration):
        pass
    import scipy

    env = {"cpu": cpu, "cores": os.cpu_count(), "python": sys.version.split()[0],
           "numpy": np.__version__, "scipy": scipy.__version__, "env": env_summary()}
    if rt is not None:
        d = rt.description
        version = d["platform_version"]
        pocl = re.search(r"PoCL\s+(\S+)", version)
        llvm = re.search(r"LLVM\s+([\d.]+)", version)
        env.update({
            "opencl_platform": version, "pocl": pocl.group(1) if pocl else None,
            "llvm": llvm.group(1) if llvm else None, "device": d["device"],
            "device_version": d["device_version"], "compute_units": d["compute_units"],
            "max_work_group_size": d["max_work_group_size"],
            "work_group": {"row": f"{DEFAULT_LOCAL['row']} over (y, z): one output row "
                                  "per work-item, 8-wide chunks, a tile of rows per group",
                           "voxel": f"({DEFAULT_LOCAL['voxel']}, 1, 1) over (x, y, z): one "
                                    "voxel per work-item"},
        })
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
        return {"best_mvox_s": n_voxels / min(t) / 1e6,
                "median_mvox_s": n_voxels / statistics.median(t) / 1e6,
                "best_s": min(t), "median_s": statistics.median(t), "runs": len(t)}


def timed(run: Callable[..., tuple], *, repeats: int, slow_repeats: int,
          warmup: Callable[[], object] | None = None,
          slow_seconds: float = SLOW_SECONDS,
          min_seconds: float = MIN_TIMED_SECONDS) -> Timing:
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


def sample_at_params(vol: np.ndarray, stu: np.ndarray, cval: float = 0.0) -> np.ndarray:
    """Trilinear samples of `vol` `(z, y, x)` at parameters `stu` `(..., 3)` (float64).

    Inside the cube the continuous index is `param * n - 0.5`, clamped to the voxel
    centres (as the kernels do); outside it is `cval`. `scipy.ndimage.map_coordinates`
    order 1, mode "nearest".
    """
    from scipy import ndimage

    n = np.array(vol.shape[::-1], float)
    flat = stu.reshape(-1, 3)
    with np.errstate(invalid="ignore"):
        inside = np.all((flat >= 0) & (flat <= 1), axis=-1)
    out = np.full(len(flat), cval, np.float32)
    coords = np.clip(flat[inside] * n - 0.5, 0, n - 1)[:, ::-1].T
    out[inside] = ndimage.map_coordinates(vol, coords, order=1, mode="nearest")
    return out.reshape(stu.shape[:-1])


def scipy_baseline(vol: np.ndarray, ffd, out_grid: Grid, planes: int = 16) -> np.ndarray:
    """numpy closed-form inverse (float64, broadcast per slab of `planes`) +
    `scipy.ndimage.map_coordinates(order=1)` on the voxels inside the deformed region."""
    block = closed_form.compose_affine(ffd.inverse_coefficients(), out_grid.index_to_world())
    out = np.empty(out_grid.shape, np.float32)
    nz, ny, nx = out_grid.shape
    for z0 in range(0, nz, planes):
        z1 = min(nz, z0 + planes)
        out[z0:z1] = sample_at_params(vol, closed_form.inverse_map_grid(block, (z0, z1), ny, nx))
    return out


def copy_kernel(rt, n_voxels: int) -> Callable[[bool], tuple]:
    """A timed-run function for the OpenCL copy kernel over `n_voxels` float32."""
    src = np.ones(n_voxels, np.float32)
    dst = np.empty(n_voxels, np.float32)
    sbuf = launch.host_buffer(rt, src, write=False)
    dbuf = launch.host_buffer(rt, dst, write=True)

    def run(first=False):
        t = time.perf_counter()
        ev = launch.launch_copy(rt, sbuf, dbuf, n_voxels)
        ev.wait()
        total = time.perf_counter() - t
        return None, {"kernel": (ev.profile.end - ev.profile.start) * 1e-9, "e2e": total}

    return run


def memcpy(n_voxels: int) -> Callable[[bool], tuple]:
    """A timed-run function for `np.copyto` of `n_voxels` float32."""
    src = np.ones(n_voxels, np.float32)
    dst = np.empty_like(src)

    def run(first=False):
        t = time.perf_counter()
        np.copyto(dst, src)
        return None, {"e2e": time.perf_counter() - t}

    return run


# --- cases -----------------------------------------------------------------------------------


@dataclass
class Case:
    """One net and size: the input (its box = the net's bounding box) and the output grid."""

    net: str
    ffd: object
    size: int
    out_size: int
    volumes: dict = field(default_factory=dict)

    def __post_init__(self):
        lo, hi = self.ffd.bounds()
        self.lo, self.hi = lo, hi
        self.spacing = (hi - lo) / self.size
        self.origin = lo + self.spacing / 2
        self.out_grid = self.grid(self.out_size)
        self.warm_grid = self.grid(min(WARMUP_EDGE, self.out_size))
        rng = np.random.default_rng(self.size)
        self.volumes["float32"] = rng.random((self.size,) * 3, dtype=np.float32)

    def grid(self, n: int) -> Grid:
        sp = (self.hi - self.lo) / n
        return Grid((n, n, n), tuple(sp), tuple(self.lo + sp / 2))

    @property
    def n_out(self) -> int:
        return int(np.prod(self.out_grid.shape))

    def volume(self, dtype: str) -> np.ndarray:
        if dtype not in self.volumes:
            f = self.volumes["float32"]
            if np.dtype(dtype).kind in "iu":
                info = np.iinfo(dtype)
                self.volumes[dtype] = np.rint(f * info.max).astype(dtype)
            else:
                self.volumes[dtype] = f.astype(dtype)
        return self.volumes[dtype]

    def warp_kwargs(self, grid: Grid | None = None) -> dict:
        return dict(spacing=tuple(self.spacing), origin=tuple(self.origin),
                    like=grid or self.out_grid)


# --- methods ---------------------------------------------------------------------------------


def run_opencl(case: Case, order: int, dtype: str, variant: str,
               warm: bool = False) -> Callable[[bool], tuple]:
    """birffd_cl's `warp` (OpenCL); clocks "e2e" (the call) and "kernel" (profiling events).

    `warm`: a `WARMUP_EDGE`³ input and output instead, which builds the same kernel.
    """
    vol = case.volume(dtype)
    kwargs = case.warp_kwargs()
    if warm:
        e = min(WARMUP_EDGE, case.size)
        vol = np.ascontiguousarray(vol[:e, :e, :e])
        sp = (case.hi - case.lo) / e
        kwargs = dict(spacing=tuple(sp), origin=tuple(case.lo + sp / 2), like=case.warm_grid)

    def run(first=False):
        stats = WarpStats()
        t = time.perf_counter()
        out = warp(vol, case.ffd, order=order, variant=variant, stats=stats, **kwargs)
        total = time.perf_counter() - t
        return out, {"e2e": total, "kernel": stats.kernel_seconds}

    return run


def run_numpy_reference(case: Case, grid: Grid | None = None) -> Callable[[bool], tuple]:
    vol = case.volume("float32")

    def run(first=False):
        t = time.perf_counter()
        out = warp(vol, case.ffd, order=1, backend="numpy", **case.warp_kwargs(grid))
        return out, {"e2e": time.perf_counter() - t}

    return run


def run_scipy(case: Case, grid: Grid | None = None) -> Callable[[bool], tuple]:
    vol = case.volume("float32")

    def run(first=False):
        t = time.perf_counter()
        out = scipy_baseline(vol, case.ffd, grid or case.out_grid)
        return out, {"e2e": time.perf_counter() - t}

    return run


def run_newton(case: Case, grid: Grid | None = None, evaluator: str = "fused",
               info: dict | None = None, planes: int | None = None) -> Callable[[bool], tuple]:
    """Newton per voxel of `grid`, slab by slab, then `sample_at_params` at its positions.

    On the first timed run (`first`) the closed form is evaluated per slab too (outside
    the timed intervals) to fill `info`: iterations, non-converged fraction among the
    voxels inside the deformed region (by the closed form) and parameter error.
    """
    vol = case.volume("float32")
    grid = grid or case.out_grid
    nz, ny, nx = grid.shape
    planes = planes or max(1, (1 << 16) // (ny * nx))

    def run(first=False):
        out = np.empty(grid.shape, np.float32)
        seconds = 0.0
        acc = {"inside": 0, "nonconv": 0, "iters": [], "err_conv": 0.0, "err_all": 0.0,
               "iters_all": 0}
        for z0 in range(0, nz, planes):
            z1 = min(nz, z0 + planes)
            t = time.perf_counter()
            xyz = grid.world_points((z0, z1)).reshape(-1, 3)
            stu, iters, conv = newton_inverse(case.ffd, xyz, PARAM_ERROR_BOUND,
                                              NEWTON_MAX_ITER, evaluator=evaluator)
            out[z0:z1] = sample_at_params(vol, stu.reshape(z1 - z0, ny, nx, 3))
            seconds += time.perf_counter() - t
            if first and info is not None:
                exact = case.ffd.inverse(xyz)
                inside = np.all((exact >= 0) & (exact <= 1), axis=1)
                err = np.abs(stu - exact).max(axis=1)
                acc["inside"] += int(inside.sum())
                acc["nonconv"] += int((inside & ~conv).sum())
                acc["iters"].append(iters[inside])
                acc["iters_all"] += int(iters.sum())
                if (inside & conv).any():
                    acc["err_conv"] = max(acc["err_conv"], float(err[inside & conv].max()))
                if inside.any():
                    acc["err_all"] = max(acc["err_all"], float(np.nanmax(err[inside])))
        if first and info is not None:
            its = np.concatenate(acc["iters"]) if acc["iters"] else np.zeros(1)
            info.update({
                "evaluator": evaluator, "tolerance_param": PARAM_ERROR_BOUND,
                "max_iter": NEWTON_MAX_ITER, "inside_voxels": acc["inside"],
                "nonconverged_inside_fraction": acc["nonconv"] / max(1, acc["inside"]),
                "iterations_inside_mean": float(its.mean()),
                "iterations_inside_p99": float(np.percentile(its, 99)),
                "iterations_inside_max": int(its.max()),
                "iterations_all_mean": acc["iters_all"] / grid_voxels(grid),
                "param_error_max_converged": acc["err_conv"],
                "param_error_max_inside": acc["err_all"],
            })
        return out, {"e2e": seconds}

    return run


def grid_voxels(grid: Grid) -> int:
    return int(np.prod(grid.shape))


# --- VTK -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VtkConfig:
    """A `vtkGridTransform` sampling φ: `nodes`³ nodes over the parameter range
    `[-margin, 1 + margin]`³ mapped onto the input box, interpolation, inverse settings
    (`tolerance` in world units)."""

    nodes: int
    interpolation: str
    margin: float
    tolerance: float
    iterations: int

    def label(self) -> str:
        return (f"{self.nodes}^3 {self.interpolation} margin {self.margin:g} "
                f"tol {self.tolerance:.1e} iter {self.iterations}")


def vtk_quiet() -> None:
    """Silence VTK's warnings (its inverse prints one per non-converged point)."""
    import vtk

    vtk.vtkObject.GlobalWarningDisplayOff()


def vtk_grid_transform(case: Case, cfg: VtkConfig):
    """`(forward, inverse)` VTK transforms: forward maps an input world point p to
    φ(param(p)), as a displacement grid φ(param(p)) - p over the input box."""
    import vtk

    vtk_quiet()
    from vtk.util import numpy_support

    from .newton import FusedEvaluator

    m = cfg.nodes
    g = np.linspace(-cfg.margin, 1 + cfg.margin, m)
    ext = case.hi - case.lo
    par = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1)  # [ix, iy, iz]
    par = np.ascontiguousarray(par.transpose(2, 1, 0, 3)).reshape(-1, 3)  # x fastest
    with np.errstate(all="ignore"):
        disp = FusedEvaluator(case.ffd).value(par) - (case.lo + par * ext)
    disp = np.nan_to_num(disp, nan=0.0, posinf=1e30, neginf=-1e30)
    img = vtk.vtkImageData()
    img.SetDimensions(m, m, m)
    img.SetSpacing(*((g[1] - g[0]) * ext))
    img.SetOrigin(*(case.lo - cfg.margin * ext))
    arr = numpy_support.numpy_to_vtk(np.ascontiguousarray(disp), deep=1)
    arr.SetNumberOfComponents(3)
    img.GetPointData().SetScalars(arr)
    gt = vtk.vtkGridTransform()
    gt.SetDisplacementGridData(img)
    if cfg.interpolation == "cubic":
        gt.SetInterpolationModeToCubic()
    else:
        gt.SetInterpolationModeToLinear()
    gt.SetInverseTolerance(cfg.tolerance)
    gt.SetInverseIterations(cfg.iterations)
    inverse = gt.GetInverse()
    inverse.Update()
    return gt, inverse


def vtk_map_points(inverse, xyz: np.ndarray) -> np.ndarray:
    """Output world points `(n, 3)` through VTK's inverse transform (to input points)."""
    import vtk
    from vtk.util import numpy_support

    pin, pout = vtk.vtkPoints(), vtk.vtkPoints()
    pin.SetData(numpy_support.numpy_to_vtk(np.ascontiguousarray(xyz, np.float64), deep=1))
    inverse.TransformPoints(pin, pout)
    return numpy_support.vtk_to_numpy(pout.GetData()).astype(np.float64)


def vtk_reslice(case: Case, cfg: VtkConfig, grid: Grid | None = None,
                vol: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Warp with `vtkImageReslice` (linear) through VTK's inverse grid transform; returns
    the output and the seconds of `reslice.Update()` alone (the grid already built).

    vtkImageReslice maps each output point to an input point with its reslice
    transform: that is the inverse of the forward deformation, hence `.GetInverse()`.
    """
    import vtk
    from vtk.util import numpy_support

    vol = case.volume("float32") if vol is None else vol
    grid = grid or case.out_grid
    _, inverse = vtk_grid_transform(case, cfg)
    image = vtk.vtkImageData()
    image.SetDimensions(*vol.shape[::-1])
    image.SetSpacing(*case.spacing)
    image.SetOrigin(*case.origin)
    flat = np.ascontiguousarray(vol).reshape(-1)
    image.GetPointData().SetScalars(numpy_support.numpy_to_vtk(flat, deep=0))
    reslice = vtk.vtkImageReslice()
    reslice.SetInputData(image)
    reslice.SetResliceTransform(inverse)
    reslice.SetInterpolationModeToLinear()
    reslice.SetBackgroundLevel(0.0)
    reslice.SetOutputDimensionality(3)
    reslice.SetOutputSpacing(*grid.spacing)
    reslice.SetOutputOrigin(*grid.origin)
    nz, ny, nx = grid.shape
    reslice.SetOutputExtent(0, nx - 1, 0, ny - 1, 0, nz - 1)
    t = time.perf_counter()
    reslice.Update()
    seconds = time.perf_counter() - t
    data = reslice.GetOutput().GetPointData().GetScalars()
    out = numpy_support.vtk_to_numpy(data).reshape(grid.shape).copy()
    del flat
    return out, seconds


def vtk_candidates(case: Case, quick: bool = False) -> list[VtkConfig]:
    """Grid-transform settings tried: a plain one (VTK's default tolerance, linear) and
    cubic grids over a growing margin (the margin keeps VTK's Newton, which starts from
    `x - displacement(x)`, from converging to a spurious root outside the grid)."""
    ext_min = float(np.min(case.hi - case.lo))
    tight = 0.1 * PARAM_ERROR_BOUND * ext_min
    plain = VtkConfig(16 if quick else 64, "linear", 0.0, 1e-3, 500)
    nodes = (16, 32) if quick else (64, 128)
    margins = (0.0, 1.0) if quick else (0.05, 0.5, 1.0, 2.0)
    return [plain] + [VtkConfig(m, "cubic", mg, tight, 50) for m in nodes for mg in margins]


def _vtk_try(case: Case, cfg: VtkConfig, x_in, e_in, x_all) -> dict:
    ext = case.hi - case.lo
    _, inverse = vtk_grid_transform(case, cfg)
    t = time.perf_counter()
    p = vtk_map_points(inverse, x_in)
    t_in = time.perf_counter() - t
    t = time.perf_counter()
    vtk_map_points(inverse, x_all)
    t_all = time.perf_counter() - t
    err = np.abs((p - case.lo) / ext - e_in).max(axis=1)
    err = np.where(np.isfinite(err), err, 1e30)  # failed (NaN) points: huge
    return {"config": cfg.__dict__ | {"label": cfg.label()},
            "param_error_max": float(err.max()),
            "param_error_p999": float(np.quantile(err, 0.999)),
            "param_error_median": float(np.median(err)),
            "wrong_root_fraction": float(np.mean(err > 1e-3)),
            "inside_mpts_s": len(x_in) / t_in / 1e6, "all_mpts_s": len(x_all) / t_all / 1e6}


def vtk_calibrate(case: Case, quick: bool = False, n_points: int = 20000,
                  seed: int = 0) -> tuple[VtkConfig, list[dict], bool]:
    """Choose VTK's grid-transform settings by measurement on sample points.

    Stage 1 tries `vtk_candidates` (grid and margin, tight tolerance, 50 iterations);
    stage 2 loosens the tolerance and cuts the iterations of the best of them. The
    choice is the fastest reaching the kernels' parameter accuracy (`PARAM_ERROR_BOUND`
    at every sampled inside point), else the most accurate. Error is in parameter space
    against the exact parameters of points inside the deformed region (half of them
    within 1% of a face); speed over points spread over the whole output box (most lie
    outside the region, where VTK's Newton often runs to its iteration limit). Returns
    `(config, table, reached)`.
    """
    rng = np.random.default_rng(seed)
    ext = case.hi - case.lo
    x_all = case.lo + rng.random((max(1, n_points // 5), 3)) * ext
    e_in = rng.random((n_points, 3))
    near = rng.random(n_points) < 0.5  # half of them within 1% of a face
    axis = rng.integers(0, 3, n_points)
    depth = rng.random(n_points) * 0.01
    side = rng.random(n_points) < 0.5
    e_in[near, axis[near]] = np.where(side[near], depth[near], 1 - depth[near])
    x_in = case.ffd.forward(e_in)
    rows = [_vtk_try(case, cfg, x_in, e_in, x_all) for cfg in vtk_candidates(case, quick)]

    def pick(table):
        ok = [r for r in table if r["param_error_max"] <= PARAM_ERROR_BOUND]
        if ok:
            return max(ok, key=lambda r: r["all_mpts_s"]), True
        return min(table, key=lambda r: (r["wrong_root_fraction"], r["param_error_max"])), False

    first, _ = pick(rows)
    base = VtkConfig(**{k: v for k, v in first["config"].items() if k != "label"})
    ext_min = float(np.min(ext))
    for tol_factor, iters in ((0.1, 20), (0.5, 20), (0.5, 10)):
        cfg = VtkConfig(base.nodes, base.interpolation, base.margin,
                        tol_factor * PARAM_ERROR_BOUND * ext_min, iters)
        rows.append(_vtk_try(case, cfg, x_in, e_in, x_all))
    best, reached = pick(rows)
    best["chosen"] = True
    cfg = VtkConfig(**{k: v for k, v in best["config"].items() if k != "label"})
    return cfg, rows, reached


def run_vtk(case: Case, cfg: VtkConfig, grid: Grid | None = None) -> Callable[[bool], tuple]:
    """VTK end to end ("e2e": grid transform built from φ, image wrapped, resliced, copied
    out) and "reslice" (`vtkImageReslice.Update()` alone)."""

    def run(first=False):
        t = time.perf_counter()
        out, update = vtk_reslice(case, cfg, grid)
        return out, {"e2e": time.perf_counter() - t, "reslice": update}

    return run


# --- the work-group sweep --------------------------------------------------------------------


def kernel_launcher(rt, case: Case, variant: str, order: int = 1, dtype: str = "float32"):
    """`(launch(local_size) -> kernel seconds, output)`: one full-input warp launch, set up
    as `warp()` does for a single slab, with a chosen work-group size."""
    vol = case.volume(dtype)
    src = np.ascontiguousarray(vol[..., None])
    if order == 3:
        src, _ = launch.cubic_coefficients(rt, src)
    dst = np.empty(case.out_grid.shape + (1,), launch.device_dtype(rt, vol.dtype))
    n_in = tuple(float(v) for v in (case.size,) * 3)
    block = closed_form.compose_affine(case.ffd.inverse_coefficients(),
                                       case.out_grid.index_to_world())
    kblock, mask = closed_form.kernel_block(block, n_in, max(case.out_grid.shape),
                                            case.ffd.quadric_axis)
    kernel = launch.warp_kernel(
        rt, variant=variant, order=order, mode="constant", mass_preserving=False, channels=1,
        quadric_axis=case.ffd.quadric_axis, affine_mask=mask, wide_index=False,
        src_dtype=src.dtype, dst_dtype=dst.dtype)
    src_buf = launch.host_buffer(rt, src, write=False)
    dst_buf = launch.host_buffer(rt, dst, write=True)
    block_buf = launch.constant_buffer(rt, kblock)
    det_scale = float(np.prod(case.hi - case.lo) / np.prod(case.out_grid.spacing))

    def run(local_size):
        ev = launch.launch_warp(
            rt, kernel, variant, src_buf, dst_buf, block_buf, src_shape=src.shape[2::-1],
            src_offset=(0, 0, 0), src_full=src.shape[2::-1], dst_shape=dst.shape[2::-1] + (0,),
            n_in=n_in, cval=0.0, det_scale=det_scale, local_size=local_size)
        ev.wait()
        return (ev.profile.end - ev.profile.start) * 1e-9

    def output():
        launch.sync_to_host(rt, dst_buf, dst)
        return dst[..., 0]

    return run, output


def _local_label(ls) -> str:
    return "x".join(str(v) for v in ls) if isinstance(ls, tuple | list) else str(ls)


def workgroup_sweep(rt, case: Case, repeats: int) -> list[dict]:
    """Kernel-only time of both variants (order 1, float32) per work-group size."""
    rows = []
    nx = case.out_grid.shape[2]
    for variant, sizes in SWEEP_LOCAL.items():
        run, _ = kernel_launcher(rt, case, variant)
        limit = rt.device.max_work_group_size
        for ls in sizes:
            if np.prod(ls) > limit or (variant == "voxel" and ls > 4 * nx):
                continue
            run(ls)
            times = [run(ls) for _ in range(repeats)]
            rows.append({"net": case.net, "size": case.size, "variant": variant,
                         "local_size": ls, "default": ls == DEFAULT_LOCAL[variant],
                         "best_mvox_s": case.n_out / min(times) / 1e6,
                         "median_mvox_s": case.n_out / statistics.median(times) / 1e6})
    return rows


# --- the run ---------------------------------------------------------------------------------


def face_band(case: Case, band: float = PARAM_ERROR_BOUND, planes: int = 16) -> np.ndarray:
    """Output voxels within `band` (parameter space) of a face of the deformed region.

    Their centres lie on the region's boundary to within the kernels' accuracy, so any
    method may put them either side (sample or `cval`): errors are measured without them.
    """
    block = closed_form.compose_affine(case.ffd.inverse_coefficients(),
                                       case.out_grid.index_to_world())
    nz, ny, nx = case.out_grid.shape
    mask = np.empty(case.out_grid.shape, bool)
    for z0 in range(0, nz, planes):
        z1 = min(nz, z0 + planes)
        p = closed_form.inverse_map_grid(block, (z0, z1), ny, nx)
        with np.errstate(invalid="ignore"):
            loose = np.all((p >= -band) & (p <= 1 + band), axis=-1)
            strict = np.all((p >= band) & (p <= 1 - band), axis=-1)
        mask[z0:z1] = loose & ~strict
    return mask


def _error(out, exact, band=None) -> dict:
    """Max abs difference from the exact image and the fraction of voxels off by more than
    `OFF_THRESHOLD`, over the voxels outside the face `band`."""
    if out is None or exact is None:
        return {}
    diff = np.abs(np.asarray(out, np.float64) - exact)
    if band is not None:
        diff = diff[~band]
    return {"max_abs_error": float(diff.max()) if diff.size else 0.0,
            "fraction_off": float((diff > OFF_THRESHOLD).mean()) if diff.size else 0.0,
            "fraction_off_0.1": float((diff > 0.1).mean()) if diff.size else 0.0}


def _parse_list(text, cast) -> tuple:
    if isinstance(text, str):
        return tuple(cast(v) for v in text.split(",") if v.strip())
    return tuple(cast(v) for v in text)


HEADER = (f"{'net':8} {'size':>5} {'method':36} {'ord':>3} {'dtype':7} {'runs':>4} "
          f"{'best':>9} {'median':>9} {'warm s':>7} {'MiB tr':>7} {'MiB rss':>7} "
          f"{'x numpy':>8} {'x newton':>8} {'x vtk':>7} {'%copy':>6} {'max err':>8} "
          f"{'%off':>6}")


def _format_row(row: dict) -> str:
    def f(key, fmt):
        v = row.get(key)
        return format(v, fmt) if isinstance(v, int | float) else "-"

    off = format(100 * row["fraction_off"], "6.3f") if "fraction_off" in row else "-"
    return (f"{row['net']:8} {row['size']:>5} {row['method']:36} {f('order', '>3')} "
            f"{row.get('dtype') or '-':7} {row['runs']:>4} {f('best_mvox_s', '9.2f')} "
            f"{f('median_mvox_s', '9.2f')} {f('warmup_s', '7.2f')} {f('traced_mib', '7.1f')} "
            f"{f('rss_mib', '7.1f')} {f('x_numpy', '8.1f')} {f('x_newton', '8.1f')} "
            f"{f('x_vtk', '7.1f')} {f('percent_of_copy', '6.1f')} "
            f"{f('max_abs_error', '8.1e')} {off:>6}")


def _row(case: Case, method: str, timing: Timing, clock: str, **extra) -> dict:
    row = {"net": case.net, "size": case.size, "output_edge": case.out_size, "method": method,
           "clock": clock, **timing.figures(clock, case.n_out), "warmup_s": timing.warmup_s,
           "slow": timing.slow, **extra}
    if clock == "e2e":
        row["traced_mib"] = None if timing.traced_peak is None else timing.traced_peak / 2**20
        row["rss_mib"] = None if timing.rss_peak is None else timing.rss_peak / 2**20
    return row


@dataclass
class _Run:
    """What `run_bench` measures with, and what it has found so far."""

    rt: object
    methods: tuple
    orders: tuple
    dtypes: tuple
    repeats: int
    slow_repeats: int
    slow_seconds: float
    quick: bool
    sweep_size: int
    slow_sizes: tuple
    slow_max_seconds: float
    results: dict
    out: Callable[[str], object]
    vtk: dict = field(default_factory=dict)

    def too_slow(self, case: Case, method: str) -> bool:
        """Skip `method` at this size when one run, predicted from its seconds per voxel at
        the previous size of the same net, would exceed `slow_max_seconds` (0: never)."""
        prev = [r for r in self.results["rows"] if r["net"] == case.net and r["method"] == method]
        if not prev or self.slow_max_seconds <= 0:
            return False
        predicted = case.n_out / (prev[-1]["best_mvox_s"] * 1e6)
        if predicted <= self.slow_max_seconds:
            return False
        note = (f"{method} skipped for {case.net} {case.size}^3: one run predicted "
                f"{predicted:.0f} s > --slow-max-seconds {self.slow_max_seconds:g}")
        self.results["skipped"].append(note)
        self.out(f"# {note}")
        return True

    def timed(self, run, warmup=None) -> Timing:
        return timed(run, repeats=self.repeats, slow_repeats=self.slow_repeats,
                     warmup=warmup, slow_seconds=self.slow_seconds,
                     min_seconds=0.0 if self.quick else MIN_TIMED_SECONDS)

    def floors(self, size: int, n_out: int, out) -> float:
        t_copy = self.timed(copy_kernel(self.rt, n_out))
        t_mem = self.timed(memcpy(n_out))
        floor = t_copy.figures("kernel", n_out)
        self.results["floors"].append({
            "size": size, "output_voxels": n_out, "copy_kernel": floor,
            "copy_kernel_e2e": t_copy.figures("e2e", n_out),
            "numpy_memcpy": t_mem.figures("e2e", n_out)})
        out(f"\n# {round(n_out ** (1 / 3))}^3 output: OpenCL copy kernel (memory-traffic floor) "
            f"best {floor['best_mvox_s']:.0f} Mvoxel/s, median {floor['median_mvox_s']:.0f}; "
            f"numpy memcpy best {t_mem.figures('e2e', n_out)['best_mvox_s']:.0f} Mvoxel/s")
        return floor["best_mvox_s"]

    def case(self, case: Case) -> list[dict]:
        """Every method on one case; rows with errors against the exact image."""
        rows, exact, band = [], None, None
        f32 = dict(order=1, dtype="float32")
        if "numpy" in self.methods:
            tm = self.timed(run_numpy_reference(case), run_numpy_reference(case, case.warm_grid))
            exact = tm.output.astype(np.float64)
            band = face_band(case)
            self.results["face_band"].append({"net": case.net, "size": case.size,
                                              "voxels": int(band.sum()),
                                              "fraction": float(band.mean())})
            rows.append(_row(case, "numpy reference", tm, "e2e", **f32, **_error(exact, exact)))
        if "scipy" in self.methods:
            tm = self.timed(run_scipy(case), run_scipy(case, case.warm_grid))
            rows.append(_row(case, "numpy closed form + map_coordinates", tm, "e2e", **f32,
                             **_error(tm.output, exact, band)))
        slow_ok = not self.slow_sizes or case.size in self.slow_sizes
        if ("newton" in self.methods and slow_ok
                and not self.too_slow(case, "newton + map_coordinates")):
            smallest = case.size == min(self.slow_sizes or self.results["settings"]["sizes"])
            for evaluator in ("fused", "ffd") if smallest else ("fused",):
                info = {"net": case.net, "size": case.size}
                tm = self.timed(run_newton(case, evaluator=evaluator, info=info),
                                run_newton(case, case.warm_grid, evaluator))
                label = ("newton + map_coordinates" if evaluator == "fused"
                         else "newton (ffd.forward/.jacobian)")
                rows.append(_row(case, label, tm, "e2e", **f32, **_error(tm.output, exact, band)))
                self.results["newton"].append(info)
        if ("vtk" in self.methods and slow_ok
                and not self.too_slow(case, "vtk reslice (inverse grid transform)")):
            if case.net not in self.vtk:
                cfg, table, reached = vtk_calibrate(case, quick=self.quick)
                self.vtk[case.net] = (cfg, next(r for r in table if r.get("chosen")), reached)
                self.results["vtk_calibration"].append({
                    "net": case.net, "size": case.size, "candidates": table,
                    "chosen": cfg.__dict__, "equal_accuracy": reached})
            cfg, chosen, reached = self.vtk[case.net]
            tm = self.timed(run_vtk(case, cfg), run_vtk(case, cfg, case.warm_grid))
            extra = dict(vtk_config=cfg.label(), vtk_equal_accuracy=reached,
                         vtk_param_error_max=chosen["param_error_max"],
                         vtk_wrong_root_fraction=chosen["wrong_root_fraction"],
                         **_error(tm.output, exact, band))
            rows.append(_row(case, "vtk reslice (inverse grid transform)", tm, "e2e", **f32,
                             **extra))
            rows.append(_row(case, "vtk reslice, Update() only", tm, "reslice", **f32,
                             **extra))
        if "opencl" in self.methods:
            for order in self.orders:
                for dtype in self.dtypes:
                    for variant in launch.VARIANTS:
                        tm = self.timed(run_opencl(case, order, dtype, variant),
                                        run_opencl(case, order, dtype, variant, warm=True))
                        err = (_error(tm.output, exact, band)
                               if order == 1 and dtype == "float32" else {})
                        for clock, name in (("kernel", "kernel only"), ("e2e", "end to end")):
                            rows.append(_row(case, f"opencl {variant} {name}", tm, clock,
                                             order=order, dtype=dtype, variant=variant, **err))
            if case.size == self.sweep_size:
                self.results["workgroup_sweep"].extend(
                    workgroup_sweep(self.rt, case, self.repeats))
        return rows


def run_bench(sizes: Sequence[int] | str | None = DEFAULT_SIZES,
              orders: Sequence[int] | str | None = DEFAULT_ORDERS,
              dtypes: Sequence[str] | str | None = DEFAULT_DTYPES, *, repeats: int = 5,
              slow_repeats: int = 5, json_path: str | None = None,
              plot_path: str | None = None, quick: bool = False,
              out: Callable[[str], object] = print, nets: Sequence[str] = NETS,
              output_size: int | None = None, methods: Sequence[str] | str = METHODS,
              slow_sizes: Sequence[int] | str | None = None,
              slow_seconds: float = SLOW_SECONDS,
              slow_max_seconds: float = SLOW_MAX_SECONDS) -> dict:
    """Run the benchmark; print its tables through `out` and return the results (the JSON
    document: environment, settings, rows, Newton and VTK details, sweep, scaling, targets).

    Per net and size N: an N³ input (random float32; uint8 = its rounded ×255) whose box is
    the net's bounding box, warped onto an `output_size`³ grid (default N³) over the same
    bounds, mode constant. `quick` swaps the default sizes for `QUICK_SIZES` and tries fewer
    VTK settings (for tests). A method whose timed run takes over `slow_seconds` gets
    `slow_repeats` timed runs instead of `repeats`. `slow_sizes` limits the sizes Newton
    and VTK run at (default: all); either is skipped, with a note, at a size where one run
    is predicted (from the previous size) to take over `slow_max_seconds` (0: never).
    """
    t_start = time.perf_counter()
    sizes = _parse_list(sizes or DEFAULT_SIZES, int)
    if quick and sizes == DEFAULT_SIZES:
        sizes = QUICK_SIZES
    orders = _parse_list(orders or DEFAULT_ORDERS, int)
    dtypes = _parse_list(dtypes or DEFAULT_DTYPES, str)
    methods = _parse_list(methods or METHODS, str)
    slow_sizes = _parse_list(slow_sizes or (), int)
    nets = _parse_list(nets or NETS, str)
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ValueError(f"unknown methods {bad}; choose from {','.join(METHODS)}")
    if repeats < 1 or slow_repeats < 1 or min(sizes) < 2:
        raise ValueError("need repeats >= 1, slow_repeats >= 1 and sizes >= 2")
    from ..engine.opencl import get_runtime

    rt = get_runtime() if {"opencl", "copy"} & set(methods) else None
    env = environment(rt)
    settings = _settings(sizes, orders, dtypes, nets, output_size, repeats, slow_repeats,
                         slow_seconds, slow_sizes, quick, methods)
    settings["slow_max_seconds"] = slow_max_seconds
    _print_header(env, settings, out)
    results = {"environment": env, "settings": settings, "rows": [], "floors": [],
               "face_band": [], "newton": [], "vtk_calibration": [], "workgroup_sweep": [],
               "skipped": []}
    run = _Run(rt, methods, orders, dtypes, repeats, slow_repeats, slow_seconds, quick,
               _sweep_size(sizes), slow_sizes, slow_max_seconds, results, out)
    for size in sizes:
        edge = output_size or size
        floor = run.floors(size, edge**3, out) if "copy" in methods else None
        for net in nets:
            case = Case(net, load_lattice(example_path(net)), size, edge)
            rows = run.case(case)
            _ratios(rows, floor)
            out("\n" + HEADER)
            for row in rows:
                out(_format_row(row))
            results["rows"].extend(rows)
            del case, rows
    _report_tail(results, sizes, out)
    for note in results["skipped"]:
        out(f"# {note}")
    results["wall_seconds"] = time.perf_counter() - t_start
    out(f"\n# total wall time {results['wall_seconds']:.0f} s")
    if json_path:
        with open(json_path, "w") as fh:
            json.dump(results, fh, indent=1, default=_json_default)
        out(f"# wrote {json_path}")
    if plot_path:
        plot_results(results, plot_path)
        out(f"# wrote {plot_path}")
    return results


def _settings(sizes, orders, dtypes, nets, output_size, repeats, slow_repeats, slow_seconds,
              slow_sizes, quick, methods) -> dict:
    return {
        "sizes": list(sizes), "orders": list(orders), "dtypes": list(dtypes),
        "nets": list(nets), "output": f"{output_size}^3" if output_size else "N^3 (= input)",
        "repeats": repeats, "slow_repeats": slow_repeats, "slow_seconds": slow_seconds,
        "slow_sizes": list(slow_sizes) or "all", "quick": quick, "methods": list(methods),
        "timing": (f"best and median of at least {repeats} timed runs (fast methods: more, up "
                   f"to {MAX_REPEATS}, until {MIN_TIMED_SECONDS:g} s were timed) after one "
                   "warm-up; a method whose "
                   f"first timed run takes over {slow_seconds:g} s gets {slow_repeats} timed "
                   f"run(s) instead ('runs' column). Warm-up: a {WARMUP_EDGE}^3 warp for "
                   "OpenCL (builds the kernel the timed runs use); a "
                   f"{WARMUP_EDGE}^3 output for the host baselines (nothing to compile). "
                   "Mvoxel/s of output voxels."),
        "memory": ("measured during the first timed run: 'MiB tr' = tracemalloc peak (numpy "
                   "and Python allocations only), 'MiB rss' = RSS high-water mark above the "
                   "RSS before the run (all allocations: OpenCL, VTK, numpy; memory the "
                   "process already holds from earlier runs is reused and not counted)"),
        "newton": (f"newton_inverse: float64, analytic Jacobian, tolerance {PARAM_ERROR_BOUND:g}"
                   " in parameter space (= PARAM_ERROR_BOUND, the kernels' guaranteed error), "
                   f"at most {NEWTON_MAX_ITER} iterations, affine start, step capped at 0.5; "
                   "sampled with scipy.ndimage.map_coordinates order 1 at Newton's positions"),
        "vtk": ("vtkImageReslice (linear, 2 threads) with the inverse of a vtkGridTransform "
                "sampling φ over the input box; grid, margin, tolerance and iterations chosen "
                "per net by measurement (table below)"),
        "errors": (f"against the numpy reference (float64, exact); 'max err' and '%off' (voxels "
                   f"off by > {OFF_THRESHOLD:g}) leave out the voxels within "
                   f"{PARAM_ERROR_BOUND:g} (parameter space) of a face of the deformed region, "
                   "which any method may put either side"),
    }


def _print_header(env: dict, settings: dict, out) -> None:
    out(f"# birffd bench: {env['cpu']}, {env['cores']} cores; Python {env['python']}, "
        f"numpy {env['numpy']}, scipy {env['scipy']}")
    if "device" in env:
        out(f"# OpenCL: {env['device']}, PoCL {env['pocl']}, LLVM {env['llvm']}, "
            f"{env['compute_units']} compute units, max work-group {env['max_work_group_size']}"
            f"; POCL_*/PYOPENCL_* env {env['env'] or '{}'}")
        out(f"# work-groups: row {env['work_group']['row']}; voxel {env['work_group']['voxel']}")
    if env.get("vtk"):
        out(f"# VTK {env['vtk']} ({env['vtk_threads']} threads, SMP {env['vtk_smp_backend']})")
    out(f"# sizes {settings['sizes']}, output {settings['output']}, repeats "
        f"{settings['repeats']}, slow repeats {settings['slow_repeats']} (runs over "
        f"{settings['slow_seconds']:g} s), Newton/VTK sizes {settings['slow_sizes']}, skipped "
        f"where one run is predicted over {settings['slow_max_seconds']:g} s (0: never)")
    for key in ("timing", "memory", "newton", "vtk", "errors"):
        out(f"# {key}: {settings[key]}")


def _sweep_size(sizes) -> int:
    """The size the work-group sweep runs at: the largest not above 256."""
    small = [s for s in sizes if s <= 256]
    return max(small) if small else min(sizes)


def _json_default(o):
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _ratios(case_rows: list[dict], floor: float | None) -> None:
    def best(method):
        return next((r["best_mvox_s"] for r in case_rows if r["method"] == method), None)

    refs = {"x_numpy": best("numpy reference"), "x_newton": best("newton + map_coordinates"),
            "x_vtk": best("vtk reslice (inverse grid transform)")}
    for row in case_rows:
        for key, ref in refs.items():
            row[key] = row["best_mvox_s"] / ref if ref else None
        row["percent_of_copy"] = 100 * row["best_mvox_s"] / floor if floor else None


def _report_tail(results: dict, sizes, out) -> None:
    rows = results["rows"]
    if results["newton"]:
        out("\n# Newton (per voxel, inside = inside the deformed region by the closed form)")
        out(f"{'net':8} {'size':>5} {'evaluator':9} {'inside':>10} {'it mean':>7} {'it p99':>6} "
            f"{'it max':>6} {'it all':>6} {'%nonconv':>9} {'err conv':>9} {'err inside':>10}")
        for n in results["newton"]:
            out(f"{n['net']:8} {n['size']:>5} {n['evaluator']:9} {n['inside_voxels']:>10} "
                f"{n['iterations_inside_mean']:7.2f} {n['iterations_inside_p99']:6.0f} "
                f"{n['iterations_inside_max']:6d} {n['iterations_all_mean']:6.2f} "
                f"{100 * n['nonconverged_inside_fraction']:9.4f} "
                f"{n['param_error_max_converged']:9.1e} {n['param_error_max_inside']:10.1e}")
    for cal in results["vtk_calibration"]:
        out(f"\n# VTK grid transforms tried for {cal['net']} (parameter error vs the closed form "
            f"at inside points; target {PARAM_ERROR_BOUND:g}); equal accuracy "
            f"{'reached' if cal['equal_accuracy'] else 'NOT reached: chosen = most accurate'}")
        for r in cal["candidates"]:
            out(f"  {'*' if r.get('chosen') else ' '} {r['config']['label']:48} max "
                f"{r['param_error_max']:8.1e} p99.9 {r['param_error_p999']:8.1e} median "
                f"{r['param_error_median']:8.1e} wrong root {100 * r['wrong_root_fraction']:6.2f}% "
                f"{r['all_mpts_s']:6.2f} Mpts/s")
    if results["workgroup_sweep"]:
        out("\n# work-group sweep (kernel only, order 1, float32; * = the library's default)")
        for r in results["workgroup_sweep"]:
            out(f"  {r['net']:8} {r['size']:>5} {r['variant']:6} local "
                f"{_local_label(r['local_size']):>7}"
                f"{'*' if r['default'] else ' '} best {r['best_mvox_s']:9.1f} median "
                f"{r['median_mvox_s']:9.1f} Mvoxel/s")
        for net in sorted({r["net"] for r in results["workgroup_sweep"]}):
            sw = [r for r in results["workgroup_sweep"] if r["net"] == net]
            top = max(sw, key=lambda r: r["best_mvox_s"])
            out(f"  fastest for {net}: {top['variant']} local {_local_label(top['local_size'])}")
    # scaling: ns per output voxel across sizes
    scaling = {}
    for r in rows:
        key = (r["net"], r["method"], r.get("order"), r.get("dtype"))
        scaling.setdefault(key, {})[r["size"]] = 1e3 / r["best_mvox_s"]
    results["scaling"] = []
    if len(sizes) > 1:
        out(f"\n# scaling: ns per output voxel (best) by size; ratio = max/min over sizes, "
            f"flat when <= {FLAT_RATIO:g}")
        for (net, method, order, dtype), per in scaling.items():
            if len(per) < 2:
                continue
            ratio = max(per.values()) / min(per.values())
            flat = ratio <= FLAT_RATIO
            results["scaling"].append({"net": net, "method": method, "order": order,
                                       "dtype": dtype, "ns_per_voxel": per, "ratio": ratio,
                                       "flat": flat})
            cells = " ".join(f"{s}:{v:9.2f}" for s, v in sorted(per.items()))
            out(f"  {net:8} {method:36} o{order} {dtype or '-':7} {cells}  ratio {ratio:5.2f}"
                f" {'flat' if flat else 'NOT flat'}")
    # targets
    results["targets"] = []
    out("\n# targets, end to end, order 1 float32 (best OpenCL variant): >= 300x Newton, "
        ">= 100x VTK")
    for net, size in sorted({(r["net"], r["size"]) for r in rows}):
        sel = [r for r in rows if r["net"] == net and r["size"] == size]
        cl = [r for r in sel if r["method"].startswith("opencl") and r["clock"] == "e2e"
              and r.get("order") == 1 and r.get("dtype") == "float32"]
        if not cl:
            continue
        top = max(cl, key=lambda r: r["best_mvox_s"])
        t = {"net": net, "size": size, "variant": top["variant"],
             "mvox_s": top["best_mvox_s"], "x_newton": top.get("x_newton"),
             "x_vtk": top.get("x_vtk")}
        vtk_row = next((r for r in sel if r["method"].startswith("vtk")), None)
        t["vtk_equal_accuracy"] = vtk_row["vtk_equal_accuracy"] if vtk_row else None
        t["newton_ok"] = None if t["x_newton"] is None else t["x_newton"] >= 300
        t["vtk_ok"] = None if t["x_vtk"] is None else t["x_vtk"] >= 100
        results["targets"].append(t)

        def verdict(x, ok):
            return "-" if x is None else f"{x:7.1f}x ({'met' if ok else 'NOT met'})"

        note = ""
        if vtk_row:
            note = (" [VTK " + ("at equal accuracy" if vtk_row["vtk_equal_accuracy"] else
                                "NOT at equal accuracy (its best)")
                    + f": sampled param error {vtk_row['vtk_param_error_max']:.1e}, image max "
                    f"err {vtk_row.get('max_abs_error', float('nan')):.1e}, "
                    f"{100 * vtk_row.get('fraction_off', float('nan')):.3f}% voxels off]")
        out(f"  {net:8} {size:>5} {top['variant']:5} {top['best_mvox_s']:9.1f} Mvoxel/s  "
            f"vs Newton {verdict(t['x_newton'], t['newton_ok'])}  vs VTK "
            f"{verdict(t['x_vtk'], t['vtk_ok'])}{note}")


def plot_results(results: dict, path: str) -> None:
    """Throughput (best, Mvoxel/s) against volume size for every method, one panel per net.

    Order 1 float32 (the figure every method shares) in colour; the OpenCL end-to-end
    figures of the other orders and dtypes as thin grey lines; the copy floors dotted.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["rows"]
    nets = sorted({r["net"] for r in rows}) or ["(none)"]
    fig, axes = plt.subplots(1, len(nets), figsize=(6.5 * len(nets) + 3, 5.2), squeeze=False)
    colours = plt.get_cmap("tab10").colors
    for ax, net in zip(axes[0], nets, strict=True):
        headline, other = {}, {}
        for r in rows:
            if r["net"] != net:
                continue
            key = r["method"]
            if r.get("order") == 1 and r.get("dtype") == "float32":
                headline.setdefault(key, []).append((r["size"], r["best_mvox_s"]))
            elif r["method"].startswith("opencl") and r["clock"] == "e2e":
                other.setdefault(f"{key} o{r['order']} {r['dtype']}", []).append(
                    (r["size"], r["best_mvox_s"]))
        for i, (_label, pts) in enumerate(sorted(other.items())):
            pts.sort()
            ax.plot(*zip(*pts, strict=True), color="0.6", lw=0.8, ls="--", marker=".",
                    label="OpenCL end to end, other orders/dtypes" if i == 0 else None)
        for i, (label, pts) in enumerate(sorted(headline.items())):
            pts.sort()
            ax.plot(*zip(*pts, strict=True), color=colours[i % len(colours)], lw=2,
                    marker="o", label=label)
        floors = sorted(results.get("floors", []), key=lambda f: f["size"])
        if floors:
            xs = [f["size"] for f in floors]
            ax.plot(xs, [f["copy_kernel"]["best_mvox_s"] for f in floors], "k:", marker="s",
                    label="OpenCL copy kernel (floor)")
            ax.plot(xs, [f["numpy_memcpy"]["best_mvox_s"] for f in floors], color="0.4",
                    ls=":", marker="^", label="numpy memcpy")
        ax.set_yscale("log")
        ax.set_xlabel("volume edge N (N³ voxels)")
        ax.set_ylabel("Mvoxel/s of output (best)")
        ax.set_title(f"{net}: order 1, float32 input")
        ax.grid(True, which="both", alpha=0.3)
    handles, labels = axes[0][-1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center right", fontsize=7)
    fig.suptitle("birffd_cl warp throughput against the iterative baselines")
    fig.tight_layout(rect=(0, 0, 1 - 2.8 / fig.get_figwidth(), 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- command line ----------------------------------------------------------------------------


def add_bench_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the `birffd bench` options to `parser`."""
    parser.add_argument("--sizes", default=",".join(map(str, DEFAULT_SIZES)),
                        help="volume edges N (N^3 input and output), default 128,256,384")
    parser.add_argument("--orders", default=",".join(map(str, DEFAULT_ORDERS)),
                        help="interpolation orders for the OpenCL kernels (default 0,1,3)")
    parser.add_argument("--dtypes", default=",".join(DEFAULT_DTYPES),
                        help="input dtypes for the OpenCL kernels (default uint8,float32)")
    parser.add_argument("--nets", default=",".join(NETS), help="bundled nets (figure2,figure3)")
    parser.add_argument("--output-size", type=int, metavar="M",
                        help="fixed M^3 output grid (default: N^3, the input size)")
    parser.add_argument("--methods", default=",".join(METHODS),
                        help=f"subset of {','.join(METHODS)}")
    parser.add_argument("--slow-sizes", metavar="N,...",
                        help="sizes Newton and VTK run at (default: all of --sizes)")
    parser.add_argument("--slow-max-seconds", type=float, default=SLOW_MAX_SECONDS,
                        help="skip Newton/VTK at a size where one run is predicted to take "
                             f"longer (default {SLOW_MAX_SECONDS:g}; 0: never skip)")
    parser.add_argument("--repeats", type=int, default=5,
                        help="timed runs per figure, at least (5; fast methods run until "
                        f"{MIN_TIMED_SECONDS:g} s were timed, at most {MAX_REPEATS} runs)")
    parser.add_argument("--slow-repeats", type=int, default=5,
                        help=f"timed runs for methods slower than {SLOW_SECONDS:g} s a run "
                        "(5; fewer for a quicker run)")
    parser.add_argument("--json", metavar="OUT", help="write all results as JSON")
    parser.add_argument("--plot", metavar="OUT.png", help="plot throughput against size")
    parser.add_argument("--quick", action="store_true",
                        help=f"tiny sizes ({','.join(map(str, QUICK_SIZES))}) for a smoke test")
    return parser


def bench_main(args: argparse.Namespace) -> int:
    """Run `run_bench` from parsed `add_bench_arguments` options; returns the exit status
    (0, or 2 with a one-line message on stderr for bad options)."""
    try:
        run_bench(args.sizes, args.orders, args.dtypes, repeats=args.repeats,
                  slow_repeats=args.slow_repeats, json_path=args.json, plot_path=args.plot,
                  quick=args.quick, nets=_parse_list(args.nets, str),
                  output_size=args.output_size, methods=_parse_list(args.methods, str),
                  slow_sizes=args.slow_sizes, slow_max_seconds=args.slow_max_seconds)
    except ValueError as exc:
        print(f"birffd bench: error: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="birffd bench", description=__doc__.splitlines()[0])
    return bench_main(add_bench_arguments(parser).parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
