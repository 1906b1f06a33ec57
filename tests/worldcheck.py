"""An independent world-space truth for warps: per output voxel centre `X` (from the output
affine), the input point `D⁻¹(X)` from the closed form in float64, its continuous index
from the input's own affine (numpy.linalg, not the engine's index maps), and the value
from `scipy.ndimage.map_coordinates` (order 0 or 1, edge-clamped like the kernels)."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

import birffd_cl as bf
from birffd_cl.core.grid import Grid
from birffd_cl.engine.warp import PARAM_ERROR_BOUND, resolve


def world_truth(volume: bf.Volume, deformation, out_affine: np.ndarray, out_shape, order: int):
    """`(values, valid)` on the output grid: `valid` marks voxels whose input point lies in
    the deformed region and on the input's voxels, away (for order 0) from rounding ties."""
    d = resolve(deformation, Grid.of(volume))
    nz, ny, nx = out_shape
    iz, iy, ix = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    idx = np.stack([ix, iy, iz], axis=-1).reshape(-1, 3).astype(float)
    x = idx @ out_affine[:3, :3].T + out_affine[:3, 3]
    y = d.deform_inverse(x)
    a = volume.affine
    f = np.linalg.solve(a[:3, :3], (y - a[:3, 3]).T).T  # (ix, iy, iz)
    n = np.array(volume.shape[::-1], float)
    slack = PARAM_ERROR_BOUND * n.max() + 1e-6
    with np.errstate(invalid="ignore"):
        valid = np.all(np.isfinite(f), axis=1) & np.all(
            (f >= -0.5 + slack) & (f <= n - 0.5 - slack), axis=1
        )
        if order == 0:
            frac = f - np.floor(f)
            valid &= np.all(np.abs(frac - 0.5) > slack, axis=1)
    data = np.asarray(volume.data, dtype=np.float64)
    coords = np.clip(np.nan_to_num(f), 0, n - 1)[:, ::-1].T  # (z, y, x) rows
    values = ndimage.map_coordinates(data, coords, order=order, mode="nearest")
    return values.reshape(out_shape), valid.reshape(out_shape)
