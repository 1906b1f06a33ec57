"""Shared by the OME-Zarr, TIFF-geometry and unit tests: an anisotropic microscope volume
(µm) holding a linear ramp of world position, and the bundled bump lattice written out in
numbers of a given unit, so that the truth of a warp is the closed form g(D⁻¹(X))."""

from __future__ import annotations

import json

import numpy as np

from birffd_cl.core.grid import Grid
from birffd_cl.core.lattice import example_path, parse_lattice
from birffd_cl.engine.warp import PARAM_ERROR_BOUND

SHAPE = (10, 16, 20)  # z, y, x
SPACING = (0.25, 0.3, 1.5)  # x, y, z in µm: anisotropic, like a confocal stack
ORIGIN = (2.0, -1.0, 4.5)
GRAD = np.array([1.0, 2.0, 0.5])  # g(x, y, z) = GRAD . (x, y, z), per µm


def ramp(shape=SHAPE, spacing=SPACING, origin=ORIGIN, dtype=np.float32) -> np.ndarray:
    """g at the voxel centres, `(z, y, x)`."""
    grid = Grid(shape, spacing, origin)
    return (grid.world_points() @ GRAD).reshape(shape).astype(dtype)


def box_um(shape=SHAPE, spacing=SPACING, origin=ORIGIN) -> np.ndarray:
    lo, hi = Grid(shape, spacing, origin).world_box()
    return np.array([lo, hi])


def bump_document(box, unit: str, factor: float = 1.0) -> dict:
    """The bundled bump (box units) as a lattice file in `unit`: numbers = `factor` *
    (µm positions on `box`)."""
    doc = json.loads(example_path("bump").read_text())
    frac = np.asarray(doc["control_points"], float)
    box = np.asarray(box, float)
    doc["control_points"] = ((box[0] + frac * (box[1] - box[0])) * factor).tolist()
    doc["rest_box"] = (box * factor).tolist()
    doc["units"] = unit
    return doc


def bump_um(box):
    """The µm lattice the truth uses (built from µm numbers, not by conversion)."""
    return parse_lattice(bump_document(box, "um"))


def truth(ffd_um, out_grid: Grid, in_grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """`(g(D⁻¹(X)), mask)` on `out_grid`: mask marks input points between the input's first
    and last voxel centres (where linear interpolation of a ramp is exact)."""
    x = out_grid.world_points().reshape(-1, 3)
    y = ffd_um.deform_inverse(x)
    a = in_grid.affine()
    f = np.linalg.solve(a[:3, :3], (y - a[:3, 3]).T).T
    n = np.array(in_grid.shape[::-1], float)
    slack = PARAM_ERROR_BOUND * n.max() + 1e-9
    with np.errstate(invalid="ignore"):
        mask = np.all(np.isfinite(f), axis=1) & np.all((f >= slack) & (f <= n - 1 - slack), 1)
    return (np.nan_to_num(y) @ GRAD).reshape(out_grid.shape), mask.reshape(out_grid.shape)


def tolerance(in_grid: Grid, values: np.ndarray, float32: bool = True) -> float:
    """|g| rounding in float32 plus the float32 kernels' index error along each axis."""
    step = GRAD * np.asarray(in_grid.spacing)
    index = float(np.sum(step * PARAM_ERROR_BOUND * np.array(in_grid.shape[::-1])))
    scale = float(np.abs(values).max())
    return (index + 8 * 6e-8 * scale) if float32 else 1e-9 * max(scale, 1.0)
