"""Axis-aligned voxel grids and the parameter cube ↔ world box convention.

Arrays are `(z, y, x[, c])`; `shape` here is that `(nz, ny, nx)`. `spacing` and
`origin` are in world order `(x, y, z)`; `origin` is the centre of voxel `[0, 0, 0]`.
The parameter cube `[0, 1]^3` is the grid's full box, edge to edge:
`box = (origin - spacing/2, origin + (n - 1/2) spacing)`, so voxel centre `i`
sits at parameter `(i + 1/2) / n`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _triple(value, name: str, positive: bool = False) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (3,)).copy()
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{name} must be positive, got {value!r}")
    return arr


@dataclass(frozen=True)
class Grid:
    """An axis-aligned grid: `shape` `(nz, ny, nx)`, `spacing`/`origin` `(x, y, z)`."""

    shape: tuple[int, int, int]
    spacing: tuple[float, float, float] = (1.0, 1.0, 1.0)
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        shape = tuple(int(n) for n in self.shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(f"grid shape must be 3 positive sizes (z, y, x), got {self.shape}")
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "spacing", tuple(_triple(self.spacing, "spacing", True)))
        object.__setattr__(self, "origin", tuple(_triple(self.origin, "origin")))

    @property
    def size_xyz(self) -> np.ndarray:
        """Voxel counts in world order `(nx, ny, nz)`."""
        return np.array(self.shape[::-1], dtype=float)

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """World box `(lo, hi)` covered by the voxels, edge to edge."""
        sp, org = np.asarray(self.spacing), np.asarray(self.origin)
        return org - sp / 2, org + (self.size_xyz - 0.5) * sp

    def index_to_world(self) -> np.ndarray:
        """4x4 `H` with `(1, x, y, z) = H @ (1, ix, iy, iz)`."""
        h = np.eye(4)
        h[1:, 0] = self.origin
        h[1:, 1:] = np.diag(self.spacing)
        return h

    def world_points(self, z_range: tuple[int, int] | None = None) -> np.ndarray:
        """World coordinates of voxel centres `(nz', ny, nx, 3)` for slices `z_range`."""
        z0, z1 = z_range or (0, self.shape[0])
        iz, iy, ix = np.meshgrid(np.arange(z0, z1), np.arange(self.shape[1]),
                                 np.arange(self.shape[2]), indexing="ij")
        idx = np.stack([ix, iy, iz], axis=-1).astype(float)
        return np.asarray(self.origin) + idx * np.asarray(self.spacing)

    def slab(self, z0: int, z1: int) -> Grid:
        """The sub-grid of output slices `z0:z1`."""
        org = np.asarray(self.origin).copy()
        org[2] += z0 * self.spacing[2]
        return Grid((z1 - z0, self.shape[1], self.shape[2]), self.spacing, tuple(org))

    @classmethod
    def covering(cls, lo, hi, spacing) -> Grid:
        """Grid at `spacing` whose box covers `[lo, hi]`, centred on it."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        spacing = _triple(spacing, "spacing", True)
        n = np.maximum(1, np.ceil((hi - lo) / spacing - 1e-9)).astype(int)
        centre = (lo + hi) / 2
        origin = centre - (n - 1) / 2 * spacing
        return cls(tuple(int(v) for v in n[::-1]), tuple(spacing), tuple(origin))


def output_grid(ffd, input_grid: Grid, *, output_shape=None, output_spacing=None,
                output_origin=None, like=None) -> Grid:
    """The output grid: `like`, or built from shape/spacing/origin, defaulting to a grid
    over `ffd.bounds()` at the input spacing."""
    if like is not None:
        if any(v is not None for v in (output_shape, output_spacing, output_origin)):
            raise ValueError("give either like= or output_shape/output_spacing/output_origin")
        if isinstance(like, Grid):
            return like
        return Grid(like.shape, like.spacing, like.origin)
    lo, hi = ffd.bounds()
    if output_shape is not None:
        shape = tuple(int(n) for n in output_shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(f"output_shape must be 3 positive sizes (z, y, x), got {output_shape}")
        n = np.array(shape[::-1], float)
        if output_spacing is None:
            spacing = (hi - lo) / n
            spacing = np.where(spacing > 0, spacing, np.asarray(input_grid.spacing))
        else:
            spacing = _triple(output_spacing, "output_spacing", True)
        if output_origin is None:
            origin = (lo + hi) / 2 - (n - 1) / 2 * spacing
        else:
            origin = _triple(output_origin, "output_origin")
        return Grid(shape, tuple(spacing), tuple(origin))
    spacing = input_grid.spacing if output_spacing is None else output_spacing
    grid = Grid.covering(lo, hi, spacing)
    if output_origin is not None:
        grid = Grid(grid.shape, grid.spacing, tuple(_triple(output_origin, "output_origin")))
    return grid
