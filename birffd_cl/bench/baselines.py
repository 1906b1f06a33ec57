"""The iterative and library baselines, on the same cases as birffd_cl's own methods.

- numpy closed-form inverse + `scipy.ndimage.map_coordinates(order=1)` (`run_scipy`), the
  parameters from the case's `WarpMap` (the blocks the kernels evaluate);
- per-voxel Newton inversion of the same φ (`newton.newton_inverse`, tolerance
  `PARAM_ERROR_BOUND` in parameter space) + the same `map_coordinates` sampling
  (`run_newton`);
- VTK: `vtkImageReslice` through the inverse of a `vtkGridTransform` sampled from φ, its
  settings chosen per net by measurement (`vtk_calibrate`, `run_vtk`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core.grid import Grid
from ..engine.warp import PARAM_ERROR_BOUND
from ..engine.warpmap import WarpMap
from .newton import FusedEvaluator, newton_inverse
from .runs import Case, grid_params

NEWTON_MAX_ITER = 20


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


def scipy_baseline(vol: np.ndarray, wmap: WarpMap, planes: int = 16) -> np.ndarray:
    """numpy closed-form inverse (float64, broadcast per slab of `planes`, from the stage
    blocks of `wmap`) + `scipy.ndimage.map_coordinates(order=1)` on the voxels inside the
    deformed region."""
    out = np.empty(wmap.out_grid.shape, np.float32)
    nz = wmap.out_grid.shape[0]
    for z0 in range(0, nz, planes):
        z1 = min(nz, z0 + planes)
        out[z0:z1] = sample_at_params(vol, grid_params(wmap, (z0, z1)))
    return out


def run_scipy(case: Case, grid: Grid | None = None) -> Callable[[bool], tuple]:
    """`scipy_baseline` on the case's `WarpSpec` (built in the timed call, as `warp()`
    builds its own)."""
    vol = case.volume("float32")

    def run(first=False):
        t = time.perf_counter()
        out = scipy_baseline(vol, case.spec(grid=grid).map)
        return out, {"e2e": time.perf_counter() - t}

    return run


def run_newton(
    case: Case,
    grid: Grid | None = None,
    evaluator: str = "fused",
    info: dict | None = None,
    planes: int | None = None,
) -> Callable[[bool], tuple]:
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
        acc = {
            "inside": 0,
            "nonconv": 0,
            "iters": [],
            "err_conv": 0.0,
            "err_all": 0.0,
            "iters_all": 0,
        }
        for z0 in range(0, nz, planes):
            z1 = min(nz, z0 + planes)
            t = time.perf_counter()
            xyz = grid.world_points((z0, z1)).reshape(-1, 3)
            stu, iters, conv = newton_inverse(
                case.ffd, xyz, PARAM_ERROR_BOUND, NEWTON_MAX_ITER, evaluator=evaluator
            )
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
            info.update(
                {
                    "evaluator": evaluator,
                    "tolerance_param": PARAM_ERROR_BOUND,
                    "max_iter": NEWTON_MAX_ITER,
                    "inside_voxels": acc["inside"],
                    "nonconverged_inside_fraction": acc["nonconv"] / max(1, acc["inside"]),
                    "iterations_inside_mean": float(its.mean()),
                    "iterations_inside_p99": float(np.percentile(its, 99)),
                    "iterations_inside_max": int(its.max()),
                    "iterations_all_mean": acc["iters_all"] / grid_voxels(grid),
                    "param_error_max_converged": acc["err_conv"],
                    "param_error_max_inside": acc["err_all"],
                }
            )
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
        return (
            f"{self.nodes}^3 {self.interpolation} margin {self.margin:g} "
            f"tol {self.tolerance:.1e} iter {self.iterations}"
        )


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


def vtk_reslice(
    case: Case, cfg: VtkConfig, grid: Grid | None = None, vol: np.ndarray | None = None
) -> tuple[np.ndarray, float]:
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
    return {
        "config": cfg.__dict__ | {"label": cfg.label()},
        "param_error_max": float(err.max()),
        "param_error_p999": float(np.quantile(err, 0.999)),
        "param_error_median": float(np.median(err)),
        "wrong_root_fraction": float(np.mean(err > 1e-3)),
        "inside_mpts_s": len(x_in) / t_in / 1e6,
        "all_mpts_s": len(x_all) / t_all / 1e6,
    }


def vtk_calibrate(
    case: Case, quick: bool = False, n_points: int = 20000, seed: int = 0
) -> tuple[VtkConfig, list[dict], bool]:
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
        cfg = VtkConfig(
            base.nodes,
            base.interpolation,
            base.margin,
            tol_factor * PARAM_ERROR_BOUND * ext_min,
            iters,
        )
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
